"""The simulated system: network topology, mutable rest lengths, pinned set, fast evaluation.

`System` is what integrators see: ``rhs(x)`` (the paper's velocity, zero on
pinned nodes), ``hessian(x)`` (of V, on a fixed CSR pattern), ``energies(x)``,
and ``release_walls(x, t)``, which every integrator calls after every step.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from gelstream.sim import kernels, walls
from gelstream.sim.mechanics import MechanicsParams
from gelstream.sim.network import Network
from gelstream.sim.walls import WallParams


def hessian_pattern(n_nodes: int, edges: np.ndarray, hinges: np.ndarray):
    """The fixed CSR pattern of the Hessian and the slot map of `kernels.hessian_values`.

    Returns
    -------
    indptr, indices : ndarray
        CSR structure of the (2 n_nodes)^2 matrix, rows sorted.
    slot : ndarray
        For each element entry in kernel order, its position in the CSR data.
    """
    r2 = np.arange(2)
    # edges: blocks aa, ab, ba, bb
    ea, eb = edges[:, 0], edges[:, 1]
    pairs_e = np.stack([np.stack([ea, ea], 1), np.stack([ea, eb], 1), np.stack([eb, ea], 1), np.stack([eb, eb], 1)], 1)
    hn = hinges.reshape(-1, 3)
    pairs_h = np.stack([np.stack([hn[:, P], hn[:, Q]], 1) for P in range(3) for Q in range(3)], 1)
    rows, cols = [], []
    for pairs in (pairs_e.reshape(-1, 2), pairs_h.reshape(-1, 2)):
        # for each block: rows 2p + r, cols 2q + c, r, c in (0, 1) row-major
        rr = 2 * pairs[:, 0, None, None] + r2[None, :, None]
        cc = 2 * pairs[:, 1, None, None] + r2[None, None, :]
        rr, cc = np.broadcast_arrays(rr, cc)
        rows.append(rr.reshape(-1))
        cols.append(cc.reshape(-1))
    rows = np.concatenate(rows).astype(np.int64)
    cols = np.concatenate(cols).astype(np.int64)
    ndof = 2 * n_nodes
    keys = rows * ndof + cols
    # every node gets its diagonal block so pinned rows can be set to identity
    diag = np.arange(ndof, dtype=np.int64)
    uniq, inv = np.unique(np.concatenate([keys, diag * ndof + diag]), return_inverse=True)
    slot = inv[: keys.size].astype(np.int64)
    urow = uniq // ndof
    indices = (uniq % ndof).astype(np.int32)
    indptr = np.zeros(ndof + 1, dtype=np.int32)
    np.cumsum(np.bincount(urow, minlength=ndof), out=indptr[1:])
    return indptr, indices, slot


@dataclass
class System:
    """A network with its state: rest lengths, pinned nodes, depinning times.

    Attributes
    ----------
    net : Network
    mech : MechanicsParams
    walls : WallParams
    rest : ndarray (n_edges,)
        Current rest lengths (motors shorten them).
    pinned : ndarray (n_nodes,) bool
        Nodes currently held by a wall.
    depin_time : ndarray (n_nodes,)
        Time each wall node let go (NaN: never, or never pinned).
    n_released_total : int
        Releases so far; integrators compare it to know when to refactorise.
    """

    net: Network
    mech: MechanicsParams = field(default_factory=MechanicsParams)
    walls: WallParams = field(default_factory=WallParams)
    rest: np.ndarray = None  # type: ignore[assignment]
    pinned: np.ndarray = None  # type: ignore[assignment]
    depin_time: np.ndarray = None  # type: ignore[assignment]
    n_released_total: int = 0

    def __post_init__(self) -> None:
        self.edges = np.ascontiguousarray(self.net.edges, dtype=np.int64)
        self.hinges = np.ascontiguousarray(self.net.hinges.reshape(-1, 3), dtype=np.int64)
        if self.rest is None:
            self.rest = np.ones(self.net.n_edges)
        if self.pinned is None:
            self.pinned = walls.initial_pinned(self.net.site, self.net.size, self.walls)
        if self.depin_time is None:
            self.depin_time = np.full(self.net.n_nodes, np.nan)
        self.was_pinned = self.pinned.copy()
        self.y_fixed = walls.initial_y_fixed(self.net.site, self.net.size, self.walls)
        # the force on a wall node needs only the elements touching wall nodes
        wall = self.was_pinned
        self._wall_e = np.flatnonzero(wall[self.edges].any(1)) if self.edges.size else np.zeros(0, np.int64)
        self._wall_edges = np.ascontiguousarray(self.edges[self._wall_e])
        hw = wall[self.hinges].any(1) if self.hinges.size else np.zeros(0, bool)
        self._wall_hinges = np.ascontiguousarray(self.hinges[hw])
        self._indptr, self._indices, self._slot = hessian_pattern(self.net.n_nodes, self.edges, self.hinges)
        self._data = np.zeros(self._indices.size)
        self._v = np.empty((self.net.n_nodes, 2))
        self._f = np.empty((self.net.n_nodes, 2))
        m = self.mech
        self._k = (m.k_stretch, m.alpha, m.k_bend, m.gamma_par, m.gamma_perp)

    @property
    def n_nodes(self) -> int:
        return self.net.n_nodes

    def copy(self) -> System:
        """An independent copy of the mutable state (rest lengths, pinned set, depin times)."""
        return System(
            self.net,
            self.mech,
            self.walls,
            self.rest.copy(),
            self.pinned.copy(),
            self.depin_time.copy(),
            self.n_released_total,
        )

    def rhs(self, x: np.ndarray) -> np.ndarray:
        """dx/dt = F_s/gamma_par + F_b/gamma_perp, zero on pinned nodes (a new array)."""
        ks, al, kb, gp, gq = self._k
        kernels.velocity_and_force(x, self.edges, self.rest, self.hinges, ks, al, kb, gp, gq, self._v, self._f)
        v = self._v.copy()
        v[self.pinned] = 0.0
        v[self.y_fixed, 1] = 0.0
        return v

    def force(self, x: np.ndarray) -> np.ndarray:
        """Physical force -grad(U_s + U_b) on every node (a new array)."""
        ks, al, kb, gp, gq = self._k
        kernels.velocity_and_force(x, self.edges, self.rest, self.hinges, ks, al, kb, gp, gq, self._v, self._f)
        return self._f.copy()

    def energies(self, x: np.ndarray) -> tuple[float, float]:
        """(U_stretch, U_bend)."""
        m = self.mech
        us, ub = kernels.energies(x, self.edges, self.rest, self.hinges, m.k_stretch, m.alpha, m.k_bend)
        return float(us), float(ub)

    def potential(self, x: np.ndarray) -> float:
        """V = U_s / gamma_par + U_b / gamma_perp."""
        us, ub = self.energies(x)
        return us / self.mech.gamma_par + ub / self.mech.gamma_perp

    def hessian(self, x: np.ndarray) -> sp.csr_matrix:
        """Hessian of V on the fixed pattern (all dofs, pinned ones included)."""
        ks, al, kb, gp, gq = self._k
        kernels.hessian_values(x, self.edges, self.rest, self.hinges, ks, al, kb, gp, gq, self._slot, self._data)
        n = 2 * self.n_nodes
        return sp.csr_matrix((self._data.copy(), self._indices, self._indptr), shape=(n, n))

    def free_dofs(self) -> np.ndarray:
        """Indices of the dofs of nodes not pinned."""
        free = np.flatnonzero(~self.pinned)
        dofs = np.stack([2 * free, 2 * free + 1], 1).reshape(-1)
        if self.y_fixed.any():
            dofs = dofs[~np.repeat(self.y_fixed[free], 2) | (dofs % 2 == 0)]
        return dofs

    def hold(self, guess: np.ndarray, x: np.ndarray) -> np.ndarray:
        """``guess`` with the held coordinates (pinned nodes, held y) taken from ``x``, in place."""
        guess[self.pinned] = x[self.pinned]
        guess[self.y_fixed, 1] = x[self.y_fixed, 1]
        return guess

    def release_walls(self, x: np.ndarray, t: float) -> int:
        """Release pinned nodes whose force exceeds a threshold at time t; returns how many.

        Only the edges and hinges touching wall nodes are evaluated: the force
        on a wall node is exact, the others are not needed.
        """
        if not self.pinned.any():
            return 0
        ks, al, kb, gp, gq = self._k
        rest = np.ascontiguousarray(self.rest[self._wall_e])
        kernels.velocity_and_force(x, self._wall_edges, rest, self._wall_hinges, ks, al, kb, gp, gq, self._v, self._f)
        n = walls.release(self._f, self.pinned, self.walls, t, self.depin_time)
        self.n_released_total += n
        return n
