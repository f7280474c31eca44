"""Simulated camera: a textured gel moved by a known displacement sequence, with the artefacts of a real
uncaging experiment (UV flash, photobleaching, defocus, stage drift, camera noise, a second channel).

The texture (``texture``: ``blobs`` -- blurred blobs and short filaments, the default; ``particles`` -- PIV
particle images; ``filaments`` -- long curved fibres; ``photo`` -- a photograph bundled with scikit-image,
grass/gravel/brick by seed) lives on a finer grid than the camera (2 samples per px, 1 for frames over
1024 px). By default the gel extends past the frame far enough for the whole contraction, capped at half a
frame on each side; with ``gel_width_px`` / ``gel_height_px`` it is a finite rectangular body (centred, with
a soft edge and a uniform base fluorescence) on a dark background, so that segmentation sees its edges and
its area; its left and right edges are the walls.

Frame ``i`` is the texture seen through the exact inverse of the cumulative deformation (material point
``(X, Y)`` of frame 0, frame centre ``c``, stage drift ``D_i = i (dx, dy)``)::

    x = p_x + sx_i (X - p_x) + Dx_i,    y = c_y + sy_i(X) (Y - c_y) + Dy_i

sampled with ``cv2.remap``. ``p_x`` is the centre, or the wall that holds when only one lets go;
``sy_i(X)`` depends on ``X`` only for the hourglass.

Motions (``motion``), with peak areal rate ``r = strain_rate_per_frame``, uncaging frame ``u`` and time
constant ``tau = clip((n_frames - u) / 4, 3, 25)`` frames; ``h_i`` is the true areal Hencky strain
``0.5 ln J`` of the step ``i-1 -> i``, and ``h_i = 0`` for ``i <= u`` (no motion before uncaging):

- ``still``: ``h_i = 0`` (only noise, drift, bleaching change);
- ``free``: ``h_i = -r exp(-(i-u-1)/tau)``, an exponential rise of the contraction to a plateau, isotropic
  (``ln sx`` and ``ln sy`` both step by ``h_i``);
- ``pinned-detach``: the walls (left and right) hold the gel, ``h_i = -r/10`` for ``u < i < detach_frame``,
  all of it along the rows' normal (``ln sy`` steps by ``2 h_i``, ``sx`` stays 1: the edges stay on the
  walls); then it lets go, ``h_i = -r exp(-(i-detach_frame)/tau)`` isotropically, and the edges leave the
  walls (``detach_wall='left'``/``'right'``: only that edge, the other stays on its wall); with
  ``detach_ramp_frames = q > 0`` the speed builds up gradually, ``h_i`` times ``1 - exp(-(i-detach_frame+1)/q)``
  (the first detached step has ``1 - exp(-1/q)`` of the full rate);
- ``pinned-holds``: the free timeline, all of it along the walls (``ln sy`` steps by ``2 h_i``); it never
  lets go;
- ``hourglass``: both walls hold and the gel necks: ``ln sy_i(X) = w(X) sum_k 2 h_k`` with the free
  timeline and ``w(X) = cos^2(pi (X - c_x) / (2 a))`` (``a``: half the gel width, or of the frame), 1 at the
  mid column and 0 at the walls; ``x`` does not move. The step's ``0.5 ln J = w(X) h_i`` is non-uniform.

Artefacts (frame indices absolute): ``flash_frames`` -- counts ``x FLASH_GAIN + FLASH_OFFSET``, the bright
parts saturate at 65535 (counted as ``saturated_pixels``); ``defocus_frames`` -- blurred by
``DEFOCUS_SIGMA_PX`` and contrast x ``DEFOCUS_CONTRAST``; ``bleach_per_min`` -- the signal (not the
background) decays by that % per minute of ``i * interval_s``; ``noise_rel`` -- Gaussian camera noise;
``drift_px_per_frame`` -- rigid drift, part of the truth. With ``channels=2``, channel 1 is the uncaging
channel: a dim, smooth image of the gel (background ``UNCAGING_BACKGROUND_COUNTS``), whose signal steps
from ``UNCAGING_PRE_LEVEL`` to 1 at ``uncaging_frame``, with its own noise and twice the bleaching.

Each frame carries ``truth``: ``u_px``, ``v_px`` (float32, the exact displacement from frame ``i-1`` at
every pixel centre of frame ``i-1``, zero for frame 0; drift included), ``mean_areal_hencky`` (the mean of
the step's 0.5 ln J over the gel's columns, ``h_i`` except for the hourglass), ``detached``
(``i >= detach_frame`` for pinned-detach), ``flash`` and ``defocus`` (the frame has that artefact).
``SyntheticSource.truth_meta`` holds ``kind`` (the motion), ``detach_frame`` (None when it never
detaches), ``detach_wall``, ``uncaging_frame``, ``channels``, ``flash_frames``, ``defocus_frames``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from typing import Any

import cv2
import numpy as np

from gelstream.acquisition.checks import FrameCounter, robust_mean
from gelstream.acquisition.pacing import Pacer
from gelstream.contract.frame import Frame
from gelstream.contract.scene import SyntheticSourceConfig
from gelstream.errors import bad_value

log = logging.getLogger(__name__)

OVERSAMPLE = 2  # texture samples per camera pixel (1 for frames over LARGE_FRAME_PX)
LARGE_FRAME_PX = 1024
BACKGROUND_COUNTS = 1500.0
SIGNAL_COUNTS = 8000.0
MOTIONS = ("still", "free", "pinned-detach", "pinned-holds", "hourglass")
TEXTURES = ("blobs", "particles", "filaments", "photo")
PHOTOS = ("grass", "gravel", "brick")  # bundled with scikit-image (no download), textured everywhere
FLASH_GAIN = 4.0
FLASH_OFFSET = 30000.0
DEFOCUS_SIGMA_PX = 3.0
DEFOCUS_CONTRAST = 0.6
UNCAGING_BACKGROUND_COUNTS = 600.0
UNCAGING_SIGNAL_COUNTS = 1200.0
UNCAGING_PRE_LEVEL = 0.3
UNCAGING_BLEACH_FACTOR = 2.0  # the uncaging channel bleaches this much faster than the analysed one
UNCAGING_SMOOTH_PX = 4.0


def step_hencky(
    motion: str, *, n_frames: int, rate: float, detach_frame: int, uncaging_frame: int = 0,
    detach_ramp_frames: float = 0.0,
) -> np.ndarray:
    """True per-step areal Hencky strain ``h[i]`` of step ``i-1 -> i`` (``h[i] = 0`` for ``i <= uncaging_frame``).

    Parameters
    ----------
    motion : {'still', 'free', 'pinned-detach', 'pinned-holds', 'hourglass'}
        The displacement sequence (module docstring); for the hourglass, the strain at the mid column.
    n_frames : int
        Number of frames.
    rate : float
        Peak areal contraction rate per frame (positive; contraction is negative strain).
    detach_frame : int
        First frame of the fast contraction (pinned-detach), absolute index.
    uncaging_frame : int
        Frame of the uncaging; no motion up to it.
    detach_ramp_frames : float
        Build-up time constant of the detached contraction, frames (pinned-detach; 0: at once).

    Returns
    -------
    numpy.ndarray
        float64, length ``n_frames``.
    """
    i = np.arange(n_frames, dtype=np.float64)
    u = int(uncaging_frame)
    tau = float(np.clip((n_frames - u) / 4.0, 3.0, 25.0))
    if motion == "still":
        h = np.zeros(n_frames)
    elif motion in ("free", "pinned-holds", "hourglass"):
        h = -rate * np.exp(-(i - u - 1.0) / tau)
    elif motion == "pinned-detach":
        after = -rate * np.exp(-(i - detach_frame) / tau)
        if detach_ramp_frames > 0:
            after = after * (1.0 - np.exp(-np.maximum(i - detach_frame + 1.0, 0.0) / detach_ramp_frames))
        h = np.where(i < detach_frame, -0.1 * rate, after)
    else:
        raise bad_value("source.motion", motion, f"choose one of {list(MOTIONS)}")
    h[: u + 1] = 0.0
    return h


def step_log_scales(motion: str, h: np.ndarray, *, detach_frame: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-step ``(ln sx_i/sx_{i-1}, ln sy_i/sy_{i-1})`` whose sum over the axes is ``2 h_i``.

    Isotropic except while the walls hold ``x`` (pinned phase of ``pinned-detach``, ``pinned-holds``,
    ``hourglass``; for the hourglass the ``y`` step is the mid column's).
    """
    if motion == "pinned-detach":
        pinned = np.arange(len(h)) < detach_frame
        return np.where(pinned, 0.0, h), np.where(pinned, 2.0 * h, h)
    if motion in ("pinned-holds", "hourglass"):
        return np.zeros_like(h), 2.0 * h
    return h.copy(), h.copy()


def _normalise(tex: np.ndarray, blur_px: float) -> np.ndarray:
    tex = cv2.GaussianBlur(tex.astype(np.float32), (0, 0), blur_px)
    tex -= tex.min()
    return (tex / (tex.max() + 1e-12)).astype(np.float32)


def _blob_texture(hh: int, ww: int, rng: np.random.Generator, k: int) -> np.ndarray:
    blobs = cv2.GaussianBlur(rng.standard_normal((hh, ww)).astype(np.float32), (0, 0), 2.5 * k)
    blobs = np.maximum(blobs / (blobs.std() + 1e-12) - 0.5, 0.0)
    fil = np.zeros((hh, ww), np.float32)
    n_fil = max(8, (hh * ww) // (150 * k * k))
    p0 = rng.uniform(0, 1, (n_fil, 2)) * (ww, hh)
    ang = rng.uniform(0, np.pi, n_fil)
    length = rng.uniform(6, 30, n_fil) * k
    p1 = p0 + length[:, None] * np.c_[np.cos(ang), np.sin(ang)]
    bright = rng.uniform(0.4, 1.0, n_fil)
    for a, b, w in zip(p0.astype(np.int32), p1.astype(np.int32), bright, strict=True):
        cv2.line(fil, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), float(w), thickness=k)
    return 0.6 * blobs / (blobs.max() + 1e-12) + fil


def _photo_texture(hh: int, ww: int, seed: int) -> np.ndarray:
    from skimage import data

    img = getattr(data, PHOTOS[seed % len(PHOTOS)])().astype(np.float32)
    zoom = max(hh / img.shape[0], ww / img.shape[1])  # cover the grid, then crop the centre
    big = cv2.resize(img, (max(ww, round(img.shape[1] * zoom)), max(hh, round(img.shape[0] * zoom))),
                     interpolation=cv2.INTER_CUBIC)
    y0, x0 = (big.shape[0] - hh) // 2, (big.shape[1] - ww) // 2
    return big[y0 : y0 + hh, x0 : x0 + ww]


def make_texture(
    shape: tuple[int, int], *, seed: int, oversample: int = OVERSAMPLE, kind: str = "blobs"
) -> np.ndarray:
    """A fluorescence-like texture in [0, 1] (float32).

    ``shape`` is in camera px; the result has ``oversample`` samples per px and is band-limited (blur
    sigma >= 1.2 camera px) so that sampling it is smooth. ``kind``: one of `TEXTURES` (module docstring).
    """
    from gelstream.analysis import synthetic_images as si

    rng = np.random.default_rng(seed)
    k = int(oversample)
    hh, ww = shape[0] * k, shape[1] * k
    if kind == "blobs":
        return _normalise(_blob_texture(hh, ww, rng, k), 1.2 * k)
    if kind == "particles":
        n = rng.poisson(0.03 * shape[0] * shape[1])
        x, y = rng.uniform(-2 * k, ww + 2 * k, n), rng.uniform(-2 * k, hh + 2 * k, n)
        spots = si.render_points((hh, ww), x, y, intensity=rng.uniform(0.6, 1.0, n), sigma_px=1.3 * k)
        return _normalise(spots, 0.5 * k)
    if kind == "filaments":
        pair = si.filament_pair((hh, ww), si.zero_field(), density=0.004 / k**2, length_px=60.0 * k,
                                sigma_px=1.2 * k, noise_std=0.0, seed=seed)
        return _normalise(pair.frame_a, 0.5 * k)
    if kind == "photo":
        return _normalise(_photo_texture(hh, ww, seed), 1.2 * k)
    raise bad_value("source.texture", kind, f"choose one of {list(TEXTURES)}")


class SyntheticCamera:
    """The deterministic renderer behind `SyntheticSource` (no pacing, no clock).

    Parameters
    ----------
    config : SyntheticSourceConfig
        The scene's source section.
    interval_s : float
        Frame interval, s (for ``bleach_per_min``).
    """

    def __init__(self, config: SyntheticSourceConfig, *, interval_s: float = 1.0) -> None:
        self.config = config
        self.interval_s = float(interval_s)
        self.shape = (config.height_px, config.width_px)
        self.n_frames = config.n_frames
        self.h = step_hencky(
            config.motion,
            n_frames=config.n_frames,
            rate=config.strain_rate_per_frame,
            detach_frame=config.detach_frame,
            uncaging_frame=config.uncaging_frame,
            detach_ramp_frames=config.detach_ramp_frames,
        )
        lx, ly = step_log_scales(config.motion, self.h, detach_frame=config.detach_frame)
        self.log_sx, self.log_sy = np.cumsum(lx), np.cumsum(ly)  # of frame i vs frame 0 (sy: at the mid column)
        self.scale_x, self.scale_y = np.exp(self.log_sx), np.exp(self.log_sy)
        self.scale = np.sqrt(self.scale_x * self.scale_y)  # linear scale of the area (mid column)
        self.centre = ((self.shape[1] - 1) / 2.0, (self.shape[0] - 1) / 2.0)  # (x, y)
        self.half_width_px = (config.gel_width_px if config.gel_width_px is not None else self.shape[1]) / 2.0
        wall = {"both": 0.0, "left": 1.0, "right": -1.0}[config.detach_wall]  # the wall that holds
        self.pivot_x = self.centre[0] + (wall * self.half_width_px if config.motion == "pinned-detach" else 0.0)
        dx, dy = (float(d) for d in config.drift_px_per_frame)
        n = np.arange(self.n_frames, dtype=np.float64)
        self.drift_x, self.drift_y = dx * n, dy * n
        self.oversample = OVERSAMPLE if max(self.shape) <= LARGE_FRAME_PX else 1
        smin = float(min(self.scale_x.min(), self.scale_y.min()))
        lever = 0.5 if self.pivot_x == self.centre[0] else 1.0  # a held wall is a frame away from the far edge
        reach = lever * max(self.shape) * (1.0 / smin - 1.0) + float(np.hypot(self.drift_x[-1], self.drift_y[-1]))
        # the gel extends past the frame by at most half a frame: a stronger contraction shows its edge
        self.pad_px = int(min(np.ceil(reach) + 8, max(8, max(self.shape) // 2)))
        padded = (self.shape[0] + 2 * self.pad_px, self.shape[1] + 2 * self.pad_px)
        self.texture = make_texture(padded, seed=config.seed, oversample=self.oversample, kind=config.texture)
        if config.gel_width_px is not None or config.gel_height_px is not None:
            self.texture = self._gel_body(self.texture, config.gel_width_px, config.gel_height_px)
        yy, xx = np.mgrid[0 : self.shape[0], 0 : self.shape[1]].astype(np.float64)
        self._xx, self._yy = xx, yy
        bleach = 1.0 - config.bleach_per_min / 100.0
        minutes = n * self.interval_s / 60.0
        self.bleach = bleach**minutes
        self.uncaging_bleach = bleach ** (UNCAGING_BLEACH_FACTOR * minutes)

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

    def neck_profile(self, X: np.ndarray) -> np.ndarray:
        """``w(X)`` of the hourglass at material columns ``X`` (1 at the mid column, 0 at and past the walls)."""
        s = (np.asarray(X, np.float64) - self.centre[0]) / self.half_width_px
        return np.where(np.abs(s) < 1.0, np.cos(0.5 * np.pi * s) ** 2, 0.0)

    def _log_sy(self, i: int, X: np.ndarray) -> np.ndarray | float:
        if self.config.motion == "hourglass":
            return self.log_sy[i] * self.neck_profile(X)
        return float(self.log_sy[i])

    def forward(self, i: int, X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position in frame ``i`` of the material points at frame-0 coordinates ``(X, Y)``."""
        x = self.pivot_x + self.scale_x[i] * (X - self.pivot_x) + self.drift_x[i]
        y = self.centre[1] + np.exp(self._log_sy(i, X)) * (Y - self.centre[1]) + self.drift_y[i]
        return x, y

    def reference_coords(
        self, i: int, x: np.ndarray | None = None, y: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Frame-0 coordinates ``(X, Y)`` of points ``(x, y)`` of frame ``i`` (default: its pixel centres)."""
        x = self._xx if x is None else x
        y = self._yy if y is None else y
        X = self.pivot_x + (x - self.drift_x[i] - self.pivot_x) / self.scale_x[i]
        Y = self.centre[1] + (y - self.drift_y[i] - self.centre[1]) * np.exp(-self._log_sy(i, X))
        return X, Y

    def clean(self, i: int) -> np.ndarray:
        """Noise-free frame ``i`` in [0, 1], float32 (geometry only: no artefact)."""
        X, Y = self.reference_coords(i)
        k = self.oversample
        map_x = ((X + self.pad_px) * k + (k - 1) / 2.0).astype(np.float32)
        map_y = ((Y + self.pad_px) * k + (k - 1) / 2.0).astype(np.float32)
        return cv2.remap(self.texture, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def _optics(self, i: int, clean: np.ndarray) -> np.ndarray:
        if i in self.config.defocus_frames:
            blurred = cv2.GaussianBlur(clean, (0, 0), DEFOCUS_SIGMA_PX)
            m = float(blurred.mean())
            return (m + DEFOCUS_CONTRAST * (blurred - m)).astype(np.float32)
        return clean

    def _to_uint16(self, counts: np.ndarray) -> tuple[np.ndarray, int]:
        counts = np.rint(counts)
        clipped = int(np.count_nonzero((counts < 0) | (counts > 65535)))
        return np.clip(counts, 0, 65535).astype(np.uint16), clipped

    def image(self, i: int, clean: np.ndarray | None = None) -> tuple[np.ndarray, int]:
        """Camera frame ``i`` of the analysed channel (uint16) and the number of pixels clipped to uint16.

        ``clean``: `clean` (i), when the caller has it already.
        """
        clean = self._optics(i, self.clean(i) if clean is None else clean)
        counts = BACKGROUND_COUNTS + SIGNAL_COUNTS * float(self.bleach[i]) * clean.astype(np.float64)
        if self.config.noise_rel > 0:
            rng = np.random.default_rng([self.config.seed, 1, i])
            counts += rng.standard_normal(counts.shape) * (self.config.noise_rel * SIGNAL_COUNTS)
        if i in self.config.flash_frames:
            counts = counts * FLASH_GAIN + FLASH_OFFSET
        return self._to_uint16(counts)

    def uncaging_level(self, i: int) -> float:
        """Signal level of the uncaging channel at frame ``i`` (before bleaching): a step at uncaging_frame."""
        return 1.0 if i >= self.config.uncaging_frame else UNCAGING_PRE_LEVEL

    def uncaging_image(self, i: int, clean: np.ndarray | None = None) -> np.ndarray:
        """Camera frame ``i`` of channel 1, the uncaging channel (uint16): dim, smooth, steps up at uncaging."""
        body = cv2.GaussianBlur(self.clean(i) if clean is None else clean, (0, 0), UNCAGING_SMOOTH_PX)
        level = self.uncaging_level(i) * float(self.uncaging_bleach[i])
        counts = UNCAGING_BACKGROUND_COUNTS + UNCAGING_SIGNAL_COUNTS * level * body.astype(np.float64)
        if self.config.noise_rel > 0:
            rng = np.random.default_rng([self.config.seed, 2, i])
            counts += rng.standard_normal(counts.shape) * (self.config.noise_rel * UNCAGING_SIGNAL_COUNTS)
        return self._to_uint16(counts)[0]

    def channels(self, i: int) -> list[np.ndarray]:
        """All channels of frame ``i`` (``config.channels`` uint16 images; channel 0 is analysed)."""
        clean = self.clean(i)
        out = [self.image(i, clean)[0]]
        if self.config.channels == 2:
            out.append(self.uncaging_image(i, clean))
        return out

    def truth(self, i: int) -> dict[str, Any]:
        """Ground truth of frame ``i`` (displacement from frame ``i-1`` on its pixel grid)."""
        d = self.detach_frame
        if i > 0:
            X, Y = self.reference_coords(i - 1)
            x, y = self.forward(i, X, Y)
            u, v = x - self._xx, y - self._yy
            # 0.5 ln J of the step, per column of the gel (x' depends on X only, y' is linear in Y)
            cols = X[0]
            half_log_j = 0.5 * (np.log(self.scale_x[i] / self.scale_x[i - 1])
                                + (self._log_sy(i, cols) - self._log_sy(i - 1, cols)))
            in_gel = np.abs(cols - self.centre[0]) <= self.half_width_px
            if self.config.gel_width_px is None:  # the gel extends past the frame: every column
                in_gel[:] = True
            hencky = float(np.mean(np.broadcast_to(half_log_j, cols.shape)[in_gel])) if in_gel.any() else 0.0
            if self.config.motion != "hourglass":
                hencky = float(self.h[i])
        else:
            u = v = np.zeros(self.shape)
            hencky = 0.0
        return {
            "u_px": u.astype(np.float32),
            "v_px": v.astype(np.float32),
            "mean_areal_hencky": hencky,
            "detached": bool(d is not None and i >= d),
            "flash": i in self.config.flash_frames,
            "defocus": i in self.config.defocus_frames,
        }


class SyntheticSource:
    """Frames of a `SyntheticCamera`, paced, with ground truth on every frame.

    Each frame's ``uncaging_signal`` is the robust mean (`robust_mean`) of the uncaging channel
    (``channels=2``), else of the analysed image; only the analysed channel is yielded as the image.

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
        self.camera = SyntheticCamera(config, interval_s=interval_s)
        self.shape: tuple[int, int] = self.camera.shape
        self.dtype: np.dtype = np.dtype(np.uint16)
        self.interval_s: float = float(interval_s)
        self.n_frames: int | None = config.n_frames
        self.uncaging_time_s = float(uncaging_time_s)
        self.truth_meta: dict[str, Any] = {
            "kind": config.motion,
            "motion": config.motion,
            "detach_frame": self.camera.detach_frame,
            "detach_wall": config.detach_wall,
            "uncaging_frame": config.uncaging_frame,
            "channels": config.channels,
            "flash_frames": list(config.flash_frames),
            "defocus_frames": list(config.defocus_frames),
        }
        self._pacer = Pacer(pacing or config.pacing, interval_s=self.interval_s, speed=speed)
        self._counter = FrameCounter(f"synthetic:{config.motion}")
        self.clipped_pixels = 0
        self.saturated_pixels = 0

    @property
    def counts(self) -> dict[str, int]:
        """Frames yielded and flagged so far, pixels clipped to uint16 (noise) and saturated by a flash."""
        return {**self._counter.counts, "clipped_pixels": self.clipped_pixels,
                "saturated_pixels": self.saturated_pixels}

    start_index: int = 0
    """Frames before this index are not made (a resumed run, `gelstream.stream.resume`)."""

    def __iter__(self) -> Iterator[Frame]:
        cam = self.camera
        for i in range(self.start_index, cam.n_frames):
            clean = cam.clean(i)
            image, clipped = cam.image(i, clean)
            if i in cam.config.flash_frames:
                self.saturated_pixels += clipped
            elif clipped:
                if not self.clipped_pixels:
                    log.warning(
                        "synthetic frame %d: %d pixels clipped to the uint16 range (noise_rel too high; counted)",
                        i,
                        clipped,
                    )
                self.clipped_pixels += clipped
            signal = robust_mean(cam.uncaging_image(i, clean) if cam.config.channels == 2 else image)
            self._counter.see(i, image)
            self._pacer.wait(i - self.start_index)
            yield Frame(
                index=i,
                time_s=i * self.interval_s - self.uncaging_time_s,
                image=image,
                wall_time=time.time(),
                truth=cam.truth(i),
                uncaging_signal=signal,
            )

    def close(self) -> None:
        """Nothing to release (idempotent)."""
