"""Output destinations as written on the command line or in the config (``HOST:PORT?key=value``)."""

from __future__ import annotations

import pytest

from streamer.errors import UsageError
from streamer.live.config import parse_destination


def test_vmc_names_option():
    assert parse_destination("127.0.0.1:39539", "vmc_out").names is None      # the daemon picks by the map
    assert parse_destination("127.0.0.1:39539?names=map", "vmc_out").names == "map"
    assert parse_destination("127.0.0.1:39539?names=vrm&max_rate=60", "vmc_out").names == "vrm"
    with pytest.raises(UsageError, match="names must be one of vrm, map"):
        parse_destination("127.0.0.1:39539?names=upper", "vmc_out")
    with pytest.raises(UsageError, match="unknown option 'names'"):
        parse_destination("127.0.0.1:9001?names=vrm", "osc_out")


def test_an_output_to_port_0_is_refused():
    """Port 0 binds "any free port" for a listener; as a destination it kept a daemon retrying forever
    ("Transport endpoint is not connected")."""
    for key in ("osc_out", "vmc_out", "livelink_out"):
        with pytest.raises(UsageError, match="port 0 is no destination"):
            parse_destination("127.0.0.1:0", key)


@pytest.mark.parametrize("osc_in, output", [
    ("127.0.0.1:9000", "127.0.0.1:9000?max_rate=60"),      # docs/engines/unity.md's old example did this
    ("0.0.0.0:9000", "127.0.0.1:9000"),
    ("0.0.0.0:9000", "localhost:9000"),
    ("0.0.0.0:9000", "LOCALHOST:9000"),
    ("localhost:9000", "127.0.0.1:9000"),
    ("127.0.0.1:9000", "localhost:9000"),
    ("[::]:9000", "[::1]:9000"),
    ("[::]:9000", "127.0.0.1:9000"),
    # the same address spelt otherwise, and 0.0.0.0 as a destination (Linux sends it over loopback); each of these
    # reached a socket on 127.0.0.1 (a review's run), and the daemon read its own output
    ("127.0.0.1:9000", "0.0.0.0:9000"),
    ("127.0.0.1:9000", "127.1:9000"),
    ("127.0.0.1:9000", "127.000.000.001:9000"),
    ("127.0.0.1:9000", "[::ffff:127.0.0.1]:9000"),
    ("0.0.0.0:9000", "127.0.0.2:9000"),
    ("[::1]:9000", "[::]:9000"),
])
def test_an_output_that_is_the_daemons_own_input_is_refused(tmp_path, osc_in, output):
    from streamer.live.config import DaemonConfig

    for key in ("osc_out", "vmc_out", "livelink_out"):
        with pytest.raises(UsageError, match="own OSC input"):
            DaemonConfig(calibration=tmp_path / "c.npz", osc_in=osc_in, **{key: (output,)})



@pytest.mark.parametrize("host", ["0.0.0.0", "127.1", "127.000.000.001"])
def test_those_spellings_do_reach_a_socket_on_loopback(host):
    """The premise of the refusals above, on this machine's own network stack: a datagram to each reaches a
    socket bound to 127.0.0.1."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as listener, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        listener.bind(("127.0.0.1", 0))
        listener.settimeout(2.0)
        sender.sendto(b"ping", (host, listener.getsockname()[1]))
        assert listener.recv(16) == b"ping"

def test_an_output_beside_the_input_is_taken(tmp_path):
    from streamer.live.config import DaemonConfig

    for osc_in, output in (("127.0.0.1:9000", "127.0.0.1:9001"), ("127.0.0.1:9000", "10.0.0.7:9000"),
                           ("127.0.0.2:9000", "127.0.0.1:9000"),
                           ("0.0.0.0:9000", "[::1]:9000")):        # an IPv4 socket never hears IPv6's loopback
        assert DaemonConfig(calibration=tmp_path / "c.npz", osc_in=osc_in, osc_out=(output,)).osc_out == (output,)
