"""Where the bus and services listen, and CURVE security for endpoints that cross hosts.

``ipc://``, ``inproc://`` and tcp on loopback are local; any other endpoint needs a
`KeyDirectory` (made by ``torquematch bus --generate-keys DIR``), which holds::

    server.key              the server's public key (every client pins it)
    server.key_secret       the server's key pair (only where a server runs)
    client.key_secret       this host's client key pair
    authorized_clients/     public keys (*.key) of the clients that servers accept
"""

from __future__ import annotations

import dataclasses
import ipaddress
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

__all__ = [
    "DEFAULT_BUS",
    "ENVIRONMENT_VARIABLE",
    "BusEndpoints",
    "BusError",
    "KeyDirectory",
    "check_endpoint",
    "is_local_endpoint",
    "require_keys_off_host",
]

ENVIRONMENT_VARIABLE = "TORQUEMATCH_BUS"
DEFAULT_BUS = "tcp://127.0.0.1:7511,tcp://127.0.0.1:7512"
"""Publishers connect to the first endpoint, subscribers to the second."""


class BusError(RuntimeError):
    """The bus cannot be set up or used (bad endpoint, missing keys, bind failure)."""


def is_local_endpoint(endpoint: str) -> bool:
    """Whether ``endpoint`` stays on this host (ipc, inproc, or tcp on a loopback address).

    ``tcp://*:port``, interface names and host names other than ``localhost`` count as
    crossing hosts.
    """
    scheme, _, rest = endpoint.partition("://")
    if scheme in ("ipc", "inproc"):
        return True
    if scheme != "tcp":
        return False
    address = rest.rpartition(";")[2]
    host = address.rpartition(":")[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_endpoint(endpoint: str, what: str) -> None:
    if not isinstance(endpoint, str) or "://" not in endpoint:
        raise ValueError(f"{what}: expected an endpoint like tcp://127.0.0.1:7511, "
                         f"got {endpoint!r}")
    scheme = endpoint.partition("://")[0]
    if scheme not in ("tcp", "ipc", "inproc"):
        raise ValueError(f"{what}: unsupported transport {scheme!r} in {endpoint!r} "
                         "(use tcp, ipc or inproc)")


def require_keys_off_host(endpoint: str, keys: KeyDirectory | None, what: str) -> None:
    if keys is None and not is_local_endpoint(endpoint):
        raise ValueError(
            f"{what}: {endpoint} is not a loopback or ipc endpoint, and crossing hosts "
            "requires CURVE keys: add ',curve=DIR' to the bus spec (or pass keys to the "
            "service), with DIR made by `torquematch bus --generate-keys DIR`"
        )


@dataclasses.dataclass(frozen=True, slots=True)
class KeyDirectory:
    """A folder of ZeroMQ CURVE certificates (layout in the module docstring)."""

    path: Path

    SERVER_PUBLIC = "server.key"
    SERVER_SECRET = "server.key_secret"
    CLIENT_SECRET = "client.key_secret"
    AUTHORIZED = "authorized_clients"

    @classmethod
    def generate(cls, path: Path) -> KeyDirectory:
        """Create ``path`` with a new server and client key pair, the client authorised.

        Copy the directory to every host; remove ``server.key_secret`` from hosts that run
        no server. More clients: add their ``*.key`` files to ``authorized_clients/``.
        """
        authorized = path / cls.AUTHORIZED
        authorized.mkdir(parents=True, exist_ok=True)
        for name in ("server", "client"):
            secret = path / f"{name}.key_secret"
            if secret.exists():
                raise BusError(f"{secret} exists; not overwriting keys")
            zmq.auth.create_certificates(path, name)
            os.chmod(secret, 0o600)
        (authorized / "client.key").write_bytes((path / "client.key").read_bytes())
        return cls(path)

    def _load(self, name: str, *, secret: bool) -> tuple[bytes, bytes | None]:
        file = self.path / name
        try:
            public, secret_key = zmq.auth.load_certificate(file)
        except (OSError, ValueError) as exc:
            raise BusError(f"{file}: cannot read CURVE certificate ({exc})") from exc
        if secret and secret_key is None:
            raise BusError(f"{file}: holds no secret key")
        return public, secret_key

    def secure_client(self, socket: zmq.Socket[Any]) -> None:
        """Make ``socket`` a CURVE client that pins the server key."""
        server_public, _ = self._load(self.SERVER_PUBLIC, secret=False)
        public, secret = self._load(self.CLIENT_SECRET, secret=True)
        socket.curve_secretkey = secret
        socket.curve_publickey = public
        socket.curve_serverkey = server_public

    def secure_server(self, socket: zmq.Socket[Any]) -> None:
        """Make ``socket`` a CURVE server (clients are checked by `authenticator`)."""
        public, secret = self._load(self.SERVER_SECRET, secret=True)
        socket.curve_secretkey = secret
        socket.curve_publickey = public
        socket.curve_server = True

    def authenticator(self, context: zmq.Context[Any]) -> ThreadAuthenticator:
        """A started ZAP handler on ``context`` accepting only the authorised client keys."""
        authorized = self.path / self.AUTHORIZED
        if not authorized.is_dir():
            raise BusError(f"{authorized}: missing (the public keys of allowed clients)")
        # pyzmq logs an unreadable key and then accepts no client at all: refuse it here
        keys = sorted(authorized.glob("*.key"))
        if not keys:
            raise BusError(f"{authorized}: no *.key file (the public keys of allowed clients)")
        for key in keys:
            self._load(f"{self.AUTHORIZED}/{key.name}", secret=False)
        auth = ThreadAuthenticator(context)
        auth.start()
        auth.configure_curve(domain="*", location=str(authorized))
        return auth


@dataclasses.dataclass(frozen=True, slots=True)
class BusEndpoints:
    """Where the bus proxy listens: publishers connect to ``publish`` (its XSUB),
    subscribers to ``subscribe`` (its XPUB); ``keys`` enables CURVE."""

    publish: str
    subscribe: str
    keys: KeyDirectory | None = None

    def __post_init__(self) -> None:
        check_endpoint(self.publish, "bus publish endpoint")
        check_endpoint(self.subscribe, "bus subscribe endpoint")
        if self.publish == self.subscribe and not self.publish.endswith((":*", ":0")):
            raise ValueError(f"bus endpoints must differ, got {self.publish!r} twice")
        require_keys_off_host(self.publish, self.keys, "bus publish endpoint")
        require_keys_off_host(self.subscribe, self.keys, "bus subscribe endpoint")

    @classmethod
    def parse(cls, text: str) -> BusEndpoints:
        """``"PUB,SUB"`` or ``"PUB,SUB,curve=DIR"`` (the ``--bus`` and env var syntax)."""
        parts = [part.strip() for part in text.split(",")]
        if len(parts) not in (2, 3) or not all(parts):
            raise ValueError(f"bus spec {text!r}: expected 'PUB,SUB' or 'PUB,SUB,curve=DIR'")
        keys = None
        if len(parts) == 3:
            option, _, value = parts[2].partition("=")
            if option != "curve" or not value:
                raise ValueError(f"bus spec {text!r}: third part must be curve=DIR, "
                                 f"got {parts[2]!r}")
            keys = KeyDirectory(Path(value))
        return cls(parts[0], parts[1], keys)

    @classmethod
    def from_environment(cls, environ: Mapping[str, str] | None = None) -> BusEndpoints:
        """The bus named by ``TORQUEMATCH_BUS``, or `DEFAULT_BUS` when it is unset or empty."""
        env = os.environ if environ is None else environ
        text = env.get(ENVIRONMENT_VARIABLE, "").strip()
        try:
            return cls.parse(text or DEFAULT_BUS)
        except ValueError as exc:
            raise ValueError(f"{ENVIRONMENT_VARIABLE}: {exc}") from exc

    def __str__(self) -> str:
        keys = "" if self.keys is None else f",curve={self.keys.path}"
        return f"{self.publish},{self.subscribe}{keys}"

