"""Segmentation of the gel in a fluorescence frame (scikit-image, OpenCV filters).

The frame is block-averaged to at most ``max_side_px`` (speed), smoothed by a
Gaussian wider than the filament texture, and thresholded adaptively: a pixel
is gel if it is above the global Otsu level of the smoothed frame
(`skimage.filters.threshold_otsu`), or above its local Gaussian-weighted mean
(the `skimage.filters.threshold_local` 'gaussian' rule, computed with OpenCV's
faster Gaussian) by half the gap between the Otsu level and the background.
Morphological opening and closing clean the result; it is then restricted to
the columns between the walls (pinned scenes), small objects are dropped, and
the largest component, with its holes filled, is the gel. On request the
edge is also placed halfway up its local step (`half_step_edge`): the area
inside that edge does not move when the gel brightens as it contracts (the
boundary strain's area; docs/detection.md "Where the gel's edge is").

The paper used SAM, which we cannot ship; this is the scikit-image route its
Methods also name (local adaptive thresholding).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from skimage import filters, measure, morphology

from gelstream.errors import InputError, bad_value


@dataclass(frozen=True)
class Segmentation:
    """The gel found in one frame.

    Attributes
    ----------
    mask : numpy.ndarray
        Bool, the largest component with holes filled, on the working grid.
    raw : numpy.ndarray
        Bool, the largest component before filling (holes open).
    factor : int
        Block-averaging factor from the frame to the working grid.
    area_px : float
        Gel area in frame px (``mask.sum() * factor**2``).
    component_areas_px : tuple of float
        Areas of every component above ``min_object_frac`` of the frame, largest first, frame px.
    hole_area_px : float
        Area of the holes inside the gel (``mask & ~raw``), frame px.
    n_holes : int
        Holes inside the gel larger than the small-object size.
    pieces : numpy.ndarray or None
        Bool, every component above the small-object size, holes filled (None when empty).
    half_step_area_px : float
        Area inside the gel's edge placed at its local half step (`half_step_edge`), frame px: the
        gel (``mask``'s component) refined, holes filled; ``area_px`` when ``mask`` itself has that
        edge; NaN when not asked for (``segment_gel(half_step_area=False)``).
    """

    mask: np.ndarray
    raw: np.ndarray
    factor: int
    area_px: float
    component_areas_px: tuple[float, ...]
    hole_area_px: float
    n_holes: int
    pieces: np.ndarray | None = None
    half_step_area_px: float = float("nan")

    def upsampled(self, shape: tuple[int, int]) -> np.ndarray:
        """The mask on the frame grid ``shape`` as uint8 0/1 (nearest; the uncovered margin is 0)."""
        f = self.factor
        m = self.mask.astype(np.uint8)
        if f == 1:
            big = m
        else:
            big = cv2.resize(m, (m.shape[1] * f, m.shape[0] * f), interpolation=cv2.INTER_NEAREST)
        if big.shape == tuple(shape):
            return big
        up = np.zeros(shape, np.uint8)
        h, w = min(shape[0], big.shape[0]), min(shape[1], big.shape[1])
        up[:h, :w] = big[:h, :w]
        return up


def block_mean(image: np.ndarray, factor: int) -> np.ndarray:
    """Mean over ``factor x factor`` blocks (the ragged margin is dropped), float32, NaN/inf read as 0."""
    a = np.asarray(image)
    if a.dtype.kind == "f":
        a = np.nan_to_num(a.astype(np.float32, copy=False), nan=0.0, posinf=0.0, neginf=0.0)
    elif a.dtype not in (np.uint8, np.uint16, np.int16):
        a = a.astype(np.float32)
    if factor == 1:
        return a.astype(np.float32)
    h, w = (a.shape[0] // factor) * factor, (a.shape[1] // factor) * factor
    # INTER_AREA at an integer factor is exactly the block mean
    return cv2.resize(np.ascontiguousarray(a[:h, :w]), (w // factor, h // factor),
                      interpolation=cv2.INTER_AREA).astype(np.float32)


def _gauss(a: np.ndarray, sigma: float) -> np.ndarray:
    return cv2.GaussianBlur(a, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """Holes filled: everything not reachable from the border through background (4-connected)."""
    pad = np.pad(mask.astype(np.uint8), 1)
    cv2.floodFill(pad, None, (0, 0), 2, flags=4)
    return (pad != 2)[1:-1, 1:-1]


def _disk(r: int) -> np.ndarray:
    return morphology.disk(r).astype(np.uint8)


_BAND, _LEV = 1.0, 1.5  # the band around the thresholded edge and the levels' scale, in sigmas
_MIN_WEIGHT = 0.05  # the share of a level's Gaussian weight that must lie on its side for the edge to move


def _clean(fg: np.ndarray, open_r: float, close_r: float) -> np.ndarray:
    """Morphological opening then closing (uint8 0/1)."""
    fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, _disk(max(1, round(open_r))), borderType=cv2.BORDER_REPLICATE)
    return cv2.morphologyEx(fg, cv2.MORPH_CLOSE, _disk(max(1, round(close_r))), borderType=cv2.BORDER_REPLICATE)


def _local_mean(a: np.ndarray, where: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian-weighted mean of ``a`` over the pixels ``where`` (normalised convolution), and the weight."""
    w = where.astype(np.float32)
    # smooth on that scale: computed at 1/q of the resolution (q <= sigma / 4) and interpolated back
    q = max(1, min(4, int(sigma // 4))) if min(a.shape) >= 64 else 1
    if q > 1:
        size = (a.shape[1] // q, a.shape[0] // q)
        num = _gauss(cv2.resize(a * w, size, interpolation=cv2.INTER_AREA), sigma / q)
        den = _gauss(cv2.resize(w, size, interpolation=cv2.INTER_AREA), sigma / q)
        num = cv2.resize(num, (a.shape[1], a.shape[0]), interpolation=cv2.INTER_LINEAR)
        den = cv2.resize(den, (a.shape[1], a.shape[0]), interpolation=cv2.INTER_LINEAR)
    else:
        num, den = _gauss(a * w, sigma), _gauss(w, sigma)
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / den, den


def half_step_edge(sm: np.ndarray, fg: np.ndarray, sigma: float, *, inside: np.ndarray | None = None) -> np.ndarray:
    """The gel's edge placed where the smoothed frame is halfway between the gel and the background next to it.

    A Gaussian-smoothed step from ``b`` to ``g`` crosses their midpoint at the step itself, whatever
    the sigma; a threshold ``T`` set by the whole frame crosses it ``sigma * Phi^-1((g - T) / (g - b))``
    off the step (outward where the gel is brighter than the level ``T`` suits, inward where it is
    dimmer), and a gel that brightens as it contracts moves that edge. So within ``sigma`` of the
    thresholded edge a pixel is gel where ``sm`` exceeds ``(g + b) / 2``, with ``g`` and ``b`` the
    Gaussian-weighted (``1.5 sigma``) means of ``sm`` over the gel and the background farther than
    ``sigma`` from that edge. A pixel with little of either next to it (``_MIN_WEIGHT`` of the
    weight) keeps the threshold's verdict: a gel held at its wall (no background between the walls
    there: the step is the wall's, not the gel's edge), a gel thinner than ``2 sigma``. The rest of
    the mask is kept. The levels are those next to the edge, so a gel brighter in its middle than
    at its edge keeps its edge; a steep brightness gradient within a few sigma of the edge still
    pulls it inward (docs/detection.md).

    Parameters
    ----------
    sm : numpy.ndarray
        The smoothed frame (float32).
    fg : numpy.ndarray
        The thresholded gel (uint8 or bool).
    sigma : float
        The smoothing's sigma, px of ``sm``.
    inside : numpy.ndarray, optional
        Bool, the pixels that may be gel (between the walls); the others count for neither level.

    Returns
    -------
    numpy.ndarray
        uint8 0/1, the gel with its edge moved.
    """
    fg = fg.astype(np.uint8)
    r = max(1, round(_BAND * sigma))
    ker = _disk(r)
    inner = cv2.erode(fg, ker, borderType=cv2.BORDER_REPLICATE)
    outer = cv2.dilate(fg, ker, borderType=cv2.BORDER_REPLICATE) == 0
    if inside is not None:
        outer &= inside
        inner &= inside.astype(np.uint8)
    g, wg = _local_mean(sm, inner.astype(bool), _LEV * sigma)
    b, wb = _local_mean(sm, outer, _LEV * sigma)
    # a pixel with no background next to it between the walls (the gel held at a wall) keeps the threshold's
    # verdict: its step is the wall, not the gel's edge
    band = (inner == 0) & ~outer
    movable = band & (wg > _MIN_WEIGHT) & (wb > _MIN_WEIGHT)
    kept = fg.astype(bool) & ~movable
    with np.errstate(invalid="ignore"):
        return (inner.astype(bool) | kept | (movable & (sm > 0.5 * (g + b)))).astype(np.uint8)


def segment_gel(
    image: np.ndarray,
    *,
    walls_px: tuple[float, float] | None = None,
    max_side_px: int = 512,
    smooth_px: float = 8.0,
    block_frac: float = 0.25,
    open_px: float = 4.0,
    close_px: float = 8.0,
    min_object_frac: float = 0.002,
    min_contrast: float = 1.0,
    edge: str = "threshold",
    half_step_area: bool = False,
) -> Segmentation:
    """Segment the gel in one frame.

    Parameters
    ----------
    image : numpy.ndarray
        2-D frame, any numeric dtype (NaN/inf read as 0).
    walls_px : (float, float), optional
        Left and right wall columns, frame px; the gel is kept between them.
    max_side_px : int
        Block-average the frame until its larger side is at most this.
    smooth_px, open_px, close_px : float
        Gaussian sigma, opening and closing radii, in frame px.
    block_frac : float
        Local-threshold block side as a fraction of the working frame's smaller side.
    min_object_frac : float
        Components and holes smaller than this fraction of the frame are ignored.
    min_contrast : float
        The gel/background step of the smoothed frame must exceed this many SDs of the
        unsmoothed residual (texture + noise); else the frame has no gel (pure noise).
    edge : {"threshold", "half_step"}
        The mask's edge. "threshold": where the thresholds put it (what the detectors read);
        "half_step": moved to where the smoothed frame crosses halfway between the local gel level
        and the local background (`half_step_edge`), so it stays where it is when the gel brightens
        or dims.
    half_step_area : bool
        With ``edge="threshold"``, also measure ``half_step_area_px`` (the boundary strain's area).

    Returns
    -------
    Segmentation
        An all-False mask (area 0) for a blank, constant or pure-noise frame.
    """
    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 4:
        raise InputError(f"frame shape {img.shape}: segmentation needs a 2-D frame of at least 4x4 px")
    if max_side_px < 16:
        raise bad_value("max_side_px", max_side_px, "use at least 16")
    factor = max(1, int(np.ceil(max(img.shape) / max_side_px)))
    a = block_mean(img, factor)
    s = lambda px: max(px / factor, 0.5)  # noqa: E731  (frame px -> working px)
    sm = _gauss(a, s(smooth_px))
    empty = np.zeros(sm.shape, bool)
    min_px = max(4, int(min_object_frac * sm.size))

    def result(mask: np.ndarray, raw: np.ndarray, comps: tuple[float, ...],
               pieces: np.ndarray | None = None, half_area: float = float("nan")) -> Segmentation:
        holes = mask & ~raw
        lab, n = ndimage.label(holes)
        sizes = np.bincount(lab.ravel())[1:] if n else np.zeros(0)
        n_holes = int((sizes >= min_px).sum())
        area = float(mask.sum()) * factor**2
        if edge == "half_step" or (half_step_area and not comps):
            half_area = area
        return Segmentation(mask, raw, factor, area, comps, float(holes.sum()) * factor**2, n_holes, pieces,
                            half_area)

    if edge not in ("half_step", "threshold"):
        raise bad_value("edge", edge, 'use "half_step" or "threshold"')
    if not np.isfinite(sm).all() or np.ptp(sm) <= 1e-6 * max(1.0, float(np.abs(sm).max())):
        return result(empty, empty, ())
    sub = (slice(None, None, 2),) * 2 if sm.size > 65536 else (slice(None),) * 2  # statistics on a subsample
    sms = sm[sub]
    otsu = filters.threshold_otsu(sms)
    bg = float(sms[sms <= otsu].mean())
    fg_level = float(sms[sms > otsu].mean()) if (sms > otsu).any() else bg
    if not fg_level - bg > min_contrast * float(np.std(a[sub] - sms)):
        return result(empty, empty, ())
    block = max(int(block_frac * min(sm.shape)) | 1, 3)
    # skimage.filters.threshold_local(method='gaussian') is a Gaussian of sigma (block - 1) / 6; that wide
    # blur is computed at a quarter of the resolution and interpolated back (it is smooth on that scale)
    sig = (block - 1) / 6.0
    if sig > 8 and min(sm.shape) >= 64:
        q = 4
        small = cv2.resize(sm, (sm.shape[1] // q, sm.shape[0] // q), interpolation=cv2.INTER_AREA)
        local = cv2.resize(_gauss(small, sig / q), (sm.shape[1], sm.shape[0]), interpolation=cv2.INTER_LINEAR)
    else:
        local = _gauss(sm, sig)
    fg = ((sm > otsu) | (sm > local + 0.5 * (otsu - bg))).astype(np.uint8)
    fg = _clean(fg, s(open_px), s(close_px))
    inside = np.ones(fg.shape, bool)
    if walls_px is not None:
        inside[:, : max(int(np.floor(walls_px[0] / factor)), 0)] = False
        inside[:, max(int(np.ceil(walls_px[1] / factor)) + 1, 0) :] = False
    refined = None
    if edge == "half_step" or half_step_area:
        refined = _clean(half_step_edge(sm, fg & inside, s(smooth_px), inside=inside),
                         s(open_px), s(close_px)).astype(bool) & inside
        if edge == "half_step":
            fg = refined
    fg = fg.astype(bool) & inside
    lab = measure.label(fg, connectivity=1)
    if lab.max() == 0:
        return result(empty, empty, ())
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    order = np.argsort(sizes)[::-1]
    comps = tuple(float(sizes[i]) * factor**2 for i in order if sizes[i] >= min_px)
    if not comps:
        return result(empty, empty, ())
    raw = lab == order[0]
    mask = _fill_holes(raw)
    pieces = _fill_holes(np.isin(lab, order[: len(comps)])) if len(comps) > 1 else mask
    half_area = float("nan")
    if edge == "threshold" and refined is not None:
        # the refined gel next to the thresholded one (the edge moved by at most the band), holes filled
        near = cv2.dilate(mask.astype(np.uint8), _disk(max(1, round(_BAND * s(smooth_px))) + 1)).astype(bool)
        half_area = float(_fill_holes(refined & near).sum()) * factor**2
    return result(mask, raw, comps, pieces, half_area)
