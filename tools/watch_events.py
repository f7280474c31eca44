"""Print a run's events as they arrive: a small subscriber a microscope controller can copy.

Usage::

    python -m gelstream.tools.watch_events --out OUT          # the run writing into OUT (reads OUT/endpoints.json)
    python -m gelstream.tools.watch_events tcp://127.0.0.1:5557 [--kinds detachment,uncaging] [--json]
        [--count N] [--timeout-s 600]

It subscribes to the aggregator's ``events`` (XPUB) endpoint, topics ``run_start``, ``event`` and
``run_stop`` (stream/PROTOCOL.md, "Live events"), prints one line per event (``--json``: the event
document as one JSON line, for a program to read), and ends at the run's ``run_stop``, after ``--count``
events, or after ``--timeout-s`` without any message. A message it cannot decode is counted and skipped.
The PUB topic is lossy by design (a subscriber that is too slow loses messages, never the run); run.h5
``/events`` keeps every event.

Exit status: 0 when the run stopped (or ``--count`` was reached), 3 on a timeout.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import zmq

from gelstream.errors import GelstreamError, bad_value
from gelstream.stream.messages import decode

TOPICS = (b"run_start", b"event", b"run_stop")
EXIT_TIMEOUT = 3


def endpoint_of_run(out_dir: str | Path, *, wait_s: float = 30.0) -> str:
    """The ``events`` endpoint of the run writing into ``out_dir`` (waits up to ``wait_s`` for it to start)."""
    path = Path(out_dir) / "endpoints.json"
    deadline = time.monotonic() + wait_s
    while not path.exists():
        if time.monotonic() > deadline:
            raise bad_value("--out", str(out_dir), f"no {path.name} there after {wait_s:g} s: start the run first "
                            "(gelstream run/replay/demo --out DIR) or give the events endpoint")
        time.sleep(0.1)
    return str(json.loads(path.read_text())["events"])


def format_event(doc: dict[str, Any]) -> str:
    """One line for an event document."""
    return (f"{doc['event']:<15} frame {doc['frame']:>5} (emitted at {doc['emitted_frame']:>5})  "
            f"t = {doc['time_s']:9.1f} s  confidence {doc['confidence']:.2f}  {doc.get('detail', '')}")


def watch(
    endpoint: str,
    *,
    on_event: Callable[[dict[str, Any]], None],
    kinds: Iterable[str] | None = None,
    count: int | None = None,
    timeout_s: float = 600.0,
    on_other: Callable[[str, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Subscribe to ``endpoint`` and call ``on_event(doc)`` for each event, until the run stops.

    Parameters
    ----------
    endpoint : str
        The aggregator's ``events`` endpoint (``tcp://HOST:PORT`` or ``ipc://PATH``).
    on_event : callable
        Called with each event document (``event``, ``frame``, ``emitted_frame``, ``time_s``,
        ``confidence``, ``detail``, ``run_id``).
    kinds : iterable of str, optional
        Only these event kinds (default: all).
    count : int, optional
        Stop after this many events.
    timeout_s : float
        Stop after this long without any message, s.
    on_other : callable, optional
        Called with ``(kind, doc)`` for ``run_start`` and ``run_stop``.

    Returns
    -------
    dict
        ``events`` (how many were passed on), ``bad_messages``, ``stopped`` (the run_stop was seen),
        ``timed_out``.
    """
    wanted = set(kinds) if kinds is not None else None
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    for topic in TOPICS:
        sub.setsockopt(zmq.SUBSCRIBE, topic)
    sub.connect(endpoint)
    out = {"events": 0, "bad_messages": 0, "stopped": False, "timed_out": False}
    last = time.monotonic()
    try:
        while count is None or out["events"] < count:
            if not sub.poll(200):
                if time.monotonic() - last > timeout_s:
                    out["timed_out"] = True
                    break
                continue
            last = time.monotonic()
            try:
                msg = decode(sub.recv_multipart(copy=False))
            except GelstreamError:
                out["bad_messages"] += 1
                continue
            doc = msg.header.model_dump(mode="json")
            if msg.kind == "event":
                if wanted is None or doc["event"] in wanted:
                    out["events"] += 1
                    on_event(doc)
            elif on_other is not None:
                on_other(msg.kind, doc)
            if msg.kind == "run_stop":
                out["stopped"] = True
                break
    finally:
        sub.close(0)
        ctx.term()
    return out


def main(argv: list[str] | None = None) -> int:
    """Command line: print the events of one run."""
    ap = argparse.ArgumentParser(prog="watch_events", description=__doc__.split("\n\n")[0])
    ap.add_argument("endpoint", nargs="?", help="the aggregator's events endpoint (tcp://... or ipc://...)")
    ap.add_argument("--out", type=Path, help="or: the --out folder of the run (its endpoints.json)")
    ap.add_argument("--kinds", default=None, help="comma-separated event kinds to print (default: all)")
    ap.add_argument("--json", action="store_true", help="one JSON document per event line")
    ap.add_argument("--count", type=int, default=None, help="stop after this many events")
    ap.add_argument("--timeout-s", type=float, default=600.0, help="stop after this long without a message")
    a = ap.parse_args(argv)
    try:
        if (a.endpoint is None) == (a.out is None):
            raise bad_value("endpoint", a.endpoint, "give the events endpoint or --out DIR (one of them)")
        if a.count is not None and a.count < 1:
            raise bad_value("--count", a.count, "give a positive number of events")
        endpoint = a.endpoint or endpoint_of_run(a.out)

        def show(doc: dict[str, Any]) -> None:
            print(json.dumps(doc) if a.json else format_event(doc), flush=True)

        def other(kind: str, doc: dict[str, Any]) -> None:
            if a.json:
                return
            if kind == "run_start":
                print(f"run {doc['run_id']}: {doc.get('n_frames') or 'live'} frames, {doc['interval_s']:g} s apart",
                      flush=True)
            else:
                print(f"run {doc['run_id']} stopped: {doc['reason']}", flush=True)

        kinds = [k.strip() for k in a.kinds.split(",") if k.strip()] if a.kinds else None
        res = watch(endpoint, on_event=show, kinds=kinds, count=a.count, timeout_s=a.timeout_s, on_other=other)
    except GelstreamError as err:
        print(f"watch_events: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    if res["bad_messages"]:
        print(f"watch_events: {res['bad_messages']} undecodable message(s) skipped", file=sys.stderr)
    if res["timed_out"]:
        print(f"watch_events: no message for {a.timeout_s:g} s: stopped", file=sys.stderr)
        return EXIT_TIMEOUT
    return 0


if __name__ == "__main__":
    sys.exit(main())
