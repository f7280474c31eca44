"""``gelstream sim SCENE --out DIR``: run a named lattice simulation and write DIR/sim.h5."""

from __future__ import annotations

import argparse

from gelstream.errors import bad_value


def add_parser(sub) -> argparse.ArgumentParser:
    """Register the ``sim`` subcommand."""
    from gelstream.sim.scenes import SCENES

    p = sub.add_parser(
        "sim",
        help="run a lattice active-gel simulation (writes DIR/sim.h5)",
        description="Run a named lattice simulation scene and write DIR/sim.h5 "
        "(positions, energies, depinning truth, rendered frames).",
    )
    p.add_argument("scene", choices=sorted(SCENES), metavar="SCENE", help=f"one of {sorted(SCENES)}")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--size", type=int, default=None, help="lattice sites per side (default: the scene's)")
    p.add_argument("--duration-s", type=float, default=None, help="simulated seconds of experiment")
    p.add_argument("--seed", type=int, default=0, help="seed of network, motors and camera noise")
    p.add_argument("--frames-every-s", type=float, default=10.0, help="seconds between snapshots/frames")
    p.add_argument("--render-px", type=int, default=512, help="side of the rendered frames, px (0: none)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing DIR/sim.h5")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run the simulation; prints the output path and the depinning summary."""
    import h5py

    from gelstream.sim.run import run_to_h5
    from gelstream.sim.scenes import TIME_UNIT_S, get_scene

    if args.duration_s is not None and not args.duration_s > 0:
        raise bad_value("--duration-s", args.duration_s, "give a positive number of seconds")
    if not args.frames_every_s > 0:
        raise bad_value("--frames-every-s", args.frames_every_s, "give a positive number of seconds")
    if args.size is not None and args.size < 3:
        raise bad_value("--size", args.size, "give at least 3 sites per side")
    if args.render_px and args.render_px < 8:
        raise bad_value("--render-px", args.render_px, "give 0 (no frames) or at least 8 px")
    duration = None if args.duration_s is None else args.duration_s / TIME_UNIT_S
    scene = get_scene(args.scene, size=args.size, duration=duration, seed=args.seed)
    path = run_to_h5(
        scene,
        args.out,
        frames_every=args.frames_every_s / TIME_UNIT_S,
        render_px=args.render_px,
        overwrite=args.overwrite,
        progress=not args.no_progress,
    )
    with h5py.File(path, "r") as f:
        t = f["truth/depin_time_s"][:]
        n = f["sim/time_s"].shape[0]
    first = f"first at {t.min():.1f} s" if t.size else "none"
    print(f"{path}: {n} snapshots; wall nodes let go: {t.size} ({first})")
    return 0
