"""The NatNet client protocol object, fed real Motive packets and encoded ones, with no sockets."""

import numpy as np
import pytest

from streamer.capture.natnet_client import NatNetClientProtocol
from streamer.formats import natnet as nn

V3 = (3, 0, 0, 0)
INFO = nn.encode_server_info(nn.ServerInfo("Motive", (2, 1, 0, 0), V3, 1, 1511, False, "0.0.0.0"))
FACE = ("Nose", "Chin", "ForeHead")


def frame(number, sets, params=0, version=V3):
    return nn.encode_frame(number, sets, timestamp=number / 120, params=params, version=version)


def ids(outgoing):
    return [nn.split_message(d)[0] for d in outgoing]


@pytest.fixture
def connected():
    client = NatNetClientProtocol()
    client.start(0.0)
    assert ids(client.take_outgoing()) == [nn.NAT_CONNECT]
    client.receive(INFO, 0.01)
    assert ids(client.take_outgoing()) == [nn.NAT_REQUEST_MODELDEF]
    client.receive(nn.encode_model_definitions([("Alice", FACE), ("all", FACE)]), 0.02)
    return client


def test_handshake_with_the_real_motive_packets(reference_data):
    folder = reference_data / "natnet"
    client = NatNetClientProtocol()
    client.start(0.0)
    client.take_outgoing()
    assert client.receive((folder / "mocapframe_packet_v3.bin").read_bytes(), 0.0) is None
    assert client.rejected == {"no_server_info": 1}
    client.receive((folder / "serverinfo_packet_v3.bin").read_bytes(), 0.1)
    assert client.server_info.natnet_version == V3
    assert ids(client.take_outgoing()) == [nn.NAT_REQUEST_MODELDEF]
    client.receive((folder / "modeldef_packet_v3.bin").read_bytes(), 0.2)
    assert [m.name for m in client.definitions.marker_sets] == ["RaceQuad", "all"]
    # The real frame carries no marker sets (only a rigid body and labelled markers): nothing to deliver.
    assert client.receive((folder / "mocapframe_packet_v3.bin").read_bytes(), 0.3) is None


def test_frames_become_subjects(connected):
    positions = np.array([[0.1, 1.6, 0.2], [0.1, 1.5, 0.2], [np.nan] * 3])
    got = connected.receive(frame(7, [("Alice", positions), ("all", positions)]), 1.0)
    assert got.number == 7 and got.time == pytest.approx(7 / 120)
    assert list(got.subjects) == ["Alice"]  # Motive's own "all" set is left out
    alice = got.subjects["Alice"]
    assert alice.names == FACE
    np.testing.assert_allclose(alice.positions[:2], positions[:2], rtol=1e-6)
    assert np.isnan(alice.positions[2]).all()


def test_models_changed_asks_again_and_waits_for_the_new_names(connected):
    positions = np.ones((3, 3))
    assert connected.receive(frame(1, [("Alice", positions)]), 1.0) is not None
    assert connected.receive(frame(2, [("Alice", positions)], params=nn.FRAME_MODELS_CHANGED), 1.01) is None
    assert ids(connected.take_outgoing()) == [nn.NAT_REQUEST_MODELDEF]
    assert connected.rejected["no_definitions"] == 1 and connected.events["models_changed"] == 1
    connected.receive(nn.encode_model_definitions([("Alice", ("A", "B", "C", "D"))]), 1.02)
    got = connected.receive(frame(3, [("Alice", np.ones((4, 3)))]), 1.03)
    assert got.subjects["Alice"].names == ("A", "B", "C", "D")


def test_mismatch_and_unknown_sets_are_counted_others_kept(connected):
    got = connected.receive(frame(1, [("Alice", np.ones((2, 3))), ("Bob", np.ones((1, 3)))]), 1.0)
    assert got is None
    assert connected.rejected["definition_mismatch"] == 1 and connected.rejected["unknown_marker_set"] == 1
    assert ids(connected.take_outgoing()) == [nn.NAT_REQUEST_MODELDEF]  # one request, not one per problem


def test_vanished_marker_set_is_an_event(connected):
    # Motive flags a change of the tracked models in a frame; the client asks for the definitions again.
    connected.receive(frame(0, [("Alice", np.ones((3, 3)))], params=nn.FRAME_MODELS_CHANGED), 0.4)
    assert ids(connected.take_outgoing()) == [nn.NAT_REQUEST_MODELDEF]
    connected.receive(nn.encode_model_definitions([("Alice", FACE), ("Bob", ("x",))]), 0.5)
    connected.receive(frame(1, [("Alice", np.ones((3, 3))), ("Bob", np.ones((1, 3)))]), 1.0)
    got = connected.receive(frame(2, [("Alice", np.ones((3, 3)))]), 1.01)
    assert list(got.subjects) == ["Alice"] and connected.events["marker_set_vanished"] == 1


def test_bad_packets_are_counted_never_raised(connected):
    good = frame(5, [("Alice", np.ones((3, 3)))])
    for bad in (good[:-3], good + b"\0", b"\x63\x00\x00\x00", b"\x07", nn.encode_connect()):
        assert connected.receive(bad, 2.0) is None
    assert connected.rejected == {"truncated": 2, "oversized": 1, "unknown_id": 1, "unexpected_message": 1}
    assert connected.receive(good, 2.1).number == 5


def test_keepalives_and_repeated_definition_requests():
    client = NatNetClientProtocol(keepalive_interval=1.0, retry_interval=1.0)
    client.start(0.0)
    client.take_outgoing()
    client.tick(0.5)
    assert client.take_outgoing() == []  # no server yet: repeating the connect is the pump's (with backoff)
    client.receive(INFO, 1.0)
    client.take_outgoing()
    client.tick(1.5)
    assert ids(client.take_outgoing()) == [nn.NAT_KEEPALIVE]
    client.tick(2.1)  # the definitions never came
    assert ids(client.take_outgoing()) == [nn.NAT_REQUEST_MODELDEF]
    client.tick(2.6)
    assert ids(client.take_outgoing()) == [nn.NAT_KEEPALIVE]


def test_natnet_41_stream():
    client = NatNetClientProtocol()
    client.start(0.0)
    client.receive(nn.encode_server_info(nn.ServerInfo("Motive", (3, 1, 0, 0), (4, 1, 0, 0), 1, 1511, False,
                                                       "0.0.0.0")), 0.0)
    client.receive(nn.encode_model_definitions([("Alice", FACE)], (4, 1, 0, 0)), 0.0)
    got = client.receive(frame(9, [("Alice", np.ones((3, 3)))], version=(4, 1, 0, 0)), 0.1)
    assert got.subjects["Alice"].names == FACE


def test_server_info_and_definitions_nobody_asked_for_change_nothing(connected):
    """Review 2026-12-25: one server info announcing NatNet 4.1 to a client of a 3.0 server, from anyone on the
    network, made every later frame undecodable; one set of model definitions with the markers in another order
    silently relabelled every later frame."""
    positions = np.arange(9.0).reshape(3, 3)
    forged_info = nn.encode_server_info(nn.ServerInfo("evil", (0, 1, 0, 0), (4, 1, 0, 0), 1, 1, False, "0.0.0.0"))
    relabelled = nn.encode_model_definitions([("Alice", FACE[::-1]), ("all", FACE)])
    # from another address than the server's command port
    connected.receive(forged_info, 0.5, from_server=False)
    connected.receive(relabelled, 0.51, from_server=False)
    # from the server's address, but unasked
    connected.receive(forged_info, 0.52)
    connected.receive(relabelled, 0.53)
    got = connected.receive(frame(1, [("Alice", positions)]), 1.0)
    assert got.subjects["Alice"].names == FACE
    np.testing.assert_array_equal(got.subjects["Alice"].positions, positions)
    assert connected.server_info == nn.decode_server_info(nn.split_message(INFO)[1])
    assert dict(connected.rejected) == {"foreign_sender": 2, "unexpected_message": 2}
