"""CURVE on tcp: only the run's peers are heard (real processes, real sockets on 127.0.0.1).

Before: a rogue DEALER that sent `ready` took 98 of 120 raw frames, and a forged `run_stop` on `collect`
ended a run at 16 of 120 pairs with rc 0 'completed'.
"""

from __future__ import annotations

import json
import re
import stat
import subprocess
import sys
import time

import pytest
import zmq
import zmq.auth

from gelstream.errors import ConfigError
from gelstream.stream import messages as m
from gelstream.stream.curve import create_keys, load_keys
from gelstream.stream.scene import scene_from_dict
from gelstream.stream.sinks.readback import read_h5
from gelstream.tests.stream_helpers import stage_endpoints, stop, wait_for, write_scene


def test_a_keys_folder_has_the_documented_layout_and_private_secrets(tmp_path):
    folder = create_keys(tmp_path / "keys")
    for name in ("server.key", "server.key_secret", "client.key", "client.key_secret", "authorized/client.key"):
        assert (folder / name).is_file(), name
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    for name in ("server.key_secret", "client.key_secret"):
        assert stat.S_IMODE((folder / name).stat().st_mode) == 0o600
    keys = load_keys(folder, binder=True)
    assert len(keys.server_public) == 40 and keys.server_secret is not None
    with pytest.raises(ConfigError, match="already holds keys"):
        create_keys(folder)


def test_a_worker_host_without_the_server_secret_cannot_bind(tmp_path):
    folder = create_keys(tmp_path / "keys")
    (folder / "server.key_secret").unlink()
    load_keys(folder, binder=False)  # a worker needs no server secret
    with pytest.raises(ConfigError, match=r"server\.key_secret"):
        load_keys(folder, binder=True)


def test_binding_beyond_loopback_needs_keys_or_an_explicit_insecure():
    base = {"interval_s": 1.0, "source": {"kind": "synthetic"}}
    with pytest.raises(ConfigError, match="keys_dir"):
        scene_from_dict({**base, "stream": {"transport": "tcp", "host": "0.0.0.0"}})
    assert not scene_from_dict({**base, "stream": {"transport": "tcp", "host": "0.0.0.0", "insecure": True}}
                               ).stream.uses_curve()
    assert scene_from_dict({**base, "stream": {"transport": "tcp"}}).stream.uses_curve()
    assert not scene_from_dict(base).stream.uses_curve()  # ipc: the socket files are private to the run folder



def test_peers_without_the_runs_keys_get_nothing_and_inject_nothing(tmp_path):
    scene = write_scene(tmp_path, n_frames=30, pacing="realtime", interval_s=0.15, transport="tcp", rerun=False,
                        peer_timeout_s=5.0)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True)
    ctx = zmq.Context()
    rogue_keys = [zmq.curve_keypair() for _ in range(2)]
    received = 0
    socks = []
    try:
        log = out / "run.log"
        wait_for(lambda: log.exists() and "first worker" in log.read_text(), timeout_s=60, what="the run to start")
        eps = stage_endpoints(log)
        run_id = re.search(r"run (\d{8}T\d{6}Z-[0-9a-f]+)", log.read_text())
        run_id = run_id.group(1) if run_id else "x"
        plain_dealer = ctx.socket(zmq.DEALER)  # no CURVE at all
        curve_dealer = ctx.socket(zmq.DEALER)  # CURVE, but a key pair the run never authorised
        forger = ctx.socket(zmq.PUSH)  # tries to end the run early
        server_public = b"0" * 40  # a rogue does not have the server key; try with a guess as well
        curve_dealer.curve_serverkey = server_public
        curve_dealer.curve_publickey, curve_dealer.curve_secretkey = rogue_keys[0]
        for s, ep in ((plain_dealer, eps["work"]), (curve_dealer, eps["work"]), (forger, eps["collect"])):
            s.setsockopt(zmq.LINGER, 0)
            s.setsockopt(zmq.SNDTIMEO, 200)
            s.connect(ep)
            socks.append(s)
        ready = m.encode(m.Ready(run_id=run_id, worker="rogue", credit=100))
        forged = m.encode(m.RunStop(run_id=run_id, reason="completed", wall_time=time.time(), expected_seqs=3))
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            for s, parts in ((plain_dealer, ready), (curve_dealer, ready), (forger, forged)):
                try:
                    s.send_multipart(parts)
                except zmq.Again:
                    pass
            for s in (plain_dealer, curve_dealer):
                while s.poll(0):
                    s.recv_multipart()
                    received += 1
            time.sleep(0.05)
        output, _ = proc.communicate(timeout=120)
    finally:
        for s in socks:
            s.close(0)
        ctx.term()
        stop(proc)
    assert received == 0, "a peer without the run's keys was given pairs"
    assert proc.returncode == 0, output
    h5 = read_h5(out / "run.h5")
    doc = h5["attrs"]["run_stop"]
    assert doc["reason"] == "completed" and doc["gaps"] == [] and doc["counts"]["frames_recorded"] == 30
    assert h5["frames"]["n_images"] == 30
    assert doc["counts"].get("aggregator_bad_handshakes", doc["counts"].get("bad_handshakes", 0)) > 0, doc["counts"]
    assert "Traceback" not in log.read_text()


def test_a_run_on_a_keys_folder_made_by_the_cli_completes(tmp_path):
    """The multi-host set-up: `gelstream keys DIR`, and the scene names it (every stage then loads it)."""
    keys = tmp_path / "keys"
    subprocess.run([sys.executable, "-m", "gelstream", "keys", str(keys)], check=True, capture_output=True,
                   timeout=60)
    scene = write_scene(tmp_path, n_frames=8, transport="tcp", rerun=False, peer_timeout_s=5.0)
    scene.write_text(scene.read_text().replace("[stream]\n", f"[stream]\nkeys_dir = {json.dumps(str(keys))}\n"))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(out)],
                          capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    h5 = read_h5(out / "run.h5")
    assert h5["attrs"]["run_stop"]["reason"] == "completed" and h5["frames"]["n_images"] == 8
