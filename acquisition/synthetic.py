"""Simulated camera: a fluorescence-like texture moved by a known displacement sequence.

The texture (blurred blobs and short filaments, deterministic from the seed)
lives on a finer grid than the camera (2 samples per px, 1 for frames over
1024 px). By default the gel extends past the frame far enough for the whole
contraction, capped at half a frame on each side; with ``gel_width_px`` /
``gel_height_px`` it is a finite rectangular body (centred, with a soft edge
and a uniform base fluorescence) on a dark background, so that segmentation
sees its edges and its area. Frame ``i`` is the texture seen through the exact
inverse of the cumulative deformation ``x = c + S_i (X - c)`` with
``S_i = diag(sx_i, sy_i)`` about the frame centre ``c``, sampled with ``cv2.remap``.

Motions (``motion``), with peak areal rate ``r = strain_rate_per_frame`` and
time constant ``tau = clip(n_frames / 4, 3, 25)`` frames; ``h_i`` is the true
areal Hencky strain ``0.5 ln J`` of the step ``i-1 -> i``:

- ``still``: ``h_i = 0`` (only the camera noise changes);
- ``free``: ``h_i = -r exp(-(i-1)/tau)``, an exponential rise of the
  contraction to a plateau, isotropic (``ln sx`` and ``ln sy`` both step by ``h_i``);
- ``pinned-detach``: the walls (left and right) hold the gel, ``h_i = -r/10``
  for ``i < detach_frame``, all of it along the rows' normal (``ln sy`` steps by
  ``2 h_i``, ``sx`` stays 1: the edges stay on the walls); then it lets go,
  ``h_i = -r exp(-(i-detach_frame)/tau)`` isotropically, and the edges leave the walls.

Each frame carries ``truth``: ``u_px``, ``v_px`` (float32, the exact
displacement from frame ``i-1`` at every pixel centre of frame ``i-1``,
zero for frame 0), ``mean_areal_hencky`` (``h_i``, uniform over the gel) and
``detached`` (``i >= detach_frame`` for pinned-detach).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from typing import Any

import cv2
import numpy as np

from gelstream.acquisition.checks import FrameCounter
from gelstream.acquisition.pacing import Pacer
from gelstream.errors import bad_value
from gelstream.stream.frame import Frame
from gelstream.stream.scene import SyntheticSourceConfig

log = logging.getLogger(__name__)

OVERSAMPLE = 2  # texture samples per camera pixel (1 for frames over LARGE_FRAME_PX)
LARGE_FRAME_PX = 1024
BACKGROUND_COUNTS = 1500.0
SIGNAL_COUNTS = 8000.0
MOTIONS = ("still", "free", "pinned-detach")


def step_hencky(motion: str, *, n_frames: int, rate: float, detach_frame: int) -> np.ndarray:
    """True per-step areal Hencky strain ``h[i]`` of step ``i-1 -> i`` (``h[0] = 0``).

    Parameters
    ----------
    motion : {'still', 'free', 'pinned-detach'}
        The displacement sequence (module docstring).
    n_frames : int
        Number of frames.
    rate : float
        Peak areal contraction rate per frame (positive; contraction is negative strain).
    detach_frame : int
        First frame of the fast contraction (pinned-detach).

    Returns
    -------
    numpy.ndarray
        float64, length ``n_frames``.
    """
    i = np.arange(n_frames, dtype=np.float64)
    tau = float(np.clip(n_frames / 4.0, 3.0, 25.0))
    if motion == "still":
        h = np.zeros(n_frames)
    elif motion == "free":
        h = -rate * np.exp(-(i - 1.0) / tau)
    elif motion == "pinned-detach":
        h = np.where(i < detach_frame, -0.1 * rate, -rate * np.exp(-(i - detach_frame) / tau))
    else:
        raise bad_value("source.motion", motion, f"choose one of {list(MOTIONS)}")
    h[0] = 0.0
    return h


def step_log_scales(motion: str, h: np.ndarray, *, detach_frame: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-step ``(ln sx_i/sx_{i-1}, ln sy_i/sy_{i-1})`` whose sum over the axes is ``2 h_i``.

    Isotropic except the pinned phase of ``pinned-detach``, where the walls hold ``x``.
    """
    if motion == "pinned-detach":
        pinned = np.arange(len(h)) < detach_frame
        return np.where(pinned, 0.0, h), np.where(pinned, 2.0 * h, h)
    return h.copy(), h.copy()


def make_texture(shape: tuple[int, int], *, seed: int, oversample: int = OVERSAMPLE) -> np.ndarray:
    """A fluorescence-like texture in [0, 1] (float32): blurred blobs and short filaments.

    ``shape`` is in camera px; the result has ``oversample`` samples per px and is
    band-limited (blur sigma >= 1.2 camera px) so that sampling it is smooth.
    """
    rng = np.random.default_rng(seed)
    hh, ww = shape[0] * oversample, shape[1] * oversample
    blobs = cv2.GaussianBlur(rng.standard_normal((hh, ww)).astype(np.float32), (0, 0), 2.5 * oversample)
    blobs = np.maximum(blobs / (blobs.std() + 1e-12) - 0.5, 0.0)
    fil = np.zeros((hh, ww), np.float32)
    n_fil = max(8, (shape[0] * shape[1]) // 150)
    p0 = rng.uniform(0, 1, (n_fil, 2)) * (ww, hh)
    ang = rng.uniform(0, np.pi, n_fil)
    length = rng.uniform(6, 30, n_fil) * oversample
    p1 = p0 + length[:, None] * np.c_[np.cos(ang), np.sin(ang)]
    bright = rng.uniform(0.4, 1.0, n_fil)
    for a, b, w in zip(p0.astype(np.int32), p1.astype(np.int32), bright, strict=True):
        cv2.line(fil, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), float(w), thickness=oversample)
    tex = 0.6 * blobs / (blobs.max() + 1e-12) + fil
    tex = cv2.GaussianBlur(tex, (0, 0), 1.2 * oversample)
    tex -= tex.min()
    return (tex / (tex.max() + 1e-12)).astype(np.float32)


class SyntheticCamera:
    """The deterministic renderer behind `SyntheticSource` (no pacing, no clock).

    Parameters
    ----------
    config : SyntheticSourceConfig
        The scene's source section.
    """

    def __init__(self, config: SyntheticSourceConfig) -> None:
        self.config = config
        self.shape = (config.height_px, config.width_px)
        self.n_frames = config.n_frames
        self.h = step_hencky(
            config.motion,
            n_frames=config.n_frames,
            rate=config.strain_rate_per_frame,
            detach_frame=config.detach_frame,
        )
        lx, ly = step_log_scales(config.motion, self.h, detach_frame=config.detach_frame)
        self.scale_x, self.scale_y = np.exp(np.cumsum(lx)), np.exp(np.cumsum(ly))  # of frame i vs frame 0
        self.scale = np.sqrt(self.scale_x * self.scale_y)  # linear scale of the area; 0.5 ln J = ln(s_i/s_{i-1})
        self.centre = ((self.shape[1] - 1) / 2.0, (self.shape[0] - 1) / 2.0)  # (x, y)
        self.oversample = OVERSAMPLE if max(self.shape) <= LARGE_FRAME_PX else 1
        smin = float(min(self.scale_x.min(), self.scale_y.min()))
        reach = 0.5 * max(self.shape) * (1.0 / smin - 1.0)
        # the gel extends past the frame by at most half a frame: a stronger contraction shows its edge
        self.pad_px = int(min(np.ceil(reach) + 8, max(8, max(self.shape) // 2)))
        padded = (self.shape[0] + 2 * self.pad_px, self.shape[1] + 2 * self.pad_px)
        self.texture = make_texture(padded, seed=config.seed, oversample=self.oversample)
        if config.gel_width_px is not None or config.gel_height_px is not None:
            self.texture = self._gel_body(self.texture, config.gel_width_px, config.gel_height_px)
        yy, xx = np.mgrid[0 : self.shape[0], 0 : self.shape[1]].astype(np.float64)
        self._dx, self._dy = xx - self.centre[0], yy - self.centre[1]

    def _gel_body(self, tex: np.ndarray, width_px: int | None, height_px: int | None) -> np.ndarray:
        """The texture inside a centred rectangle of the reference frame, dark outside, soft-edged."""
        k = self.oversample
        yy, xx = np.mgrid[0 : tex.shape[0], 0 : tex.shape[1]].astype(np.float64)
        X = (xx - (k - 1) / 2.0) / k - self.pad_px - self.centre[0]
        Y = (yy - (k - 1) / 2.0) / k - self.pad_px - self.centre[1]
        inside = np.ones(tex.shape, bool)
        if width_px is not None:
            inside &= np.abs(X) <= width_px / 2.0
        if height_px is not None:
            inside &= np.abs(Y) <= height_px / 2.0
        body = cv2.GaussianBlur(inside.astype(np.float32), (0, 0), 1.0 * k)
        return (body * (0.3 + 0.7 * tex)).astype(np.float32)

    @property
    def detach_frame(self) -> int | None:
        """First detached frame, None for motions without detachment or beyond the run."""
        d = self.config.detach_frame
        return d if self.config.motion == "pinned-detach" and d < self.n_frames else None

    def reference_coords(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame-0 coordinates ``(X, Y)`` of every pixel centre of frame ``i`` (exact inverse map)."""
        return self.centre[0] + self._dx / float(self.scale_x[i]), self.centre[1] + self._dy / float(self.scale_y[i])

    def clean(self, i: int) -> np.ndarray:
        """Noise-free frame ``i`` in [0, 1], float32."""
        X, Y = self.reference_coords(i)
        k = self.oversample
        map_x = ((X + self.pad_px) * k + (k - 1) / 2.0).astype(np.float32)
        map_y = ((Y + self.pad_px) * k + (k - 1) / 2.0).astype(np.float32)
        return cv2.remap(self.texture, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def image(self, i: int) -> tuple[np.ndarray, int]:
        """Camera frame ``i`` (uint16) and the number of pixels clipped to the uint16 range."""
        counts = BACKGROUND_COUNTS + SIGNAL_COUNTS * self.clean(i).astype(np.float64)
        if self.config.noise_rel > 0:
            rng = np.random.default_rng([self.config.seed, 1, i])
            counts += rng.standard_normal(counts.shape) * (self.config.noise_rel * SIGNAL_COUNTS)
        counts = np.rint(counts)
        clipped = int(np.count_nonzero((counts < 0) | (counts > 65535)))
        return np.clip(counts, 0, 65535).astype(np.uint16), clipped

    def truth(self, i: int) -> dict[str, Any]:
        """Ground truth of frame ``i`` (displacement from frame ``i-1`` on its pixel grid)."""
        rx = float(self.scale_x[i] / self.scale_x[i - 1]) if i > 0 else 1.0
        ry = float(self.scale_y[i] / self.scale_y[i - 1]) if i > 0 else 1.0
        d = self.detach_frame
        # the pixel centres of frame i-1 sit at c + d; they move by (r - 1) d
        return {
            "u_px": ((rx - 1.0) * self._dx).astype(np.float32),
            "v_px": ((ry - 1.0) * self._dy).astype(np.float32),
            "mean_areal_hencky": float(self.h[i]),
            "detached": bool(d is not None and i >= d),
        }


class SyntheticSource:
    """Frames of a `SyntheticCamera`, paced, with ground truth on every frame.

    Parameters
    ----------
    config : SyntheticSourceConfig
        The scene's source section.
    interval_s : float
        Frame interval, s.
    uncaging_time_s : float
        ``Frame.time_s = index * interval_s - uncaging_time_s``.
    pacing : {'realtime', 'speed', 'max'}, optional
        Default: the config's pacing.
    speed : float
        Multiplier for ``pacing='speed'``.
    """

    def __init__(
        self,
        config: SyntheticSourceConfig,
        *,
        interval_s: float = 1.0,
        uncaging_time_s: float = 0.0,
        pacing: str | None = None,
        speed: float = 1.0,
    ) -> None:
        self.camera = SyntheticCamera(config)
        self.shape: tuple[int, int] = self.camera.shape
        self.dtype: np.dtype = np.dtype(np.uint16)
        self.interval_s: float = float(interval_s)
        self.n_frames: int | None = config.n_frames
        self.uncaging_time_s = float(uncaging_time_s)
        self.truth_meta: dict[str, Any] = {"detach_frame": self.camera.detach_frame, "motion": config.motion}
        self._pacer = Pacer(pacing or config.pacing, interval_s=self.interval_s, speed=speed)
        self._counter = FrameCounter(f"synthetic:{config.motion}")
        self.clipped_pixels = 0

    @property
    def counts(self) -> dict[str, int]:
        """Frames yielded and flagged so far, and pixels clipped to uint16."""
        return {**self._counter.counts, "clipped_pixels": self.clipped_pixels}

    def __iter__(self) -> Iterator[Frame]:
        for i in range(self.camera.n_frames):
            image, clipped = self.camera.image(i)
            if clipped:
                if not self.clipped_pixels:
                    log.warning(
                        "synthetic frame %d: %d pixels clipped to the uint16 range (noise_rel too high; counted)",
                        i,
                        clipped,
                    )
                self.clipped_pixels += clipped
            self._counter.see(i, image)
            self._pacer.wait(i)
            yield Frame(
                index=i,
                time_s=i * self.interval_s - self.uncaging_time_s,
                image=image,
                wall_time=time.time(),
                truth=self.camera.truth(i),
            )

    def close(self) -> None:
        """Nothing to release (idempotent)."""
