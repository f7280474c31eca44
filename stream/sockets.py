"""ZeroMQ sockets of the pipeline: endpoints, factories, liveness, sequence gaps.

Topology (all lossless except the viewer PUB):

```
source  ROUTER (bind "work")  <-- DEALER  worker(s)   pairs out, READY/heartbeats in (credit)
source  PUSH  (connect "collect") --+
worker  PUSH  (connect "collect") --+--> PULL (bind "collect")  aggregator
                                         PUB  (bind "events")   aggregator -> viewers (lossy)
```

The handshake is credit based: a worker sends ``ready`` with a credit, and the
source sends a pair only to a worker holding credit, so a worker that joins
late loses nothing (the source waits for one). Every socket has a small
explicit high-water mark and linger 0; every peer sends heartbeats and is
declared dead after ``peer_timeout_s`` of silence.
"""

from __future__ import annotations

import logging
import os
import socket as pysocket
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass, replace
from pathlib import Path

import zmq

from gelstream.errors import ConfigError, bad_value

from .curve import CurveKeys, secure

ENDPOINT_NAMES = ("work", "collect", "events")
_log = logging.getLogger("gelstream.sockets")


@dataclass(frozen=True)
class Endpoints:
    """The three endpoints of a pipeline.

    A tcp endpoint with port 0 (``tcp://127.0.0.1:0``) is bound on a port the kernel picks at the
    moment of binding (no port is chosen first and bound later, so none can be taken in between).
    Its binder reports the endpoint it got (`bound`) into ``bound_dir``, and a stage that connects
    to it waits for that report (`resolve`).

    Attributes
    ----------
    work : str
        Bound by the source's ROUTER; workers connect their DEALER.
    collect : str
        Bound by the aggregator's PULL; source and workers connect their PUSH.
    events : str
        Bound by the aggregator's PUB for viewers.
    bound_dir : str, optional
        Folder where binders of port-0 endpoints write the endpoint they got, one file per name.
    """

    work: str
    collect: str
    events: str
    bound_dir: str | None = None

    def as_arg(self) -> str:
        """Command-line form ``work=...,collect=...,events=...[,bound=DIR]``."""
        text = ",".join(f"{n}={getattr(self, n)}" for n in ENDPOINT_NAMES)
        return text + (f",bound={self.bound_dir}" if self.bound_dir else "")

    def bound(self, name: str, sock: zmq.Socket) -> Endpoints:
        """After binding ``name``: the endpoints with the port it really got, reported to ``bound_dir``.

        Returns ``self`` unchanged when ``name`` was not a port-0 endpoint.
        """
        if not random_port(getattr(self, name)):
            return self
        real = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        if self.bound_dir is not None:
            folder = Path(self.bound_dir)
            folder.mkdir(mode=0o700, parents=True, exist_ok=True)
            tmp = folder / f".{name}.{os.getpid()}"
            tmp.write_text(real)
            tmp.replace(folder / name)  # atomic: a reader sees the whole endpoint or nothing
        return replace(self, **{name: real})

    def resolve(self, name: str, *, timeout_s: float = 120.0, stop: object = None) -> str:
        """The endpoint to connect to for ``name``: as given, or, for port 0, the port its binder reported.

        Parameters
        ----------
        timeout_s : float
            How long to wait for the binder's report.
        stop : optional
            Anything that turns true when the stage is asked to stop (a `StopFlag`): the wait ends.

        Raises
        ------
        ConfigError
            Port 0 without ``bound_dir``, no report within ``timeout_s``, or stopped while waiting.
        """
        ep = getattr(self, name)
        if not random_port(ep):
            return ep
        if self.bound_dir is None:
            raise bad_value(f"--endpoints {name}", ep, "give the port the binder reported (port 0 needs bound=DIR)")
        path = Path(self.bound_dir) / name
        deadline = time.monotonic() + timeout_s
        while True:
            if path.exists():
                got = path.read_text().strip()
                return check_endpoint(got, name=f"{path} ({name})")
            if stop or time.monotonic() > deadline:
                why = "stopped" if stop else f"not reported within {timeout_s:g} s"
                raise ConfigError(f"--endpoints {name}={ep}: the port its binder got was {why} "
                                  f"(no {path}): start the stage that binds {name} first")
            time.sleep(0.02)

    def reported(self, name: str) -> str | None:
        """The endpoint for ``name`` if it is known now (given, or reported by its binder), else None."""
        ep = getattr(self, name)
        if not random_port(ep):
            return ep
        path = Path(self.bound_dir) / name if self.bound_dir is not None else None
        return check_endpoint(path.read_text().strip(), name=name) if path is not None and path.exists() else None

    def resolved(self, *, timeout_s: float = 120.0, stop: object = None) -> Endpoints:
        """Every endpoint resolved (see `resolve`)."""
        return replace(self, **{n: self.resolve(n, timeout_s=timeout_s, stop=stop) for n in ENDPOINT_NAMES})

    @classmethod
    def parse(cls, text: str) -> Endpoints:
        """Parse the ``--endpoints`` command-line form.

        Raises
        ------
        ConfigError
            When a name is missing or unknown or an endpoint is not ipc:// or tcp://.
        """
        found: dict[str, str] = {}
        for item in filter(None, (p.strip() for p in text.split(","))):
            name, sep, ep = item.partition("=")
            if name == "bound" and sep and ep:
                found[name] = ep
                continue
            if not sep or name not in ENDPOINT_NAMES:
                raise bad_value("--endpoints", text, f"give {','.join(n + '=URL' for n in ENDPOINT_NAMES)}")
            check_endpoint(ep, name=f"--endpoints {name}")
            found[name] = ep
        missing = [n for n in ENDPOINT_NAMES if n not in found]
        if missing:
            raise bad_value("--endpoints", text, f"add {', '.join(m + '=URL' for m in missing)}")
        return cls(**{n: found[n] for n in ENDPOINT_NAMES}, bound_dir=found.get("bound"))


def random_port(endpoint: str) -> bool:
    """Whether ``endpoint`` is ``tcp://HOST:0``: bind on whatever port is free at that moment."""
    return endpoint.startswith("tcp://") and endpoint.rsplit(":", 1)[-1] == "0"


def check_endpoint(endpoint: str, *, name: str = "endpoint", allow_remote: bool = True) -> str:
    """Check an endpoint is ``ipc://PATH`` or ``tcp://HOST:PORT`` and return it."""
    if endpoint.startswith("ipc://") and len(endpoint) > len("ipc://"):
        return endpoint
    if endpoint.startswith("tcp://"):
        host, _, port = endpoint[len("tcp://"):].rpartition(":")
        if host and port.isdigit():
            if not allow_remote and host not in ("127.0.0.1", "localhost"):
                raise bad_value(name, endpoint, "bind 127.0.0.1 unless another interface is explicitly wanted")
            return endpoint
    raise bad_value(name, endpoint, "use ipc://PATH or tcp://HOST:PORT")


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A port on ``host`` that is free right now (tests and tools only: a pipeline binds port 0, `Endpoints`)."""
    with pysocket.socket(pysocket.AF_INET, pysocket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def check_port_free(host: str, port: int, *, name: str) -> None:
    """Refuse a fixed tcp port another process holds (for servers that do not report a failed bind).

    Raises
    ------
    ConfigError
        ``host:port`` is bound by someone else; the message names the option ``name``.
    """
    with pysocket.socket(pysocket.AF_INET, pysocket.SOCK_STREAM) as s:
        s.setsockopt(pysocket.SOL_SOCKET, pysocket.SO_REUSEADDR, 1)  # as servers do: TIME_WAIT is no user
        try:
            s.bind((host, int(port)))
        except OSError as err:
            raise bad_value(name, port, f"{host}:{port} is already in use ({err.strerror}): choose another port "
                                        "or stop the process that holds it") from None


def default_endpoints(
    *, transport: str = "ipc", run_dir: str | Path | None = None, host: str = "127.0.0.1"
) -> Endpoints:
    """Endpoints for a pipeline on this machine.

    Parameters
    ----------
    transport : {'ipc', 'tcp'}
        ipc sockets in ``run_dir`` (a fresh temporary folder if None), or tcp on ``host``.
    run_dir : path, optional
        Folder for the ipc socket files (kept short: ipc paths are limited to ~100 bytes), and for the
        reports of the tcp ports bound (``bound/``).
    host : str
        tcp bind host, loopback by default. tcp endpoints are port 0: each binder takes a free port
        when it binds and reports it (`Endpoints.bound`).
    """
    if transport == "ipc":
        folder = Path(run_dir) if run_dir is not None else Path(tempfile.mkdtemp(prefix="gs-"))
        folder.mkdir(parents=True, exist_ok=True)
        eps = {n: f"ipc://{folder / n}.sock" for n in ENDPOINT_NAMES}
        if any(len(e) > 100 for e in eps.values()):
            folder = Path(tempfile.mkdtemp(prefix="gs-"))
            eps = {n: f"ipc://{folder / n}.sock" for n in ENDPOINT_NAMES}
        return Endpoints(**eps)
    if transport == "tcp":
        folder = Path(run_dir) if run_dir is not None else Path(tempfile.mkdtemp(prefix="gs-"))
        return Endpoints(**{n: f"tcp://{host}:0" for n in ENDPOINT_NAMES}, bound_dir=str(folder / "bound"))
    raise bad_value("stream.transport", transport, "use 'ipc' or 'tcp'")


def make_socket(
    ctx: zmq.Context,
    kind: int,
    *,
    hwm: int,
    bind: str | None = None,
    connect: str | None = None,
    identity: bytes | None = None,
    keys: CurveKeys | None = None,
) -> zmq.Socket:
    """A socket with explicit small high-water marks and linger 0, bound or connected.

    Parameters
    ----------
    ctx : zmq.Context
    kind : int
        ``zmq.PUSH``, ``zmq.PULL``, ``zmq.ROUTER``, ``zmq.DEALER``, ``zmq.PUB``...
    hwm : int
        Send and receive high-water mark in messages (a frame may be several MiB).
    bind, connect : str, optional
        Exactly one endpoint to bind or connect.
    identity : bytes, optional
        Routing id (DEALER workers).
    keys : CurveKeys, optional
        CURVE keys: a bound socket is a CURVE server, a connected one a client (`gelstream.stream.curve`).
    """
    if (bind is None) == (connect is None):
        raise ConfigError("make_socket needs exactly one of bind= or connect=")
    sock = ctx.socket(kind)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.SNDHWM, hwm)
    sock.setsockopt(zmq.RCVHWM, hwm)
    if identity is not None:
        sock.setsockopt(zmq.IDENTITY, identity)
    if kind == zmq.ROUTER:
        sock.setsockopt(zmq.ROUTER_MANDATORY, 1)
    secure(sock, keys, binder=bind is not None)
    if bind is not None:
        if bind.startswith("ipc://"):
            path = bind[len("ipc://"):]
            if os.path.exists(path):
                os.unlink(path)  # a stale socket file from a killed run
        try:
            # port 0: the kernel picks a free port as the socket binds (read it with Endpoints.bound)
            sock.bind(bind[:-1] + "*" if random_port(bind) else bind)
        except zmq.ZMQError as err:
            sock.close(0)
            raise ConfigError(f"cannot bind {bind}: {err}: choose another endpoint or stop its user") from None
    else:
        sock.connect(connect)
    return sock


class LazySocket:
    """A connecting socket whose peer's port may be reported later (port 0, `Endpoints`).

    Until the binder of ``name`` has reported its endpoint, sends raise ``zmq.Again`` (as a full
    socket would); the first send after the report connects. For a stage that needs its peer only
    once the peer has spoken (the aggregator's confirmations to the source).
    """

    def __init__(self, ctx: zmq.Context, kind: int, *, endpoints: Endpoints, name: str, **options: object) -> None:
        self._ctx, self._kind, self._endpoints, self._name, self._options = ctx, kind, endpoints, name, options
        self.socket: zmq.Socket | None = None

    def _connected(self) -> zmq.Socket | None:
        if self.socket is None:
            ep = self._endpoints.reported(self._name)
            if ep is not None:
                self.socket = make_socket(self._ctx, self._kind, connect=ep, **self._options)  # type: ignore[arg-type]
        return self.socket

    def send_multipart(self, parts: list, flags: int = 0) -> None:
        """Send on the connected socket; ``zmq.Again`` while the peer's endpoint is unknown."""
        sock = self._connected()
        if sock is None:
            raise zmq.Again()
        sock.send_multipart(parts, flags=flags)

    def close(self, linger: int | None = None) -> None:
        """Close the socket if it was ever connected."""
        if self.socket is not None:
            self.socket.close(linger)


class HandshakeMonitor:
    """Counts connections that ended without a ZMTP handshake (random bytes sent to a port).

    zmq drops such a connection itself; this monitor makes it visible and
    counted. A connection is accepted (event value: its fd), then either
    completes its handshake or is disconnected; a disconnect of an fd that
    never completed one is a failed handshake (handshakes are matched to accepted
    connections oldest first, so a bad and a good peer connecting at the same
    instant may be confused). Call `poll` from the owner's loop.
    """

    _EVENTS = (zmq.EVENT_ACCEPTED | zmq.EVENT_HANDSHAKE_SUCCEEDED | zmq.EVENT_DISCONNECTED
               | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
               | zmq.EVENT_HANDSHAKE_FAILED_AUTH)

    def __init__(self, sock: zmq.Socket) -> None:
        self._mon = sock.get_monitor_socket(self._EVENTS)
        self._waiting: list[int] = []  # accepted fds, oldest first, not yet through the handshake
        self.failed = 0

    def poll(self) -> list[str]:
        """Drain pending events; returns a one-line description per failed handshake."""
        from zmq.utils.monitor import recv_monitor_message

        lines = []
        while self._mon.poll(0):
            ev = recv_monitor_message(self._mon)
            kind, value = ev["event"], int(ev["value"])
            _log.debug("monitor %s %s (waiting %s)", kind, value, self._waiting)
            if kind == zmq.EVENT_ACCEPTED:
                self._waiting.append(value)
            elif kind == zmq.EVENT_HANDSHAKE_SUCCEEDED and self._waiting:
                self._waiting.pop(0)
            elif kind == zmq.EVENT_DISCONNECTED and value in self._waiting:
                self._waiting.remove(value)
                self.failed += 1
                where = ev["endpoint"].decode(errors="replace")
                lines.append(f"handshake failed on {where} (not a ZMTP peer, or without the run's keys)")
        return lines

    def close(self) -> None:
        """Close the monitor socket."""
        self._mon.close(0)


class Liveness:
    """Last-seen times of peers; a peer silent for ``timeout_s`` is dead."""

    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = float(timeout_s)
        self._seen: dict[str, float] = {}

    def saw(self, peer: str, now: float | None = None) -> None:
        """Record that ``peer`` spoke."""
        self._seen[peer] = time.monotonic() if now is None else now

    def forget(self, peer: str) -> None:
        """Stop tracking ``peer``."""
        self._seen.pop(peer, None)

    def dead(self, now: float | None = None) -> list[str]:
        """Peers silent for longer than the timeout."""
        now = time.monotonic() if now is None else now
        return [p for p, t in self._seen.items() if now - t > self.timeout_s]

    def alive(self, now: float | None = None) -> list[str]:
        """Peers heard from within the timeout."""
        now = time.monotonic() if now is None else now
        return [p for p, t in self._seen.items() if now - t <= self.timeout_s]


class Ticker:
    """True once every ``period_s`` (for heartbeats in a poll loop)."""

    def __init__(self, period_s: float) -> None:
        self.period_s = float(period_s)
        self._next = 0.0

    def due(self) -> bool:
        """Whether the period has passed since the last time this returned True."""
        now = time.monotonic()
        if now >= self._next:
            self._next = now + self.period_s
            return True
        return False


def gaps(seen: Iterable[int], expected: int | None = None) -> list[list[int]]:
    """Missing sequence ranges ``[first, last]`` (inclusive) in ``0..expected-1``.

    Parameters
    ----------
    seen : iterable of int
        Sequence numbers received.
    expected : int, optional
        How many there should be (``max(seen)+1`` if None).
    """
    got = sorted(set(seen))
    n = expected if expected is not None else (got[-1] + 1 if got else 0)
    out: list[list[int]] = []
    prev = -1
    for s in [*(g for g in got if g < n), n]:
        if s > prev + 1:
            out.append([prev + 1, s - 1])
        prev = s
    return out
