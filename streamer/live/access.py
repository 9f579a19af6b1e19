"""Who may talk to the daemon: pure rules, no sockets.

* **Senders** (OSC frames and OSC control): only addresses in the allowed networks (``--allow-from``, default
  loopback only). A datagram from anywhere else is refused and counted as ``forbidden_sender``.
* **Web pages**: the HTTP ``Host`` header must name the daemon itself (guards against DNS rebinding); a WebSocket
  with an ``Origin`` may control the daemon only when that origin is the daemon's own page or is listed
  (``allowed_origins``); one with no ``Origin`` (a tool, not a browser) may read.
* **Control token**: when the daemon listens beyond loopback, every control request (OSC or WebSocket) must carry
  the token; the page gets it from its own URL (``http://HOST:PORT/?token=...``, printed at start).

What this does not protect: the stream itself (anyone allowed to connect can read frames and /status), and the
network between the capture system and the daemon (UDP source addresses can be forged on a shared network; use a
capture network you trust).
"""

from __future__ import annotations

import hmac
import ipaddress
import secrets
from dataclasses import dataclass
from enum import Enum

from streamer.errors import UsageError

#: The default of ``--allow-from``: this machine only.
LOOPBACK_NETWORKS = ("127.0.0.0/8", "::1/128")

WILDCARD_HOSTS = frozenset({"0.0.0.0", "::", ""})


class Role(Enum):
    """What a WebSocket connection may do."""

    READ = "read"          # receive the stream
    CONTROL = "control"    # receive it and send control requests
    FOREIGN = "foreign"    # refused: a page of another site


def parse_networks(texts, what: str = "allow_from") -> tuple:
    """``ADDRESS[/BITS]`` strings (IPv4 or IPv6) to networks; a bare address is one host."""
    networks = []
    for text in texts:
        try:
            networks.append(ipaddress.ip_network(str(text).strip(), strict=False))
        except ValueError as exc:
            raise UsageError(f"{what} {text!r}: expected ADDRESS or ADDRESS/BITS ({exc})") from None
    return tuple(networks)


class SenderFilter:
    """Which source addresses may send frames and control. Remembers its verdict per address (bounded)."""

    CACHE_SIZE = 1024

    def __init__(self, networks):
        self.networks = tuple(networks)
        self._verdicts: dict[str, bool] = {}

    def allows(self, host: str) -> bool:
        verdict = self._verdicts.get(host)
        if verdict is None:
            try:
                address = ipaddress.ip_address(host.split("%", 1)[0])
            except ValueError:
                verdict = False
            else:
                if address.version == 6 and address.ipv4_mapped is not None:
                    address = address.ipv4_mapped
                verdict = any(address in network for network in self.networks)
            if len(self._verdicts) >= self.CACHE_SIZE:
                self._verdicts.clear()
            self._verdicts[host] = verdict
        return verdict


def is_loopback(host: str) -> bool:
    """Does a bind address listen on this machine only? (``localhost`` counts; a wildcard does not.)"""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def new_token() -> str:
    return secrets.token_urlsafe(16)


def token_matches(given, expected: str | None) -> bool:
    """True when no token is required, or ``given`` is the token (compared in constant time)."""
    if expected is None:
        return True
    return isinstance(given, str) and hmac.compare_digest(given.encode(), expected.encode())


@dataclass(frozen=True)
class WebAccess:
    """The page's rules for one listening address.

    Attributes:
        own_hosts: Host names (without port) the page answers to.
        any_host: answer to any Host (a wildcard bind with no ``allowed_hosts``).
        allowed_origins: origins besides the page's own that may control.
        token: the control token, or None when none is required.
    """

    own_hosts: frozenset
    any_host: bool
    allowed_origins: frozenset
    token: str | None = None

    @classmethod
    def for_bind(cls, bind_host: str, allowed_hosts=(), allowed_origins=(), token=None) -> "WebAccess":
        own = {"127.0.0.1", "localhost", "[::1]", *allowed_hosts}
        if bind_host not in WILDCARD_HOSTS:
            own.add(f"[{bind_host}]" if ":" in bind_host else bind_host)
        any_host = bind_host in WILDCARD_HOSTS and not allowed_hosts
        return cls(frozenset(own), any_host, frozenset(allowed_origins), token)

    def host_ok(self, host_header: str | None) -> bool:
        if self.any_host:
            return True
        host = host_header or ""
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        return name in self.own_hosts

    def role(self, origin: str | None, host_header: str | None, token=None) -> Role:
        """The role of a WebSocket asking with these headers (and the ``token`` of its URL, if any)."""
        if origin is None:
            role = Role.READ
        elif origin in self.allowed_origins or (origin == f"http://{host_header}" and self.host_ok(host_header)):
            role = Role.CONTROL
        else:
            return Role.FOREIGN
        if role is Role.READ and token is not None and self.token is not None and token_matches(token, self.token):
            return Role.CONTROL  # a tool that knows the token may control
        if role is Role.CONTROL and not token_matches(token, self.token):
            return Role.READ  # the page without the token may watch, not control
        return role
