"""Render a ``run.rrd`` in rerun's web viewer in headless Chromium and save PNG screenshots.

Usage::

    .venv/bin/python -m gelstream.tools.snapshot_viewer demo-out/run.rrd --out docs/figures/viewer.png \
        [--width 1600 --height 1000] [--timeout-s 180] [--json timing.json]

How (everything on 127.0.0.1):

1. The rerun-sdk's own viewer server: ``rerun RUN.rrd --web-viewer --bind 127.0.0.1
   --web-viewer-port P --port G`` (the CLI shipped with rerun-sdk; ``--bind`` puts both
   its web server and its gRPC proxy on loopback; without it they listen on 0.0.0.0).
2. Chromium (Debian package ``chromium``) headless with software WebGL: ``--headless=new
   --use-angle=swiftshader --enable-unsafe-swiftshader --ignore-gpu-blocklist`` (SwiftShader is
   Chromium's CPU renderer; without ``--enable-unsafe-swiftshader`` Chromium >= 137 refuses
   WebGL on it, and the viewer shows an error instead of the recording), plus ``--no-sandbox``
   when run as root and ``--disable-dev-shm-usage`` in containers.
3. The page opens the recording over plain HTTP (default ``--source http``: this tool serves the
   file's folder on 127.0.0.1 with a CORS header, ``?url=http://127.0.0.1:H/run.rrd``) or through
   the CLI's gRPC proxy (``--source grpc``, ``?url=rerun+http://127.0.0.1:G/proxy``); it is driven
   over the DevTools protocol (``websocket-client``: the stdlib has no websocket): navigate, then
   screenshot every second (``--frames-dir`` keeps them). ``first_content_s``: the first shot that
   shows the viewer with data (many colours, not the one-colour loading screen); ``settled_s``: two
   shots in a row the same. The PNG is taken when it has settled.

What made the demo "load" in minutes before (measured 16:10 UTC, quiet machine): the data were all in
the viewer after ~14 s, but its time cursor started at the first frame and *played* the recording at
1× (under software WebGL each step re-renders every view; after 150 s it had reached t = −3.5 s of a
108 s run), so it never settled. The blueprint now opens at the latest frame (``TimePanel``
``play_state="following"`` on the ``frame`` timeline): the same demo settles in ~22 s, the data show
after ~14 s.

``rerun analytics disable`` once on the machine stops the viewer's usage analytics.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

CHROMIUM_FLAGS = (
    "--headless=new",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--disable-dev-shm-usage",
    "--no-first-run",
    "--no-default-browser-check",
    "--hide-scrollbars",
    "--mute-audio",
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                return
        except OSError:
            time.sleep(0.2)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout_s:g} s")


def _rerun_cli() -> str:
    here = Path(sys.executable).parent / "rerun"
    found = str(here) if here.exists() else shutil.which("rerun")
    if not found:
        raise SystemExit("the rerun CLI (from rerun-sdk) was not found next to this Python or on PATH")
    return found


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    raise SystemExit("no Chromium: install the Debian package: apt-get install -y chromium")


class _Page:
    """A minimal DevTools-protocol client for one page."""

    def __init__(self, ws_url: str) -> None:
        import websocket  # websocket-client

        self.ws = websocket.create_connection(ws_url, timeout=240, suppress_origin=True)  # software WebGL is slow
        self.n = 0

    def call(self, method: str, **params: object) -> dict:
        self.n += 1
        self.ws.send(json.dumps({"id": self.n, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self.n:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def close(self) -> None:
        self.ws.close()


def _looks_loaded(png: bytes) -> tuple[bool, np.ndarray]:
    import cv2

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    small = img[::4, ::4].reshape(-1, 3).astype(np.int32) // 16
    colours = len(np.unique(small[:, 0] * 256 + small[:, 1] * 16 + small[:, 2]))
    return colours > 60, img


def _serve_file(rrd: Path) -> tuple[Any, int]:
    """Serve ``rrd``'s folder over HTTP on 127.0.0.1 with CORS (the viewer's page is on another port)."""
    import functools
    import http.server
    import threading

    class Handler(http.server.SimpleHTTPRequestHandler):
        def end_headers(self) -> None:
            self.send_header("Access-Control-Allow-Origin", "*")
            super().end_headers()

        def log_message(self, *args: object) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0),
                                             functools.partial(Handler, directory=str(rrd.parent)))  # fmt: skip
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, server.server_address[1]


def snapshot(rrd: Path, out: Path, *, width: int = 1600, height: int = 1000, timeout_s: float = 300.0,
             settle_s: float = 3.0, source: str = "http",
             frames_dir: Path | None = None) -> dict[str, float]:  # fmt: skip
    """Screenshot the web viewer showing ``rrd``; returns ``first_content_s``, ``settled_s`` and the size.

    Raises
    ------
    TimeoutError
        The viewer did not show the recording within ``timeout_s``.
    """
    web, grpc, devtools = _free_port(), _free_port(), _free_port()
    procs: list[subprocess.Popen] = []
    servers: list[Any] = []
    profile = tempfile.mkdtemp(prefix="gelstream-chromium-")
    try:
        procs.append(subprocess.Popen([_rerun_cli(), str(rrd), "--web-viewer", "--bind", "127.0.0.1",
                                       "--web-viewer-port", str(web), "--port", str(grpc)],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                      env={**os.environ, "BROWSER": "true"},
                                      start_new_session=True))  # fmt: skip
        _wait_port(web, 30)
        flags = [*CHROMIUM_FLAGS, f"--window-size={width},{height}", f"--remote-debugging-port={devtools}",
                 "--remote-debugging-address=127.0.0.1", f"--user-data-dir={profile}"]  # fmt: skip
        if os.geteuid() == 0:
            flags.append("--no-sandbox")
        procs.append(subprocess.Popen([_chromium(), *flags, "about:blank"], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, start_new_session=True))  # fmt: skip
        _wait_port(devtools, 30)
        targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{devtools}/json/list", timeout=10).read())
        page = _Page(next(t for t in targets if t["type"] == "page")["webSocketDebuggerUrl"])
        page.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1,
                  mobile=False)  # fmt: skip
        if source == "http":
            server, http_port = _serve_file(rrd)
            servers.append(server)
            data_url = f"http://127.0.0.1:{http_port}/{urllib.parse.quote(rrd.name)}"
        else:
            data_url = f"rerun+http://127.0.0.1:{grpc}/proxy"
        t0 = time.monotonic()
        page.call("Page.navigate", url=f"http://127.0.0.1:{web}/?url={urllib.parse.quote(data_url, safe='')}")
        last = None
        load_s = first_s = None
        while time.monotonic() - t0 < timeout_s:
            time.sleep(1.0)
            png = page.screenshot()
            if frames_dir is not None:
                frames_dir.mkdir(parents=True, exist_ok=True)
                (frames_dir / f"t{time.monotonic() - t0:05.1f}.png").write_bytes(png)
            loaded, img = _looks_loaded(png)
            if loaded and first_s is None:
                first_s = time.monotonic() - t0
            if loaded and last is not None and last.shape == img.shape and np.abs(
                    last.astype(int) - img).mean() < 0.5:  # fmt: skip
                load_s = time.monotonic() - t0 - 1.0
                break
            last = img if loaded else None
        if load_s is None:
            out.with_name(out.stem + "-timeout.png").write_bytes(page.screenshot())
            raise TimeoutError(f"the web viewer did not show {rrd} within {timeout_s:g} s")
        time.sleep(settle_s)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(page.screenshot())
        page.close()
        return {"first_content_s": round(first_s or load_s, 1), "settled_s": round(load_s, 1), "width": width,
                "height": height}  # fmt: skip
    finally:
        for p in reversed(procs):  # each in its own session: the rerun wrapper and Chromium start children
            for sig in (15, 9):
                try:
                    os.killpg(p.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    p.wait(timeout=10)
                    break
                except subprocess.TimeoutExpired:
                    continue
        for server in servers:
            server.shutdown()
        shutil.rmtree(profile, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rrd", type=Path, help="the run.rrd to show")
    ap.add_argument("--out", type=Path, default=Path("docs/figures/viewer.png"), help="PNG to write")
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=1000)
    ap.add_argument("--timeout-s", type=float, default=300.0, help="give up when the viewer has not loaded by then")
    ap.add_argument("--json", type=Path, default=None, help="also write the timing here")
    ap.add_argument("--source", choices=("http", "grpc"), default="http",
                    help="how the viewer gets the file: over HTTP (default) or the rerun CLI's gRPC proxy")
    ap.add_argument("--frames-dir", type=Path, default=None, help="keep every screenshot taken while loading here")
    args = ap.parse_args()
    if not args.rrd.is_file():
        raise SystemExit(f"{args.rrd} does not exist: give a run.rrd (gelstream demo --out DIR writes one)")
    res = snapshot(args.rrd, args.out, width=args.width, height=args.height, timeout_s=args.timeout_s,
                   source=args.source, frames_dir=args.frames_dir)
    res["source"] = args.source
    res["chunks"] = _chunks(args.rrd)
    print(f"{args.rrd}: {res['chunks']} chunks (recording); web viewer (software WebGL, headless Chromium): "
          f"data shown after {res['first_content_s']:.1f} s, settled at the run's end after {res['settled_s']:.1f} s; "
          f"wrote {args.out}")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))


def _chunks(rrd: Path) -> int:
    from rerun.chunk import RrdReader

    return sum(1 for _ in RrdReader(str(rrd)).stream())


if __name__ == "__main__":
    main()
