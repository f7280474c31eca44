"""PIV: the displacement between two frames on a window grid.

Multi-pass FFT cross-correlation with window deformation and refinement
(e.g. 64 -> 32 -> 32 px), sub-pixel peak fits, validation (normalised median
test, peak ratio, correlation coefficient) and replacement of rejected
vectors; an optional predictor field (the previous pair's) seeds the
deformation so that fewer passes reach the same accuracy; the OpenCV
dense optical flows (DIS, Farneback) are engines with the same output.

Convention: ``u(x, y)`` is the displacement, px, of the material at column
``x``, row ``y`` of ``frame_a`` (frame ``b`` is warped onto frame ``a``).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import cv2
import numpy as np

from gelstream.errors import InputError

from .kernels import kernel_threads, piv_window_zncc
from .piv_correlation import Grid, correlate_windows, extract_windows, make_grid, offset_corners
from .piv_deform import bspline_coefficients, resample_field, warp_frame
from .piv_memory import keep_working_memory
from .piv_presets import PivSettings, resolve_settings
from .piv_subpixel import find_peaks
from .piv_texture import correlatable_windows, failed_regions
from .piv_validation import normalized_median_outliers, replace_invalid
from .vectorfield import VectorField

_BUSY_LOAD_PER_CORE = 1.5
"""A machine whose 1-minute load average is at least this many runnable tasks per core is busy: one thread."""


def threads_to_use(requested: int, *, load: float | None = None, cores: int | None = None) -> int:
    """The threads a pair runs on: ``requested`` (``workers``), or one when the machine is busy.

    On a loaded machine two threads that must meet at every FFT batch and kernel wait for each other:
    measured on 2 cores at a load average of 14-17 (OpenPIV's real pairs, one process), one thread took
    0.50 s per test5 pair against 0.68 s for two, and 1.72 s against 2.83 s on test4; on a quiet
    machine two threads are faster. The result does not depend on the thread count.
    """
    if requested <= 1:
        return 1
    if load is None:
        try:
            load = os.getloadavg()[0]
        except OSError:
            return requested
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return requested if load < _BUSY_LOAD_PER_CORE * cores else 1


_PEAK_RATIO_CAP = 1000.0
_CONVERGING = 0.7
"""A refinement pass runs again only while the correction falls below this fraction of the one before."""


def _as_frame(name: str, frame: Any) -> np.ndarray:
    arr = np.asarray(frame)
    if arr.ndim != 2:
        raise InputError(f"{name} has shape {arr.shape}: give a 2-D frame (rows, cols)")
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool) or np.iscomplexobj(arr):
        raise InputError(f"{name} has dtype {arr.dtype}: give an integer or real float frame")
    return arr.astype(np.float32, copy=False)


def _prepare(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None, *,
             finite: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Finite copies of the frames and the 0/1 weight of usable pixels (None when all are usable).

    ``finite``: the frames are known to be finite (they came as integers), so they are not checked.
    """
    if mask is None and (finite or (np.isfinite(np.sum(a)) and np.isfinite(np.sum(b)))):
        # one NaN or inf makes the (float32, pairwise) sum non-finite; so may an overflow (|values| ~1e31 and
        # more), and then the check below finds every pixel finite
        return a, b, None
    fa, fb = np.isfinite(a), np.isfinite(b)
    ok = fa & fb
    if mask is not None:
        ok &= mask
    if not fa.all():
        a = np.where(fa, a, np.float32(np.mean(a, where=fa)) if fa.any() else np.float32(0))
    if not fb.all():
        b = np.where(fb, b, np.float32(np.mean(b, where=fb)) if fb.any() else np.float32(0))
    weight = None if ok.all() else ok.astype(np.float32)
    return a, b, weight


def _coverage(weight: np.ndarray | None, grid: Grid) -> np.ndarray:
    if weight is None:
        return np.ones((grid.ny, grid.nx), np.float32)
    return extract_windows(weight, grid).mean(axis=(-2, -1), dtype=np.float32)


def _empty(settings: dict[str, Any], reason: str) -> VectorField:
    z = np.zeros((0, 0), np.float32)
    return VectorField(
        x=np.zeros(0, np.float32), y=np.zeros(0, np.float32), u=z, v=z.copy(), valid=np.zeros((0, 0), bool),
        quality=z.copy(), settings={**settings, "empty_reason": reason},
    )


def _one_pass(a, b, weight, grid, field, s: PivSettings, *, final: bool, coef=None, cache=None):
    """Correlate on ``grid`` after warping ``b`` by ``field`` (x, y, u, v) or None."""
    ny, nx = grid.ny, grid.nx
    corners_b = None
    if field is None:
        bw, pu, pv = b, np.zeros((ny, nx)), np.zeros((ny, nx))
    elif s.deform:
        fx, fy, fu, fv = field
        bw = warp_frame(b, fx, fy, fu, fv, interp=s.interp, coefficients=coef)
        pu, pv = resample_field(fx, fy, fu, fv, grid.x, grid.y, window=grid.window)
    else:  # discrete window offset: b's windows moved by the rounded predictor, no interpolation
        fx, fy, fu, fv = field
        pu, pv = resample_field(fx, fy, fu, fv, grid.x, grid.y)
        rb, cb, oy, ox = offset_corners(b.shape, grid, np.rint(pv).astype(np.int64), np.rint(pu).astype(np.int64))
        corners_b = (rb, cb)
        bw, pu, pv = b, ox.astype(np.float64), oy.astype(np.float64)
    corr, norm = correlate_windows(a, bw, grid, weight=weight, workers=s.workers, cache=cache, corners_b=corners_b)
    pk = find_peaks(corr, subpixel=s.subpixel, unbias=s.overlap_correction)
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = np.where(norm > 0, pk.height / norm, np.nan)
        ratio = np.where(pk.second > 0, pk.height / pk.second, _PEAK_RATIO_CAP)
    ratio = np.where(norm > 0, np.minimum(ratio, _PEAK_RATIO_CAP), np.nan)
    if (field is None or not s.deform) and final:
        # no deformation: the circular correlation cannot tell a displacement above half a window
        # from its wrapped image, so check the match directly at the integer displacement. At zero lag
        # nothing wraps: there (unweighted offset windows, centred in space on both sides) the correlation's
        # own coefficient is that direct one.
        iy, ix = np.nan_to_num(np.rint(pk.dy), nan=0), np.nan_to_num(np.rint(pk.dx), nan=0)
        check = (iy != 0) | (ix != 0) if weight is None and corners_b is not None else np.ones(iy.shape, bool)
        jy, jx = np.meshgrid(grid.oy + np.arange(ny) * grid.step, grid.ox + np.arange(nx) * grid.step, indexing="ij")
        di = (pv.ravel() + iy)[check].astype(np.int64)
        dj = (pu.ravel() + ix)[check].astype(np.int64)
        rho = rho.copy()
        rho[check] = piv_window_zncc(a, b, jy.ravel()[check], jx.ravel()[check], di, dj, grid.window)
    u = (pu + pk.dx.reshape(ny, nx)).astype(np.float32)
    v = (pv + pk.dy.reshape(ny, nx)).astype(np.float32)
    cov = _coverage(weight, grid)
    inside = cov >= max(s.min_coverage, 1e-6)
    valid = (
        inside
        & np.isfinite(u) & np.isfinite(v)
        & ~pk.at_edge.reshape(ny, nx)
        & (np.nan_to_num(rho.reshape(ny, nx), nan=-1.0) >= s.min_correlation)
        & (np.nan_to_num(ratio.reshape(ny, nx), nan=0.0) >= s.min_peak_ratio)
    )
    if s.median_threshold > 0:
        valid &= ~normalized_median_outliers(u, v, valid, threshold=s.median_threshold, eps_px=s.median_eps_px)
    correction = np.nan
    if field is not None and s.deform and valid.any():
        correction = float(np.percentile(np.hypot(u - pu, v - pv)[valid], 90))
    return u, v, valid, inside, ratio.reshape(ny, nx).astype(np.float32), correction


def _seed(a, b, weight, s: PivSettings, settings: dict) -> VectorField | None:
    """The DIS optical-flow seed field (None when the preset has no seed or the frame is too small)."""
    if s.seed not in ("dis", "auto") or min(a.shape) < 2 * s.windows[-1]:
        return None
    from .optical_flow import optical_flow

    settings["seeded_by"] = "dis"
    return optical_flow(a, b, engine="dis", window_px=2 * s.windows[-1], overlap=0.0, weight=weight,
                        min_coverage=s.min_coverage, dis_preset=s.seed_preset)


def _run_passes(a, b, weight, passes, field, s: PivSettings, settings: dict | None = None, *, refine: bool = True):
    """The passes ``passes`` (window sides), then (``refine``) the refinement passes (`_refine`).

    Returns ``(u, v, valid, inside, ratio, grid, passes_run, state)``; ``state`` lets `_refine` go on from
    the last pass (``state["pending"]``: not refined yet).
    """
    if field is not None:
        s = dataclasses.replace(s, deform=s.predictor_deform)
    final_w = passes[-1]
    passes = (*(w for w in passes[:-1] if w <= min(a.shape)), final_w)
    deforms = s.deform and (field is not None or len(passes) > 1)
    coef = bspline_coefficients(b) if s.interp == "bspline" and deforms else None
    cache: dict = {}
    for k, w in enumerate(passes):
        final = k == len(passes) - 1
        ov = s.overlap if final or w == final_w else s.coarse_overlap
        if k == 0 and not final and field is None and s.coarse_scale > 1 and w % s.coarse_scale == 0:
            field = _binned_pass(a, b, weight, w, ov, s)
            if field is not None:
                continue
        grid = make_grid(a.shape, w, max(1, round(w * (1 - ov))))
        u, v, valid, inside, ratio, corr = _one_pass(a, b, weight, grid, field, s, final=final, coef=coef,
                                                     cache=cache)
        if final:
            break
        fu, fv = replace_invalid(u, v, valid, np.ones(u.shape, bool))
        field = (grid.x, grid.y, fu, fv) if np.isfinite(fu).all() else None
    state = {"s": s, "coef": coef, "cache": cache, "corrections": [round(corr, 4)] if np.isfinite(corr) else [],
             "pending": True}
    out = (u, v, valid, inside, ratio, grid, passes, state)
    return _refine(a, b, weight, out, settings) if refine else out


def _refine(a, b, weight, out, settings: dict | None):
    """More passes of the final window while the last one corrected its deformation by more than ``refine_px``.

    Window deformation converges over passes; one pass is not enough where the field it started from was
    far off (large gradients after a coarse first pass, a predictor from before a change of motion). The
    correction is the 90th percentile of ``|(u, v) - predictor|`` over the valid vectors
    (``settings["corrections_px"]``). The first extra pass runs when it exceeds ``refine_px``; once the
    field was shown to be far off, the next ones follow the convergence down to half of it (near the
    noise of the correction) while it still falls (a correction that stopped falling is the images' noise).
    """
    u, v, valid, inside, ratio, grid, passes, state = out
    s, corrections = state["s"], list(state["corrections"])
    refined = 0
    while s.refine_px is not None and refined < s.refine_passes and corrections and (
            corrections[-1] > s.refine_px if refined == 0 else
            corrections[-1] > 0.5 * s.refine_px and corrections[-1] < _CONVERGING * corrections[-2]):
        fu, fv = replace_invalid(u, v, valid, np.ones(u.shape, bool))
        if not np.isfinite(fu).all():
            break
        u, v, valid, inside, ratio, corr = _one_pass(a, b, weight, grid, (grid.x, grid.y, fu, fv), s, final=True,
                                                     coef=state["coef"], cache=state["cache"])
        refined += 1
        passes = (*passes, grid.window)
        if not np.isfinite(corr):
            break
        corrections.append(round(corr, 4))
    if settings is not None and corrections:
        settings["corrections_px"] = corrections
    return u, v, valid, inside, ratio, grid, passes, {**state, "corrections": corrections, "pending": False}


def _bin(img: np.ndarray, k: int) -> np.ndarray:
    h, w = (img.shape[0] // k) * k, (img.shape[1] // k) * k
    return cv2.resize(img[:h, :w], (w // k, h // k), interpolation=cv2.INTER_AREA)


def _binned_pass(a, b, weight, w: int, ov: float, s: PivSettings):
    """A first pass of window ``w`` on the frames binned ``k`` x ``k`` (``coarse_scale``): the field in full-frame px.

    ``k``² fewer pixels to transform; the field only has to place the next pass's windows.
    None when the binned frames are too small or nothing could be filled in.
    """
    k = s.coarse_scale
    ak, bk = _bin(a, k), _bin(b, k)
    wk = w // k
    grid = make_grid(ak.shape, wk, max(1, round(wk * (1 - ov))))
    if grid.ny == 0 or grid.nx == 0 or wk < 8:
        return None
    weight_k = None if weight is None else _bin(weight, k)
    u, v, valid, _, _, _ = _one_pass(ak, bk, weight_k, grid, None, s, final=False)
    fu, fv = replace_invalid(u, v, valid, np.ones(u.shape, bool))
    if not np.isfinite(fu).all():
        return None
    to_full = lambda c: ((c + 0.5) * k - 0.5).astype(np.float32)  # noqa: E731 (pixel j of the binned frame covers k px)
    return to_full(grid.x), to_full(grid.y), fu * k, fv * k


def _seeded(a, b, weight, s: PivSettings, settings: dict):
    """The seeded passes (``predictor_windows``) on the frame, or None when the seed is unusable."""
    seed = _seed(a, b, weight, s, settings)
    if seed is None or not seed.u.size:
        return None
    su, sv = replace_invalid(seed.u, seed.v, seed.valid, np.ones(seed.u.shape, bool))
    if not np.isfinite(su).all():
        return None
    return _run_passes(a, b, weight, s.predictor_windows, (seed.x, seed.y, su, sv), s, settings)


_MIN_BORDER_VECTORS = 8


def _border_motion(u, v, valid, failed, step: int) -> tuple[float, float] | None:
    """Median displacement and displacement gradient (px/px) of the valid vectors bordering the failed regions.

    None when fewer than ``_MIN_BORDER_VECTORS`` valid vectors border them (no evidence of the motion).
    """
    ring = cv2.dilate(failed.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) & ~failed & valid
    if ring.sum() < _MIN_BORDER_VECTORS:
        return None
    fu, fv = np.where(valid, u, np.nan), np.where(valid, v, np.nan)
    grads = [g for f in (fu, fv) for g in np.gradient(f, float(step))] if min(u.shape) > 1 else []
    with np.errstate(invalid="ignore"):
        g = np.sqrt(sum(x * x for x in grads)) if grads else np.zeros(u.shape)
    g = g[ring]
    g = g[np.isfinite(g)]
    return float(np.median(np.hypot(u[ring], v[ring]))), float(np.median(g)) if g.size else 0.0


def _auto_seed(a, b, weight, out, s: PivSettings, settings: dict):
    """``seed="auto"``: seed with DIS only where the multipass failed for want of range, not of image.

    Failures count only in windows that the images allow to correlate (`piv_texture`: unseeded
    regions, background and edges do not count) and only in regions (an isolated failure is replaced
    by its neighbours' mean, which a seed cannot improve). Their share of the correlatable windows
    must exceed ``seed_trigger``, and the valid vectors bordering them must show the motion the
    first window cannot follow: a median displacement of at least ``seed_min_border_px`` (default an
    eighth of the first window, half its quarter-window range) or a gradient that shears that window
    by ``seed_min_border_shear_px`` (with too few valid vectors around them to tell, the seed runs).
    Failed regions bordered by motion well inside the multipass's
    range are decorrelation (reflections, a moving object, out-of-plane motion): the seed would only
    find the same displacements (``settings['seed_skipped']`` says why).
    """
    u, v, valid, inside, _, grid, passes, _ = out
    if 1 - valid[inside].mean() <= s.seed_trigger:
        return out
    considered = inside & correlatable_windows(a, b, grid, weight)
    failed = failed_regions(valid, considered)
    share = float(failed.sum() / max(considered.sum(), 1))
    settings.update(seed_correlatable=float(considered.sum() / inside.sum()), seed_failed_share=share)
    if share <= s.seed_trigger:
        settings["seed_skipped"] = "failures only where the images cannot correlate, or isolated"
        return out
    first = passes[0]
    border = _border_motion(u, v, valid, failed, grid.step)
    if border is not None:
        disp, grad = border
        settings.update(seed_border_px=disp, seed_border_shear_px=grad * first)
        min_px = s.seed_min_border_px if s.seed_min_border_px is not None else first / 8
        if disp < min_px and grad * first < s.seed_min_border_shear_px:
            settings["seed_skipped"] = "failed regions bordered by motion within the multipass's range"
            return out
    seeded = _seeded(a, b, weight, s, settings)
    if seeded is not None and seeded[2][seeded[3]].mean() >= valid[inside].mean():
        return seeded
    settings["seed_rejected"] = True
    return out


def piv(
    frame_a: np.ndarray,
    frame_b: np.ndarray,
    *,
    preset: str = "balanced",
    mask: np.ndarray | None = None,
    predictor: VectorField | None = None,
    engine: str | None = None,
    window_px: int | None = None,
    windows: tuple[int, ...] | None = None,
    overlap: float | None = None,
    predictor_windows: tuple[int, ...] | None = None,
    subpixel: str | None = None,
    interp: str | None = None,
    median_threshold: float | None = None,
    min_peak_ratio: float | None = None,
    min_correlation: float | None = None,
    replace: bool | None = None,
    **overrides: Any,
) -> VectorField:
    """Displacement field from ``frame_a`` to ``frame_b``.

    Parameters
    ----------
    frame_a, frame_b : numpy.ndarray
        2-D frames of equal shape, any integer or float dtype, any size.
        NaN/inf pixels are excluded from the correlation (their windows lose coverage).
    preset : str
        ``"fast"``, ``"balanced"`` or ``"accurate"`` (`piv_presets.PRESETS`, measured in ``docs/piv.md``).
    mask : numpy.ndarray, optional
        Bool, True where the gel is (region of interest). Windows with less than
        ``min_coverage`` of their pixels inside give NaN, ``valid=False`` (never replaced).
    predictor : VectorField, optional
        A field expected to be close to the answer (the previous pair's): the
        first pass deforms by it and only ``predictor_windows`` passes run.
    engine, window_px, windows, overlap, predictor_windows, subpixel, interp, median_threshold, \
min_peak_ratio, min_correlation, replace :
        Override the preset (see `piv_presets.PivSettings`); ``window_px`` scales every pass so the last
        is ``window_px``. ``None`` keeps the preset's value.
    **overrides
        Further `PivSettings` fields (``coarse_overlap``, ``seed``, ``seed_preset``, ``dis_preset``, ``deform``,
        ``overlap_correction``, ``median_eps_px``, ``min_coverage``, ``workers``); any other key
        raises `ConfigError` naming it and the valid options.

    Returns
    -------
    VectorField
        On the grid of the last pass (window centres). ``valid`` False marks rejected
        vectors (replaced by neighbours' means where possible, so finite) and masked
        ones (NaN). A frame smaller than the last window gives an empty (0 x 0) field
        with ``settings["empty_reason"]``.

    Raises
    ------
    InputError
        Frames that are not 2-D numeric arrays of the same shape, or a mask of another shape.
    ConfigError
        An unknown preset or option, or a value out of range.
    """
    s = resolve_settings(
        preset, window_px=window_px, engine=engine, windows=windows, overlap=overlap,
        predictor_windows=predictor_windows, subpixel=subpixel, interp=interp, median_threshold=median_threshold,
        min_peak_ratio=min_peak_ratio, min_correlation=min_correlation, replace=replace, **overrides,
    )
    a = _as_frame("frame_a", frame_a)
    b = _as_frame("frame_b", frame_b)
    if a.shape != b.shape:
        raise InputError(f"frame_b has shape {b.shape}, frame_a {a.shape}: give two frames of the same shape")
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != a.shape:
            raise InputError(f"mask has shape {mask.shape}: give a bool array of the frame shape {a.shape}")
    settings = {**s.as_dict(), "preset": preset, "predictor_used": False}
    integers = all(np.asarray(f).dtype.kind in "iub" for f in (frame_a, frame_b))
    a, b, weight = _prepare(a, b, mask, finite=integers)
    keep_working_memory()
    threads = threads_to_use(s.workers)
    s = dataclasses.replace(s, workers=threads)
    with kernel_threads(threads):
        return _engine(a, b, weight, predictor, s, settings)


def _engine(a, b, weight, predictor, s: PivSettings, settings: dict) -> VectorField:
    """`piv` on prepared frames (the threads already chosen)."""
    if s.engine != "piv":
        from .optical_flow import optical_flow

        return optical_flow(a, b, engine=s.engine, window_px=s.windows[-1], overlap=s.overlap, weight=weight,
                            min_coverage=s.min_coverage, min_correlation=s.min_correlation,
                            median_threshold=s.median_threshold, dis_preset=s.dis_preset, settings=settings)
    if predictor is None and s.seed == "dis":
        predictor = _seed(a, b, weight, s, settings)
    field = None
    passes = s.windows
    if predictor is not None and predictor.u.size:
        pu, pv = replace_invalid(predictor.u, predictor.v, np.isfinite(predictor.u) & np.isfinite(predictor.v),
                                 np.ones(predictor.u.shape, bool))
        if np.isfinite(pu).all():
            field = (predictor.x, predictor.y, pu, pv)
            passes = s.predictor_windows
            settings["predictor_used"] = True
    final_w = passes[-1]
    if make_grid(a.shape, final_w, max(1, round(final_w * (1 - s.overlap)))).ny == 0 or min(a.shape) < final_w:
        return _empty(settings, f"frame {a.shape} is smaller than the final window {final_w} px")
    # seed="auto" decides on the multipass as it is; refining a field the seed then replaces would be wasted
    defer = field is None and s.seed == "auto"
    out = _run_passes(a, b, weight, passes, field, s, settings, refine=not defer)
    if defer and out[3].any():
        out = _auto_seed(a, b, weight, out, s, settings)
    if field is not None:
        inside = out[3]
        if inside.any() and out[2][inside].mean() < s.predictor_min_valid:
            # the predictor was wrong (the motion changed): start again without it
            settings["predictor_rejected"] = True
            seed = _seed(a, b, weight, s, settings)
            if seed is not None:
                su, sv = replace_invalid(seed.u, seed.v, seed.valid, np.ones(seed.u.shape, bool))
            if seed is not None and np.isfinite(su).all():
                out = _run_passes(a, b, weight, s.predictor_windows, (seed.x, seed.y, su, sv), s, settings)
            else:
                out = _run_passes(a, b, weight, s.windows, None, s, settings)
    if out[7]["pending"]:
        out = _refine(a, b, weight, out, settings)
    u, v, valid, inside, ratio, grid, passes, _ = out
    settings["passes_run"] = list(passes)
    if s.replace:
        ru, rv = replace_invalid(u, v, valid, inside)
    else:
        ru, rv = np.where(valid, u, np.nan), np.where(valid, v, np.nan)
    ru = np.where(inside, ru, np.nan).astype(np.float32)
    rv = np.where(inside, rv, np.nan).astype(np.float32)
    settings.update(window_px=grid.window, step_px=grid.step)
    quality = np.where(inside, ratio, np.nan).astype(np.float32)
    return VectorField(x=grid.x, y=grid.y, u=ru, v=rv, valid=valid, quality=quality, settings=settings)
