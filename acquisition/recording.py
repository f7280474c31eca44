"""Write a simulated experiment as the paper's microscope records it: a two-channel ImageJ hyperstack.

`write_recording` renders a `SyntheticCamera` into ``TCYX`` (channel 0: the analysed actin-like
channel, channel 1 with ``channels=2``: the uncaging NADH/DAPI-like channel), uint16, with ImageJ
``finterval`` (s) and the pixel size, and writes the truth beside it as ``<name>.truth.json``
(``truth_meta`` and the per-frame ``mean_areal_hencky``, ``detached``, ``flash``, ``defocus``). Used by the
tests and by CLI replays (``tools/make_recording.py``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import tifffile

from gelstream.acquisition.synthetic import SyntheticSource
from gelstream.contract.scene import SyntheticSourceConfig
from gelstream.errors import OutputExistsError, bad_value


def truth_path(path: str | Path) -> Path:
    """The truth sidecar of a recording: ``REC.tif`` -> ``REC.truth.json``."""
    path = Path(path)
    return path.with_name(path.name.split(".")[0] + ".truth.json")


def write_recording(
    path: str | Path,
    config: SyntheticSourceConfig,
    *,
    interval_s: float = 20.0,
    pixel_size_um: float = 0.65,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Render a simulated experiment into an ImageJ hyperstack ``TCYX`` and its truth sidecar.

    Parameters
    ----------
    path : str or Path
        The ``.tif`` to write.
    config : SyntheticSourceConfig
        The simulated experiment (``channels`` gives C).
    interval_s : float
        Frame interval written as ImageJ ``finterval``, s (the paper: 20 s).
    pixel_size_um : float
        Pixel size written as the resolution, um.
    overwrite : bool
        Replace an existing file (else an error: nothing recorded is overwritten without being asked).

    Returns
    -------
    dict
        The truth written to the sidecar.

    Raises
    ------
    OutputExistsError
        ``path`` or its sidecar exists and ``overwrite`` is False.
    ConfigError
        ``interval_s`` or ``pixel_size_um`` is not > 0.
    """
    path = Path(path)
    if not interval_s > 0:
        raise bad_value("interval_s", interval_s, "give the frame interval in s, > 0")
    if not pixel_size_um > 0:
        raise bad_value("pixel_size_um", pixel_size_um, "give the pixel size in um, > 0")
    side = truth_path(path)
    for p in (path, side):
        if p.exists() and not overwrite:
            raise OutputExistsError(f"{p} exists: choose another path or pass overwrite=True (--overwrite)")
    src = SyntheticSource(config, interval_s=interval_s)
    cam = src.camera
    stack = np.empty((cam.n_frames, config.channels, *cam.shape), np.uint16)
    per_frame: dict[str, list[Any]] = {k: [] for k in ("mean_areal_hencky", "detached", "flash", "defocus")}
    for i in range(cam.n_frames):
        stack[i] = np.stack(cam.channels(i))
        t = cam.truth(i)
        for k in per_frame:
            per_frame[k].append(t[k])
    path.parent.mkdir(parents=True, exist_ok=True)
    tifffile.imwrite(
        path, stack, imagej=True, resolution=(1.0 / pixel_size_um, 1.0 / pixel_size_um),
        metadata={"axes": "TCYX", "finterval": float(interval_s), "unit": "um"},
    )
    truth = {"truth_meta": src.truth_meta, "interval_s": float(interval_s), "pixel_size_um": float(pixel_size_um),
             "analysed_channel": 0, "uncaging_channel": 1 if config.channels == 2 else None,
             "config": config.model_dump(mode="json"), **per_frame}
    side.write_text(json.dumps(truth, indent=1))
    return truth
