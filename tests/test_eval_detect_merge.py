"""tools/eval_detect: chunks of seeds run separately and merged into one table (no PIV: results made by hand)."""

from __future__ import annotations

import json

import pytest

from gelstream.tools.eval_detect import RunResult, main, make_spec, merge_runs


def _run(kind: str, seed: int, frame: int | None, truth: int | None = 20) -> RunResult:
    ev = [] if frame is None else [{"kind": "detachment", "frame": frame, "emitted_frame": frame + 1,
                                    "confidence": 0.9, "detail": "wall=both: test"}]
    return RunResult(kind=kind, seed=seed, params={"uncaging_frame": 4}, truth_detach=truth, truth_wall="both",
                     truth_onset=5, truth_bad=[], events=ev, peak_evidence=None if truth else 0.4)


def _write(path, runs):
    path.write_text(json.dumps({"runs": [r.__dict__ for r in runs]}))


def test_chunks_of_seeds_merge_into_one_table(tmp_path, capsys):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    _write(a, [_run("detach-mid", 0, 20), _run("still", 0, None, truth=None)])
    _write(b, [_run("detach-mid", 1, 25), _run("still", 1, None, truth=None)])
    assert main(["--merge", str(a), str(b), "--json", str(tmp_path / "all.json")]) == 0
    doc = json.loads((tmp_path / "all.json").read_text())
    assert doc["runs_per_kind"] == {"detach-mid": 2, "still": 2}
    mid = doc["kinds"]["detach-mid"]
    assert mid["within_target"] == 0.5 and mid["frame_delay"] == {"median": 2.5, "max": 5.0}
    assert doc["kinds"]["still"]["false_detachments"] == 0 and doc["kinds"]["still"]["peak_evidence_max"] == 0.4
    assert "| detach-mid | 2 |" in capsys.readouterr().out


def test_a_run_in_two_chunks_is_refused():
    with pytest.raises(SystemExit, match="detach-mid:3"):
        merge_runs([_run("detach-mid", 3, 20)], [_run("detach-mid", 3, 21)])


def test_seed_ranges_are_the_same_runs_whatever_the_chunk():
    assert make_spec("detach-slow", 7).source == make_spec("detach-slow", 7).source
    assert make_spec("detach-slow", 7).source["detach_ramp_frames"] > 0
