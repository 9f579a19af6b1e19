"""The replay servers against independent clients: the `natnet` package's NatNetClient (unicast) for the NatNet
server, qtm-rt (Qualisys' own client) for the fake QTM RT server."""

import asyncio

import numpy as np
import pytest

from streamer.capture.servers import NatNetReplayServer, QtmReplayServer, ReplayFrames
from streamer.errors import UsageError
from streamer.formats import qtm
from streamer.formats.takes import read_take


@pytest.fixture(scope="module")
def jaw_m(animface):
    return read_take(animface / "JawMoCap.c3d").slice(0, 240).in_units("m")


def test_replay_frames_side_by_side(jaw_m):
    short = jaw_m.slice(0, 10)
    frames = ReplayFrames([("A", jaw_m), ("B", short)])
    number, t, subjects = frames.frame(9)
    assert number == jaw_m.first_frame + 9 and [n for n, _ in subjects] == ["A", "B"]
    assert [n for n, _ in frames.frame(10)[2]] == ["A"]
    # looped, each take starts again at its own end: B never leaves (it was absent for 230 frames of every 240)
    looped = ReplayFrames([("A", jaw_m), ("B", short)], loop=True)
    for k in (9, 10, 25, 239, 240, 250):
        number, _, subjects = looped.frame(k)
        assert number == jaw_m.first_frame + k
        assert [n for n, _ in subjects] == ["A", "B"]
        np.testing.assert_array_equal(subjects[0][1], jaw_m.frames[k % 240])
        np.testing.assert_array_equal(subjects[1][1], short.frames[k % 10])
    with pytest.raises(UsageError, match="rates"):
        ReplayFrames([("A", jaw_m), ("B", jaw_m.replace(rate=120.0))])
    with pytest.raises(UsageError, match="share a name"):
        ReplayFrames([("A", jaw_m), ("A", jaw_m)])


def test_natnet_package_client_reads_the_replay_server(jaw_m):
    import natnet
    got, definitions = [], []

    async def scenario():
        server = NatNetReplayServer(ReplayFrames([("JawMoCap", jaw_m)]), speed=4.0, wait_client=False)
        await server.start()
        client = natnet.NatNetClient(server_ip_address="127.0.0.1", local_ip_address="127.0.0.1",
                                     command_port=server.port, data_port=server.data_port, use_multicast=False)
        client.on_data_frame_received_event.handlers.append(got.append)
        client.on_data_description_received_event.handlers.append(definitions.append)
        loop = asyncio.get_running_loop()
        stream = asyncio.create_task(server.stream())
        await loop.run_in_executor(None, client.connect, 5.0)  # blocking: server info over the command port
        client.request_modeldef()
        client.run_async()
        await stream
        await asyncio.sleep(0.3)
        client.stop_async()
        info = client.server_info
        client.shutdown()
        server.close()
        return info

    info = asyncio.run(scenario())
    assert info.application_name == "streamer replay" and info.nat_net_protocol_version.components[:2] == (3, 0)
    assert [(m.name, m.marker_names) for m in definitions[0].marker_sets] == [("JawMoCap", jaw_m.markers)]
    assert len(got) > 150  # those sent after its connect
    for frame in got:
        k = frame.prefix.frame_number - jaw_m.first_frame
        [marker_set] = frame.marker_sets
        np.testing.assert_allclose(np.array(marker_set.marker_pos_list), jaw_m.frames[k], atol=1e-6)


def test_qtm_rt_talks_to_the_fake_qtm(jaw_m):
    import qtm_rt
    take = jaw_m.in_units("mm")

    async def scenario():
        server = QtmReplayServer(ReplayFrames([("Alice", take), ("Bob", take.slice(0, 100))]), speed=4.0,
                                 wait_client=True)
        await server.start()
        connection = await qtm_rt.connect("127.0.0.1", server.port, version="1.25")
        assert connection is not None
        answers = {"version": await connection.qtm_version(), "order": await connection.byte_order()}
        xml = await connection.get_parameters(["3d"])
        with pytest.raises(qtm_rt.QRTCommandException):
            await connection.get_current_frame(components=["6d"])
        packets = []
        stream = asyncio.create_task(server.stream())
        await connection.stream_frames(components=["3dres"], on_packet=packets.append)
        await stream
        await asyncio.sleep(0.2)
        await connection.stream_frames_stop()
        current = await connection.get_current_frame(components=["3d"])
        connection.disconnect()
        server.close()
        return answers, xml, packets, current, server

    answers, xml, packets, current, server = asyncio.run(scenario())
    assert answers["order"] == b"Byte order is little endian"
    labels = qtm.parse_3d_parameters(xml).labels
    assert labels[:2] == ("Alice_ForeHead_M", "Alice_ForeHead_L") and len(labels) == 2 * take.n_markers
    assert [p.framenumber for p in packets] == list(take.frame_numbers)
    for k, packet in enumerate(packets):
        _, markers = packet.get_3d_markers_residual()
        xyz = np.array([[m.x, m.y, m.z] for m in markers])
        np.testing.assert_allclose(xyz[:41], take.frames[k], atol=1e-3)
        if k >= 100:
            assert np.isnan(xyz[41:]).all()
    assert current.framenumber == take.frame_numbers[-1]
    assert server.rejected["unsupported_component"] == 1
