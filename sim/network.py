"""The diluted triangular lattice: filaments, crosslinkers, phantom nodes, pruning.

Lattice sites sit on rows with alternate rows offset by half a spacing, so the
lattice is a rectangle: site ``(i, j)`` (column ``i``, row ``j``) is at
``x = i + (j % 2) / 2``, ``y = j * sqrt(3) / 2`` in units of the spacing
``l0 = 1``. Each of the three bonds a site owns (along 0, 60 and 120 degrees)
is present with probability ``p_occ``. A filament is a maximal collinear run of
present bonds. Where two filaments pass through a site a permanent crosslinker
joins them (one shared node); where three pass, two chosen at random share a
node and the third gets its own copy of the site (a phantom filament, it
passes through without constraint).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from gelstream.errors import bad_value

SQRT3_2 = np.sqrt(3.0) / 2.0


@dataclass(frozen=True)
class Network:
    """Topology and rest geometry of one lattice network.

    Attributes
    ----------
    positions : ndarray, (n_nodes, 2) float64
        Initial node positions (x, y) in lattice units.
    edges : ndarray, (n_edges, 2) int64
        Node indices of each spring.
    hinges : ndarray, (n_hinges, 3) int64
        Consecutive node triplets (i, j, k) on one filament; the bending angle sits at j.
    edge_filament : ndarray, (n_edges,) int64
        Filament of each edge.
    site : ndarray, (n_nodes, 2) int64
        Lattice site (column, row) of each node; phantom copies share their site.
    is_phantom : ndarray, (n_nodes,) bool
        True for the node copy of a phantom third filament.
    n_crosslinkers : int
        Number of sites where two filaments are joined.
    size : int
        Lattice side (columns = rows = size).
    """

    positions: np.ndarray
    edges: np.ndarray
    hinges: np.ndarray
    edge_filament: np.ndarray
    site: np.ndarray
    is_phantom: np.ndarray
    n_crosslinkers: int
    size: int

    @property
    def n_nodes(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    def wall_nodes(self) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the nodes on the left (column 0) and right (column size-1) walls."""
        left = np.flatnonzero(self.site[:, 0] == 0)
        right = np.flatnonzero(self.site[:, 0] == self.size - 1)
        return left, right


def _step(i: int, j: int, direction: int) -> tuple[int, int]:
    """Neighbouring site of (i, j) along 0, 60 or 120 degrees (rows offset by parity)."""
    if direction == 0:
        return i + 1, j
    odd = j % 2
    if direction == 1:
        return i + odd, j + 1
    return i + odd - 1, j + 1


def _back(i: int, j: int, direction: int) -> tuple[int, int]:
    """The site whose step along `direction` lands on (i, j)."""
    if direction == 0:
        return i - 1, j
    odd = (j - 1) % 2
    if direction == 1:
        return i - odd, j - 1
    return i - odd + 1, j - 1


def build_network(size: int, *, p_occ: float = 0.8, seed: int | None = 0, prune: bool = True) -> Network:
    """Build a diluted triangular lattice network.

    Parameters
    ----------
    size : int
        Sites per side (>= 3).
    p_occ : float
        Probability that each lattice bond is present (paper: 0.8).
    seed : int or None
        Seed of `numpy.random.default_rng` for bonds and phantom choices.
    prune : bool
        Keep only the largest connected cluster (isolated pieces make the
        Hessian singular and carry no load).

    Returns
    -------
    Network
    """
    if int(size) != size or size < 3:
        raise bad_value("size", size, "give an integer >= 3 sites per side")
    if not 0.0 < p_occ <= 1.0:
        raise bad_value("p_occ", p_occ, "give a probability in (0, 1]")
    size = int(size)
    rng = np.random.default_rng(seed)
    present = rng.random((3, size, size)) < p_occ  # [direction, i, j]: bond from (i, j)
    for i in range(size):
        for j in range(size):
            for d in range(3):
                ni, nj = _step(i, j, d)
                if not (0 <= ni < size and 0 <= nj < size):
                    present[d, i, j] = False

    # Filaments: maximal collinear runs of present bonds, as lists of sites.
    filaments: list[list[tuple[int, int]]] = []
    for d in range(3):
        for i in range(size):
            for j in range(size):
                if not present[d, i, j]:
                    continue
                pi, pj = _back(i, j, d)
                is_start = not (0 <= pi < size and 0 <= pj < size and present[d, pi, pj])
                if not is_start:
                    continue
                run = [(i, j)]
                ci, cj = i, j
                while present[d, ci, cj]:
                    ci, cj = _step(ci, cj, d)
                    run.append((ci, cj))
                filaments.append(run)

    # Which filaments pass through each site.
    through: dict[tuple[int, int], list[int]] = {}
    for f, run in enumerate(filaments):
        for s in run:
            through.setdefault(s, []).append(f)

    node_of: dict[tuple[tuple[int, int], int], int] = {}  # (site, filament) -> node
    sites: list[tuple[int, int]] = []
    phantom: list[bool] = []
    n_xl = 0
    for s in sorted(through):
        fs = through[s]
        if len(fs) == 3:
            pair = list(rng.choice(3, size=2, replace=False))
            third = next(k for k in range(3) if k not in pair)
            shared = len(sites)
            sites.append(s)
            phantom.append(False)
            node_of[(s, fs[pair[0]])] = shared
            node_of[(s, fs[pair[1]])] = shared
            node_of[(s, fs[third])] = len(sites)
            sites.append(s)
            phantom.append(True)
            n_xl += 1
        else:
            n = len(sites)
            sites.append(s)
            phantom.append(False)
            for f in fs:
                node_of[(s, f)] = n
            n_xl += len(fs) == 2

    edges, edge_fil, hinges = [], [], []
    for f, run in enumerate(filaments):
        nodes = [node_of[(s, f)] for s in run]
        for a, b in itertools.pairwise(nodes):
            edges.append((a, b))
            edge_fil.append(f)
        for a, b, c in zip(nodes[:-2], nodes[1:-1], nodes[2:], strict=True):
            hinges.append((a, b, c))

    site_arr = np.array(sites, dtype=np.int64).reshape(-1, 2)
    pos = np.column_stack([site_arr[:, 0] + 0.5 * (site_arr[:, 1] % 2), site_arr[:, 1] * SQRT3_2]).astype(np.float64)
    net = Network(
        positions=pos,
        edges=np.array(edges, dtype=np.int64).reshape(-1, 2),
        hinges=np.array(hinges, dtype=np.int64).reshape(-1, 3),
        edge_filament=np.array(edge_fil, dtype=np.int64),
        site=site_arr,
        is_phantom=np.array(phantom, dtype=bool),
        n_crosslinkers=n_xl,
        size=size,
    )
    return largest_cluster(net) if prune else net


def largest_cluster(net: Network) -> Network:
    """The sub-network of the largest edge-connected cluster, nodes renumbered.

    A crosslinker that lost a partner filament stays a shared node; the
    crosslinker count is recomputed from the surviving filaments.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = net.n_nodes
    if net.n_edges == 0:
        raise bad_value("p_occ", "too low", "raise p_occ or size: the lattice has no bonds")
    g = coo_matrix((np.ones(net.n_edges), (net.edges[:, 0], net.edges[:, 1])), shape=(n, n))
    _, labels = connected_components(g, directed=False)
    degree = np.bincount(net.edges.ravel(), minlength=n)
    labels = np.where(degree > 0, labels, -1)
    counts = np.bincount(labels[labels >= 0])
    keep = labels == int(np.argmax(counts))
    new_index = np.full(n, -1, dtype=np.int64)
    new_index[keep] = np.arange(int(keep.sum()))
    ekeep = keep[net.edges[:, 0]]
    hkeep = keep[net.hinges[:, 0]] if net.hinges.size else np.zeros(0, dtype=bool)
    edges = new_index[net.edges[ekeep]]
    fil = net.edge_filament[ekeep]
    # crosslinkers: nodes on edges of >= 2 distinct filaments
    fil_per_node = {}
    for (a, b), f in zip(edges, fil, strict=True):
        fil_per_node.setdefault(int(a), set()).add(int(f))
        fil_per_node.setdefault(int(b), set()).add(int(f))
    n_xl = sum(len(v) >= 2 for v in fil_per_node.values())
    return Network(
        positions=net.positions[keep].copy(),
        edges=edges,
        hinges=new_index[net.hinges[hkeep]] if net.hinges.size else net.hinges,
        edge_filament=fil,
        site=net.site[keep].copy(),
        is_phantom=net.is_phantom[keep].copy(),
        n_crosslinkers=int(n_xl),
        size=net.size,
    )
