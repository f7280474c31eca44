"""Helpers of the stream tests: tiny scenes, stage processes started and stopped by pid."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

TINY_SCENE = """\
schema_version = 1
name = "tiny"
interval_s = {interval_s}
uncaging_time_s = 0.0

[source]
kind = "synthetic"
motion = "{motion}"
n_frames = {n_frames}
height_px = {height}
width_px = {width}
seed = 3
detach_frame = {detach}
pacing = "{pacing}"

[boundary]
kind = "free"

[metrics]
boundary_strain = false
intermittency = false

[outputs]
rerun = {rerun}
rerun_image_downsample = 2

[stream]
transport = "{transport}"
heartbeat_s = 0.2
peer_timeout_s = {peer_timeout_s}
"""


def write_scene(folder: Path, *, n_frames: int = 10, height: int = 96, width: int = 128, pacing: str = "max",
                interval_s: float = 1.0, motion: str = "free", rerun: bool = True, transport: str = "ipc",
                peer_timeout_s: float = 2.0, name: str = "scene.toml") -> Path:
    """A small synthetic scene TOML in ``folder``."""
    text = TINY_SCENE.format(n_frames=n_frames, height=height, width=width, pacing=pacing, interval_s=interval_s,
                             motion=motion, detach=max(1, n_frames // 2), rerun=str(rerun).lower(),
                             transport=transport, peer_timeout_s=peer_timeout_s)
    path = Path(folder) / name
    path.write_text(text)
    return path


def gelstream(*args: str, log: Path | None = None) -> subprocess.Popen:
    """Start ``python -m gelstream ARGS`` (stdout/stderr to ``log`` or pipes)."""
    out = open(log, "a") if log else subprocess.PIPE
    debug = ["--debug"] if os.environ.get("GELSTREAM_TEST_DEBUG") else []
    proc = subprocess.Popen([sys.executable, "-m", "gelstream", *debug, *args], stdout=out, stderr=subprocess.STDOUT
                            if log else subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    if log:
        out.close()
    return proc


def stop(*procs: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """Stop processes by their own pid: SIGTERM, then SIGKILL after ``timeout_s``."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    t_end = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(timeout=max(0.1, t_end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)


def wait_for(cond: Callable[[], bool], *, timeout_s: float, what: str) -> None:
    """Poll ``cond`` every 50 ms until true; fail after ``timeout_s``."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def pairs_in(out: Path) -> int:
    """How many pairs ``out/run.h5`` holds so far (read under SWMR), or -1 before it is readable."""
    import h5py

    try:
        with h5py.File(out / "run.h5", "r", libver="latest", swmr=True) as f:
            return f["frames/index"].shape[0]
    except (OSError, KeyError):
        return -1


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists and is not a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def stage_arg(log: Path, stage: str, flag: str) -> str:
    """The value of ``flag`` on the command line of a pipeline's ``stage`` (pid from ``run.log``, Linux /proc)."""
    import re

    pid = int(re.search(rf"started {stage} pid (\d+)", Path(log).read_text()).group(1))
    cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    return cmd[cmd.index(flag.encode()) + 1].decode()


def stage_endpoints(log: Path, timeout_s: float = 60.0) -> dict[str, str]:
    """The endpoints a running pipeline's stages bound, by name (``endpoints.json`` next to ``run.log``).

    tcp ports are bound at port 0 and reported, so a stage's command line holds no port to read.
    """
    import json

    path = Path(log).parent / "endpoints.json"
    wait_for(path.exists, timeout_s=timeout_s, what=str(path))
    return json.loads(path.read_text())


class Stages:
    """Aggregator, source and workers started alone with explicit endpoints, as on several hosts.

    ``out`` is the aggregator's folder, ``log`` every stage's output, ``eps`` the endpoints argument
    (``endpoints`` the `Endpoints`);
    ``workers`` by id. `stop_all` stops each by its own pid (SIGCONT first to a worker left stopped).
    """

    def __init__(self, folder: Path, scene: Path, workers: list[str], *, transport: str = "ipc",
                 agg_args: tuple[str, ...] = (), src_args: tuple[str, ...] = ()) -> None:
        from gelstream.stream.sockets import default_endpoints

        self.scene = Path(scene)
        self.endpoints = default_endpoints(transport=transport, run_dir=Path(folder) / "s")
        self.eps = self.endpoints.as_arg()
        self.out, self.log = Path(folder) / "out", Path(folder) / "stages.log"
        self.agg = gelstream("aggregator", "--scene", str(scene), "--endpoints", self.eps, "--out", str(self.out),
                             *agg_args, log=self.log)
        self.src = gelstream("source", "--scene", str(scene), "--endpoints", self.eps, *src_args, log=self.log)
        self.workers: dict[str, subprocess.Popen] = {}
        for w in workers:
            self.add_worker(w)

    def add_worker(self, worker_id: str) -> subprocess.Popen:
        """Start ``gelstream worker --endpoints ...`` (a worker joining the running run)."""
        self.workers[worker_id] = gelstream("worker", "--scene", str(self.scene), "--endpoints", self.eps,
                                            "--worker-id", worker_id, log=self.log)
        return self.workers[worker_id]

    def wait_end(self, *, agg_s: float = 60, src_s: float = 10, workers_s: float = 10) -> None:
        """Wait for the aggregator, then the source, then every worker still running."""
        self.agg.wait(timeout=agg_s)
        self.src.wait(timeout=src_s)
        for p in self.workers.values():
            if p.returncode is None:
                p.wait(timeout=workers_s)

    def kill(self, name: str) -> None:
        """SIGKILL one stage (``aggregator``, ``source`` or a worker id) by its own pid and reap it."""
        proc = {"aggregator": self.agg, "source": self.src}.get(name) or self.workers[name]
        proc.kill()
        proc.wait(timeout=10)

    def stop_all(self) -> None:
        """Stop every stage by its own pid (a stopped worker is continued first)."""
        for p in self.workers.values():
            if p.poll() is None:
                os.kill(p.pid, signal.SIGCONT)
        stop(self.agg, self.src, *self.workers.values())


def pause(proc: subprocess.Popen, seconds: float) -> None:
    """SIGSTOP a stage for ``seconds`` (heartbeats stop too), then SIGCONT it (also when interrupted)."""
    os.kill(proc.pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(proc.pid, signal.SIGCONT)


class HandMadeSource:
    """One real worker behind a hand-made source: a bound ROUTER for work and a PULL for results, over ipc.

    The test plays the source: `ready` waits for the worker's credit, `send` deals it messages, `pair` builds a
    pair of two images, `results` collects what comes back, `close` stops the worker by its own pid and closes
    the sockets. ``log`` is the worker's output.
    """

    def __init__(self, folder: Path, scene: Path, worker_id: str, *, worker_scene: bool = False) -> None:
        import zmq

        from gelstream.stream.sockets import Endpoints, default_endpoints

        self.scene = Path(scene)
        eps = default_endpoints(transport="ipc", run_dir=Path(folder) / "s")
        self.ctx = zmq.Context()
        self.router, self.pull = self.ctx.socket(zmq.ROUTER), self.ctx.socket(zmq.PULL)
        for s in (self.router, self.pull):
            s.setsockopt(zmq.LINGER, 0)
        self.router.bind(eps.work)
        self.pull.bind(eps.collect)
        self.log = Path(folder) / "worker.log"
        scene_args = ("--scene", str(scene)) if worker_scene else ()
        self.worker = gelstream("worker", *scene_args, "--endpoints",
                                Endpoints(work=eps.work, collect=eps.collect, events=eps.events).as_arg(),
                                "--worker-id", worker_id, log=self.log)

    def ready(self, timeout_s: float = 30.0):
        """The worker's identity and its next `Ready` (other messages on the way are skipped)."""
        from gelstream.stream import messages as m

        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if self.router.poll(200):
                ident, *parts = self.router.recv_multipart()
                msg = m.decode(parts)
                if isinstance(msg.header, m.Ready):
                    return ident, msg.header
        raise AssertionError(f"no ready from the worker within {timeout_s} s")

    def run_start(self, run_id: str = "R", shape: tuple[int, int] = (64, 80), n_frames: int = 4):
        """The `RunStart` of a float32 run of ``shape`` with the scene's settings."""
        from gelstream.stream import messages as m
        from gelstream.stream.scene import load_scene

        return m.RunStart(run_id=run_id, scene=load_scene(self.scene).model_dump(mode="json"), versions={},
                          wall_time=0.0, shape=list(shape), dtype="float32", interval_s=1.0, n_frames=n_frames,
                          has_truth=False)

    @staticmethod
    def pair(run_id: str, seq: int, image, prev_image) -> list:
        """The parts of pair ``seq`` (frames seq-1 and seq) of run ``run_id``."""
        from gelstream.stream import messages as m

        named = [("image", image), ("prev_image", prev_image)]
        h = m.PairHeader(run_id=run_id, seq=seq, index=seq, time_s=0.0, wall_time=time.time(),
                         buffers=m.buffer_specs(named), prev_index=seq - 1, prev_time_s=0.0)
        return m.encode(h, [image, prev_image])

    def send(self, ident: bytes, parts: list) -> None:
        """Deal ``parts`` to the worker ``ident``."""
        self.router.send_multipart([ident, *parts])

    def results(self, n: int, *, first_timeout_s: float = 30.0, more_s: float = 0.0) -> list:
        """Up to ``n`` decoded results, each waited for up to ``first_timeout_s``, then those within ``more_s``."""
        from gelstream.stream import messages as m

        got = []
        while len(got) < n and self.pull.poll(int(first_timeout_s * 1000)):
            got.append(m.decode(self.pull.recv_multipart()))
        if more_s:
            time.sleep(more_s)
            while self.pull.poll(0):
                got.append(m.decode(self.pull.recv_multipart()))
        return got

    def close(self) -> None:
        """Stop the worker by its own pid and close the sockets."""
        stop(self.worker)
        self.router.close(0)
        self.pull.close(0)
        self.ctx.term()
