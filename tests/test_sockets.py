"""Socket factories, endpoints, liveness, gap reporting, and the handshake-failure monitor."""

from __future__ import annotations

import socket as pysocket
import time

import pytest
import zmq

from gelstream.errors import ConfigError
from gelstream.stream.sockets import (
    Endpoints,
    HandshakeMonitor,
    Liveness,
    Ticker,
    default_endpoints,
    gaps,
    make_socket,
)


def test_endpoints_round_trip_and_refuse_bad_forms():
    eps = Endpoints(work="tcp://127.0.0.1:5000", collect="ipc:///tmp/x.sock", events="tcp://127.0.0.1:5002")
    assert Endpoints.parse(eps.as_arg()) == eps
    with pytest.raises(ConfigError, match="add events=URL"):
        Endpoints.parse("work=tcp://127.0.0.1:1,collect=tcp://127.0.0.1:2")
    with pytest.raises(ConfigError, match="ipc://PATH or tcp://HOST:PORT"):
        Endpoints.parse("work=http://x,collect=tcp://127.0.0.1:2,events=tcp://127.0.0.1:3")
    with pytest.raises(ConfigError, match="--endpoints"):
        Endpoints.parse("nonsense")


def test_default_endpoints_are_ipc_in_the_run_folder_or_loopback_tcp(tmp_path):
    ipc = default_endpoints(transport="ipc", run_dir=tmp_path)
    assert all(getattr(ipc, n).startswith(f"ipc://{tmp_path}") for n in ("work", "collect", "events"))
    tcp = default_endpoints(transport="tcp", run_dir=tmp_path)
    # no port is chosen in advance: each binder takes one as it binds and reports it in the run folder
    assert [getattr(tcp, n) for n in ("work", "collect", "events")] == ["tcp://127.0.0.1:0"] * 3
    assert tcp.bound_dir == str(tmp_path / "bound")
    assert Endpoints.parse(tcp.as_arg()) == tcp
    with pytest.raises(ConfigError, match=r"stream\.transport"):
        default_endpoints(transport="udp")


def test_port_zero_is_bound_at_once_reported_and_resolved_by_the_peers(tmp_path):
    """A binder of tcp://127.0.0.1:0 gets its port from the kernel as it binds; connecting stages read its report."""
    eps = default_endpoints(transport="tcp", run_dir=tmp_path)
    ctx = zmq.Context()
    try:
        pull = make_socket(ctx, zmq.PULL, hwm=2, bind=eps.collect)
        got = eps.bound("collect", pull)
        port = int(got.collect.rsplit(":", 1)[1])
        assert port > 0 and got.work == eps.work  # only the bound one changes
        assert (tmp_path / "bound" / "collect").read_text() == got.collect
        # the socket really listens there, on loopback only
        with pysocket.create_connection(("127.0.0.1", port), timeout=2):
            pass
        # a peer started with the port-0 endpoints connects to the reported port and its message arrives
        push = make_socket(ctx, zmq.PUSH, hwm=2, connect=eps.resolve("collect", timeout_s=1))
        push.send(b"hello")
        assert pull.poll(5000) and pull.recv() == b"hello"
        # the other ports have no binder yet: a peer waits, then says which stage to start
        with pytest.raises(ConfigError, match="start the stage that binds work"):
            eps.resolve("work", timeout_s=0.2)
        with pytest.raises(ConfigError, match="stopped"):
            eps.resolve("work", timeout_s=30, stop=True)
        # port 0 without a report folder cannot be connected to
        bare = Endpoints(work="tcp://127.0.0.1:0", collect="tcp://127.0.0.1:0", events="tcp://127.0.0.1:0")
        with pytest.raises(ConfigError, match="bound=DIR"):
            bare.resolve("work")
        push.close(0)
        pull.close(0)
    finally:
        ctx.term()


def test_sockets_have_small_explicit_hwm_and_linger_zero(tmp_path):
    ctx = zmq.Context()
    try:
        s = make_socket(ctx, zmq.PUSH, hwm=3, bind=f"ipc://{tmp_path}/a.sock")
        assert s.getsockopt(zmq.SNDHWM) == 3 and s.getsockopt(zmq.RCVHWM) == 3
        assert s.getsockopt(zmq.LINGER) == 0
        r = make_socket(ctx, zmq.ROUTER, hwm=2, bind="tcp://127.0.0.1:0")
        assert r.getsockopt(zmq.SNDHWM) == 2
        with pytest.raises(ConfigError, match="exactly one"):
            make_socket(ctx, zmq.PULL, hwm=1)
        s.close(0)
        r.close(0)
    finally:
        ctx.term()


def test_push_blocks_at_the_hwm_instead_of_dropping(tmp_path):
    """The lossless path: with no reader, a PUSH accepts about 2 x HWM messages, then refuses (never drops)."""
    ctx = zmq.Context()
    ep = f"ipc://{tmp_path}/b.sock"
    try:
        pull = make_socket(ctx, zmq.PULL, hwm=2, bind=ep)
        push = make_socket(ctx, zmq.PUSH, hwm=2, connect=ep)
        sent = 0
        t_end = time.monotonic() + 5
        while time.monotonic() < t_end:
            try:
                push.send(str(sent).encode(), flags=zmq.NOBLOCK)
                sent += 1
            except zmq.Again:
                if sent:
                    break
                time.sleep(0.01)
        assert 2 <= sent <= 8
        got = []
        while pull.poll(200):
            got.append(int(pull.recv()))
        assert got == list(range(sent))
        push.close(0)
        pull.close(0)
    finally:
        ctx.term()


def test_gaps_reports_missing_ranges_inclusive():
    assert gaps([0, 1, 2, 3]) == []
    assert gaps([0, 1, 4, 5, 9], expected=12) == [[2, 3], [6, 8], [10, 11]]
    assert gaps([], expected=3) == [[0, 2]]
    assert gaps([3, 1, 1, 0]) == [[2, 2]]


def test_liveness_declares_silent_peers_dead():
    live = Liveness(1.0)
    live.saw("a", now=10.0)
    live.saw("b", now=10.8)
    assert live.dead(now=11.5) == ["a"] and live.alive(now=11.5) == ["b"]
    live.forget("a")
    assert live.dead(now=20.0) == ["b"]


def test_ticker_fires_once_per_period():
    t = Ticker(0.2)
    assert t.due() and not t.due()
    time.sleep(0.25)
    assert t.due()


@pytest.mark.parametrize("payload", [b"GET / HTTP/1.1\r\nHost: x\r\n\r\n", bytes(range(256)) * 4, b"\xff" * 64])
def test_random_bytes_to_a_port_are_counted_and_the_socket_keeps_working(payload):
    ctx = zmq.Context()
    pull = make_socket(ctx, zmq.PULL, hwm=4, bind="tcp://127.0.0.1:0")
    mon = HandshakeMonitor(pull)
    push = None
    try:
        ep = pull.getsockopt(zmq.LAST_ENDPOINT).decode()
        push = make_socket(ctx, zmq.PUSH, hwm=4, connect=ep)  # a good peer before and after
        push.send(b"before")
        assert pull.poll(5000) and pull.recv() == b"before"
        with pysocket.create_connection(("127.0.0.1", int(ep.rsplit(":", 1)[1])), timeout=2) as raw:
            raw.sendall(payload)
            time.sleep(0.2)
        lines: list[str] = []
        t_end = time.monotonic() + 5
        while not lines and time.monotonic() < t_end:
            lines += mon.poll()
            time.sleep(0.05)
        assert mon.failed == 1 and "handshake failed" in lines[0]
        push.send(b"still here")
        assert pull.poll(5000) and pull.recv() == b"still here"
        assert mon.poll() == [] and mon.failed == 1
    finally:
        mon.close()
        if push is not None:
            push.close(0)
        pull.close(0)
        ctx.term()
