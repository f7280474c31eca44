"""PIV presets: named settings chosen from the measurements of ``tools/bench_piv.py``.

See ``docs/piv.md`` for the measured cost and error of each preset.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

from gelstream.errors import ConfigError, bad_value

from .piv_subpixel import SUBPIXEL_METHODS

INTERPOLATIONS = ("bspline", "cubic", "cv2_cubic", "cv2_linear")
"""Image interpolations of the deformation (`piv_deform.deform`); here so that resolving a preset (the
aggregator's run.h5 attributes) imports neither OpenCV nor numba."""

ENGINES = ("piv", "dis", "farneback")


@dataclass(frozen=True)
class PivSettings:
    """Every setting of the PIV / optical-flow engines.

    Attributes
    ----------
    engine : str
        ``"piv"`` (FFT cross-correlation), ``"dis"`` or ``"farneback"`` (OpenCV dense optical flow).
    windows : tuple of int
        Window side of each pass, px (largest first); the last one sets the output grid.
    overlap : float
        Window overlap fraction in [0, 1) of the passes at the final window size:
        step = round(window * (1 - overlap)).
    coarse_overlap : float
        Overlap of the passes with larger windows (they only seed the deformation).
    coarse_scale : int
        The first pass (when it is not the last and runs without a predictor) correlates the
        frames binned ``coarse_scale`` x ``coarse_scale`` (its window divided likewise): that many
        squared fewer pixels to transform, for a field that only places the next pass's windows.
    predictor_windows : tuple of int
        Passes used when a predictor field (the previous pair's, or the seed) is given.
    refine_px : float or None
        After the last pass, one more pass of the final window runs when it corrected its deformation
        by more than this (90th percentile over valid vectors, px), and further ones (up to
        ``refine_passes`` in all) while the correction stays above half of it and still falls (below 0.7
        of the one before; on a sparse or noisy texture it levels off at the images' noise): the deformation converges
        over passes, and one pass does not reach the answer where the field it started from was far off
        (large gradients after a coarse first pass; a predictor from before a change of motion). On
        OpenPIV's real pairs a converged pass corrects by 0.06-0.07 px, a first pass by 0.10-0.17 px.
        None: never. Only deformed passes count (``settings["corrections_px"]`` lists them).
    refine_passes : int
        Most extra passes ``refine_px`` may add.
    predictor_min_valid : float
        If fewer than this fraction of the vectors seeded by a predictor are valid, the
        predictor is dropped and the full ``windows`` passes run (``settings["predictor_rejected"]``).
    seed : str or None
        ``"dis"``: without a predictor (or when it is rejected), seed the passes with
        OpenCV DIS optical flow (pyramidal, so it follows displacements and gradients far
        beyond a window) and run ``predictor_windows``; ``"auto"``: run ``windows`` and
        seed only if they leave more than ``seed_trigger`` invalid; None (override with ``"none"``):
        run ``windows``. ``windows``
        also run when the frame is too small for the seed (less than two final windows).
    seed_trigger : float
        ``seed="auto"``: the DIS seed runs only when the ``windows`` passes leave failed regions
        covering more than this fraction of the windows the images allow to correlate
        (`piv_texture.correlatable_windows`; isolated failures do not count).
    seed_min_border_px : float or None
        ``seed="auto"``: ... and only when the valid vectors bordering those regions move at least
        this much (median, px; None: an eighth of the first window) ...
    seed_min_border_shear_px : float
        ... or their displacement gradient shears the first window by at least this much (px).
    seed_preset : str
        DIS preset of the seed (``ultrafast``, ``fast``, ``medium``).
    dis_preset : str
        DIS preset of the ``"dis"`` engine.
    subpixel : str
        Peak fit, one of `SUBPIXEL_METHODS`.
    overlap_correction : bool
        Divide the correlation around the peak by the window overlap before the sub-pixel
        fit (removes the bias towards zero lag of uncompensated displacement).
    deform : bool
        True: passes after the first warp frame ``b`` by the current field (window
        deformation); False: they only shift ``b``'s windows by the rounded field
        (discrete window offset: no interpolation, cheaper, blind to gradients).
    predictor_deform : bool
        ``deform`` for the passes seeded by a predictor or the seed.
    interp : str
        Image interpolation of the deformation, one of `INTERPOLATIONS`.
    median_threshold : float
        Normalised median test threshold (0 disables the test).
    median_eps_px : float
        Noise level of the median test, px.
    min_peak_ratio : float
        Smallest accepted first/second peak ratio.
    min_correlation : float
        Smallest accepted correlation coefficient at the peak (catches wrapped displacements).
    min_coverage : float
        Smallest fraction of a window's pixels that must be inside the mask and finite.
    replace : bool
        Replace rejected vectors by their neighbours' mean (they stay ``valid=False``).
    workers : int
        Threads for scipy.fft and the numba kernels; one when the machine is busy (a 1-minute load
        average of at least 1.5 per core, `piv.threads_to_use`). The result does not depend on it.
    """

    engine: str = "piv"
    windows: tuple[int, ...] = (64, 32, 32)
    overlap: float = 0.5
    coarse_overlap: float = 0.0
    coarse_scale: int = 1
    predictor_windows: tuple[int, ...] = (32,)
    refine_px: float | None = None
    refine_passes: int = 0
    predictor_min_valid: float = 0.5
    seed: str | None = None
    seed_trigger: float = 0.02
    seed_min_border_px: float | None = None
    seed_min_border_shear_px: float = 3.5
    seed_preset: str = "fast"
    dis_preset: str = "medium"
    subpixel: str = "gauss3"
    overlap_correction: bool = True
    deform: bool = True
    predictor_deform: bool = True
    interp: str = "bspline"
    median_threshold: float = 2.0
    median_eps_px: float = 0.1
    min_peak_ratio: float = 1.1
    min_correlation: float = 0.4
    min_coverage: float = 0.5
    replace: bool = True
    workers: int = 2

    def as_dict(self) -> dict[str, Any]:
        """Plain ``dict`` (tuples as lists) for the VectorField settings and HDF5 attributes."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}  # every field is a scalar, str or tuple of int
        d["windows"] = list(self.windows)
        d["predictor_windows"] = list(self.predictor_windows)
        return d


PRESETS: dict[str, PivSettings] = {
    "fast": PivSettings(windows=(64, 32), overlap=0.0, predictor_windows=(32,), deform=False, coarse_scale=2),
    "balanced": PivSettings(
        windows=(64, 32), overlap=0.5, predictor_windows=(32,), seed="auto", seed_preset="ultrafast",
        refine_px=0.2, refine_passes=3,
    ),
    "accurate": PivSettings(
        windows=(64, 32, 32, 32), overlap=0.5, predictor_windows=(32, 32, 32), seed="dis", seed_preset="fast"
    ),
}

SETTING_NAMES = tuple(f.name for f in fields(PivSettings))


def _windows(name: str, value: Any) -> tuple[int, ...]:
    try:
        t = tuple(int(w) for w in value)
    except TypeError as exc:
        raise bad_value(name, value, "give a sequence of window sides in px, e.g. (64, 32)") from exc
    if not t or any(w < 4 for w in t):
        raise bad_value(name, value, "give at least one window, each >= 4 px")
    return t


def resolve_settings(preset: str, window_px: int | None = None, **changes: Any) -> PivSettings:
    """Settings of ``preset`` with ``changes`` applied and checked.

    Parameters
    ----------
    preset : str
        One of ``PRESETS``.
    window_px : int, optional
        Final window side, px: every pass of the preset is scaled by ``window_px / last window``.
    **changes
        Any `PivSettings` field; ``None`` values are ignored.

    Returns
    -------
    PivSettings

    Raises
    ------
    ConfigError
        Unknown preset or key, or a value out of range (the message names it and the fix).
    """
    if preset not in PRESETS:
        raise bad_value("preset", preset, f"use one of {tuple(PRESETS)}")
    unknown = sorted(set(changes) - set(SETTING_NAMES))
    if unknown:
        raise ConfigError(
            f"unknown PIV option {unknown[0]!r}: valid options are {', '.join(('window_px', *SETTING_NAMES))}"
        )
    s = replace(PRESETS[preset], **{k: v for k, v in changes.items() if v is not None})
    s = replace(
        s, windows=_windows("windows", s.windows), predictor_windows=_windows("predictor_windows", s.predictor_windows)
    )
    if window_px is not None:
        if int(window_px) < 4:
            raise bad_value("window_px", window_px, "use a window of at least 4 px")
        last = s.windows[-1]
        s = replace(
            s,
            windows=tuple(max(4, round(w * int(window_px) / last)) for w in s.windows),
            predictor_windows=tuple(max(4, round(w * int(window_px) / last)) for w in s.predictor_windows),
        )
    if s.engine not in ENGINES:
        raise bad_value("engine", s.engine, f"use one of {ENGINES}")
    if s.subpixel not in SUBPIXEL_METHODS:
        raise bad_value("subpixel", s.subpixel, f"use one of {SUBPIXEL_METHODS}")
    if s.interp not in INTERPOLATIONS:
        raise bad_value("interp", s.interp, f"use one of {INTERPOLATIONS}")
    if not 0.0 <= s.overlap < 1.0:
        raise bad_value("overlap", s.overlap, "use a fraction in [0, 1)")
    if not 0.0 <= s.coarse_overlap < 1.0:
        raise bad_value("coarse_overlap", s.coarse_overlap, "use a fraction in [0, 1)")
    if not 0.0 <= s.min_coverage <= 1.0:
        raise bad_value("min_coverage", s.min_coverage, "use a fraction in [0, 1]")
    if s.seed == "none":
        s = replace(s, seed=None)
    if s.seed not in (None, "dis", "auto"):
        raise bad_value("seed", s.seed, "use 'dis', 'auto' or 'none'")
    for key in ("dis_preset", "seed_preset"):
        if getattr(s, key) not in ("ultrafast", "fast", "medium"):
            raise bad_value(key, getattr(s, key), "use 'ultrafast', 'fast' or 'medium'")
    if s.coarse_scale < 1:
        raise bad_value("coarse_scale", s.coarse_scale, "use a binning factor of at least 1")
    if s.refine_px is not None and not s.refine_px > 0:
        raise bad_value("refine_px", s.refine_px, "use a correction in px > 0, or None to never refine")
    if s.refine_passes < 0:
        raise bad_value("refine_passes", s.refine_passes, "use a count >= 0")
    if s.workers < 1:
        raise bad_value("workers", s.workers, "use at least 1 thread")
    return s
