"""A peer for the output codecs' tests: liblo's ``oscdump`` (an OSC implementation independent of ours and of
python-osc) receiving our datagrams on a real UDP socket."""

from __future__ import annotations

import shutil
import socket
import subprocess
import time

import pytest


def _free_port() -> int:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    return port


def _listening(port: int) -> bool:
    hex_port = ":%04X " % port
    with open("/proc/net/udp") as table:
        return any(hex_port in line for line in table)


@pytest.fixture
def oscdump(tmp_path):
    """``dump(datagrams, expect) -> [line parts]``: sends the datagrams to a fresh ``oscdump`` over UDP and returns
    its lines, split as ``[timetag, address, types, arg, ...]`` (strings keep their quotes), once ``expect`` lines
    came (10 s at most)."""
    if shutil.which("oscdump") is None:
        pytest.skip("liblo-tools (oscdump) is not installed")
    procs = []

    def dump(datagrams, expect):
        port = _free_port()
        out_path = tmp_path / f"oscdump-{port}.txt"
        out = open(out_path, "w")
        # oscdump listens on every interface (given a host, liblo takes it for a multicast group)
        proc = subprocess.Popen(["oscdump", "-L", str(port)], stdout=out, stderr=subprocess.STDOUT)
        procs.append((proc, out))
        deadline = time.monotonic() + 10
        while not _listening(port):
            assert time.monotonic() < deadline, "oscdump did not start listening"
            time.sleep(0.02)
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for datagram in datagrams:
            sender.sendto(datagram, ("127.0.0.1", port))
        sender.close()
        while True:
            lines = out_path.read_text().splitlines()
            if len(lines) >= expect or time.monotonic() > deadline:
                return [line.split() for line in lines]
            time.sleep(0.02)

    yield dump
    for proc, out in procs:
        proc.terminate()
        proc.wait(5)
        out.close()
