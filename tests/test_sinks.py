"""Sinks: OSC and VMC over real loopback sockets read by python-osc, blend maps, client queues, the recorder."""

import asyncio
import socket
from pathlib import Path

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage as PyOscMessage

from streamer.errors import TakeFormatError, UsageError
from streamer.formats.takes import read_take
from streamer.sinks import (BlendMap, ClientQueue, OscSink, Recorder, VmcSink, assemble_take, load_vmc_map,
                            parse_vmc_map, read_spool)


@pytest.fixture
def receiver():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(2)
    yield sock
    sock.close()


def test_osc_sink_sends_frames_and_names(receiver):
    sink = OscSink("127.0.0.1", receiver.getsockname()[1], ["a", "b"], ["jaw", "smile"])
    try:
        sink.send_names()
        sink.send_frame(3, 0.25, np.array([[1, 2, 3], [4, 5, np.nan]]), np.array([0.1, 0.2]))
        sink.send_frame(4, 0.3, np.zeros((2, 3)), None)  # no contractions: markers only
        got = [PyOscMessage(receiver.recv(2048)) for _ in range(5)]
    finally:
        sink.close()
    assert [m.address for m in got] == ["/streamer/markers/names", "/streamer/muscles/names", "/streamer/markers",
                                         "/streamer/muscles", "/streamer/markers"]
    assert got[0].params == ["a", "b"] and got[1].params == ["jaw", "smile"]
    assert got[2].params[:7] == [3, 0.25, 1, 2, 3, 4, 5] and np.isnan(got[2].params[7])
    assert got[3].params == [3, 0.25, pytest.approx(0.1), pytest.approx(0.2)]
    assert got[4].params[0] == 4
    assert sink.stats()["sent"] == 5 and sink.stats()["errors"] == 0


def test_osc_sink_survives_a_vanished_receiver():
    """A renderer that quits leaves a closed port: sends go on without raising, and reach it when it is back."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    sink = OscSink("127.0.0.1", port, ["a"], [])
    probe.close()  # the renderer vanishes
    try:
        for n in range(50):
            sink.send_frame(n, n / 60, np.zeros((1, 3)), None)
        back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        back.bind(("127.0.0.1", port))
        back.settimeout(2)
        sink.send_frame(99, 1.0, np.ones((1, 3)), None)
        assert PyOscMessage(back.recv(2048)).params[0] == 99
        back.close()
    finally:
        sink.close()


def test_vmc_sink_one_apply_per_frame(receiver):
    blend = BlendMap(("jawOpen", "mouthSmileLeft"), np.array([[2.0, 0.0], [0.0, 1.0]]), 0.0, 1.0)
    sink = VmcSink("127.0.0.1", receiver.getsockname()[1], blend)
    try:
        sink.send_frame(1, 0.5, None, np.array([0.2, 1.7]))
        sink.send_frame(2, 0.6, None, None)  # no contractions: nothing to send
        sink.send_frame(3, 0.7, None, np.array([0.7, -0.1]))
        bundles = [OscBundle(receiver.recv(2048)) for _ in range(2)]
    finally:
        sink.close()
    frames = [[(m.address, m.params) for m in b] for b in bundles]
    assert frames[0] == [("/VMC/Ext/OK", [1]), ("/VMC/Ext/T", [0.5]), ("/VMC/Ext/Blend/Val", ["jawOpen", pytest.approx(0.4)]),
                         ("/VMC/Ext/Blend/Val", ["mouthSmileLeft", 1.0]), ("/VMC/Ext/Blend/Apply", [])]
    assert frames[1][2:4] == [("/VMC/Ext/Blend/Val", ["jawOpen", 1.0]), ("/VMC/Ext/Blend/Val", ["mouthSmileLeft", 0.0])]


def test_vmc_map_parsing():
    channels = ("Left_Zygomatic_Major", "Right_Zygomatic_Major", "jaw")
    blend = parse_vmc_map('clamp = [0, 1]\n[blend]\njawOpen = "jaw"\n'
                          'mouthSmile = { Left_Zygomatic_Major = 0.5, Right_Zygomatic_Major = 0.5 }\n', channels)
    assert blend.names == ("jawOpen", "mouthSmile")
    np.testing.assert_array_equal(blend.matrix, [[0, 0, 1], [0.5, 0.5, 0]])
    np.testing.assert_allclose(blend.apply(np.array([0.4, 0.8, 2.0])), [1.0, 0.6])
    identity = BlendMap.identity(channels)
    np.testing.assert_array_equal(identity.apply(np.array([-1.0, 2.0, 3.0])), [-1, 2, 3])  # no clamp


@pytest.mark.parametrize("text, problem", [
    ("[blend]\nx = 'nope'\n", "does not have"),
    ("[blend]\n", "non-empty"),
    ("clamp = [1, 0]\n[blend]\nx = 'a'\n", "clamp"),
    ("[blend]\nx = { a = 'heavy' }\n", "must be a number"),
    ("scale = 2\n[blend]\nx = 'a'\n", "unknown keys"),
    ("[blend\n", "not valid TOML"),
])
def test_vmc_map_errors(text, problem):
    with pytest.raises(UsageError, match=problem):
        parse_vmc_map(text, ("a",), "map.toml")


def test_vmc_map_file_not_found(tmp_path):
    with pytest.raises(UsageError, match="cannot read"):
        load_vmc_map(tmp_path / "absent.toml", ("a",))


def test_client_queue_drops_oldest_frames_and_keeps_control():
    async def scenario():
        queue = ClientQueue("c", maxlen=3)
        queue.put_control("hello")
        for i in range(10):
            queue.put_frame(f"frame {i}")
        queue.put_control("state")
        got = [await queue.get() for _ in range(5)]
        waiter = asyncio.ensure_future(queue.get())
        await asyncio.sleep(0.01)
        assert not waiter.done()  # an empty queue waits ...
        queue.put_frame("frame 10")
        assert await asyncio.wait_for(waiter, 1) == "frame 10"  # ... until something comes
        queue.close()
        return got, queue.dropped, await queue.get()

    got, dropped, after_close = asyncio.run(scenario())
    assert got == ["hello", "state", "frame 7", "frame 8", "frame 9"]
    assert dropped == 7 and after_close is None


def test_recorder_writes_a_take_with_gaps_missing(tmp_path):
    path = tmp_path / "rec.npz"
    recorder = Recorder(path, ("a", "b"), "mm")
    frames = {n: np.full((2, 3), float(n)) for n in (10, 11, 12, 14, 15)}  # 13 never arrived
    frames[12][1] = np.nan
    for n, f in frames.items():
        recorder.send_frame(n, 1.0 + (n - 10) / 60, f, None)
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
        recorder.send_frame(n, n / 60, f, None)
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


def test_shipped_example_vmc_map_fits_the_default_rig():
    from streamer.rigs import load_rig

    rig = load_rig()
    blend = load_vmc_map("example", rig.channels)
    assert "jawOpen" in blend.names and blend.low == 0.0 and blend.high == 1.0
    top = rig.ranges[:, 1]
    # a fully contracted channel drives its blend shapes to at most 1, the jaw's to exactly 1
    assert blend.apply(top).max() <= 1.0
    assert blend.apply(top)[blend.names.index("jawOpen")] == pytest.approx(1.0)
    puffed = blend.apply(rig.contraction_vector({"Left_Cheek_Puff": 12.0, "Right_Cheek_Puff": 12.0}))
    assert puffed[blend.names.index("cheekPuff")] == pytest.approx(1.0, abs=0.01)
    assert blend.apply(rig.contraction_vector({"Left_Cheek_Puff": -5.0}))[blend.names.index("cheekPuff")] == 0.0
    values = blend.apply(rig.contraction_vector({"Left_Zygomatic_Major": 1.9}))
    assert values[blend.names.index("mouthSmileLeft")] == pytest.approx(1.0, abs=0.01)
    assert values[blend.names.index("mouthSmileRight")] == 0.0


def test_client_queue_never_loses_the_latest_state():
    """A client that stops reading for longer than its control queue holds still gets the current state."""
    async def drain(queue, n):
        got = [await queue.get() for _ in range(n)]
        queue.close()
        return got

    queue = ClientQueue("c", maxlen=2, control_maxlen=4)
    queue.put_control("hello")
    queue.put_state("state rate 1.2")
    for i in range(10):
        queue.put_control(f"status {i}")  # a status push a second while the client is stalled
    assert asyncio.run(drain(queue, 4)) == ["state rate 1.2", "status 7", "status 8", "status 9"]

    queue = ClientQueue("c", maxlen=2, control_maxlen=4)
    queue.put_state("state rate 1.2")
    queue.put_state("state rate 1.1")
    for i in range(10):
        queue.put_control(f"status {i}")
        queue.put_frame(f"frame {i}")
    queue.put_state("state rate 1.0")  # once newer, an older state may go like any other message
    queue.put_control("ack")
    assert asyncio.run(drain(queue, 6)) == ["status 8", "status 9", "state rate 1.0", "ack", "frame 8", "frame 9"]
    queue = ClientQueue("c", maxlen=2)  # a reader keeping up gets every change, in order
    queue.put_state("a")
    queue.put_state("b")
    assert asyncio.run(drain(queue, 2)) == ["a", "b"]
