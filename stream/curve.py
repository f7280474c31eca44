"""CURVE authentication of the pipeline's tcp sockets (`zmq.auth`): one implementation for every stage.

Keys folder layout (``gelstream keys DIR`` makes one; a run on one host makes
an ephemeral one in its private run folder)::

    DIR/server.key            public key of the binders (source ``work``, aggregator ``collect``/``events``)
    DIR/server.key_secret     its secret: only on the hosts that bind (mode 0600)
    DIR/client.key            public key of the connecting peers (workers, viewers, the other stages)
    DIR/client.key_secret     its secret: on every host that connects (mode 0600)
    DIR/authorized/*.key      the client public keys the binders accept (client.key is copied here;
                              add another host's own client.key to let it in)

A binder runs a ZAP authenticator that accepts only the keys in
``authorized/``: a peer without them cannot complete the handshake, so it
gets no pair, cannot inject a result or a run-stop, and reads nothing. Its
failed handshakes are counted (``bad_handshakes``).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import zmq

from gelstream.errors import ConfigError

if TYPE_CHECKING:
    from zmq.auth.thread import ThreadAuthenticator
# zmq.auth (asyncio with it: ~50 ms) is imported where keys are used: an ipc run, the local default, never needs it


@dataclass(frozen=True)
class CurveKeys:
    """The keys one stage needs: the server's public key always; secrets as its role requires."""

    folder: Path
    server_public: bytes
    server_secret: bytes | None
    client_public: bytes
    client_secret: bytes
    authorized: Path


def create_keys(folder: str | Path, *, overwrite: bool = False) -> Path:
    """Make a keys folder (layout in the module docstring); secrets and the folder are private to this user.

    Raises
    ------
    ConfigError
        When ``folder`` already holds keys and ``overwrite`` is not set.
    """
    path = Path(folder)
    if (path / "server.key").exists() and not overwrite:
        raise ConfigError(f"{path} already holds keys: choose another folder or pass --overwrite "
                          "(every host would then need the new keys)")
    path.mkdir(parents=True, exist_ok=True)
    os.chmod(path, 0o700)
    for name in ("server", "client"):
        for suffix in (".key", ".key_secret"):
            (path / f"{name}{suffix}").unlink(missing_ok=True)
        import zmq.auth

        zmq.auth.create_certificates(str(path), name)
        os.chmod(path / f"{name}.key_secret", 0o600)
    authorized = path / "authorized"
    authorized.mkdir(exist_ok=True)
    shutil.copy(path / "client.key", authorized / "client.key")
    return path


def load_keys(folder: str | Path, *, binder: bool) -> CurveKeys:
    """Read a keys folder for a stage; ``binder`` stages need the server's secret too.

    Raises
    ------
    ConfigError
        Naming the missing or unreadable file and how to make the folder.
    """
    path = Path(folder)
    needed = ["server.key", "client.key_secret"] + (["server.key_secret"] if binder else [])
    for name in needed:
        if not (path / name).is_file():
            raise ConfigError(f"keys folder {path} has no {name}: make one with `gelstream keys DIR` and copy it "
                              "to every host (server.key_secret only where the source and aggregator run)")
    import zmq.auth

    try:
        server_public, _ = zmq.auth.load_certificate(str(path / "server.key"))
        client_public, client_secret = zmq.auth.load_certificate(str(path / "client.key_secret"))
        server_secret = zmq.auth.load_certificate(str(path / "server.key_secret"))[1] if binder else None
    except (OSError, ValueError) as err:
        raise ConfigError(f"keys folder {path}: cannot read the certificates ({err}): make it again with "
                          "`gelstream keys DIR`") from None
    if client_secret is None or (binder and server_secret is None):
        raise ConfigError(f"keys folder {path}: a *.key_secret file holds no secret key: make it again")
    return CurveKeys(path, server_public, server_secret, client_public, client_secret, path / "authorized")


def secure(sock: zmq.Socket, keys: CurveKeys | None, *, binder: bool) -> None:
    """Set a socket's CURVE options (before bind/connect); no-op without keys."""
    if keys is None:
        return
    if binder:
        if keys.server_secret is None:
            raise ConfigError("this stage binds a socket but its keys have no server secret (server.key_secret)")
        sock.curve_server = True
        sock.curve_publickey = keys.server_public
        sock.curve_secretkey = keys.server_secret
    else:
        sock.curve_serverkey = keys.server_public
        sock.curve_publickey = keys.client_public
        sock.curve_secretkey = keys.client_secret


def start_authenticator(ctx: zmq.Context, keys: CurveKeys | None) -> ThreadAuthenticator | None:
    """Start the ZAP handler of a binding stage: only the public keys in ``authorized/`` get in."""
    if keys is None:
        return None
    from zmq.auth.thread import ThreadAuthenticator

    auth = ThreadAuthenticator(ctx, log=None)
    auth.start()
    auth.configure_curve(domain="*", location=str(keys.authorized))
    return auth
