"""Write a simulated uncaging experiment as a two-channel ImageJ hyperstack (TCYX, actin + NADH).

Usage::

    python -m gelstream.tools.make_recording REC.tif [--motion pinned-detach] [--n-frames 40]
        [--uncaging-frame 5] [--detach-frame 20] [--flash 5] [--defocus 12] [--bleach 3] [--drift 0.3 0.1]
        [--texture blobs] [--interval 20] [--set key=value ...] [--overwrite]

Any other field of the synthetic source (``SyntheticSourceConfig``) is given with ``--set key=value``
(the value parsed as JSON when it parses, e.g. ``--set detach_wall=\\"left\\"`` or ``--set seed=3``).
The truth goes to ``REC.truth.json``.
"""

from __future__ import annotations

import argparse
import json
import sys

from gelstream.acquisition.recording import truth_path, write_recording
from gelstream.errors import ConfigError, GelstreamError
from gelstream.stream.scene import SyntheticSourceConfig


def _value(text: str) -> object:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments, write the recording, print where it went."""
    ap = argparse.ArgumentParser(prog="make_recording", description=__doc__.split("\n\n")[0])
    ap.add_argument("path", help="the .tif to write")
    ap.add_argument("--motion", default="pinned-detach")
    ap.add_argument("--n-frames", type=int, default=40)
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--uncaging-frame", type=int, default=5)
    ap.add_argument("--detach-frame", type=int, default=20)
    ap.add_argument("--channels", type=int, default=2)
    ap.add_argument("--flash", type=int, nargs="*", default=None, help="flash frames (default: the uncaging frame)")
    ap.add_argument("--defocus", type=int, nargs="*", default=[])
    ap.add_argument("--bleach", type=float, default=3.0, help="%% signal lost per minute")
    ap.add_argument("--drift", type=float, nargs=2, default=(0.0, 0.0), metavar=("DX", "DY"))
    ap.add_argument("--texture", default="blobs")
    ap.add_argument("--interval", type=float, default=20.0, help="frame interval, s (the paper: 20)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--overwrite", action="store_true")
    a = ap.parse_args(argv)
    fields: dict[str, object] = {
        "kind": "synthetic", "motion": a.motion, "n_frames": a.n_frames, "height_px": a.height, "width_px": a.width,
        "uncaging_frame": a.uncaging_frame, "detach_frame": a.detach_frame, "channels": a.channels,
        "flash_frames": [a.uncaging_frame] if a.flash is None else a.flash, "defocus_frames": a.defocus,
        "bleach_per_min": a.bleach, "drift_px_per_frame": tuple(a.drift), "texture": a.texture,
        "gel_width_px": a.width - 16, "gel_height_px": a.height * 5 // 8, "strain_rate_per_frame": 0.01,
    }
    for item in a.set:
        key, sep, value = item.partition("=")
        if not sep:
            print(f"make_recording: --set {item!r}: give KEY=VALUE", file=sys.stderr)
            return 2
        fields[key] = _value(value)
    try:
        try:
            config = SyntheticSourceConfig(**fields)
        except ValueError as err:
            raise ConfigError(f"make_recording: {err}") from None
        write_recording(a.path, config, interval_s=a.interval, overwrite=a.overwrite)
    except GelstreamError as err:
        print(err, file=sys.stderr)
        return 2
    print(f"wrote {a.path} (TCYX, C={config.channels}, {config.n_frames} frames every {a.interval:g} s) "
          f"and {truth_path(a.path)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
