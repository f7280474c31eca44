"""Ground truth of simulated sources brought onto the PIV grid for ``/truth`` in run.h5."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.ndimage import map_coordinates

_TRUTH_KEYS = {"u_px", "v_px", "truth_x_px", "truth_y_px", "mean_areal_hencky", "detached", "detach_frame",
               "hencky_window_cum", "hencky_stencil_cum", "window_x_px", "window_y_px"}


def extra_truth_scalars(truth: dict[str, Any]) -> dict[str, float]:
    """Scalar numbers in a frame's truth beyond the known keys (e.g. a simulator's wall forces)."""
    out = {}
    for key, value in truth.items():
        if key in _TRUTH_KEYS or isinstance(value, str):
            continue
        if isinstance(value, bool | int | float) or (isinstance(value, np.generic) and value.ndim == 0):
            out[key] = float(value)
    return out


def truth_on_grid(
    truth: dict[str, Any],
    key: str,
    x: np.ndarray,
    y: np.ndarray,
    *,
    coords: tuple[str, str] = ("truth_x_px", "truth_y_px"),
) -> np.ndarray:
    """Sample a truth field (``u_px``/``v_px``) at PIV grid centres, bilinear, float32.

    The field is on the frame's pixel grid (pixel centres at integer px), or on
    the grid named by ``coords`` (default ``truth_x_px``/``truth_y_px``) when the truth gives it
    (where it is the PIV grid itself, the values come back unchanged).
    """
    field = np.asarray(truth[key], dtype=np.float64)
    yy, xx = np.meshgrid(np.asarray(y, np.float64), np.asarray(x, np.float64), indexing="ij")
    if coords[0] in truth and coords[1] in truth:
        tx, ty = np.asarray(truth[coords[0]], np.float64), np.asarray(truth[coords[1]], np.float64)
        same = tx.size == np.size(x) and ty.size == np.size(y)
        if same and np.allclose(tx, x, atol=1e-3) and np.allclose(ty, y, atol=1e-3) and field.shape == yy.shape:
            return field.astype(np.float32)  # already on the PIV grid (NaN kept where it is, not smeared)
        xx = np.interp(xx, tx, np.arange(tx.size))
        yy = np.interp(yy, ty, np.arange(ty.size))
    return map_coordinates(field, [yy, xx], order=1, mode="nearest").astype(np.float32)


def compact_truth(truth: dict[str, Any], x: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """The truth with its full-frame displacement fields replaced by their samples at the PIV grid.

    ``u_px``/``v_px`` on the frame's pixel grid (2 x 4 bytes per pixel, four times a uint16 frame) become
    ``(ny, nx)`` float32 samples at the grid centres ``x``/``y`` (`truth_on_grid`), with ``truth_x_px`` /
    ``truth_y_px`` naming that grid, so `truth_on_grid` on the PIV grid gives back exactly what it gives
    for the full fields (what ``/truth/u``, ``/truth/v`` in run.h5 store). The aggregator holds every frame
    until its pair's field arrives: compacted, a held simulated frame costs its image, not five times it.
    Truth already on its own grid (``truth_x_px`` given) or without full-frame fields comes back as given.

    Parameters
    ----------
    truth : dict
        A frame's truth (`gelstream.contract.frame.Frame.truth`).
    x, y : ndarray
        The PIV grid's window centres, px.

    Returns
    -------
    dict
        A new dict when anything was compacted, else ``truth`` itself.
    """
    if "truth_x_px" in truth or "truth_y_px" in truth:
        return truth
    keys = [k for k in ("u_px", "v_px") if k in truth and np.ndim(truth[k]) == 2]
    if not keys:
        return truth
    out = dict(truth)
    for key in keys:
        out[key] = truth_on_grid(truth, key, x, y)
    out["truth_x_px"] = np.asarray(x, np.float64).copy()
    out["truth_y_px"] = np.asarray(y, np.float64).copy()
    return out
