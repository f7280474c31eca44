"""How well t = 0 is found from the data: seeded simulated experiments, the found uncaging frame against the truth.

Usage::

    python -m gelstream.tools.eval_uncaging [--seeds 20] [--json PATH]

For each case (where the uncaging is: frame 0, 1, early, mid, late, absent) and noise/bleaching level, it
renders ``--seeds`` two-channel synthetic experiments (`acquisition.synthetic`, random texture, motion,
frame size, drift, a UV flash in the analysed channel at the uncaging frame) and runs the online
`UncagingClock` on the per-frame uncaging signal, as the aggregator does; with ``--method flash`` it uses
the analysed channel's flash instead. A hit is the true frame (no step is the right answer when the
uncaging is at frame 0 or absent); prints one table row per case and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from gelstream.acquisition import SyntheticSource
from gelstream.analysis.uncaging import UncagingClock
from gelstream.stream.scene import SyntheticSourceConfig

N_FRAMES = 30
CASES = {"at 0": 0, "at 1": 1, "early (4)": 4, "mid (15)": 15, "late (27)": 27, "absent": 99}
LEVELS = {"clean": (0.02, 0.0), "noisy + bleach 5 %/min": (0.1, 5.0), "very noisy + bleach 15 %/min": (0.25, 15.0)}


def run_case(uncaging: int, noise: float, bleach: float, seed: int, method: str) -> dict[str, object]:
    """One simulated experiment: the true and the found uncaging frame."""
    rng = np.random.default_rng([seed, uncaging, int(noise * 100), int(bleach)])
    motion = str(rng.choice(["still", "free", "pinned-holds", "hourglass", "pinned-detach"]))
    h, w = int(rng.choice([48, 64, 96])), int(rng.choice([64, 80, 128]))
    flash = [uncaging] if uncaging < N_FRAMES else []
    cfg = SyntheticSourceConfig(
        kind="synthetic", motion=motion, n_frames=N_FRAMES, height_px=h, width_px=w, seed=seed,
        channels=1 if method == "flash" else 2, uncaging_frame=uncaging, detach_frame=max(uncaging + 3, 20),
        flash_frames=flash, bleach_per_min=bleach, noise_rel=noise, strain_rate_per_frame=0.01,
        texture=str(rng.choice(["blobs", "particles", "filaments", "photo"])),
        drift_px_per_frame=(float(rng.uniform(-0.5, 0.5)), float(rng.uniform(-0.5, 0.5))),
        gel_width_px=w - 8, gel_height_px=h * 5 // 8,
    )
    clock = UncagingClock(method)  # type: ignore[arg-type]
    for f in SyntheticSource(cfg, interval_s=20.0):
        clock.update(f.index, f.uncaging_signal, f.time_s)
    truth = uncaging if 0 < uncaging < N_FRAMES else None  # at frame 0 there is nothing before it to step from
    if method == "flash" and uncaging == 0:
        truth = 0  # a flash at frame 0 is seen against frame 1
    return {"truth": truth, "found": clock.frame, "emitted": clock.emitted_frame, "motion": motion,
            "confidence": None if clock.result is None else clock.result.confidence}


def main(argv: list[str] | None = None) -> int:
    """Run the cases, print the table, write JSON."""
    ap = argparse.ArgumentParser(prog="eval_uncaging", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--method", choices=["channel", "flash"], default="channel")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    logging.getLogger("gelstream.acquisition.synthetic").setLevel(logging.ERROR)  # clipping at noise 0.25: expected
    t0 = time.perf_counter()
    rows = []
    print(f"uncaging found from the {a.method} signal: {a.seeds} seeded runs of {N_FRAMES} frames per row")
    print(f"{'case':<11} {'level':<29} {'right':>6} {'wrong frame':>12} {'missed':>7} {'false':>6} "
          f"{'emitted - frame':>16}")
    for case, u in CASES.items():
        for level, (noise, bleach) in LEVELS.items():
            runs = [run_case(u, noise, bleach, s, a.method) for s in range(a.seeds)]
            right = sum(r["found"] == r["truth"] for r in runs)
            missed = sum(r["truth"] is not None and r["found"] is None for r in runs)
            false = sum(r["truth"] is None and r["found"] is not None for r in runs)
            wrong = len(runs) - right - missed - false
            lag = sorted({r["emitted"] - r["found"] for r in runs if r["found"] is not None})
            rows.append({"case": case, "uncaging_frame": u, "level": level, "noise_rel": noise,
                         "bleach_per_min": bleach, "runs": len(runs), "right": right, "wrong_frame": wrong,
                         "missed": missed, "false": false, "emitted_minus_frame": lag, "detail": runs})
            print(f"{case:<11} {level:<29} {right:>6} {wrong:>12} {missed:>7} {false:>6} {lag!s:>16}")
    print(f"({time.perf_counter() - t0:.0f} s)")
    if a.json is not None:
        a.json.write_text(json.dumps({"method": a.method, "n_frames": N_FRAMES, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
