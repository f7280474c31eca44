"""Evaluation of the live detectors on simulated experiments with artefacts (issue 8).

For each kind (detachment early / mid / late, slow, fast, from one wall; a pinned gel
that holds; an hourglass; a still gel; a free gel), ``--runs`` seeded runs of the
synthetic camera with varied textures (particles, filaments, photo, blobs), frame
sizes and noise levels, and the artefacts of a real uncaging experiment: the UV flash
at the uncaging frame (and sometimes another), bleaching of 0-5 %/min, 1-2 defocused
frames, a stage drift of up to 0.5 px/frame in any direction; some runs have no
pre-uncaging frames. The analysis chain runs in-process as the worker and the
aggregator run it (PIV of each pair with the scene's preset, then
`OnlineAnalysis.update`; `observe_frame` for the first frame), which is what keeps
200 runs affordable on two cores; `tests/test_detect_e2e.py` runs the same kind of
scene through the real pipeline.

Truth: the camera's ``detach_frame`` (the first detached frame: the pair
``(d-1, d)`` is the first with the gel's edge leaving a wall) and the motion onset
``uncaging_frame + 1`` (the first step with motion). Per kind it prints the delay of
``frame`` and of ``emitted_frame`` behind the truth (median, max), the share of runs
within the targets (``0 <= frame - truth <= 2`` and ``emitted_frame - truth <= 2``),
misses, false detachments (fired on a gel that never lets go, or before the truth),
false ``stall_end`` (fired on a still gel, before the motion, or without a
pre-uncaging baseline), the stall delay, and the bad-frame recall against the
camera's flash/defocus truth. Confidence calibration: the share of correct
detachment events per confidence bin over all runs.

    python -m gelstream.tools.eval_detect [--runs 20] [--first-seed 0] [--kinds detach-mid,still] [--json out.json]
    python -m gelstream.tools.eval_detect --merge a.json b.json --json all.json     # chunks -> one table
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

KINDS = ("detach-early", "detach-mid", "detach-late", "detach-slow", "detach-fast", "detach-one-wall",
         "pinned-holds", "hourglass", "still", "free")
DETACHING = tuple(k for k in KINDS if k.startswith("detach"))
TEXTURES = ("particles", "filaments", "photo", "blobs")
SIZES = ((192, 256), (224, 288), (256, 320), (192, 320))
INTERVAL_S = 20.0
EVENTS_PINNED = ("stall_end", "detachment", "hourglass", "local_rupture", "global_rupture")
EVENTS_FREE = ("stall_end", "local_rupture", "global_rupture")


@dataclass
class RunSpec:
    """One simulated run: the source config (dict for `SyntheticSourceConfig`) and the scene around it."""

    kind: str
    seed: int
    source: dict[str, Any]
    walls_px: tuple[float, float] | None

    @property
    def uncaging_frame(self) -> int:
        return int(self.source["uncaging_frame"])


@dataclass
class RunResult:
    """What one run gave, against its truth."""

    kind: str
    seed: int
    params: dict[str, Any]
    truth_detach: int | None
    truth_wall: str | None
    truth_onset: int | None
    truth_bad: list[int]
    events: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, float] = field(default_factory=dict)
    flagged_bad: list[int] = field(default_factory=list)
    seconds: float = 0.0
    peak_evidence: float | None = None
    """Largest detachment evidence (CUSUM / its threshold) reached before any detachment fired (pinned runs)."""
    mask_gap_at_emit_px: float | None = None
    """How much further from its wall the gel edge was in the masks, at the frame the detachment was emitted
    (the larger of the two walls, px): what the masks had seen when the flow fired."""
    mask_gap_max_px: float | None = None
    """Largest change of a gel edge's distance to its wall in the masks over the run, px (either sign), on a
    gel that never lets go: the masks' jitter."""

    @property
    def uncaging_frame(self) -> int:
        return int(self.params["uncaging_frame"])


def make_spec(kind: str, seed: int) -> RunSpec:
    """The run ``seed`` of ``kind`` (deterministic)."""
    if kind not in KINDS:
        raise ValueError(f"kind {kind!r}: choose from {KINDS}")
    rng = np.random.default_rng([KINDS.index(kind), seed])
    n = int(rng.integers(40, 61))
    h, w = SIZES[seed % len(SIZES)]
    texture = TEXTURES[(seed // len(SIZES) + seed) % len(TEXTURES)]
    u = 0 if rng.random() < 0.15 else int(rng.integers(3, 8))
    margin = int(rng.integers(14, 25))
    gel_w, gel_h = w - 2 * margin, int(h * rng.uniform(0.55, 0.68))
    rate = float(rng.uniform(0.004, 0.012))
    motion = {"pinned-holds": "pinned-holds", "hourglass": "hourglass", "still": "still", "free": "free"}.get(
        kind, "pinned-detach")
    wall = "both"
    detach = n - 1
    if kind == "detach-early":
        detach = u + int(rng.integers(4, 9))
    elif kind == "detach-late":
        detach = n - int(rng.integers(6, 11))
    elif kind in ("detach-mid", "detach-slow", "detach-fast", "detach-one-wall"):
        detach = int(rng.integers(u + 10, max(u + 11, n - 12)))
    ramp = 0.0
    if kind == "detach-slow":  # slow, and its speed builds up over a frame or two
        rate = float(rng.uniform(0.0015, 0.0025))
        ramp = float(rng.uniform(0.5, 2.0))
    elif kind == "detach-fast":
        rate = float(rng.uniform(0.02, 0.04))
    elif kind == "detach-one-wall":
        wall = "left" if rng.random() < 0.5 else "right"
    flashes = [u] if rng.random() < 0.8 else []
    if rng.random() < 0.3:
        flashes.append(int(rng.integers(u + 1, n)))
    defocus = sorted({int(x) for x in rng.integers(u + 1, n, size=int(rng.integers(1, 3)))}) if rng.random() < 0.7 \
        else []
    defocus = [d for d in defocus if d not in flashes]
    ang = rng.uniform(0, 2 * np.pi)
    mag = float(rng.uniform(0.0, 0.5))
    source = dict(
        kind="synthetic", motion=motion, n_frames=n, height_px=h, width_px=w, seed=int(1000 * KINDS.index(kind) + seed),
        strain_rate_per_frame=rate, detach_frame=int(detach), detach_wall=wall, detach_ramp_frames=round(ramp, 3),
        uncaging_frame=u,
        flash_frames=sorted(set(flashes)), defocus_frames=defocus, bleach_per_min=float(rng.uniform(0.0, 5.0)),
        drift_px_per_frame=(round(mag * np.cos(ang), 3), round(mag * np.sin(ang), 3)),
        noise_rel=float(rng.uniform(0.01, 0.05)), texture=texture, gel_width_px=gel_w, gel_height_px=gel_h,
    )
    cx = (w - 1) / 2.0
    walls = None if motion == "free" else (cx - gel_w / 2.0, cx + gel_w / 2.0)
    return RunSpec(kind, seed, source, walls)


def run_chain(spec: RunSpec, *, preset: str = "balanced") -> RunResult:
    """The analysis chain of one run, in-process: PIV per pair, then `OnlineAnalysis` (as the worker/aggregator)."""
    from gelstream.acquisition.synthetic import SyntheticCamera
    from gelstream.analysis.online import OnlineAnalysis
    from gelstream.analysis.piv import piv
    from gelstream.stream.scene import SyntheticSourceConfig

    cfg = SyntheticSourceConfig(**spec.source)
    cam = SyntheticCamera(cfg, interval_s=INTERVAL_S)
    u0 = spec.uncaging_frame
    pinned = spec.walls_px is not None
    oa = OnlineAnalysis(interval_s=INTERVAL_S, boundary="pinned" if pinned else "free", walls_px=spec.walls_px,
                        events=EVENTS_PINNED if pinned else EVENTS_FREE, uncaging_time_s=u0 * INTERVAL_S)
    t0 = time.perf_counter()
    prev = cam.image(0)[0]
    oa.observe_frame(prev, index=0)
    events = []
    wall = oa._wall
    peak = 0.0 if wall is not None else None
    gaps: dict[int, float] = {}  # frame -> the larger gap growth of the two walls, px
    gap_max = 0.0 if wall is not None else None
    for i in range(1, cam.n_frames):
        img = cam.image(i)[0]
        up = oa.update(piv(prev, img, preset=preset), img, index=i, time_s=(i - u0) * INTERVAL_S)
        events += [{"kind": e.kind, "frame": e.frame, "emitted_frame": e.emitted_frame,
                    "confidence": round(e.confidence, 4), "detail": e.detail} for e in up.events]
        if wall is not None:
            g = (wall.last.get("gap_growth_left_px", np.nan), wall.last.get("gap_growth_right_px", np.nan))
            if np.isfinite(g).any():
                gaps[i] = float(np.nanmax(g))
                gap_max = max(gap_max, float(np.nanmax(np.abs(g))))
            if wall.fired is None:
                peak = max(peak, wall.cusum / wall.h)
        prev = img
    det = next((e for e in events if e["kind"] == "detachment"), None)
    at_emit = gaps.get(det["emitted_frame"]) if det is not None else None
    truth_bad = sorted(set(cfg.flash_frames) | set(cfg.defocus_frames))
    flagged = [i for i in range(cam.n_frames) if oa._quality.frame_bad(i)]
    motion = spec.source["motion"]
    return RunResult(
        kind=spec.kind, seed=spec.seed, params={k: v for k, v in spec.source.items() if k != "kind"},
        truth_detach=cam.detach_frame if motion == "pinned-detach" else None,
        truth_wall=spec.source["detach_wall"] if motion == "pinned-detach" else None,
        truth_onset=None if motion == "still" else u0 + 1, truth_bad=truth_bad, events=events,
        summary={k: float(v) for k, v in oa.summary().items()}, flagged_bad=flagged,
        seconds=time.perf_counter() - t0, peak_evidence=None if peak is None else round(float(peak), 3),
        mask_gap_at_emit_px=None if at_emit is None else round(at_emit, 2),
        mask_gap_max_px=None if gap_max is None or motion == "pinned-detach" else round(gap_max, 2),
    )


def _first(r: RunResult, kind: str) -> dict[str, Any] | None:
    return next((e for e in r.events if e["kind"] == kind), None)


def _stats(values: list[int]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "max": None}
    return {"median": float(np.median(values)), "max": float(np.max(values))}


def score(results: list[RunResult]) -> dict[str, Any]:
    """Per-kind table rows and the confidence calibration."""
    kinds: dict[str, Any] = {}
    calib: list[tuple[float, bool]] = []
    for kind in dict.fromkeys(r.kind for r in results):
        rs = [r for r in results if r.kind == kind]
        row: dict[str, Any] = {"runs": len(rs)}
        d_frame, d_emit, ok, misses, false_det, wall_ok = [], [], 0, 0, 0, 0
        for r in rs:
            det = _first(r, "detachment")
            if r.truth_detach is None:
                false_det += det is not None
                if det is not None:
                    calib.append((det["confidence"], False))
                continue
            if det is None:
                misses += 1
                continue
            df, de = det["frame"] - r.truth_detach, det["emitted_frame"] - r.truth_detach
            d_frame.append(df)
            d_emit.append(de)
            good = 0 <= df <= 2 and de <= 2
            ok += good
            false_det += df < 0
            calib.append((det["confidence"], good))
            if r.truth_wall in ("left", "right"):
                wall_ok += f"wall={r.truth_wall}" in det["detail"]
            elif r.truth_wall == "both":
                wall_ok += "wall=both" in det["detail"]
        if kind in DETACHING:
            row.update(frame_delay=_stats(d_frame), emitted_delay=_stats(d_emit), within_target=ok / len(rs),
                       misses=misses, wall_named=wall_ok)
        row["false_detachments"] = false_det
        peaks = [r.peak_evidence for r in rs if r.truth_detach is None and r.peak_evidence is not None]
        row["peak_evidence_max"] = float(max(peaks)) if peaks else None
        at_emit = [r.mask_gap_at_emit_px for r in rs
                   if r.truth_detach is not None and r.mask_gap_at_emit_px is not None]
        row["mask_gap_at_emit_px"] = _stats(at_emit)
        jitter = [r.mask_gap_max_px for r in rs if r.truth_detach is None and r.mask_gap_max_px is not None]
        row["mask_gap_max_px"] = float(max(jitter)) if jitter else None
        s_delay, false_stall, no_base = [], 0, 0
        for r in rs:
            st = _first(r, "stall_end")
            has_base = r.uncaging_frame > 1
            no_base += not has_base
            if st is None:
                continue
            if r.truth_onset is None or not has_base or st["frame"] < r.truth_onset:
                false_stall += 1
            else:
                s_delay.append(st["frame"] - r.truth_onset)
        row.update(false_stall_end=false_stall, stall_delay=_stats(s_delay), runs_without_baseline=no_base,
                   stall_nan_with_reason=sum(1 for r in rs if r.uncaging_frame <= 1
                                             and r.summary.get("stall_reason_code") == 1.0))
        bnd = [r.summary.get("stall_time_boundary_s", np.nan) / INTERVAL_S + r.uncaging_frame - r.truth_detach
               for r in rs if r.truth_detach is not None]
        bnd = [round(x) for x in bnd if np.isfinite(x)]
        row.update(boundary_stall_minus_detach=_stats(bnd),
                   hourglass_events=sum(_first(r, "hourglass") is not None for r in rs))
        tb = sum(len(r.truth_bad) for r in rs)
        hit = sum(len(set(r.truth_bad) & set(r.flagged_bad)) for r in rs)
        extra = sum(len(set(r.flagged_bad) - set(r.truth_bad)) for r in rs)
        row.update(bad_frames_truth=tb, bad_frames_found=hit, bad_frames_extra=extra,
                   seconds_per_run=float(np.mean([r.seconds for r in rs])))
        kinds[kind] = row
    bins = np.linspace(0.5, 1.0, 6)
    cal = []
    for lo, hi in itertools.pairwise(bins):
        sel = [g for c, g in calib if lo <= c < hi or (hi == 1.0 and c == 1.0)]
        cal.append({"confidence": f"[{lo:.1f}, {hi:.1f}{']' if hi == 1.0 else ')'}", "events": len(sel),
                    "correct": float(np.mean(sel)) if sel else None})
    return {"kinds": kinds, "calibration": cal}


def table(scored: dict[str, Any]) -> str:
    """Markdown tables of `score`'s result."""
    def f(x: Any) -> str:
        return "-" if x is None else (f"{x:g}" if isinstance(x, float) else str(x))

    lines = ["| kind | runs | frame delay med / max | emitted delay med / max | within target | misses | "
             "wall named | false detach | false stall_end | stall delay med / max | no baseline (NaN+reason) | "
             "bad frames found / truth (+extra) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for kind, r in scored["kinds"].items():
        fd, ed = r.get("frame_delay"), r.get("emitted_delay")
        lines.append(
            f"| {kind} | {r['runs']} | {f(fd['median']) + ' / ' + f(fd['max']) if fd else '-'} | "
            f"{f(ed['median']) + ' / ' + f(ed['max']) if ed else '-'} | "
            f"{f(round(100 * r['within_target'])) + ' %' if 'within_target' in r else '-'} | "
            f"{f(r.get('misses'))} | {f(r.get('wall_named'))} | {r['false_detachments']} | {r['false_stall_end']} | "
            f"{f(r['stall_delay']['median'])} / {f(r['stall_delay']['max'])} | "
            f"{r['runs_without_baseline']} ({r['stall_nan_with_reason']}) | "
            f"{r['bad_frames_found']} / {r['bad_frames_truth']} (+{r['bad_frames_extra']}) |")
    lines += ["", "| kind | boundary stall - detach, frames, med / max | hourglass events | "
              "largest detachment evidence of a gel that holds (x threshold) | gel edge off its wall in the masks "
              "at emission, px, med / max | largest move of a holding gel's edge in the masks, px |",
              "|---|---|---|---|---|---|"]
    for kind, r in scored["kinds"].items():
        b = r["boundary_stall_minus_detach"]
        pk = r.get("peak_evidence_max")
        ge = r.get("mask_gap_at_emit_px") or {"median": None, "max": None}
        gm = r.get("mask_gap_max_px")
        lines.append(f"| {kind} | {f(b['median'])} / {f(b['max'])} | {r['hourglass_events']} | "
                     f"{'-' if pk is None else f'{pk:.2f}'} | "
                     f"{'-' if ge['median'] is None else f(ge['median']) + ' / ' + f(ge['max'])} | "
                     f"{'-' if gm is None else f'{gm:.1f}'} |")
    lines += ["", "| confidence | detachment events | correct |", "|---|---|---|"]
    for c in scored["calibration"]:
        share = "-" if c["correct"] is None else f"{100 * c['correct']:.0f} %"
        lines.append(f"| {c['confidence']} | {c['events']} | {share} |")
    return "\n".join(lines)


def load_runs(path: str) -> list[RunResult]:
    """The per-run results of an earlier ``--json`` file."""
    with open(path) as fh:
        doc = json.load(fh)
    names = set(RunResult.__dataclass_fields__)
    return [RunResult(**{k: v for k, v in r.items() if k in names}) for r in doc["runs"]]


def merge_runs(*groups: list[RunResult]) -> list[RunResult]:
    """Runs of several files in one list, in kind order then seed order; a (kind, seed) run given twice is
    an error (two evaluations of different code must not be mixed silently)."""
    seen: dict[tuple[str, int], RunResult] = {}
    for runs in groups:
        for r in runs:
            key = (r.kind, int(r.seed))
            if key in seen:
                raise SystemExit(f"--merge: run {r.kind}:{r.seed} is in two files; merge disjoint seed ranges")
            seen[key] = r
    order = {k: i for i, k in enumerate(KINDS)}
    return sorted(seen.values(), key=lambda r: (order.get(r.kind, len(order)), r.seed))


def main(argv: list[str] | None = None) -> int:
    """Run the evaluation; print the tables; write JSON with ``--json``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=20, help="runs per kind (default 20)")
    p.add_argument("--first-seed", type=int, default=0,
                   help="seed of the first run: seeds first-seed .. first-seed + runs - 1 (to run in chunks)")
    p.add_argument("--kinds", default=",".join(KINDS), help=f"comma-separated subset of {','.join(KINDS)}")
    p.add_argument("--preset", default="balanced", help="PIV preset (the demo's: balanced)")
    p.add_argument("--json", default=None, help="write the per-run results and the tables here")
    p.add_argument("--max-minutes", type=float, default=60.0, help="stop starting new runs after this long")
    p.add_argument("--seeds", default=None, help="comma-separated kind:seed runs only (e.g. still:17,detach-mid:6)")
    p.add_argument("--rescore", default=None, help="print the tables of an earlier --json file (no runs)")
    p.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                   help="merge the runs of these --json files (disjoint kinds/seeds), print the tables, and "
                        "write them all to --json")
    a = p.parse_args(argv)
    if a.rescore:
        print(table(score(load_runs(a.rescore))))
        return 0
    if a.merge:
        results = merge_runs(*(load_runs(f) for f in a.merge))
        print(table(score(results)))
        if a.json:
            _dump(a, results)
        return 0
    if a.seeds:
        results = [run_chain(make_spec(k, int(sd)), preset=a.preset)
                   for k, sd in (x.split(":") for x in a.seeds.split(","))]
        print(table(score(results)))
        if a.json:
            _dump(a, results)
        return 0
    kinds = [k for k in a.kinds.split(",") if k]
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        p.error(f"--kinds {bad}: choose from {','.join(KINDS)}")
    t_end = time.monotonic() + 60 * a.max_minutes
    results: list[RunResult] = []
    for seed in range(a.first_seed, a.first_seed + a.runs):  # seed-major: a cut-short run has every kind alike
        if time.monotonic() > t_end:
            print(f"stopped after {a.max_minutes} min: {len(results)} runs", file=sys.stderr)
            break
        for kind in kinds:
            results.append(run_chain(make_spec(kind, seed), preset=a.preset))
        print(f"seed {seed}: {len(results)} runs done", file=sys.stderr, flush=True)
        if a.json:  # after every seed: a run cut short keeps what it has
            _dump(a, results)
    print(table(score(results)))
    if a.json:
        _dump(a, results)
    return 0


def _dump(a: argparse.Namespace, results: list[RunResult]) -> None:
    with open(a.json, "w") as fh:
        per_kind = {k: sum(r.kind == k for r in results) for k in dict.fromkeys(r.kind for r in results)}
        json.dump({"preset": a.preset, "runs_per_kind": per_kind, "interval_s": INTERVAL_S, **score(results),
                   "runs": [r.__dict__ for r in results]}, fh, indent=1, default=str)


if __name__ == "__main__":
    raise SystemExit(main())
