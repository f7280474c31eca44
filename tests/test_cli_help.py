"""The command line as a new user meets it: descriptions, built-in scenes, option checks, nothing left on failure."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from gelstream.cli import build_parser, main


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_every_subcommand_has_a_description_and_pipeline_commands_have_no_progress():
    subs = _subparsers()
    assert {"demo", "run", "scenes", "replay", "report", "sim", "source", "worker", "aggregator"} <= set(subs)
    for name, p in subs.items():
        assert p.description and len(p.description) > 20, name
        assert "``" not in p.description, name
    for name in ("demo", "run", "replay", "sim"):
        assert "--no-progress" in subs[name]._option_string_actions, name


def test_scenes_lists_the_built_in_scenes(capsys):
    assert main(["scenes"]) == 0
    out = capsys.readouterr().out
    for name in ("demo", "free-synthetic", "lattice-pinned-detach"):
        assert any(line.startswith(name + " ") for line in out.splitlines()), out
    assert "gelstream run NAME" in out


def test_run_accepts_a_built_in_name_and_names_the_choices_otherwise(tmp_path, capsys):
    from gelstream.commands.run import resolve_scene
    from gelstream.stream.scene import builtin_scene_path

    assert resolve_scene("demo") == builtin_scene_path("demo")
    assert main(["run", "no-such-scene", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "no-such-scene" in err and "demo" in err and "gelstream scenes" in err
    assert main(["run", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("command", [["demo"], ["run", "demo"], ["replay", "x.tif"]])
def test_workers_below_one_is_refused_before_anything_is_created(tmp_path, capsys, command):
    out = tmp_path / "o"
    assert main([*command, "--out", str(out), "--workers", "0"]) == 2
    assert "--workers=0" in capsys.readouterr().err
    assert not out.exists()


def test_a_failed_report_creates_no_out_folder(tmp_path, capsys):
    out = tmp_path / "report"
    assert main(["report", str(tmp_path / "no-run"), "--out", str(out)]) == 2
    assert capsys.readouterr().err.startswith("gelstream: error:")
    assert not out.exists()


def test_a_run_says_at_once_that_stages_are_starting(tmp_path):
    from gelstream.tests.stream_helpers import write_scene

    scene = write_scene(tmp_path, n_frames=3)
    proc = subprocess.run([sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[0].endswith("starting stages…")  # stdout: an error stays one line on stderr
    cmd = [sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(tmp_path / "q"), "--no-progress"]
    quiet = subprocess.run(cmd, capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert quiet.returncode == 0 and "starting stages" not in quiet.stdout + quiet.stderr
