"""Sources: address parsing, frame order, the UDP input drain, paced replay (with a driven clock), output assembly."""

import socket

import numpy as np
import pytest
from pythonosc.osc_message import OscMessage as PyOscMessage

from streamer.core.take import Take
from streamer.errors import UsageError
from streamer.formats import osc
from streamer.formats.osc_layouts import TypedLayout
from streamer.sources import (OutputAssembler, Replayer, ReplaySchedule, UdpSender, drain,
                              format_hostport, open_udp, parse_hostport)


@pytest.mark.parametrize("text, expected", [
    ("127.0.0.1:9000", ("127.0.0.1", 9000)), ("localhost:0", ("localhost", 0)), ("[::1]:8765", ("::1", 8765)),
    (" 0.0.0.0:39539 ", ("0.0.0.0", 39539)),
])
def test_parse_hostport(text, expected):
    assert parse_hostport(text) == expected


@pytest.mark.parametrize("text", ["9000", ":9000", "host:", "host:port", "host:70000", "host:-1"])
def test_parse_hostport_refuses(text):
    with pytest.raises(UsageError):
        parse_hostport(text)


def test_format_hostport():
    assert format_hostport("::1", 5) == "[::1]:5" and format_hostport("127.0.0.1", 5) == "127.0.0.1:5"


def test_drain_reads_what_waits_without_blocking():
    rx = open_udp("127.0.0.1", 0)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert drain(rx, 10) == []
        for i in range(5):
            tx.sendto(bytes([i]) * 4, rx.getsockname())
        got = []
        for _ in range(200):  # loopback delivery is immediate, but allow the scheduler a moment
            got += drain(rx, 3)
            if len(got) == 5:
                break
        assert [d.data for d in got] == [bytes([i]) * 4 for i in range(5)]
        assert all(d.peer[0] == "127.0.0.1" for d in got)
        assert [d.arrival_ns for d in got] == sorted(d.arrival_ns for d in got)
    finally:
        rx.close()
        tx.close()


def test_open_udp_refuses_a_port_in_use():
    first = open_udp("127.0.0.1", 0)
    try:
        with pytest.raises(UsageError, match="cannot listen"):
            open_udp("127.0.0.1", first.getsockname()[1], rcvbuf=None)
    finally:
        first.close()


def small_take(n_frames=5, rate=100.0):
    frames = np.arange(n_frames * 2 * 3, dtype=float).reshape(n_frames, 2, 3)
    frames[2, 1] = np.nan
    return Take(("left", "right"), frames, rate, "mm", start_time=10.0, first_frame=100)


class FakeClock:
    """A clock that only moves when the code under test sleeps (or the test says so)."""

    def __init__(self):
        self.now = 0.0
        self.sleeps = []

    def __call__(self):
        return self.now

    def sleep(self, seconds):
        self.sleeps.append(seconds)
        self.now += seconds


def test_replay_paces_frames_by_their_times():
    clock = FakeClock()
    sent = []
    replayer = Replayer(ReplaySchedule(small_take(), speed=2.0), lambda d: sent.append((clock.now, d)),
                        clock=clock, sleep=clock.sleep)
    assert replayer.run() == 5
    frames = [(t, PyOscMessage(d)) for t, d in sent if d.startswith(b"/mocap/frame")]
    names = [PyOscMessage(d) for t, d in sent if d.startswith(b"/mocap/markers")]
    assert names[0].params == ["left", "right"]
    assert [round(t, 9) for t, _ in frames] == [0.0, 0.005, 0.01, 0.015, 0.02]  # 100 Hz at 2x
    assert [m.params[0] for _, m in frames] == [100, 101, 102, 103, 104]
    assert [m.params[1] for _, m in frames] == pytest.approx([10.0, 10.01, 10.02, 10.03, 10.04])
    third = np.array(frames[2][1].params[2:])
    assert np.isnan(third[3:]).all() and (third[:3] == [12, 13, 14]).all()


def test_replay_loop_keeps_numbers_and_times_rising():
    clock = FakeClock()
    sent = []
    replayer = Replayer(ReplaySchedule(small_take(3, rate=50.0), loop=True), sent.append, clock=clock,
                        sleep=clock.sleep, names_every=1e9)
    replayer.run(max_frames=7)
    frames = [PyOscMessage(d) for d in sent if d.startswith(b"/mocap/frame")]
    assert [m.params[0] for m in frames] == list(range(100, 107))
    assert [m.params[1] for m in frames] == pytest.approx(10.0 + np.arange(7) / 50.0)
    assert frames[3].params[2:5] == frames[0].params[2:5]  # the take's first frame again


def test_replay_after_a_stall_shifts_instead_of_bursting():
    clock = FakeClock()
    times = []

    def send(datagram):
        if datagram.startswith(b"/mocap/frame"):
            times.append(clock.now)
            if len(times) == 3:
                clock.now += 0.5  # the machine stalls for half a second after the third frame

    replayer = Replayer(ReplaySchedule(small_take(8, rate=100.0)), send, clock=clock, sleep=clock.sleep)
    replayer.run()
    gaps = np.diff(times)
    assert replayer.shifts == 1
    # every frame sent, never two at once: after the stall the 10 ms spacing resumes
    assert len(times) == 8 and gaps.min() >= 0.01 - 1e-9


def test_replay_refuses_bad_speed_and_empty_takes():
    with pytest.raises(UsageError):
        ReplaySchedule(small_take(), speed=0)
    with pytest.raises(UsageError):
        ReplaySchedule(Take(("a",), np.zeros((0, 1, 3)), 60.0))


def test_replay_over_a_real_socket_decodes_as_the_take():
    rx = open_udp("127.0.0.1", 0)
    sender = UdpSender(*rx.getsockname())
    take = small_take()
    try:
        Replayer(ReplaySchedule(take, speed=50.0), sender).run()
        got = []
        for _ in range(200):
            got += drain(rx, 50)
            if sum(d.data.startswith(b"/mocap/frame") for d in got) == 5:
                break
    finally:
        rx.close()
        sender.close()
    decoder = osc.FrameDecoder(take.markers)
    frames = [decoder.decode(m) for d in got for m in osc.parse_datagram(d.data) if m.address == "/mocap/frame"]
    np.testing.assert_array_equal(np.stack([f.positions for f in frames]), take.frames.astype(np.float32))


def test_output_assembler_whole_and_chunked():
    assembler = OutputAssembler()
    values = np.arange(200 * 3, dtype=float).reshape(200, 3)
    datagrams = TypedLayout([f"m{i}" for i in range(200)]).markers(7, 0.5, values)
    got = []
    for datagram in datagrams[::-1]:  # chunks may come in any order
        got += assembler.feed(datagram)
    [(kind, number, time, frame, _)] = got
    assert (kind, number, time) == ("markers", 7, 0.5)
    np.testing.assert_array_equal(frame, values)
    [muscle_datagram] = TypedLayout((), ("a", "b", "c")).muscles(8, 0.6, [1, 2, 3])
    [(kind, number, _, muscles, _)] = assembler.feed(muscle_datagram)
    assert kind == "muscles" and number == 8 and list(muscles) == [1, 2, 3]
    names = [f"marker_{i:04d}" for i in range(200)]
    for datagram in osc.encode_names(osc.OUT_MARKER_NAMES, names):
        assert assembler.feed(datagram) == []
    assert assembler.marker_names == tuple(names)
    assembler.feed(osc.encode_names(osc.OUT_MUSCLE_NAMES, ["jaw"])[0])
    assert assembler.channel_names == ("jaw",)


def test_output_assembler_counts_a_repeated_chunk_once():
    """A duplicated datagram must not complete a frame early (with NaN holes where the lost chunk belonged)."""
    assembler = OutputAssembler()
    values = np.arange(300 * 3, dtype=float).reshape(300, 3)
    chunks = TypedLayout([f"m{i}" for i in range(300)]).markers(7, 0.5, values)
    assert len(chunks) == 4  # 94 + 94 + 94 + 18 markers
    for datagram in (chunks[0], chunks[0], chunks[0], chunks[1], chunks[3]):  # chunk 2 not yet: 3x94+94+18 >= 300
        assert assembler.feed(datagram) == []
    [(kind, number, _, frame, _)] = assembler.feed(chunks[2])
    assert (kind, number) == ("markers", 7)
    np.testing.assert_array_equal(frame, values)


def _chunk(first, total, values, types=None, address=osc.OUT_MUSCLES + osc.CHUNK_SUFFIX):
    return osc.encode_message(address, types or "idii" + "f" * len(values), [3, 0.1, first, total, *values])


@pytest.mark.parametrize("datagram, reason", [
    (_chunk(0, -1, [1.0]), "bad_value"),                   # negative total
    (_chunk(0, 0, [1.0]), "bad_value"),
    (_chunk(0, 2 ** 31 - 1, [1.0]), "bad_value"),          # would allocate 17 GB of values
    (_chunk(-1, 4, [1.0]), "bad_value"),                   # negative first
    (_chunk(4, 4, [1.0]), "bad_value"),                    # first past the end
    (_chunk(3, 4, [1.0, 2.0]), "bad_count"),               # runs past total
    (_chunk(0, 4, []), "bad_count"),                       # no values
    (_chunk(0, 4, [1.0], types="idif" + "f"), "bad_types"),  # total as a float
    (_chunk(0, 4, ["x"], types="idiis"), "bad_types"),     # a value that is not a number
    (osc.encode_message(osc.OUT_MARKERS + osc.CHUNK_SUFFIX, "idiiff", [3, 0.1, 0, 4, 1.0, 2.0]), "bad_count"),
    (osc.encode_message(osc.OUT_MARKERS, "sdf", ["3", 0.1, 1.0]), "bad_types"),
    (osc.encode_message(osc.OUT_MARKERS, "idff", [3, 0.1, 1.0, 2.0]), "bad_count"),  # not whole markers
    (osc.encode_message(osc.OUT_MARKER_NAMES + osc.CHUNK_SUFFIX, "iis", [0, 2 ** 31 - 1, "a"]), "bad_value"),
    (osc.encode_message(osc.OUT_MARKER_NAMES + osc.CHUNK_SUFFIX, "iis", [-1, 2, "a"]), "bad_value"),
    (osc.encode_message(osc.OUT_MARKER_NAMES + osc.CHUNK_SUFFIX, "iss", [0, "2", "a"]), "bad_types"),
    (osc.encode_message(osc.OUT_MARKER_NAMES, "si", ["a", 1]), "bad_types"),
], ids=["negative-total", "zero-total", "huge-total", "negative-first", "first-past-end", "past-total",
        "no-values", "float-total", "string-value", "partial-marker-chunk", "string-number", "partial-marker",
        "names-huge-total", "names-negative-first", "names-string-total", "names-not-strings"])
def test_output_assembler_refuses_what_the_network_gets_wrong(datagram, reason):
    assembler = OutputAssembler()
    with pytest.raises(osc.OscRejected) as info:
        assembler.feed(datagram)
    assert info.value.reason == reason
    # a refused message changed nothing: the same frame still assembles from good chunks
    assert assembler.feed(_chunk(0, 2, [5.0])) == []
    [(kind, number, _, frame, _)] = assembler.feed(_chunk(1, 2, [6.0]))
    assert (kind, number, list(frame)) == ("muscles", 3, [5.0, 6.0])
    assert assembler.marker_names is None


def test_output_assembler_refuses_a_chunk_that_disagrees_on_the_total():
    assembler = OutputAssembler()
    assert assembler.feed(_chunk(0, 3, [1.0])) == []
    with pytest.raises(osc.OscRejected, match="earlier chunk") as info:
        assembler.feed(_chunk(1, 2, [2.0]))
    assert info.value.reason == "bad_value"
    assert assembler.feed(_chunk(1, 3, [2.0])) == []
    [(_, _, _, frame, _)] = assembler.feed(_chunk(2, 3, [3.0]))
    assert list(frame) == [1.0, 2.0, 3.0]


def test_output_assembler_keeps_each_performer_apart():
    """Several performers on one output (``PREFIX/NAME/...``), under the output's own prefix: frames and names of
    each performer assembled on their own, whole or in chunks; another prefix's messages are not read."""
    assembler = OutputAssembler("/studio")
    names = [f"m{i}" for i in range(200)]
    alice = TypedLayout(names, prefix="/studio/alice")
    bob = TypedLayout(names[:3], prefix="/studio/bob")
    values = np.arange(600, dtype=float).reshape(200, 3)
    got = []
    for datagram in alice.markers(7, 0.5, values) + bob.markers(7, 0.5, values[:3]):
        got += assembler.feed(datagram)
    assert [(f.performer, f.kind, f.number, f.values.shape) for f in got] == [
        ("alice", "markers", 7, (200, 3)), ("bob", "markers", 7, (3, 3))]
    np.testing.assert_array_equal(got[0].values, values)
    for datagram in alice.names() + bob.names():
        assembler.feed(datagram)
    assert assembler.names("markers", "alice") == tuple(names)
    assert assembler.names("markers", "bob") == tuple(names[:3])
    assert assembler.marker_names is None                          # no performer of its own
    assert assembler.feed(TypedLayout(names[:3]).markers(8, 0.6, values[:3])[0]) == []   # /streamer/...
