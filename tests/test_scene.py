"""Scenes: TOML in, validated model out; bad keys and values named in the error."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

import pytest

from gelstream.errors import ConfigError
from gelstream.stream.scene import builtin_scene_path, load_scene, scene_from_dict

SCENES = sorted(Path(str(files("gelstream") / "scenes")).glob("*.toml"))


def test_every_shipped_scene_loads():
    assert {p.stem for p in SCENES} >= {"demo", "free-synthetic", "lattice-pinned-detach", "tiff-replay"}
    for p in SCENES:
        scene = load_scene(p)
        assert scene.name and scene.source.kind


def test_a_free_scene_runs_no_wall_detector_and_a_pinned_one_does():
    free = load_scene(builtin_scene_path("free-synthetic"))
    pinned = load_scene(builtin_scene_path("demo"))
    assert "detachment" not in free.enabled_events() and "hourglass" not in free.enabled_events()
    assert {"detachment", "hourglass"} <= set(pinned.enabled_events())


def test_unknown_key_is_named(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[source]\nkind = "synthetic"\n[piv]\nprest = "fast"\n')
    with pytest.raises(ConfigError, match=r"unknown key 'piv\.prest'"):
        load_scene(p)


@pytest.mark.parametrize(
    ("data", "fragment"),
    [
        ({"boundary": {"kind": "pinned"}}, "needs left_wall_px and right_wall_px"),
        ({"boundary": {"kind": "pinned", "left_wall_px": 50, "right_wall_px": 10}}, "must be < right_wall_px"),
        ({"metrics": {"strain_fit_k": 4}}, "must be odd"),
        ({"piv": {"preset": "fastest"}}, "piv.preset"),
        ({"interval_s": -1.0}, "interval_s"),
    ],
)
def test_bad_values_name_the_parameter(data, fragment):
    with pytest.raises(ConfigError, match=fragment):
        scene_from_dict({"source": {"kind": "synthetic"}, **data})


def test_relative_source_path_resolves_against_the_scene_file(tmp_path):
    (tmp_path / "sub").mkdir()
    p = tmp_path / "sub" / "s.toml"
    p.write_text('[source]\nkind = "tiff"\npath = "rec.tif"\n')
    assert load_scene(p).source.path == (tmp_path / "sub" / "rec.tif").resolve()


def test_missing_or_broken_files_and_unknown_builtin(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_scene(tmp_path / "nope.toml")
    (tmp_path / "bad.toml").write_text("[source\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scene(tmp_path / "bad.toml")
    with pytest.raises(ConfigError, match="choose one of"):
        builtin_scene_path("no-such-scene")
