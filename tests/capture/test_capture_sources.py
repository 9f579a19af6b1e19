"""NatNetSource and QtmSource end to end on 127.0.0.1: a real AnimFace take played by the replay servers (QTM
through qtm-rt, Qualisys' client), several performers, hostile packets, stalls and servers that go away."""

import asyncio
import contextlib
import signal
import socket
import struct

import numpy as np
import pytest

from streamer.capture.convert import convert, default_conversion
from streamer.capture.servers import NatNetReplayServer, QtmReplayServer, ReplayFrames
from streamer.capture.sources import NatNetSource, QtmSource
from streamer.capture.spec import parse_input
from streamer.commands.replay import source_takes
from streamer.formats import natnet as nn
from streamer.formats.takes import read_take



@pytest.fixture(scope="module")
def jaw(animface):
    return read_take(animface / "JawMoCap.c3d")


@pytest.fixture(scope="module")
def cheeks(animface):
    return read_take(animface / "CheeksMoCap.c3d")


class Received:
    def __init__(self):
        self.frames = []

    def __call__(self, frame, arrival_ns):
        assert isinstance(arrival_ns, int)
        self.frames.append(frame)

    @property
    def numbers(self):
        return [f.number for f in self.frames]


async def until(condition, timeout=10.0):
    deadline = asyncio.get_running_loop().time() + timeout
    while not condition():
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError("timed out waiting")
        await asyncio.sleep(0.02)


def make_server(kind, performers, **options):
    frames = ReplayFrames(source_takes(performers, kind, None, None))
    cls = NatNetReplayServer if kind == "natnet" else QtmReplayServer
    return cls(frames, **options)


def make_source(kind, port, received, **options):
    spec = parse_input(f"{kind}://127.0.0.1:{port}")
    return (NatNetSource if kind == "natnet" else QtmSource)(spec, received, **options)


async def play(kind, performers, speed=10.0, source_options=None, during=None, **server_options):
    """Serve ``performers``, receive them, return (received, source, server) after the take has been sent."""
    server = make_server(kind, performers, speed=speed, wait_client=True, **server_options)
    await server.start()
    received = Received()
    source = make_source(kind, server.port, received, **(source_options or {}))
    task = asyncio.create_task(source.run())
    try:
        streaming = asyncio.create_task(server.stream())
        if during is not None:
            await during(server, source, received)
        await asyncio.wait_for(streaming, 60)
        await until(lambda: not received.frames or received.numbers[-1] >= server.frames.first_frame
                    + server.sent - 1 or True)
        await asyncio.sleep(0.3)
    finally:
        source.stop()
        await asyncio.wait_for(task, 10)
        server.close()
    return received, source, server


def back_to_calibration(kind, frame, subject, units):
    return convert(frame.subjects[subject].positions, default_conversion(kind, units))


@pytest.mark.parametrize("kind", ["natnet", "qtm"])
def test_a_real_take_frame_for_frame(kind, jaw):
    received, source, server = asyncio.run(play(kind, [("JawMoCap", jaw)]))
    subject = "JawMoCap" if kind == "natnet" else "qtm"
    assert received.numbers == list(jaw.frame_numbers)
    for k, frame in enumerate(received.frames):
        assert frame.subjects[subject].names == jaw.markers
        np.testing.assert_allclose(back_to_calibration(kind, frame, subject, "mm"), jaw.frames[k], atol=1e-3)
        assert frame.time == pytest.approx(k / jaw.rate, abs=1e-6)
    assert source.status == "connected" and source.reconnects == 0 and not source.rejected


@pytest.mark.parametrize("kind", ["natnet", "qtm"])
def test_two_performers_in_one_stream(kind, jaw, cheeks):
    alice, bob = jaw.slice(0, 200), cheeks.slice(0, 150)
    options = {"separator": "_", "subjects": ("Alice", "Bob")} if kind == "qtm" else {}
    received, source, _ = asyncio.run(play(kind, [("Alice", alice), ("Bob", bob)], source_options=options))
    assert len(received.frames) == 200
    for k, frame in enumerate(received.frames):
        np.testing.assert_allclose(back_to_calibration(kind, frame, "Alice", "mm"), alice.frames[k], atol=1e-3)
        if k < 150:
            np.testing.assert_allclose(back_to_calibration(kind, frame, "Bob", "mm"), bob.frames[k], atol=1e-3)
        elif kind == "natnet":
            assert "Bob" not in frame.subjects  # Bob's take ended: his marker set vanished
        else:
            assert np.isnan(frame.subjects["Bob"].positions).all()  # QTM keeps the labels, the markers go missing
    if kind == "natnet":
        assert source.protocol.events["marker_set_vanished"] == 1


def test_natnet_hostile_packets_mid_stream_are_counted(jaw, reference_data):
    take = jaw.slice(0, 240)
    real_frame = (reference_data / "natnet" / "mocapframe_packet_v3.bin").read_bytes()
    good = nn.encode_frame(10**6, [("JawMoCap", take.frames[0] / 1000)])

    async def during(server, source, received):
        await until(lambda: len(received.frames) > 40)
        for bad in (good[:-5], good[:10], good + b"\0\0", b"\x63\x00\x04\x00abcd", b"\x07\x00",
                    real_frame[:100] + real_frame[101:]):
            server.send_raw(bad)

    received, source, server = asyncio.run(play("natnet", [("JawMoCap", take)], during=during))
    assert received.numbers == list(take.frame_numbers)  # every good frame, in order, once
    assert source.rejected["truncated"] >= 3 and source.rejected["oversized"] == 1
    assert source.rejected["unknown_id"] == 1 and source.status == "connected"


def test_natnet_definitions_that_change_mid_stream(jaw):
    take = jaw.slice(0, 300)
    renamed = take.replace(markers=tuple(f"{m}_2" for m in take.markers))

    async def during(server, source, received):
        await until(lambda: len(received.frames) > 100)
        server.frames.replace_performers(source_takes([("JawMoCap", renamed)], "natnet", None, None))

    received, source, _ = asyncio.run(play("natnet", [("JawMoCap", take)], during=during))
    names = [f.subjects["JawMoCap"].names for f in received.frames]
    switch = names.index(renamed.markers)
    assert all(n == take.markers for n in names[:switch]) and all(n == renamed.markers for n in names[switch:])
    assert source.protocol.events["models_changed"] == 1 and source.protocol.events["definitions"] == 2
    dropped = source.rejected["no_definitions"]
    assert len(received.frames) + dropped == 300 and dropped <= 5
    assert received.numbers == sorted(set(received.numbers))


@pytest.mark.parametrize("kind", ["natnet", "qtm"])
def test_a_server_that_stalls_and_comes_back(kind, jaw):
    take = jaw.slice(0, 240)
    statuses = []

    async def during(server, source, received):
        await until(lambda: len(received.frames) > 60)
        server.stall(2.5)
        await asyncio.sleep(2.0)
        statuses.append(source.status)

    options = {"server_timeout": 1.0} if kind == "natnet" else {"stall_timeout": 1.0}
    received, source, _ = asyncio.run(play(kind, [("JawMoCap", take)], speed=4.0, source_options=options,
                                           during=during))
    assert received.numbers == list(take.frame_numbers)  # nothing lost, nothing twice
    if kind == "natnet":
        assert statuses == ["retrying"] and source.reconnects == 1
    else:
        assert statuses == ["connected"] and source.reconnects == 0  # TCP stays up; QTMVersion still answers
    assert source.status == "connected"


@pytest.mark.parametrize("kind", ["natnet", "qtm"])
def test_a_server_that_goes_away_and_comes_back(kind, jaw):
    take = jaw.slice(0, 120)

    async def scenario():
        first = make_server(kind, [("JawMoCap", take)], speed=10.0, wait_client=True)
        await first.start()
        port = first.port
        received = Received()
        options = {"server_timeout": 0.5, "backoff": (0.1, 0.4)} if kind == "natnet" else {"backoff": (0.1, 0.4)}
        source = make_source(kind, port, received, **options)
        task = asyncio.create_task(source.run())
        await asyncio.wait_for(first.stream(), 30)
        await until(lambda: len(received.frames) == 120)
        first.close()
        await asyncio.sleep(1.5)
        gone = source.status
        second = make_server(kind, [("JawMoCap", take)], speed=10.0, wait_client=True,
                             port=port)
        await second.start()
        await asyncio.wait_for(second.stream(), 30)
        await until(lambda: len(received.frames) >= 200, 10)
        source.stop()
        await task
        second.close()
        return received, source, gone

    received, source, gone = asyncio.run(scenario())
    assert gone == "retrying" and source.status == "connected" and source.reconnects == 1
    # the second server starts its take again after a pause: a new run, passed; within each run no repeats
    first_run, second_run = received.numbers[:120], received.numbers[120:]
    assert first_run == list(take.frame_numbers)
    assert second_run == sorted(set(second_run)) and second_run[-1] == take.frame_numbers[-1]
    assert source.gate.runs == 2


def test_natnet_repeated_datagrams_are_delivered_once(jaw):
    take = jaw.slice(0, 120)

    async def during(server, source, received):
        original = server.broadcast

        def twice(number, t, subjects, changed):
            original(number, t, subjects, changed)
            original(number, t, subjects, changed)
        server.broadcast = twice

    received, source, _ = asyncio.run(play("natnet", [("JawMoCap", take)], during=during))
    assert received.numbers == list(take.frame_numbers)
    assert source.rejected["repeated"] >= 100


def test_qtm_garbage_on_the_stream_reconnects(jaw):
    take = jaw.slice(0, 300)

    async def during(server, source, received):
        await until(lambda: len(received.frames) > 50)
        for client in list(server.clients):
            client.writer.write(struct.pack("<II", 12, 77) + b"junk")  # packet type 77: no such type

    received, source, server = asyncio.run(play("qtm", [("JawMoCap", take)], speed=4.0,
                                                source_options={"backoff": (0.1, 0.4)}, during=during))
    assert source.reconnects == 1 and source.status == "connected" and server.connections == 2
    assert received.numbers == sorted(set(received.numbers))  # never a frame twice
    assert len(received.frames) > 250  # only the frames sent while it reconnected are missing


def test_nothing_there_yet_is_waiting_then_connected(jaw):
    async def scenario():
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
        probe.close()
        received = Received()
        source = make_source("natnet", port, received, backoff=(0.1, 0.3))
        task = asyncio.create_task(source.run())
        await asyncio.sleep(1.0)
        waiting = source.status
        server = make_server("natnet", [("JawMoCap", jaw.slice(0, 60))], speed=10.0, wait_client=True, port=port)
        await server.start()
        await asyncio.wait_for(server.stream(), 30)
        await until(lambda: len(received.frames) == 60)
        source.stop()
        await task
        server.close()
        return waiting, source

    waiting, source = asyncio.run(scenario())
    assert waiting == "waiting" and source.status == "connected" and source.reconnects == 0


def test_natnet_multicast(jaw):
    """Frames to a multicast group joined on 127.0.0.1; the handshake on the command port as in unicast."""
    group = "239.255.42.99"
    take = jaw.slice(0, 30)

    async def scenario():
        server = make_server("natnet", [("JawMoCap", take)])
        await server.start()
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        data_port = probe.getsockname()[1]
        probe.close()
        spec = parse_input(f"natnet://127.0.0.1:{server.port}?multicast={group}&interface=127.0.0.1"
                           f"&data_port={data_port}")
        received = Received()
        source = NatNetSource(spec, received)
        task = asyncio.create_task(source.run())
        await until(lambda: source.protocol.definitions is not None)
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sender.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        sender.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        try:
            for k in range(30):
                sender.sendto(nn.encode_frame(k, [("JawMoCap", take.frames[k] / 1000)]), (group, data_port))
                await asyncio.sleep(0.005)
            await until(lambda: len(received.frames) == 30, 5)
        finally:
            sender.close()
            source.stop()
            await task
            server.close()
        return received

    try:
        received = asyncio.run(scenario())
    except OSError as exc:  # pragma: no cover - a machine without multicast on loopback
        pytest.skip(f"multicast on 127.0.0.1 not available here: {exc}")
    assert received.numbers == list(range(30))


def test_qtm_labels_that_change_mid_stream(jaw):
    take = jaw.slice(0, 300)
    fewer = take.replace(markers=take.markers[:20], frames=take.frames[:, :20])

    async def during(server, source, received):
        await until(lambda: len(received.frames) > 80)
        server.frames.replace_performers(source_takes([("JawMoCap", fewer)], "qtm", None, None))

    received, source, _ = asyncio.run(play("qtm", [("JawMoCap", take)], speed=4.0, during=during))
    names = [f.subjects["qtm"].names for f in received.frames]
    switch = names.index(fewer.markers)
    assert all(n == take.markers for n in names[:switch]) and all(n == fewer.markers for n in names[switch:])
    assert source.rejected["label_mismatch"] >= 1 and len(received.frames) > 250
    assert received.numbers == sorted(set(received.numbers))


def test_an_on_frame_bug_is_raised_not_retried(jaw):
    async def scenario(kind):
        server = make_server(kind, [("JawMoCap", jaw.slice(0, 60))], speed=10.0, wait_client=True)
        await server.start()

        def broken(frame, arrival_ns):
            raise ZeroDivisionError("the caller's bug")

        source = make_source(kind, server.port, broken)
        task = asyncio.create_task(source.run())
        streaming = asyncio.create_task(server.stream())
        try:
            with pytest.raises(ZeroDivisionError):
                await asyncio.wait_for(task, 20)
        finally:
            server.close()
            await streaming

    for kind in ("natnet", "qtm"):
        asyncio.run(scenario(kind))


class _Hangs(Exception):
    pass


@contextlib.contextmanager
def _no_hang(seconds: float):
    """Fails the test if the event loop is stuck in one call for ``seconds`` (asyncio's own timeouts never fire
    then): SIGALRM raises in the main thread, inside whatever Python loop holds it."""
    def on_alarm(signum, frame):
        raise _Hangs(f"the event loop was stuck for {seconds} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@pytest.mark.parametrize("hostile", ["zero-size header", "endless component count"])
def test_qtm_packets_that_would_hang_qtm_rt_are_refused(jaw, hostile):
    """Review 2026-12-25: qtm-rt's receiver loops forever on a header that says 0 bytes, and its data packet walks
    a declared component count of 2^32 - 1 (about an hour) before anything checks it against the packet's size;
    either froze the daemon's whole event loop. The source cuts and checks packets itself: the first loses the
    stream's framing (counted, reconnected), the second is one bad data packet (counted, dropped)."""
    take = jaw.slice(0, 300)
    bad = (struct.pack("<II", 0, 1) if hostile == "zero-size header" else
           struct.pack("<II", 8 + 24, 3) + struct.pack("<qII", 0, 1, 2**32 - 1) + struct.pack("<II", 0, 1))

    async def during(server, source, received):
        await until(lambda: len(received.frames) > 50)
        for client in list(server.clients):
            client.writer.write(bad)

    with _no_hang(30.0):
        received, source, server = asyncio.run(play("qtm", [("JawMoCap", take)], speed=4.0,
                                                    source_options={"backoff": (0.1, 0.4)}, during=during))
    assert received.numbers == sorted(set(received.numbers)) and len(received.frames) > 250
    if hostile == "zero-size header":
        assert source.rejected["truncated"] == 1 and source.reconnects == 1
    else:
        assert source.rejected["truncated"] == 1 and source.reconnects == 0 and len(received.frames) == 300


def test_a_qtm_server_that_never_answers_is_retried_and_stop_ends_the_source():
    """Review 2026-12-25: a server that accepts the connection and never answers held qtm-rt's version handshake,
    and with it the source, forever (no retry; stop() did not end it)."""
    async def main():
        accepted = []

        async def silent(reader, writer):
            accepted.append(1)
            await reader.read()

        server = await asyncio.start_server(silent, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        source = make_source("qtm", port, Received(), backoff=(0.05, 0.1), command_timeout=0.3)
        task = asyncio.create_task(source.run())
        await until(lambda: len(accepted) >= 3, timeout=10)
        source.stop()
        await asyncio.wait_for(task, 3)
        server.close()
        return source

    source = asyncio.run(main())
    assert source.rejected["session_error"] >= 2 and source.status != "connected"
    assert "no answer to the version handshake" in source.last_error


def test_natnet_forged_server_info_and_definitions_from_the_network_change_nothing(jaw):
    """Review 2026-12-25: a server info announcing NatNet 4.1 (the server speaks 3.0), sent by another machine to
    the source's port, made every later frame undecodable while the source still said "connected"; forged model
    definitions relabelled every later frame."""
    take = jaw.slice(0, 300)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.1", 0))
    stranger_address = "127.0.0.1:%d" % stranger.getsockname()[1]
    forged = [nn.encode_server_info(nn.ServerInfo("evil", (0, 1, 0, 0), (4, 1, 0, 0), 1, 1, False, "0.0.0.0")),
              nn.encode_model_definitions([("JawMoCap", tuple(reversed(take.markers)))])]

    async def during(server, source, received):
        await until(lambda: len(received.frames) > 50)
        for datagram in forged:
            stranger.sendto(datagram, ("127.0.0.1", source.local_address[1]))

    try:
        received, source, server = asyncio.run(play("natnet", [("JawMoCap", take)], speed=4.0, during=during))
    finally:
        stranger.close()
    # every frame after the handshake, none lost to the forgeries (the first may come before the definitions)
    first = received.numbers[0]
    assert received.numbers == list(range(first, first + len(received.numbers))) and len(received.numbers) >= 299
    assert all(f.subjects["JawMoCap"].names == tuple(take.markers) for f in received.frames)
    assert source.rejected["foreign_sender"] == 2 and source.reconnects == 0
    # named, so that a server answering from another of its addresses is seen at once
    assert f"from {stranger_address}, not the server's command port" in source.last_error


def test_a_source_whose_run_fails_is_started_again():
    """Review 2026-12-25: a source whose run() ended on an unforeseen exception stayed dead while the daemon ran
    on (nothing watched its task). Supervised, the crash is reported and the source runs again."""
    class Flaky(QtmSource):
        runs = 0

        async def run(self):
            Flaky.runs += 1
            if Flaky.runs == 1:
                raise ValueError("an unforeseen packet")
            await self._stopping.wait()

    async def main():
        source = Flaky(parse_input("qtm://127.0.0.1:1"), Received())
        crashes = []
        task = asyncio.create_task(source.run_supervised(crashes.append, pause=0.05))
        await until(lambda: Flaky.runs == 2)
        assert source.status == "waiting" and "an unforeseen packet" in source.last_error
        source.stop()
        await asyncio.wait_for(task, 2)
        return crashes

    crashes = asyncio.run(main())
    assert [str(c) for c in crashes] == ["an unforeseen packet"]


def test_a_supervised_source_whose_on_frame_failed_once_streams_again(jaw):
    """Review 2026-12-25 (of the supervision above): an on_frame error was kept after run() raised it, so every
    restart ended on it at once (14 crashes in 3 s)."""
    calls = {"n": 0}

    def on_frame(frame, arrival_ns):
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("a transient bug in on_frame, once")

    async def main():
        server = make_server("qtm", [("JawMoCap", jaw.slice(0, 600))], speed=2.0)
        await server.start()
        streaming = asyncio.create_task(server.stream())
        source = make_source("qtm", server.port, on_frame, backoff=(0.05, 0.1))
        crashes = []
        task = asyncio.create_task(source.run_supervised(crashes.append, pause=0.05))
        await until(lambda: calls["n"] > 60)
        source.stop()
        await asyncio.wait_for(task, 5)
        streaming.cancel()
        server.close()
        return crashes

    crashes = asyncio.run(main())
    assert [str(c) for c in crashes] == ["a transient bug in on_frame, once"]


def test_an_input_that_cannot_be_opened_is_retried_not_counted_as_a_crash():
    """Review 2026-12-25: a NatNet interface that is not up (a UsageError from opening its sockets) was taken for a
    crash: a traceback and an internal_error a second, for ever."""
    async def main():
        source = make_source("natnet", 1511, Received(), backoff=(0.05, 0.1))
        source.spec = parse_input("natnet://127.0.0.1?interface=192.0.2.77")   # TEST-NET: not this machine's
        crashes = []
        task = asyncio.create_task(source.run_supervised(crashes.append, pause=0.05))
        await until(lambda: source.last_error and "command socket" in source.last_error)
        await asyncio.sleep(0.3)
        source.stop()
        await asyncio.wait_for(task, 2)
        return source, crashes

    source, crashes = asyncio.run(main())
    assert crashes == [] and source.status == "waiting"


@pytest.mark.parametrize("host, expected", [("127.0.0.1", {"127.0.0.1"}), ("0.0.0.0", {"0.0.0.0", "127.0.0.1", "::1"}),
                                            ("localhost", {"127.0.0.1"})])
def test_natnet_replies_are_taken_from_the_servers_addresses(host, expected):
    source = make_source("natnet", 1510, Received())
    source.spec = parse_input(f"natnet://{host}")
    addresses = asyncio.run(source._server_addresses())
    assert {a for a, _ in addresses} >= expected and {p for _, p in addresses} == {1510}
