"""The daemon's output ends: UDP transports on real loopback sockets, the recorder."""

import socket
from pathlib import Path

import numpy as np
import pytest

from streamer.errors import TakeFormatError, UsageError
from streamer.formats.takes import read_take
from streamer.sinks import Recorder, UdpTransport, assemble_take, read_spool


@pytest.fixture
def receiver():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(2)
    yield sock
    sock.close()


def test_udp_transport_binds_to_the_interface_that_reaches_its_destination(receiver):
    """Issue 11.9: output sockets bound 0.0.0.0 (every interface); connected, they take the route's (loopback)."""
    transport = UdpTransport("127.0.0.1", receiver.getsockname()[1])
    try:
        assert transport.local_address[0] == "127.0.0.1"
        transport.send(b"/x\x00\x00,\x00\x00\x00")
        data, peer = receiver.recvfrom(64)
        assert data == b"/x\x00\x00,\x00\x00\x00" and peer == transport.local_address
    finally:
        transport.close()


def test_udp_transport_reports_a_vanished_receiver_and_reaches_it_when_back():
    """A renderer that quits leaves a closed port: a later send raises (counted by the daemon), none blocks, and
    sends reach it again once it is back."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    transport = UdpTransport("127.0.0.1", port)
    probe.close()  # the renderer vanishes
    errors = 0
    try:
        for _ in range(20):
            try:
                transport.send(b"/x\x00\x00,\x00\x00\x00")
            except ConnectionRefusedError:
                errors += 1
        assert errors > 0
        back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        back.bind(("127.0.0.1", port))
        back.settimeout(2)
        for _ in range(3):  # the first send after the ICMP error may report it once more
            try:
                transport.send(b"/y\x00\x00,\x00\x00\x00")
                break
            except ConnectionRefusedError:
                pass
        assert back.recv(64) == b"/y\x00\x00,\x00\x00\x00"
        back.close()
    finally:
        transport.close()


def test_recorder_writes_a_take_with_gaps_missing(tmp_path):
    path = tmp_path / "rec.npz"
    recorder = Recorder(path, ("a", "b"), "mm")
    frames = {n: np.full((2, 3), float(n)) for n in (10, 11, 12, 14, 15)}  # 13 never arrived
    frames[12][1] = np.nan
    for n, f in frames.items():
        recorder.write(n, 1.0 + (n - 10) / 60, f)
    recorder.close()
    take = read_take(path)
    assert take.markers == ("a", "b") and take.n_frames == 6 and take.first_frame == 10
    assert take.rate == pytest.approx(60.0) and take.start_time == pytest.approx(1.0)
    assert np.isnan(take.frames[3]).all()  # frame 13
    assert np.isnan(take.frames[2, 1]).all() and (take.frames[2, 0] == 12).all()
    np.testing.assert_array_equal(take.frames[5], frames[15])
    assert not list(tmp_path.glob(".streamer-record-*"))  # the spool file is gone


def test_recorder_without_frames_writes_nothing(tmp_path):
    recorder = Recorder(tmp_path / "rec.npz", ("a",), "mm")
    assert recorder.close() is None
    assert list(tmp_path.iterdir()) == []


def test_recorder_refuses_a_missing_folder(tmp_path):
    with pytest.raises(UsageError, match="does not exist"):
        Recorder(tmp_path / "no" / "rec.npz", ("a",), "mm")


@pytest.mark.parametrize("name", ["rec.mp4", "rec", "rec.npz.bak"])
def test_recorder_refuses_an_unknown_take_format_at_start(tmp_path, name):
    with pytest.raises(UsageError, match="cannot record to") as info:
        Recorder(tmp_path / name, ("a",), "mm")
    assert ".npz" in str(info.value)  # says which extensions work
    assert list(tmp_path.iterdir()) == []  # no spool left behind


def test_recorder_keeps_the_spool_when_the_take_cannot_be_written(tmp_path, caplog):
    path = tmp_path / "rec.npz"
    recorder = Recorder(path, ("a", "b"), "mm")
    frames = {n: np.full((2, 3), float(n)) for n in range(5, 9)}
    for n, f in frames.items():
        recorder.write(n, n / 60, f)
    path.mkdir()  # something else took the name: the final rename fails, as on a full disk
    with pytest.raises(TakeFormatError, match="cannot write"):
        recorder.close()
    spools = list(tmp_path.glob(".streamer-record-*.spool"))
    assert spools == [Path(recorder.spool_path)]
    assert recorder.spool_path in caplog.text  # the log says where the recording is
    with open(recorder.spool_path, "ab") as spool:
        spool.write(b"\x01\x02\x03")  # a frame cut short when the disk filled up
    take = read_spool(recorder.spool_path, ("a", "b"))
    assert take.first_frame == 5 and take.n_frames == 4 and take.rate == pytest.approx(60.0)
    np.testing.assert_array_equal(take.frames, np.stack(list(frames.values())))


def test_assemble_take_keeps_arrival_order_across_a_new_run():
    take = assemble_take([5, 6, 1, 2], [0.5, 0.6, 0.1, 0.2], np.arange(12.0).reshape(4, 1, 3), ("a",), "mm", 30.0)
    assert take.n_frames == 4 and take.rate == pytest.approx(10.0)
    np.testing.assert_array_equal(take.frames[2, 0], [6, 7, 8])


def test_udp_transport_to_a_name_that_does_not_resolve_waits_instead_of_stopping_the_daemon():
    """An engine's machine that is not up (its name unknown yet) once stopped the daemon at start, and every other
    output with it; now the destination says why it cannot send, every send raises at once (counted), and a
    fresh socket is opened when the name resolves."""
    transport = UdpTransport("nowhere.invalid", 9)
    try:
        assert transport.sock is None and transport.wants_reopen
        assert "cannot send to nowhere.invalid:9" in transport.problem
        with pytest.raises(OSError, match="cannot send to nowhere.invalid:9"):
            transport.send(b"/x\x00\x00,\x00\x00\x00")
        with pytest.raises(OSError):
            transport.connect_new()
    finally:
        transport.close()


def _engine_pc_resolves_to(monkeypatch, ipv6: str, port: int) -> None:
    """The name ``engine-pc`` resolves to ``ipv6`` first, then to 127.0.0.1 (a resolver's answer in that order)."""
    real = socket.getaddrinfo

    def resolve(host, *args, **kwargs):
        if host == "engine-pc":
            return ([(socket.AF_INET6, socket.SOCK_DGRAM, 17, "", (ipv6, port, 0, 0))]
                    + real("127.0.0.1", *args, **kwargs))
        return real(host, *args, **kwargs)

    monkeypatch.setattr(socket, "getaddrinfo", resolve)


def test_udp_transport_prefers_ipv4_for_a_name_with_both(receiver, monkeypatch):
    """``localhost`` is ::1 and 127.0.0.1 on many systems, ::1 first: an engine listening on 0.0.0.0 never heard
    it. The resolver's answer is given here in that order; the datagram must reach the IPv4 receiver."""
    port = receiver.getsockname()[1]
    _engine_pc_resolves_to(monkeypatch, "::1", port)
    transport = UdpTransport("engine-pc", port)
    try:
        assert transport.address == ("127.0.0.1", port)
        transport.send(b"/x\x00\x00,\x00\x00\x00")
        assert receiver.recv(64) == b"/x\x00\x00,\x00\x00\x00"
    finally:
        transport.close()


def test_udp_transport_wants_a_fresh_socket_only_where_the_old_cannot_recover(receiver):
    """A receiver gone (ECONNREFUSED) or a full buffer keep the socket (it reaches the receiver once it is back);
    any other error (the network unreachable, the local address gone after the machine got a new one, where the
    old socket never sends again) wants a fresh one, which then carries the stream."""
    import errno

    transport = UdpTransport("127.0.0.1", receiver.getsockname()[1])
    try:
        for code in (errno.ECONNREFUSED, errno.EAGAIN, errno.ENOBUFS):
            transport.failed(OSError(code, "x"))
            assert not transport.wants_reopen
        old = transport.sock
        transport.failed(OSError(errno.EADDRNOTAVAIL, "Cannot assign requested address"))
        assert transport.wants_reopen
        transport.adopt(transport.connect_new())
        assert not transport.wants_reopen and transport.reopened == 1 and old.fileno() == -1   # the old one closed
        transport.send(b"/y\x00\x00,\x00\x00\x00")
        assert receiver.recv(64) == b"/y\x00\x00,\x00\x00\x00"
    finally:
        transport.close()


def test_udp_transport_tries_each_address_of_a_name_until_one_has_a_route(receiver, monkeypatch):
    """A name whose first address has no route (an IPv4 network down, IPv6 up) once retried that address for
    ever; the next address is tried. Here the first is a link-local IPv6 address without a scope, which no
    socket can be connected to."""
    port = receiver.getsockname()[1]
    _engine_pc_resolves_to(monkeypatch, "fe80::1", port)
    monkeypatch.setattr("streamer.sinks._resolve", lambda host, port: [
        (info[0], info[4]) for info in socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)])  # resolver order
    transport = UdpTransport("engine-pc", port)
    try:
        assert transport.problem is None and transport.address == ("127.0.0.1", port)
        transport.send(b"/z\x00\x00,\x00\x00\x00")
        assert receiver.recv(64) == b"/z\x00\x00,\x00\x00\x00"
    finally:
        transport.close()


def test_a_closed_transport_never_takes_a_socket_again(receiver):
    """A fresh socket that arrives after the daemon stopped (a lookup that ended late) is closed, not adopted."""
    transport = UdpTransport("127.0.0.1", receiver.getsockname()[1])
    late = transport.connect_new()
    transport.close()
    assert not transport.wants_reopen
    transport.adopt(late)
    assert transport.sock is None and late.fileno() == -1
    with pytest.raises(OSError):
        transport.send(b"x")


def test_several_subjects_into_one_file_are_refused_at_start(tmp_path):
    """``record -o ONE.c3d --subject a --subject b`` recorded a and then said b never came: refused before any
    frame now; one subject, a folder or a {subject} pattern are taken."""
    from streamer.sinks import SubjectRecorders, check_take_pattern

    with pytest.raises(UsageError, match="names one file, for 2 subjects"):
        check_take_pattern(str(tmp_path / "one.c3d"), ["a", "b"])
    with pytest.raises(UsageError, match="names one file, for 2 subjects"):
        SubjectRecorders(str(tmp_path / "one.c3d"), "mm", ["a", "b"])
    assert check_take_pattern(str(tmp_path / "one.c3d"), ["a", "a"]) is False
    assert check_take_pattern(str(tmp_path) + "/", ["a", "b"]) is True
    assert check_take_pattern(str(tmp_path / "{subject}.c3d"), ["a", "b"]) is True
