"""Run a scene and write ``DIR/sim.h5``: positions, energies, depinning truth, rendered frames.

Layout of ``sim.h5`` (times in seconds of experiment, 1 unit = TIME_UNIT_S s):

- ``/sim/time_s`` (T,), ``/sim/positions`` (T, n_nodes, 2) float32 lattice units,
  ``/sim/energy_stretch``, ``/sim/energy_bend`` (T,), ``/sim/n_pinned`` (T,)
- ``/network/edges`` (E, 2), ``/network/hinges`` (H, 3), ``/network/is_phantom``,
  ``/network/was_pinned`` (n_nodes,)
- ``/truth/depin_node`` and ``/truth/depin_time_s``: each wall node that let go and when
- ``/frames/image`` (T, rows, cols) uint16 and ``/frames/time_s`` when rendered
- attributes on ``/``: ``scene`` (JSON), ``time_unit_s``, ``integrator_stats`` (JSON)
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np

from gelstream.errors import OutputExistsError
from gelstream.sim.integrators import make_integrator
from gelstream.sim.render import Renderer
from gelstream.sim.scenes import TIME_UNIT_S, SimScene
from gelstream.sim.simulate import simulate


def scene_json(scene: SimScene) -> str:
    """The scene as JSON (every constant that defines the run)."""
    return json.dumps(dataclasses.asdict(scene), default=float)


def run_to_h5(
    scene: SimScene,
    out_dir: str | Path,
    *,
    frames_every: float = 83.0,
    render_px: int = 512,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Simulate ``scene`` and write ``out_dir/sim.h5``; returns its path.

    Parameters
    ----------
    frames_every : float
        Time units between snapshots (and rendered frames).
    render_px : int
        Side of the rendered square frames; 0 renders none.
    overwrite : bool
        Replace an existing ``sim.h5`` (else `OutputExistsError`).
    progress : bool
        Show a tqdm progress bar on stderr.
    """
    out_dir = Path(out_dir)
    path = out_dir / "sim.h5"
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path} exists: pass --overwrite or choose another --out")
    out_dir.mkdir(parents=True, exist_ok=True)
    system, x0, sched = scene.build()
    net = system.net
    renderer = Renderer(net, shape=(render_px, render_px), seed=scene.seed + 1) if render_px else None
    integ = make_integrator(scene.integrator, system, dt=scene.dt, **scene.integrator_options())
    n_snap = int(np.floor(scene.duration / frames_every + 1e-9)) + 1 + 1
    tmp = path.with_suffix(".h5.part")
    from tqdm import tqdm

    # the bar counts simulated seconds of experiment (1 time unit = TIME_UNIT_S s)
    bar = tqdm(
        total=round(scene.duration * TIME_UNIT_S, 3),
        unit="sim-s",
        disable=not progress,
        desc=scene.name,
        leave=False,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} simulated s [{elapsed}<{remaining}]",
    )
    with h5py.File(tmp, "w") as f:
        f.attrs["scene"] = scene_json(scene)
        f.attrs["time_unit_s"] = TIME_UNIT_S
        g = f.create_group("network")
        g["edges"], g["hinges"], g["is_phantom"] = net.edges, net.hinges, net.is_phantom
        g["was_pinned"] = system.was_pinned
        s = f.create_group("sim")
        pos = s.create_dataset("positions", (0, net.n_nodes, 2), maxshape=(n_snap, net.n_nodes, 2), dtype="f4")
        series = {
            k: s.create_dataset(k, (0,), maxshape=(n_snap,), dtype=dt)
            for k, dt in (("time_s", "f8"), ("energy_stretch", "f8"), ("energy_bend", "f8"), ("n_pinned", "i4"))
        }
        img = None
        if renderer is not None:
            fr = f.create_group("frames")
            img = fr.create_dataset(
                "image",
                (0, render_px, render_px),
                maxshape=(n_snap, render_px, render_px),
                dtype="u2",
                chunks=(1, render_px, render_px),
                compression="lzf",
            )
            fr["time_s"] = h5py.SoftLink("/sim/time_s")
        t_last = 0.0
        for i, snap in enumerate(
            simulate(
                system,
                x0,
                sched,
                t_end=scene.duration,
                record_every=frames_every,
                integrator=integ,
                motors=scene.motors,
            )
        ):
            pos.resize(i + 1, axis=0)
            pos[i] = snap.x
            for k, v in (
                ("time_s", snap.t * TIME_UNIT_S),
                ("energy_stretch", snap.energy_stretch),
                ("energy_bend", snap.energy_bend),
                ("n_pinned", snap.n_pinned),
            ):
                series[k].resize(i + 1, axis=0)
                series[k][i] = v
            if img is not None:
                img.resize(i + 1, axis=0)
                img[i] = renderer.render(snap.x)
            f.flush()
            bar.update((snap.t - t_last) * TIME_UNIT_S)
            t_last = snap.t
        gone = np.flatnonzero(np.isfinite(system.depin_time))
        t = f.create_group("truth")
        t["depin_node"] = gone
        t["depin_time_s"] = system.depin_time[gone] * TIME_UNIT_S
        f.attrs["integrator_stats"] = json.dumps(integ.stats)
    bar.close()
    tmp.replace(path)
    return path
