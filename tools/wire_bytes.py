"""Bytes on the wire per frame: measured by the stages' counters in a real run, against the old layout.

The source counts the buffer bytes it sends (``wire_bytes_frames`` to the aggregator, ``wire_bytes_pairs``
to the workers), the aggregator those it receives in results (``wire_bytes_results``). The old layout
(wire schema 1) is computed from the same run's sizes: a pair carried both images and the later frame's
truth arrays, and its result echoed the image and the truth arrays with the field.

    python -m gelstream.tools.wire_bytes --size 512 --frames 40 --workers 1 2 [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path


def measure(size: int, frames: int, workers: int, *, block_pairs: int = 8) -> dict[str, float]:
    """One run of a synthetic scene; bytes per frame of each message kind, new and old layout."""
    from gelstream.stream.pipeline import Pipeline
    from gelstream.stream.scene import scene_from_dict

    scene = scene_from_dict({
        "name": "wire-bytes", "interval_s": 1.0, "uncaging_time_s": 0.0,
        "source": {"kind": "synthetic", "motion": "free", "n_frames": frames, "height_px": size, "width_px": size,
                   "pacing": "max"},
        "piv": {"preset": "fast"}, "metrics": {"intermittency": False, "boundary_strain": False},
        "outputs": {"rerun": False, "keep_frames": False}, "stream": {"block_pairs": block_pairs},
    })
    with tempfile.TemporaryDirectory() as tmp:
        c = Pipeline(scene, Path(tmp) / "out", n_workers=workers).run(handle_signals=False)["run_stop"]["counts"]
    n, pairs = c["frames_sent"], c["results"]
    image = size * size * 2  # uint16
    truth = c["wire_bytes_frames"] / n - image  # the truth arrays of one frame
    field = c["wire_bytes_results"] / pairs
    new = {k: c[f"wire_bytes_{k}s"] / n for k in ("frame", "pair", "result")}
    old = {"frame": image / n, "pair": pairs * (2 * image + truth) / n, "result": pairs * (image + truth + field) / n}
    return {"size": size, "frames": n, "workers": workers, "image_bytes": image,
            **{f"new_{k}": v for k, v in new.items()}, "new_total": sum(new.values()),
            **{f"old_{k}": v for k, v in old.items()}, "old_total": sum(old.values())}


def main(argv: list[str] | None = None) -> int:
    """Print the table (bytes per frame, and in images per frame), optionally write JSON."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    rows = [measure(a.size, a.frames, w) for w in a.workers]
    print("| frames | workers | old B/frame | new B/frame (frame + pair + result) | old images/frame "
          "| new images/frame |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        img = r["image_bytes"]
        print(f"| {r['frames']} x {r['size']}² | {r['workers']} | {r['old_total']:,.0f} | {r['new_total']:,.0f} "
              f"({r['new_frame']:,.0f} + {r['new_pair']:,.0f} + {r['new_result']:,.0f}) | "
              f"{r['old_total'] / img:.2f} | {r['new_total'] / img:.2f} |")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
