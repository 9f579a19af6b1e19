"""The ``--input`` URL: which capture system to read and where, as a frozen :class:`InputSpec`.

* ``osc://HOST:PORT``: the daemon's own ``/mocap/frame`` OSC (the default source).
* ``natnet://HOST[:PORT][?multicast=GROUP&interface=ADDR&data_port=N]``: a NatNet server (Motive). PORT is its
  command port (default 1510). Unicast unless ``multicast`` names a group (``multicast`` alone, with no value or
  ``default``, means Motive's 239.255.42.99); ``interface`` is the local address that joins the group (default
  any); ``data_port`` is the server's data port (default PORT + 1, Motive's 1511).
* ``qtm://HOST[:PORT]``: a QTM RT server (default port 22223, the little-endian one).
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from urllib.parse import unquote, urlsplit

from streamer.errors import UsageError
from streamer.formats import natnet, qtm

SCHEMES = ("osc", "natnet", "qtm")


@dataclass(frozen=True)
class InputSpec:
    """A parsed ``--input``: ``kind`` ("osc", "natnet", "qtm"), ``host``, ``port`` (NatNet: the command port) and,
    for NatNet, ``data_port``, ``multicast`` (the group, or None for unicast) and ``interface``."""

    kind: str
    host: str
    port: int
    data_port: int | None = None
    multicast: str | None = None
    interface: str | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        text = f"{self.kind}://{host}:{self.port}"
        query = []
        if self.kind == "natnet":
            if self.multicast:
                query.append(f"multicast={self.multicast}")
            if self.interface:
                query.append(f"interface={self.interface}")
            if self.data_port != self.port + 1:
                query.append(f"data_port={self.data_port}")
        return text + ("?" + "&".join(query) if query else "")


def _port(text: str, value, default: int | None) -> int:
    if value is None:
        if default is None:
            raise UsageError(f"--input {text!r}: a port is needed (e.g. osc://127.0.0.1:9000)")
        return default
    if not 0 <= value <= 65535:
        raise UsageError(f"--input {text!r}: port must be 0 to 65535")
    return value


def _address(text: str, what: str, value: str) -> str:
    try:
        return str(ipaddress.ip_address(value))
    except ValueError:
        raise UsageError(f"--input {text!r}: {what} {value!r} is not an IP address") from None


def parse_input(text: str) -> InputSpec:
    """Parse an ``--input`` URL; raises :class:`~streamer.errors.UsageError` saying what is wrong."""
    text = str(text).strip()
    parts = urlsplit(text)
    scheme = parts.scheme.lower()
    if scheme not in SCHEMES or not parts.netloc:
        raise UsageError(f"--input {text!r}: expected osc://HOST:PORT, natnet://HOST[:PORT] or qtm://HOST[:PORT]")
    try:
        port = parts.port
    except ValueError:
        raise UsageError(f"--input {text!r}: the port is not a number from 0 to 65535") from None
    host = parts.hostname
    if not host:
        raise UsageError(f"--input {text!r}: no host")
    if parts.path not in ("", "/") or parts.fragment:
        raise UsageError(f"--input {text!r}: unexpected path {parts.path!r}")
    query: dict[str, list[str]] = {}
    for item in filter(None, parts.query.split("&")):
        key, _, value = item.partition("=")
        query.setdefault(unquote(key), []).append(unquote(value))
    allowed = {"multicast", "interface", "data_port"} if scheme == "natnet" else set()
    unknown = sorted(set(query) - allowed)
    if unknown:
        raise UsageError(f"--input {text!r}: unknown option(s) {', '.join(unknown)}"
                         + (f" (known: {', '.join(sorted(allowed))})" if allowed else ""))
    for key, values in query.items():
        if len(values) > 1:
            raise UsageError(f"--input {text!r}: {key} given twice")
    if scheme == "osc":
        return InputSpec("osc", host, _port(text, port, None))
    if scheme == "qtm":
        return InputSpec("qtm", host, _port(text, port, qtm.PORT))
    port = _port(text, port, natnet.COMMAND_PORT)
    group = query.get("multicast", [None])[0]
    if group is not None:
        group = natnet.MULTICAST_GROUP if group in ("", "default") else _address(text, "multicast group", group)
        if not ipaddress.ip_address(group).is_multicast:
            raise UsageError(f"--input {text!r}: {group} is not a multicast group (224.0.0.0 to 239.255.255.255)")
    interface = query.get("interface", [None])[0]
    if interface is not None:
        interface = _address(text, "interface", interface)
    data_port = query.get("data_port", [None])[0]
    if data_port is not None:
        if not data_port.isdigit():
            raise UsageError(f"--input {text!r}: data_port {data_port!r} is not a number")
        data_port = _port(text, int(data_port), None)
    else:
        data_port = port + 1 if port < 65535 else port
    return InputSpec("natnet", host, port, data_port, group, interface)
