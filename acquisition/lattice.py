"""The simulated camera: the lattice active-gel simulation rendered to frames, with ground truth.

The integrator runs in its own thread (its numba kernels release the GIL)
and hands snapshots through a bounded queue; rendering and truth happen in
the consumer's thread, so rendering does not slow the integrator and a slow
consumer applies backpressure (nothing is dropped).

Each `Frame.truth` holds:

- ``u_px``, ``v_px`` (float32, ny x nx): the true displacement from the
  previous frame (px, +u along columns, +v along rows) on the coarse grid
  ``truth_x_px`` x ``truth_y_px`` (every 16 px; node displacements
  interpolated linearly at the previous frame's positions; NaN outside the
  gel); zeros on the first frame.
- ``mean_areal_hencky``: the true per-step area-weighted mean of 0.5 ln J.
- ``detached``: whether at least half of the nodes of either wall have let go
  (the gel edge has left a wall; False for free scenes); ``released_fraction``:
  the fraction of all wall nodes that have let go.
- ``energy``: E_sim = U_stretch + U_bend; ``n_pinned``: wall nodes still held.
- ``hencky_window_cum`` (float32, on ``window_x_px`` x ``window_y_px``, the
  PIV grid of the scene's preset in the first frame): 0.5 ln det of the
  deformation gradient averaged over each PIV window, first frame to this one
  (`sim.truth.window_hencky`): the window-scale truth of the Lagrangian
  ``hencky_areal_cum``; ``hencky_window_cum_mean``: its mean over the finite
  windows. ``hencky_stencil_cum``: the same over the square the strain fit
  of a node sees (window + (k - 1) step, k = ``metrics.strain_fit_k``).
- ``outline_hencky_cum``: 0.5 ln(A / A_0) of the area inside the gel's
  outline (untorn material, holes filled; `sim.truth.ReferenceMap.outline_area`):
  the truth of the boundary strain. ``area_hencky_cum``: the same of the
  network's material area (`sim.truth.ReferenceMap.material_area`), which also
  counts the torn strands to wall nodes that never let go.

- ``wall_gap_px``: how far the gel's edge is off its walls (the larger over
  the walls of the median |x - x_pinned| of the wall's nodes, px;
  `sim.truth.wall_gap_px`; 0 for free scenes); ``wall_gap_outline_px``: the
  same seen on the outline's rows (`sim.truth.outline_wall_gaps_px`, the
  growth since the first frame of the median row's distance from a wall, the
  larger wall; what a segmentation's median row measures).

``truth_meta`` holds ``depin_time_s`` (the time each wall node that let go
did so, s, sorted; grows during the run), ``detach_time_s`` (when half of
either wall had let go, None until then; see `sim.walls.detach_time`),
``detach_frame_edge`` (the first frame whose ``wall_gap_px`` reached
`sim.truth.EDGE_DETACH_PX`: the gel has visibly left a wall; None until then),
``detach_frame_outline`` (the same with ``wall_gap_outline_px``), ``time_unit_s``, ``px_per_unit``
and ``wall_columns_px`` (initial left/right wall x in px; None if free).
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from gelstream.contract.frame import Frame
from gelstream.contract.scene import LatticeSourceConfig, Scene
from gelstream.errors import ConfigError
from gelstream.sim.integrators import make_integrator
from gelstream.sim.render import CameraParams, Renderer, mean_areal_hencky, true_displacement
from gelstream.sim.scenes import TIME_UNIT_S, get_scene
from gelstream.sim.simulate import simulate
from gelstream.sim.truth import EDGE_DETACH_PX, ReferenceMap, outline_wall_gaps_px, wall_gap_px, window_hencky
from gelstream.sim.walls import detach_time

_DONE = object()


def piv_grid(scene: Scene, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Window centres (x, y; full-frame px), side and step of the last PIV pass of the scene on ``shape``."""
    from gelstream.analysis.piv_correlation import make_grid
    from gelstream.analysis.piv_presets import resolve_settings

    st = resolve_settings(scene.piv.preset, scene.piv.window_px)
    w = int(st.windows[-1])
    roi = scene.roi
    r0, c0 = (0, 0) if roi is None else (roi.y0_px, roi.x0_px)
    r1 = shape[0] if roi is None or roi.y1_px is None else roi.y1_px
    c1 = shape[1] if roi is None or roi.x1_px is None else roi.x1_px
    step = max(1, round(w * (1 - st.overlap)))
    g = make_grid((r1 - r0, c1 - c0), w, step)
    return np.asarray(g.x, np.float64) + c0, np.asarray(g.y, np.float64) + r0, w, step


class LatticeSource:
    """`FrameSource` for ``scene.source.kind == "lattice"``.

    Parameters
    ----------
    scene : Scene
        Its ``source`` must be a `LatticeSourceConfig`.
    truth_step_px : int
        Spacing of the truth displacement grid.
    """

    def __init__(self, scene: Scene, *, truth_step_px: int = 16) -> None:
        cfg = scene.source
        if not isinstance(cfg, LatticeSourceConfig):
            raise ConfigError(f"source.kind={getattr(cfg, 'kind', None)!r}: LatticeSource needs kind='lattice'")
        self.config = cfg
        self.sim_scene = get_scene(
            cfg.scene, size=cfg.size, duration=cfg.duration_s / TIME_UNIT_S, seed=cfg.seed, integrator=cfg.integrator
        )
        self.shape = (cfg.render_px, cfg.render_px)
        self.dtype = np.dtype(np.uint16)
        self.interval_s = float(cfg.frames_every_s)
        n_int = int(np.floor(cfg.duration_s / cfg.frames_every_s + 1e-9))
        # a snapshot every interval, and one at the end when the duration is not a multiple
        self.n_frames = n_int + 1 + int(cfg.duration_s - n_int * cfg.frames_every_s > 1e-9 * cfg.duration_s)
        self._system, self._x0, self._sched = self.sim_scene.build()
        self.renderer = Renderer(
            self._system.net, shape=self.shape, camera=CameraParams(dye_per_px2=cfg.dye_per_px2), seed=cfg.seed + 1
        )
        self._nodes = np.flatnonzero(~self._system.net.is_phantom)
        self.truth_step_px = int(truth_step_px)
        left, right = self._system.net.wall_nodes()
        self._walls = [w[self._system.pinned[w]] for w in (left, right)] if self._system.pinned.any() else []
        self._x0_px = self.renderer.to_px(self._x0)
        walls = None
        if self._system.pinned.any():
            walls = [float(self._x0_px[left, 0].mean()), float(self._x0_px[right, 0].mean())]
        self.truth_meta: dict[str, Any] = {
            "depin_time_s": [],
            "detach_time_s": None,
            "detach_frame_edge": None,
            "detach_frame_outline": None,
            "time_unit_s": TIME_UNIT_S,
            "px_per_unit": self.renderer.scale,
            "wall_columns_px": walls,
            "scene": self.sim_scene.name,
        }
        self.window_x_px, self.window_y_px, self.window_px, step = piv_grid(scene, self.shape)
        # the strain at a node is a plane fit over k x k nodes: it sees window + (k - 1) step px
        self.stencil_px = self.window_px + (scene.metrics.strain_fit_k - 1) * step
        self._outline0: float | None = None
        self._row_gaps0: tuple[float, float] = (0.0, 0.0)
        self._rmap = ReferenceMap(self.renderer.to_px(self._x0[self._nodes]), max_edge_px=1.5 * self.renderer.scale)
        if cfg.dye_per_px2 > 0:  # the dye fills the truth's own material triangles: it moves with its map
            self.renderer.fill_dye(self._nodes[self._rmap.tri.simplices[self._rmap.material]], self._x0)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def _produce(self, q: queue.Queue) -> None:
        s = self._system
        try:
            integ = make_integrator(
                self.sim_scene.integrator, s, dt=self.sim_scene.dt, **self.sim_scene.integrator_options()
            )
            for snap in simulate(
                s,
                self._x0,
                self._sched,
                t_end=self.sim_scene.duration,
                record_every=self.interval_s / TIME_UNIT_S,
                integrator=integ,
                motors=self.sim_scene.motors,
            ):
                item = (snap, s.depin_time.copy())
                while not self._stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if self._stop.is_set():
                    return
        except BaseException as err:  # re-raised in the consumer
            self._error = err
        finally:
            # deliver the end marker even when a slow consumer keeps the queue full
            while True:
                try:
                    q.put(_DONE, timeout=0.1)
                    break
                except queue.Full:
                    if self._stop.is_set():
                        break

    def __iter__(self) -> Iterator[Frame]:
        q: queue.Queue = queue.Queue(maxsize=4)
        self._thread = threading.Thread(target=self._produce, args=(q,), name="lattice-sim", daemon=True)
        self._thread.start()
        prev = None
        index = 0
        while True:
            try:
                item = q.get(timeout=0.5)
            except queue.Empty:
                if self._thread.is_alive():
                    continue
                break  # the producer ended without its marker (stopped): nothing more will come
            if item is _DONE:
                break
            snap, depin = item
            image = self.renderer.render(snap.x)
            if prev is None:
                gx = np.arange(self.truth_step_px / 2, self.shape[1], self.truth_step_px)
                gy = np.arange(self.truth_step_px / 2, self.shape[0], self.truth_step_px)
                u = v = np.zeros((gy.size, gx.size), np.float32)
                hencky = 0.0
            else:
                gx, gy, u, v = true_displacement(
                    prev, snap.x, self.renderer, step_px=self.truth_step_px, nodes=self._nodes
                )
                hencky = mean_areal_hencky(prev, snap.x, nodes=self._nodes)
            cur_px = self.renderer.to_px(snap.x[self._nodes])
            win = window_hencky(self._rmap, cur_px, self.window_x_px, self.window_y_px, self.window_px)
            sten = window_hencky(self._rmap, cur_px, self.window_x_px, self.window_y_px, self.stencil_px)
            area_ratio = self._rmap.material_area(cur_px) / self._rmap.area0
            up = 4
            raster = self._rmap.outline_raster(cur_px, self.shape, upsample=up)
            outline = float(raster.sum()) / up**2
            row_gaps = (outline_wall_gaps_px(raster, tuple(self.truth_meta["wall_columns_px"]), upsample=up)
                        if self._walls else (0.0, 0.0))
            if self._outline0 is None:
                self._outline0 = outline
                self._row_gaps0 = row_gaps
            gone = np.isfinite(depin)
            self.truth_meta["depin_time_s"] = sorted((depin[gone] * TIME_UNIT_S).tolist())
            td = detach_time(depin, self._walls)
            self.truth_meta["detach_time_s"] = None if td is None else td * TIME_UNIT_S
            gap = wall_gap_px(self._x0_px, self.renderer.to_px(snap.x), self._walls)
            if gap >= EDGE_DETACH_PX and self.truth_meta["detach_frame_edge"] is None:
                self.truth_meta["detach_frame_edge"] = index
            # the outline's median row off each wall, growth since the first frame (as the masks measure it)
            row_gap = float(np.nanmax([0.0, *(g - g0 for g, g0 in zip(row_gaps, self._row_gaps0, strict=True))]))
            if row_gap >= EDGE_DETACH_PX and self.truth_meta["detach_frame_outline"] is None:
                self.truth_meta["detach_frame_outline"] = index
            n_wall = sum(w.size for w in self._walls)
            truth = {
                "u_px": u,
                "v_px": v,
                "truth_x_px": gx,
                "truth_y_px": gy,
                "mean_areal_hencky": hencky,
                "detached": td is not None,
                "released_fraction": float(gone.sum() / n_wall) if n_wall else 0.0,
                "wall_gap_px": gap,
                "wall_gap_outline_px": row_gap,
                "energy": snap.energy_stretch + snap.energy_bend,
                "n_pinned": snap.n_pinned,
                "hencky_window_cum": win.astype(np.float32),
                "window_x_px": self.window_x_px.astype(np.float32),
                "window_y_px": self.window_y_px.astype(np.float32),
                "hencky_window_cum_mean": float(np.nanmean(win)) if np.isfinite(win).any() else float("nan"),
                "hencky_stencil_cum": sten.astype(np.float32),
                "area_hencky_cum": 0.5 * float(np.log(area_ratio)),
                "outline_hencky_cum": 0.5 * float(np.log(outline / self._outline0)) if outline > 0 else float("nan"),
            }
            yield Frame(index=index, time_s=snap.t * TIME_UNIT_S, image=image, wall_time=time.time(), truth=truth)
            prev = snap.x
            index += 1
        if self._error is not None:
            raise self._error

    def close(self) -> None:
        """Stop the simulation thread (bounded wait)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
