"""Start and supervise a whole pipeline: source, worker(s) and aggregator as separate OS processes.

Each stage runs ``python -m gelstream <stage> --scene … --endpoints …`` in its
own session (so a terminal's Ctrl-C reaches only the supervisor, which then
stops the stages in order), with its stderr appended to ``OUT/run.log``. The
supervisor follows progress on the aggregator's PUB topic and, on SIGINT or
SIGTERM, stops source and workers first (the source sends the run-stop with
reason ``interrupted`` and the frames still in flight), then the aggregator,
which closes its files; anything still alive after 4.5 s is killed (the aggregator gets longer when
it has much to close: `Pipeline.close_wait_s`). Every
stage also watches its parent pid and shuts down alone if the supervisor dies.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import zmq

import gelstream
from gelstream import PARENT_PACKAGE_ENV
from gelstream.errors import GelstreamError, OutputExistsError

from .curve import create_keys, load_keys, secure
from .messages import decode
from .out_folder import OutputLock, prepare_out_dir
from .scene import Scene
from .sockets import Endpoints, check_port_free, default_endpoints
from .stage import new_run_id
from .stage_fork import ForkedStage, can_fork, describe, fork_stage, preload, start_method

OUTPUT_NAMES = ("run.h5", "run.rrd")
SHUTDOWN_S = 4.5
"""How long a stage may take to stop once asked, s (the aggregator: plus `CLOSE_S_PER_GIB` of its outputs)."""
RERUN_DRAIN_S = 2.0
"""`gelstream.stream.sinks.background.DRAIN_S` (not imported: the supervisor needs no sink modules)."""
CLOSE_S_PER_GIB = 60.0
"""Extra seconds the aggregator gets to close per GiB already written (attaching scales re-reads run.h5;
a 2 GB file on a busy disk needs tens of seconds). It still exits as soon as its files are closed."""
WORKER_GRACE_S = 3.0


def check_outputs(out_dir: Path, *, overwrite: bool) -> None:
    """Refuse to start when an output exists and ``overwrite`` is not set."""
    for name in OUTPUT_NAMES:
        p = Path(out_dir) / name
        if p.exists() and not overwrite:
            raise OutputExistsError(f"{p} already exists: choose another --out folder or pass --overwrite")


def _last_error(log_path: Path, stage: str) -> str | None:
    try:
        lines = log_path.read_text(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith(f"[{stage}] gelstream: "):
            text = line.split("gelstream: ", 1)[1]
            return text.removeprefix("error: ")
    return None


class Progress:
    """Progress from the command's start: a tqdm bar on a terminal, else a line per phase and every 10 % (or 10 s).

    Off a terminal the phase lines go to stdout and the frame counts to stderr (as before).

    Phases: ``starting stages`` (at once), ``waiting for the source`` (every stage started, the first
    frame not yet analysed: stage start-up, JIT compiles, a folder watch's first file), ``analysing``
    (frames counted), ``closing files``. The bar exists from the first phase on and shows the time
    elapsed, so nothing is silent while the stages start.
    """

    LINE_EVERY_S = 10.0

    def __init__(self, *, enabled: bool, label: str) -> None:
        self.enabled = enabled
        self.label = label
        self.bar: Any = None
        self.done = 0
        self.phase_name: str | None = None
        self.phases: list[str] = []
        self._t0 = time.monotonic()
        self._last_line = 0.0
        self._last_pct = -10
        self._tty = sys.stderr.isatty()

    def _the_bar(self, total: int | None = None) -> Any:
        if self.bar is None:
            from tqdm import tqdm

            tqdm.monitor_interval = 0  # no monitor thread: the stages are forked from this process
            self.bar = tqdm(total=total, desc=self.label, unit="frame", file=sys.stderr)
        return self.bar

    def phase(self, name: str) -> None:
        """Enter a phase (shown at once: next to the bar, or as one line)."""
        if not self.enabled or name == self.phase_name:
            return
        self.phase_name = name
        self.phases.append(name)
        if self._tty:
            self._the_bar().set_postfix_str(name)
            return
        self._last_line = time.monotonic()
        if name != "starting stages":  # the command has said that one already (gelstream.commands.run.starting)
            self._line(f"{self.label}: {name}… ({self._last_line - self._t0:.0f} s)")

    @staticmethod
    def _line(text: str) -> None:
        # off a terminal the phases go to stdout: an error stays the one line on stderr
        print(text, flush=True)

    def tick(self) -> None:
        """Called while nothing else happens: keeps the elapsed time moving (a line every 10 s off a terminal)."""
        if not self.enabled or self.phase_name is None:
            return
        now = time.monotonic()
        if self._tty:
            self._the_bar().refresh()
        elif self.phase_name != "analysing" and now - self._last_line > self.LINE_EVERY_S:
            self._last_line = now
            self._line(f"{self.label}: {self.phase_name}… ({now - self._t0:.0f} s)")

    def update(self, index: int, total: int | None) -> None:
        """The aggregator has analysed up to frame ``index`` (of ``total``)."""
        if not self.enabled:
            return
        self.phase("analysing")
        self.done = max(self.done, index + 1)
        if self._tty:
            bar = self._the_bar(total)
            if bar.total is None and total:
                bar.total = total
            bar.update(self.done - bar.n)
            return
        pct = int(100 * self.done / total) if total else -1
        now = time.monotonic()
        if (total and pct >= self._last_pct + 10) or now - self._last_line > self.LINE_EVERY_S:
            self._last_pct, self._last_line = pct - pct % 10, now
            of = f"/{total} ({pct}%)" if total else ""
            print(f"{self.label}: {self.done}{of} frames", file=sys.stderr, flush=True)

    def close(self) -> None:
        """Close the bar."""
        if self.bar is not None:
            self.bar.close()


class Pipeline:
    """One run of a scene as separate processes.

    Parameters
    ----------
    scene : Scene
        What to run.
    out_dir : Path
        Output folder (``run.h5``, ``run.rrd``, ``run.log``).
    overwrite : bool
        Replace existing outputs.
    n_workers : int, optional
        Worker processes (default: ``scene.stream.n_workers``).
    transport : {'ipc', 'tcp'}, optional
        Default: ``scene.stream.transport``.
    pacing, speed : optional
        Source pacing overrides (see `gelstream.acquisition.open_source`).
    progress : bool
        Show progress on stderr.
    worker_delay_s : float
        Start the workers this long after the source (tests of late joining).
    resume : bool
        Continue the run whose ``run.h5`` is in ``out_dir`` (`gelstream.stream.resume`): refused when
        the scene differs from the recorded one or the run is complete.
    """

    def __init__(
        self,
        scene: Scene,
        out_dir: Path,
        *,
        overwrite: bool = False,
        n_workers: int | None = None,
        transport: str | None = None,
        pacing: str | None = None,
        speed: float | None = None,
        progress: bool = False,
        label: str = "run",
        worker_delay_s: float = 0.0,
        debug: bool = False,
        resume: bool = False,
    ) -> None:
        self.scene = scene
        self.out_dir = Path(out_dir)
        self.overwrite = overwrite
        self.n_workers = int(n_workers or scene.stream.n_workers)
        self.transport = transport or scene.stream.transport
        self.pacing, self.speed = pacing, speed
        self.progress = Progress(enabled=progress, label=label)
        self.worker_delay_s = worker_delay_s
        self.debug = debug
        self.resume = resume
        self.run_id = new_run_id()
        self.procs: dict[str, subprocess.Popen | ForkedStage] = {}
        self.run_dir: Path | None = None
        self.endpoints: Endpoints | None = None
        self.log_path = self.out_dir / "run.log"
        self._stop_reason: str | None = None
        self._lock: OutputLock | None = None
        self.keys_dir: Path | None = None
        self.start_method = "spawn"  # or "fork" (`_choose_start`)

    # --- processes ----------------------------------------------------------------------------------
    def _spawn(self, stage: str, name: str, extra: list[str]) -> None:
        argv = [*(["--debug"] if self.debug else []), stage,
                "--scene", str(self.run_dir / "scene.json"), "--endpoints", self.endpoints.as_arg(),
                "--parent-pid", str(_getpid()), "--log-prefix", f"[{name}] ",
                *(["--keys", str(self.keys_dir)] if self.keys_dir is not None else []), *extra]  # fmt: skip
        if self.start_method == "fork":  # this process imports the stage's modules once (stage_fork.preload)
            took = preload(stage)
            if not can_fork():  # an import started a thread after all: fresh interpreters are safe
                self.start_method = "spawn"
                return self._spawn(stage, name, extra)
            with open(self.log_path, "a") as f:
                f.write(f"[pipeline] {stage}'s modules imported in {took:.2f} s\n")
            lock_fd = self._lock.fd if self._lock is not None else None
            self.procs[name] = fork_stage(argv, self.log_path, close_fds=(lock_fd,) if lock_fd is not None else ())
        else:
            # -P: the working folder must not shadow the installed package (a checkout's gelstream/ holds only the root)
            cmd = [sys.executable, "-u", "-P", "-m", "gelstream", *argv]
            log = open(self.log_path, "a")
            # the stage checks that it imports this very copy of gelstream (gelstream/__main__.py)
            env = {**os.environ, PARENT_PACKAGE_ENV: os.path.dirname(os.path.realpath(gelstream.__file__))}
            self.procs[name] = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                                start_new_session=True, env=env)
            log.close()
        with open(self.log_path, "a") as f:
            f.write(f"[pipeline] started {name} pid {self.procs[name].pid} ({describe(self.procs[name])})\n")

    def _choose_start(self) -> None:
        """Fork the stages from this process once it has imported the stack, where it can (`stage_fork`)."""
        self.start_method = start_method()

    def start(self) -> None:
        """Check outputs, choose endpoints, start aggregator, source and workers."""
        self.progress.phase("starting stages")
        prepare_out_dir(self.out_dir)
        self._lock = OutputLock(self.out_dir).acquire()  # before anything in the folder is looked at or removed
        if not self.resume:
            check_outputs(self.out_dir, overwrite=self.overwrite)
        if self.overwrite and self.log_path.exists():
            self.log_path.unlink()
        out = self.scene.outputs
        if out.rerun and out.rerun_serve:  # refused here, before any stage starts
            check_port_free("127.0.0.1", out.rerun_serve_port, name="outputs.rerun_serve_port")
        self.run_dir = Path(tempfile.mkdtemp(prefix="gs-"))
        resume_file = self._prepare_resume() if self.resume else None
        # the stages' scene says how many workers this run has (the source waits for them, run.h5 records it)
        stream = self.scene.stream.model_copy(update={"n_workers": self.n_workers})
        (self.run_dir / "scene.json").write_text(self.scene.model_copy(update={"stream": stream}).model_dump_json())
        self.keys_dir = self._keys_folder()
        self.endpoints = default_endpoints(transport=self.transport, run_dir=self.run_dir,
                                           host=self.scene.stream.host)
        agg_extra = ["--out", str(self.out_dir), "--run-id", self.run_id,
                     "--first-contact-s", str(self.scene.first_contact_s()),
                     "--summary", str(self.run_dir / "summary.json")]
        if self.overwrite:
            agg_extra.append("--overwrite")
        if resume_file is not None:
            agg_extra.append("--resume")
        self._choose_start()
        self._spawn("aggregator", "aggregator", agg_extra)
        src_extra = ["--run-id", self.run_id]
        if resume_file is not None:
            src_extra += ["--resume-from", str(resume_file)]
        if self.pacing:
            src_extra += ["--pacing", self.pacing]
        if self.speed:
            src_extra += ["--speed", str(self.speed)]
        self._spawn("source", "source", src_extra)
        if self.worker_delay_s:
            time.sleep(self.worker_delay_s)
        threads = max(1, _cores() // self.n_workers)  # each local worker its share of the cores
        for i in range(self.n_workers):
            self._spawn("worker", f"worker-{i}", ["--worker-id", f"worker-{i}-{self.run_id[-8:]}",
                                                  "--first-contact-s", str(self.scene.first_contact_s()),
                                                  "--threads", str(threads)])
        self._learn_endpoints()
        self.progress.phase("waiting for the source")

    def _learn_endpoints(self) -> None:
        """Wait for the ports the binders got (tcp port 0), then tell live consumers where to subscribe."""
        dead = _FirstExit(self.procs)
        try:
            self.endpoints = self.endpoints.resolved(timeout_s=self.scene.first_contact_s(), stop=dead)
        except GelstreamError:
            if dead.name is None:
                raise
            msg = _last_error(self.log_path, dead.name) or f"exited with status {dead.status} before binding"
            raise GelstreamError(f"{dead.name}: {msg} (see {self.log_path})") from None
        with open(self.log_path, "a") as f:
            f.write(f"[pipeline] endpoints: {self.endpoints.as_arg()}\n")
        # where a live consumer subscribes (tools/watch_events.py --out DIR), valid while the run lasts
        eps = {k: v for k, v in dataclasses.asdict(self.endpoints).items() if k != "bound_dir"}
        (self.out_dir / "endpoints.json").write_text(json.dumps(eps))

    def _prepare_resume(self) -> Path:
        """Check and prepare the recorded run.h5; write the source's resume point; return its path."""
        from .resume import (
            check_resumable,
            check_same_recording,
            inspect_run,
            prepare_resume,
            resume_point,
            save_resume_point,
        )

        try:
            rec = inspect_run(self.out_dir / "run.h5")
            check_resumable(rec, self.scene)
            check_same_recording(rec, self.scene)
            rec = prepare_resume(rec.cut_to_block(getattr(self.scene.stream, "block_pairs", 1)), run_id=self.run_id)
        except BaseException:
            shutil.rmtree(self.run_dir, ignore_errors=True)
            raise
        with open(self.log_path, "a") as f:
            f.write(f"[pipeline] resuming run.h5 after frame {rec.last_frame}: {rec.frame_rows} frame(s), "
                    f"{rec.pair_rows} pair(s), {rec.event_rows} event(s) kept; run {self.run_id}\n")
        return save_resume_point(resume_point(rec), self.run_dir / "resume.npz")

    def request_stop(self, reason: str = "interrupted") -> None:
        """Ask for an orderly shutdown (safe from a signal handler)."""
        self._stop_reason = reason

    def _signal_all(self, names: list[str], sig: int) -> None:
        for n in names:
            p = self.procs.get(n)
            if p is not None and p.poll() is None:
                try:
                    p.send_signal(sig)
                except ProcessLookupError:
                    pass

    def _shutdown(self) -> None:
        # all at once: the source sends its run-stop and frames in flight, the aggregator takes them
        # for up to INTERRUPT_DRAIN_S and closes its files
        t0 = time.monotonic()
        self._signal_all(list(self.procs), signal.SIGTERM)
        # a worker inside a long native call (a JIT compile, a huge FFT) cannot run its handler;
        # it holds no output and the source has already sent its pairs' frames on, so it may be killed
        workers = [n for n in self.procs if n.startswith("worker")]
        self._reap(deadline=t0 + WORKER_GRACE_S, names=workers)
        self._reap_all(t0)

    def close_wait_s(self) -> float:
        """How long the aggregator may take to close: `SHUTDOWN_S`, the rerun queue's drain, and per GiB written."""
        size = sum((self.out_dir / n).stat().st_size for n in OUTPUT_NAMES if (self.out_dir / n).exists())
        return SHUTDOWN_S + RERUN_DRAIN_S + CLOSE_S_PER_GIB * size / 2**30

    def _reap_all(self, t0: float) -> None:
        """Source and workers get `SHUTDOWN_S`, the aggregator `close_wait_s` (from ``t0``)."""
        others = [n for n in self.procs if n != "aggregator"]
        self._reap(deadline=t0 + SHUTDOWN_S, names=others)
        self._reap(deadline=t0 + self.close_wait_s())

    def _reap(self, *, deadline: float, names: list[str] | None = None, kill: bool = True) -> None:
        """Wait until ``deadline`` for the stages (``names``, else all) to exit; then kill those left (``kill``)."""
        procs = {n: p for n, p in self.procs.items() if names is None or n in names}
        while time.monotonic() < deadline and any(p.poll() is None for p in procs.values()):
            time.sleep(0.05)
        for name, p in procs.items() if kill else ():
            if p.poll() is None:
                with open(self.log_path, "a") as f:
                    f.write(f"[pipeline] {name} pid {p.pid} did not stop in time: killed\n")
                p.kill()
                p.wait(timeout=5)

    def wait(self) -> dict[str, Any]:
        """Supervise until the run ends; returns the aggregator's summary.

        Raises
        ------
        GelstreamError
            When a stage fails before the run could start (its own one-line message).
        """
        ctx = zmq.Context()
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.RCVHWM, 64)
        sub.setsockopt(zmq.SUBSCRIBE, b"update")
        sub.setsockopt(zmq.SUBSCRIBE, b"run_stop")  # the aggregator is closing its files
        secure(sub, load_keys(self.keys_dir, binder=False) if self.keys_dir is not None else None, binder=False)
        sub.connect(self.endpoints.events)
        source_gone_at: float | None = None
        try:
            while True:
                if self._stop_reason is not None:
                    self._shutdown()
                    break
                for i in range(64):  # bounded: updates may come faster than this loop turns
                    if not sub.poll(100 if i == 0 else 0):
                        break
                    try:
                        msg = decode(sub.recv_multipart(copy=False))
                    except GelstreamError:
                        continue
                    if msg.kind == "update":
                        self.progress.update(msg.header.index, msg.header.n_frames)
                    elif msg.kind == "run_stop":
                        self.progress.phase("closing files")
                self.progress.tick()
                agg = self.procs["aggregator"].poll()
                src = self.procs["source"].poll()
                if agg is not None:
                    t0 = time.monotonic()
                    self._reap(deadline=t0 + 2.0, kill=False)  # source and workers end on the run-stop
                    self._signal_all(list(self.procs), signal.SIGTERM)
                    self._reap_all(t0)
                    if agg != 0:
                        msg = _last_error(self.log_path, "aggregator")
                        if msg is None:  # killed or crashed without a word: what it flushed can be continued
                            msg = (f"exited with status {agg}; what it recorded is kept: the same command with "
                                   "--resume continues the run")
                        raise GelstreamError(f"aggregator: {msg} (see {self.log_path})")
                    break
                if src is not None and src != 0:
                    msg = _last_error(self.log_path, "source")
                    if msg is None:  # killed or crashed without a word: the aggregator closes it 'source_lost'
                        source_gone_at = source_gone_at or self._note_source_gone(src)
                        if time.monotonic() - source_gone_at < self.scene.stream.peer_timeout_s + SHUTDOWN_S:
                            continue
                    self._signal_all(list(self.procs), signal.SIGTERM)
                    self._reap_all(time.monotonic())
                    msg = msg or f"exited with status {src}"
                    raise GelstreamError(f"source: {msg} (see {self.log_path})")
        finally:
            self.progress.close()
            sub.close(0)
            ctx.term()
            self._reap_all(time.monotonic())
            if self._lock is not None:
                self._lock.release()
        summary_path = self.run_dir / "summary.json"
        summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
        shutil.rmtree(self.run_dir, ignore_errors=True)
        return summary

    def _keys_folder(self) -> Path | None:
        """CURVE keys for tcp: the scene's folder (several hosts) or ephemeral ones in the private run folder."""
        stream = self.scene.stream
        if self.transport != "tcp":
            return None
        if not stream.uses_curve(self.transport):
            print("gelstream: warning: tcp without CURVE (stream.insecure): any process that reaches the ports "
                  "can talk to this run", file=sys.stderr, flush=True)
            return None
        return stream.keys_dir or create_keys(self.run_dir / "keys")

    def _note_source_gone(self, status: int) -> float:
        with open(self.log_path, "a") as f:
            f.write(f"[pipeline] the source ended with status {status} and no message: the aggregator will close "
                    "the run as source_lost once it has taken what arrived\n")
        return time.monotonic()

    def run(self, *, handle_signals: bool = True) -> dict[str, Any]:
        """`start` then `wait`, turning SIGINT/SIGTERM into an orderly stop."""
        old = {}
        if handle_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, lambda *_: self.request_stop("interrupted"))
        try:
            self.start()
            return self.wait()
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)
            for p in self.procs.values():
                if p.poll() is None:
                    p.kill()
            if self._lock is not None:
                self._lock.release()


class _FirstExit:
    """True once any of the stages has exited (a stage waiting on a peer's port stops waiting)."""

    def __init__(self, procs: dict[str, subprocess.Popen]) -> None:
        self.procs = procs
        self.name: str | None = None
        self.status: int | None = None

    def __bool__(self) -> bool:
        for name, p in self.procs.items():
            if p.poll() is not None:
                self.name, self.status = name, p.returncode
                return True
        return False


def _cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _getpid() -> int:
    import os

    return os.getpid()


def run_pipeline(scene: Scene, out_dir: Path, **options: Any) -> dict[str, Any]:
    """Run a scene end to end (see `Pipeline` for the options); returns the summary."""
    return Pipeline(scene, out_dir, **options).run()
