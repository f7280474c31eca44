"""Pinned walls: which nodes are held, and when they let go.

A pinned node does not move. After every motor event and every integrator
step the physical force on each pinned node, F = -grad(U_s + U_b), is compared
with the depinning thresholds: the node is released when |F_x| > f_depin_h
(horizontal, along the wall normal) or |F_y| > f_depin_v (vertical, along the
wall). A force exactly at a threshold holds. Released nodes never re-pin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gelstream.errors import bad_value
from gelstream.sim import kernels


@dataclass(frozen=True)
class WallParams:
    """Depinning thresholds (paper table: h 148-296, v 74, per node) and which walls hold."""

    f_depin_h: float = 148.0
    f_depin_v: float = 74.0
    pinned: bool = True
    # the top and bottom rows keep their y (mirror planes of a gel that continues along the walls); never released
    mirror_rows: bool = False

    def __post_init__(self) -> None:
        for name in ("f_depin_h", "f_depin_v"):
            v = getattr(self, name)
            if not v >= 0:  # NaN fails too
                raise bad_value(name, v, "give a threshold force >= 0 (inf: never let go)")


def initial_pinned(site: np.ndarray, size: int, walls: WallParams) -> np.ndarray:
    """Boolean mask of pinned nodes: every node on lattice column 0 or size-1 (none if free)."""
    if not walls.pinned:
        return np.zeros(site.shape[0], dtype=bool)
    return (site[:, 0] == 0) | (site[:, 0] == size - 1)


def initial_y_fixed(site: np.ndarray, size: int, walls: WallParams) -> np.ndarray:
    """Nodes whose y is held: the top and bottom lattice rows when ``walls.mirror_rows`` (else none)."""
    if not walls.mirror_rows:
        return np.zeros(site.shape[0], dtype=bool)
    return (site[:, 1] == 0) | (site[:, 1] == size - 1)


def release(force: np.ndarray, pinned: np.ndarray, walls: WallParams, t: float, depin_time: np.ndarray) -> int:
    """Release, in place, the pinned nodes whose force exceeds a threshold; returns how many.

    Parameters
    ----------
    force : ndarray (n, 2)
        Physical force on every node.
    pinned : ndarray (n,) bool
        Updated in place.
    walls : WallParams
    t : float
        Time recorded in ``depin_time`` for each released node.
    depin_time : ndarray (n,) float
        NaN for nodes that never let go; updated in place.
    """
    return int(kernels.release_exceeding(force, pinned, walls.f_depin_h, walls.f_depin_v, float(t), depin_time))


def release_reference(force: np.ndarray, pinned: np.ndarray, walls: WallParams) -> np.ndarray:
    """Numpy reference of the release rule: the mask of nodes that would let go."""
    return pinned & ((np.abs(force[:, 0]) > walls.f_depin_h) | (np.abs(force[:, 1]) > walls.f_depin_v))


def detach_time(depin_time: np.ndarray, walls: list[np.ndarray], *, fraction: float = 0.5) -> float | None:
    """When the gel left a wall: the earliest time at which ``fraction`` of one wall's nodes had let go.

    Parameters
    ----------
    depin_time : ndarray (n_nodes,)
        Release time per node (NaN: still pinned or never pinned).
    walls : list of index arrays
        The nodes of each wall.

    Returns
    -------
    float or None
        None while no wall has reached the fraction.
    """
    best = None
    for w in walls:
        if w.size == 0:
            continue
        t = np.sort(depin_time[w][np.isfinite(depin_time[w])])
        k = int(np.ceil(fraction * w.size))
        if t.size >= k:
            tk = float(t[k - 1])
            best = tk if best is None else min(best, tk)
    return best
