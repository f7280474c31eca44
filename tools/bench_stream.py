"""Throughput and latency of the stream alone (no analysis): frames/s and latency p50/p95.

Two real processes, real sockets, the real wire contract (`encode`/`decode`,
``copy=False``, the pipeline's high-water marks):

- ``push``:  PUSH -> PULL, one frame per message (source -> aggregator, worker -> aggregator);
- ``pairs``: ROUTER -> DEALER with credit 2 and a ``ready`` acknowledgement per pair, two
  frames per message (source -> worker, the pipeline's work path).

Latency is from the sender stamping the header (just before ``send``) to the
receiver having decoded the message, on one host's clock, at the maximum rate
(so it includes the queueing the high-water marks allow). Frames are uint16.

    flock /tmp/gelstream-bench.lock python -m gelstream.tools.bench_stream [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

SIZES = (512, 2048)
TRANSPORTS = ("ipc", "tcp")
MODES = ("push", "pairs")
HWM = 4
CREDIT = 2


def _frames_for(size: int, quick: bool) -> int:
    n = 1500 if size <= 512 else 150
    return max(30, n // 5) if quick else n


def _receiver(mode: str, endpoint: str, n: int, size: int, out: Any) -> None:
    import zmq

    from gelstream.stream import messages as m
    from gelstream.stream.sockets import make_socket

    ctx = zmq.Context()
    if mode == "push":
        sock = make_socket(ctx, zmq.PULL, hwm=HWM, connect=endpoint)
    else:
        sock = make_socket(ctx, zmq.DEALER, hwm=HWM, connect=endpoint, identity=b"bench-worker")
        sock.send_multipart(m.encode(m.Ready(run_id="bench", worker="bench-worker", credit=CREDIT)))
    lat = []
    t_first = t_last = None
    got = 0
    while got < n:
        if not sock.poll(30000):
            break
        msg = m.decode(sock.recv_multipart(copy=False))
        now = time.time()
        if msg.arrays["image"].shape != (size, size):
            raise RuntimeError("wrong frame received")
        lat.append(now - msg.header.wall_time)
        if mode == "pairs":
            sock.send_multipart(m.encode(m.Ready(run_id="bench", worker="bench-worker", credit=1,
                                                 done_seq=msg.header.seq)))
        got += 1
        if got == 1:
            t_first = now
        t_last = now
    out.put({"received": got, "latency_s": lat, "t_first": t_first, "t_last": t_last})
    sock.close(0)
    ctx.term()


def _send_all(mode: str, endpoint: str, n: int, size: int) -> int:
    import zmq

    from gelstream.stream import messages as m
    from gelstream.stream.sockets import make_socket

    rng = np.random.default_rng(0)
    image = rng.integers(0, 65535, (size, size), dtype=np.uint16)
    prev = rng.integers(0, 65535, (size, size), dtype=np.uint16)
    ctx = zmq.Context()
    kind = zmq.PUSH if mode == "push" else zmq.ROUTER
    sock = make_socket(ctx, kind, hwm=HWM, bind=endpoint)
    credit = 0
    ident = None
    sent = 0
    try:
        while sent < n:
            if mode == "pairs":
                while credit == 0 or sock.poll(0):
                    if not sock.poll(30000):
                        return sent
                    ident, *parts = sock.recv_multipart()
                    credit += m.decode(parts).header.credit
            named = [("image", image)] if mode == "push" else [("image", image), ("prev_image", prev)]
            cls = m.FrameHeader if mode == "push" else m.PairHeader
            extra = {} if mode == "push" else {"prev_index": sent - 1, "prev_time_s": 0.0}
            h = cls(run_id="bench", seq=sent, index=sent, time_s=float(sent), wall_time=time.time(),
                    buffers=m.buffer_specs(named), **extra)
            parts = m.encode(h, [a for _, a in named])
            if mode == "push":
                sock.send_multipart(parts, copy=False)
            else:
                sock.send_multipart([ident, *parts], copy=False)
                credit -= 1
            sent += 1
        if mode == "pairs":  # wait for the last acknowledgements before closing
            t_end = time.monotonic() + 10
            while credit < CREDIT and time.monotonic() < t_end and sock.poll(1000):
                _ident, *parts = sock.recv_multipart()
                credit += m.decode(parts).header.credit
        else:
            time.sleep(0.5)
    finally:
        sock.close(linger=2000)
        ctx.term()
    return sent


def measure(mode: str, transport: str, size: int, n: int) -> dict[str, Any]:
    """One cell of the table: run sender (this process) and receiver (a spawned process)."""
    from gelstream.stream.sockets import free_tcp_port

    folder = Path(tempfile.mkdtemp(prefix="gsb-"))
    endpoint = f"ipc://{folder}/b.sock" if transport == "ipc" else f"tcp://127.0.0.1:{free_tcp_port()}"
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    rx = ctx.Process(target=_receiver, args=(mode, endpoint, n, size, q), daemon=True)
    rx.start()
    sent = _send_all(mode, endpoint, n, size)
    res = q.get(timeout=120)
    rx.join(timeout=10)
    if rx.is_alive():
        rx.kill()
    warm = min(10, n // 5)
    lat = np.asarray(res["latency_s"][warm:]) * 1e3
    elapsed = res["t_last"] - res["t_first"] if res["received"] > 1 else float("nan")
    fps = (res["received"] - 1) / elapsed if elapsed and elapsed > 0 else float("nan")
    frames_per_msg = 1 if mode == "push" else 2
    mib = size * size * 2 * frames_per_msg / 2**20
    return {
        "mode": mode, "transport": transport, "size": size, "sent": sent, "received": res["received"],
        "msgs_per_s": fps, "frames_per_s": fps * frames_per_msg, "mib_per_s": fps * mib,
        "latency_p50_ms": float(np.percentile(lat, 50)), "latency_p95_ms": float(np.percentile(lat, 95)),
    }


def table(rows: list[dict[str, Any]]) -> str:
    """The results as a fixed-width text table."""
    head = (f"{'mode':<6} {'transport':<9} {'frame':>10} {'msgs':>6} {'msg/s':>8} {'frames/s':>9} {'MiB/s':>8} "
            f"{'p50 ms':>8} {'p95 ms':>8}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['mode']:<6} {r['transport']:<9} {str(r['size']) + '² u16':>10} {r['received']:>6} "
            f"{r['msgs_per_s']:>8.1f} {r['frames_per_s']:>9.1f} {r['mib_per_s']:>8.1f} "
            f"{r['latency_p50_ms']:>8.2f} {r['latency_p95_ms']:>8.2f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Measure every (mode, transport, size) and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames (a smoke run)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results as JSON here")
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES), help="frame sides, px")
    parser.add_argument("--repeat", type=int, default=3, help="runs per cell; the table shows medians")
    args = parser.parse_args(argv)
    rows = []
    for size in args.sizes:
        for mode in MODES:
            for transport in TRANSPORTS:
                reps = [measure(mode, transport, size, _frames_for(size, args.quick)) for _ in range(args.repeat)]
                row = dict(reps[0])
                for key in ("msgs_per_s", "frames_per_s", "mib_per_s", "latency_p50_ms", "latency_p95_ms"):
                    row[key] = float(np.median([r[key] for r in reps]))
                row["repeats"] = args.repeat
                rows.append(row)
    import zmq

    print(f"stream alone, median of {args.repeat} runs per cell, HWM {HWM}, credit {CREDIT}; "
          f"pyzmq {zmq.__version__}, libzmq {zmq.zmq_version()}, "
          f"{platform.machine()}, {mp.cpu_count()} cores")
    print("push: 1 frame/msg (to the aggregator); pairs: 2 frames/msg, ROUTER->DEALER with credit (to a worker)")
    print(table(rows))
    for size in args.sizes:
        for mode in MODES:
            ipc = next(r for r in rows if (r["mode"], r["transport"], r["size"]) == (mode, "ipc", size))
            tcp = next(r for r in rows if (r["mode"], r["transport"], r["size"]) == (mode, "tcp", size))
            print(f"ratio ipc/tcp msg/s, {mode} {size}²: {ipc['msgs_per_s'] / tcp['msgs_per_s']:.2f}")
    if args.json is not None:
        args.json.write_text(json.dumps({"rows": rows, "hwm": HWM, "credit": CREDIT}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
