"""NatNet codec: the real Motive 2.1 / NatNet 3.0 packets in tests/data/natnet, the `natnet` package's decoder as
an independent peer, byte layouts written out here from NatNet's documented structures, and hostile packets."""

import struct

import numpy as np
import pytest

import natnet as natnet_pkg
from natnet.packet_buffer import PacketBuffer  # noqa: E402
from natnet.version import Version  # noqa: E402

from streamer.errors import CapturePacketError, InputError  # noqa: E402
from streamer.formats import natnet as nn  # noqa: E402
from streamer.formats.takes import read_take  # noqa: E402

V3 = (3, 0, 0, 0)
V41 = (4, 1, 0, 0)
PACKETS = ["serverinfo_packet_v3.bin", "modeldef_packet_v3.bin", "mocapframe_packet_v3.bin",
           "mocapframe_packet_occluded_v3.bin", "connect_packet_v3.bin", "discovery_packet_v3.bin",
           "echorequest_packet_v3.bin", "echoresponse_packet_v3.bin", "requestmodeldef_packet_v3.bin"]


@pytest.fixture(scope="module")
def packets(reference_data):
    folder = reference_data / "natnet"
    return {name: (folder / name).read_bytes() for name in PACKETS}


def peer(data: bytes, kind, version=V3):
    """Decode ``data`` (a whole message) with the `natnet` package."""
    buffer = PacketBuffer(data)
    buffer.pointer = 4
    value = kind.read_from_buffer(buffer, Version(*version))
    return value, buffer.pointer


def decode(data, version=V3):
    message_id, payload = nn.split_message(data)
    if message_id == nn.NAT_FRAMEOFDATA:
        return nn.decode_frame(payload, version)
    if message_id == nn.NAT_MODELDEF:
        return nn.decode_model_definitions(payload, version)
    if message_id == nn.NAT_SERVERINFO:
        return nn.decode_server_info(payload)
    return message_id, payload


# ------------------------------------------------------------------------------------------ real packets
def test_server_info_real(packets):
    info = decode(packets["serverinfo_packet_v3.bin"])
    # SampleClient printed "Application: Motive (ver. 2.1.0.0)", "NatNet Version: 3.0.0.0".
    assert info.app_name == "Motive" and info.app_version == (2, 1, 0, 0) and info.natnet_version == (3, 0, 0, 0)
    assert info.data_port == 1511 and info.multicast is True and info.multicast_group == "239.255.42.99"
    theirs, _ = peer(packets["serverinfo_packet_v3.bin"], natnet_pkg.ServerInfo)
    assert theirs.application_name == info.app_name
    assert theirs.nat_net_protocol_version.components == info.natnet_version


def test_model_definitions_real(packets):
    data = packets["modeldef_packet_v3.bin"]
    defs = decode(data)
    assert [(m.name, m.marker_names) for m in defs.marker_sets] == [
        ("RaceQuad", ("Marker1", "Marker2", "Marker3", "Marker4", "Marker5")),
        ("all", tuple(f"RaceQuad_{i}" for i in range(1, 6)))]
    assert defs.model_ids == {"RaceQuad": 2} and defs.skipped == {"rigid body": 1}
    theirs, end = peer(data, natnet_pkg.DataDescriptions)
    assert end == len(data)
    assert [(m.name, m.marker_names) for m in theirs.marker_sets] == [(m.name, m.marker_names)
                                                                      for m in defs.marker_sets]


def test_frame_real_known_values(packets):
    data = packets["mocapframe_packet_v3.bin"]
    frame = decode(data)
    # tests/data/README.md: frame 162734, rigid body 2 at (0.1744466, 1.4471314, -0.7343040) m, six labelled
    # markers (the first model 2 marker 1 at (0.1272162, 1.5050275, -0.8858284), the last unlabelled id 50007),
    # timestamp 1356.117 s.
    assert frame.number == 162734
    assert frame.rigid_bodies["id"].tolist() == [2]
    np.testing.assert_allclose(frame.rigid_bodies["pos"][0], [0.1744466, 1.4471314, -0.7343040], atol=1e-7)
    assert len(frame.labelled) == 6
    assert (frame.labelled.model_ids[0], frame.labelled.marker_ids[0]) == (2, 1)
    np.testing.assert_allclose(frame.labelled.positions[0], [0.1272162, 1.5050275, -0.8858284], atol=1e-7)
    assert frame.labelled.ids[-1] == 50007 and frame.labelled.unlabelled.tolist() == [False] * 5 + [True]
    assert frame.timestamp == pytest.approx(1356.117, abs=1e-3)
    assert frame.marker_sets == () and frame.unlabelled.shape == (5, 3)
    assert not frame.tracked_models_changed and not frame.recording


@pytest.mark.parametrize("name", ["mocapframe_packet_v3.bin", "mocapframe_packet_occluded_v3.bin"])
def test_frame_real_same_as_natnet_package(packets, name):
    data = packets[name]
    ours = decode(data)
    theirs, end = peer(data, natnet_pkg.DataFrame)
    # The package stops before the 4-byte end-of-data tag Motive appends; we read it.
    assert end == len(data) - 4 and data[-4:] == b"\0\0\0\0"
    assert ours.number == theirs.prefix.frame_number
    assert [n for n, _ in ours.marker_sets] == [m.model_name for m in theirs.marker_sets]
    for (_, positions), theirs_set in zip(ours.marker_sets, theirs.marker_sets):
        np.testing.assert_array_equal(positions, np.array(theirs_set.marker_pos_list))
    assert ours.labelled.ids.tolist() == [m.id_num for m in theirs.labeled_markers]
    np.testing.assert_array_equal(ours.labelled.positions, np.array([m.pos for m in theirs.labeled_markers]))
    assert ours.labelled.params.tolist() == [m.param for m in theirs.labeled_markers]
    np.testing.assert_array_equal(ours.labelled.residuals, [m.residual for m in theirs.labeled_markers])
    assert ours.timestamp == theirs.suffix.timestamp and ours.params == theirs.suffix.param
    assert ours.transmit == theirs.suffix.stamp_transmit


def test_occluded_marker_is_missing(packets):
    frame = decode(packets["mocapframe_packet_occluded_v3.bin"])
    assert frame.number == 269007
    # Labelled marker 7 << 16 | 2 is flagged occluded (params 0x0b); the frame's rigid body 7 is "FakeTree".
    assert frame.labelled.occluded.tolist() == [True, False, False, False]
    assert frame.labelled.ids[0] == (7 << 16) | 2 and frame.rigid_bodies["id"].tolist() == [7]
    definitions = nn.ModelDefinitions((nn.MarkerSetDefinition("FakeTree", tuple(f"M{i}" for i in range(1, 6))),),
                                      {"FakeTree": 7})
    sets = dict(nn.apply_occlusion(frame, definitions))
    assert np.isnan(sets["FakeTree"][1]).all()
    assert np.isfinite(np.delete(sets["FakeTree"], 1, axis=0)).all()
    assert np.isfinite(sets["all"]).all()  # "all" is no model: nothing ties the label to it


def test_client_requests_real(packets):
    assert nn.split_message(packets["requestmodeldef_packet_v3.bin"]) == (nn.NAT_REQUEST_MODELDEF, b"")
    assert packets["requestmodeldef_packet_v3.bin"] == nn.encode_request_model_definitions()
    message_id, payload = nn.split_message(packets["connect_packet_v3.bin"])
    assert message_id == nn.NAT_CONNECT and nn.decode_connect(payload) == ("NatNetLib", (3, 0, 0, 0), (3, 0, 0, 0))
    assert nn.encode_connect("NatNetLib", (3, 0, 0, 0), (3, 0, 0, 0)) == packets["connect_packet_v3.bin"]
    assert nn.split_message(packets["discovery_packet_v3.bin"])[0] == nn.NAT_DISCOVERY
    echo = packets["echorequest_packet_v3.bin"]
    assert nn.encode_echo_request(struct.unpack_from("<Q", echo, 4)[0]) == echo
    assert nn.split_message(packets["echoresponse_packet_v3.bin"])[0] == nn.NAT_ECHORESPONSE
    assert nn.encode_keep_alive() == b"\x0a\x00\x00\x00"


# --------------------------------------------------------------------------------- encoders via the package
@pytest.fixture(scope="module")
def face_metres(animface):
    take = read_take(animface / "JawMoCap.c3d").in_units("m")
    return take


@pytest.mark.parametrize("version", [V3, V41])
def test_encoded_frame_decodes_with_natnet_package(face_metres, version):
    positions = face_metres.frames[10].copy()
    positions[3] = np.nan  # one occluded marker
    labelled = nn.LabelledMarkers(np.array([(1 << 16) | 1, (1 << 16) | 4], np.uint32), positions[[0, 3]],
                                  np.array([0.01, 0.01]), np.array([0, nn.MARKER_OCCLUDED], np.uint16),
                                  np.array([1e-4, 0.0]))
    data = nn.encode_frame(1234, [("Alice", positions), ("Bob", positions[:5] + 1)], labelled=labelled,
                           timestamp=12.5, params=nn.FRAME_MODELS_CHANGED, version=version)
    theirs, end = peer(data, natnet_pkg.DataFrame, version)
    if version == V3:
        assert theirs.suffix.tracked_models_changed and end == len(data) - 4
    else:  # the package has no 4.1 precision timestamp: it takes its first bytes (0 here) for the frame params
        assert not theirs.suffix.tracked_models_changed
    assert theirs.prefix.frame_number == 1234
    assert [m.model_name for m in theirs.marker_sets] == ["Alice", "Bob"]
    expected = np.nan_to_num(positions.astype(np.float32), nan=0.0)
    np.testing.assert_array_equal(np.array(theirs.marker_sets[0].marker_pos_list, np.float32), expected)
    assert [m.id_num for m in theirs.labeled_markers] == labelled.ids.tolist()
    assert [m.occluded for m in theirs.labeled_markers] == [False, True]
    assert theirs.suffix.timestamp == 12.5
    ours = decode(data, version)
    assert ours.tracked_models_changed and ours.number == 1234
    got = dict(ours.marker_sets)["Alice"]
    assert np.isnan(got[3]).all()  # written as zeros, read back as missing
    np.testing.assert_array_equal(np.delete(got, 3, 0), np.delete(positions.astype(np.float32), 3, 0))


@pytest.mark.parametrize("version", [V3, V41])
def test_encoded_definitions_decode_with_natnet_package(face_metres, version):
    sets = [nn.MarkerSetDefinition("JawMoCap", face_metres.markers), nn.MarkerSetDefinition("Bob", ("a", "b"))]
    data = nn.encode_model_definitions(sets, version)
    theirs, end = peer(data, natnet_pkg.DataDescriptions, version)
    assert end == len(data)
    assert [(m.name, m.marker_names) for m in theirs.marker_sets] == [(s.name, s.marker_names) for s in sets]
    assert decode(data, version).marker_sets == tuple(sets)


def test_encoded_server_info_decodes_with_natnet_package():
    info = nn.ServerInfo("streamer replay", (0, 1, 0, 0), (4, 1, 0, 0), 1_000_000_000, 9001, False, "0.0.0.0")
    data = nn.encode_server_info(info)
    theirs, _ = peer(data, natnet_pkg.ServerInfo)
    assert theirs.application_name == "streamer replay"
    assert theirs.nat_net_protocol_version.components == (4, 1, 0, 0)
    assert decode(data) == info


# ------------------------------------------------------------------ layouts written out from NatNet's structures
def cstr(text):
    return text.encode() + b"\0"


def i32(*values):
    return struct.pack(f"<{len(values)}i", *values)


def f32(*values):
    return struct.pack(f"<{len(values)}f", *values)


def definitions_v3_every_kind() -> bytes:
    """Model definitions, NatNet 3.0: a rigid body, a skeleton of two bones, a force plate, a device, a camera and
    the marker set, each written field by field."""
    rigid_body = cstr("Head") + i32(5, -1) + f32(0, 0, 0) + i32(2) + f32(1, 2, 3, 4, 5, 6) + i32(0, 0)
    bone = cstr("Hip") + i32(1, -1) + f32(0, 0, 0) + i32(1) + f32(0, 0, 0) + i32(0)
    skeleton = cstr("Skel") + i32(9, 2) + bone + bone
    force_plate = (i32(1) + cstr("FP-1") + f32(0.5, 0.6) + f32(0, 0, 0) + f32(*range(144))
                   + f32(*range(12))          # four corners x 3
                   + i32(2, 1, 2) + cstr("Fx") + cstr("Fy"))
    device = i32(3) + cstr("EMG") + cstr("SN") + i32(1, 1, 1) + cstr("ch1")
    camera = cstr("Cam 1") + f32(1, 2, 3) + f32(0, 0, 0, 1)
    marker_set = cstr("Face") + i32(2) + cstr("Nose") + cstr("Chin")
    payload = i32(6) + i32(1) + rigid_body + i32(2) + skeleton + i32(3) + force_plate + i32(4) + device \
        + i32(5) + camera + i32(0) + marker_set
    return struct.pack("<HH", 5, len(payload)) + payload


def test_definitions_skip_every_kind_by_its_layout():
    defs = decode(definitions_v3_every_kind())
    assert defs.marker_sets == (nn.MarkerSetDefinition("Face", ("Nose", "Chin")),)
    assert defs.model_ids == {"Head": 5, "Skel": 9}
    assert defs.skipped == {"rigid body": 1, "skeleton": 1, "force plate": 1, "device": 1, "camera": 1}


def test_natnet_package_misreads_force_plate_corners():
    # NatNet's sForcePlateDescription has four corners (12 floats); the package reads 3 x 3 and so loses its
    # place: the marker set after the force plate does not come out (it raises or yields garbage).
    data = definitions_v3_every_kind()
    try:
        theirs, end = peer(data, natnet_pkg.DataDescriptions)
        read_right = end == len(data) and [m.name for m in theirs.marker_sets] == ["Face"]
    except Exception:  # noqa: BLE001 -- whatever the peer raises is its misreading
        read_right = False
    assert not read_right
    # The same bytes with the corners cut to the package's 3 x 3 read right by the package: the only difference.
    corners_at = data.index(f32(*range(12)))
    short = data[:corners_at] + f32(*range(9)) + data[corners_at + 48:]
    short = struct.pack("<HH", 5, len(short) - 4) + short[4:]
    theirs, end = peer(short, natnet_pkg.DataDescriptions)
    assert end == len(short) and [m.name for m in theirs.marker_sets] == ["Face"]


def frame_v41_every_section() -> bytes:
    """A NatNet 4.1 frame written field by field: every section with its count and byte size."""
    def section(count, body):
        return i32(count, len(body)) + body
    marker_set = cstr("Face") + i32(2) + f32(0.1, 0.2, 0.3, 0, 0, 0)
    rigid_body = i32(5) + f32(1, 2, 3) + f32(0, 0, 0, 1) + f32(0.001) + struct.pack("<H", 1)
    skeleton = i32(9, 1) + rigid_body
    asset = i32(11, 1) + rigid_body + i32(1) + i32(3) + f32(1, 1, 1) + f32(0.01) + struct.pack("<H", 0) + f32(0)
    labelled = i32(0x50001) + f32(0.1, 0.2, 0.3) + f32(0.01) + struct.pack("<H", 8) + f32(0.0002)
    device = i32(3, 1, 2) + f32(7, 8)
    payload = (i32(77) + section(1, marker_set) + section(1, f32(9, 9, 9)) + section(1, rigid_body)
               + section(1, skeleton) + section(1, asset) + section(1, labelled) + section(0, b"")
               + section(1, device)
               + struct.pack("<IId3Q", 0, 0, 2.5, 10, 20, 30) + struct.pack("<II", 2, 3) + struct.pack("<H", 2)
               + i32(0))
    return struct.pack("<HH", 7, len(payload)) + payload


def test_frame_v41_every_section():
    frame = decode(frame_v41_every_section(), V41)
    assert frame.number == 77 and frame.timestamp == 2.5 and frame.tracked_models_changed
    name, positions = frame.marker_sets[0]
    assert name == "Face" and np.isnan(positions[1]).all()
    np.testing.assert_allclose(positions[0], [0.1, 0.2, 0.3], rtol=1e-6)
    assert (frame.skeletons, frame.assets, frame.force_plates, frame.devices) == (1, 1, 0, 1)
    assert frame.rigid_bodies["id"].tolist() == [5] and frame.labelled.ids.tolist() == [0x50001]
    assert (frame.precision_seconds, frame.precision_fraction) == (2, 3)


def test_frame_v3_walks_skeletons_force_plates_devices():
    rigid_body = i32(5) + f32(1, 2, 3) + f32(0, 0, 0, 1) + f32(0.001) + struct.pack("<H", 1)
    payload = (i32(3) + i32(1) + cstr("Face") + i32(1) + f32(1, 2, 3) + i32(0) + i32(0) + i32(1) + i32(9, 2)
               + rigid_body + rigid_body + i32(0) + i32(1) + i32(4, 2) + i32(1) + f32(1) + i32(0) + i32(1)
               + i32(6, 1, 3) + f32(1, 2, 3) + struct.pack("<IId3Q", 0, 0, 1.0, 0, 0, 0) + struct.pack("<H", 0)
               + i32(0))
    frame = decode(struct.pack("<HH", 7, len(payload)) + payload)
    assert (frame.skeletons, frame.force_plates, frame.devices) == (1, 1, 1)
    np.testing.assert_array_equal(frame.marker_sets[0][1], [[1, 2, 3]])


# ---------------------------------------------------------------------------------------------- bad input
def decode_any(data):
    """Decode a message as a client would (version 3.0), whatever its id."""
    message_id, payload = nn.split_message(data)
    if message_id == nn.NAT_FRAMEOFDATA:
        nn.decode_frame(payload, V3)
    elif message_id == nn.NAT_MODELDEF:
        nn.decode_model_definitions(payload, V3)
    elif message_id == nn.NAT_SERVERINFO:
        nn.decode_server_info(payload)


@pytest.mark.parametrize("name", PACKETS)
def test_every_truncation_is_a_clear_error(packets, name):
    data = packets[name]
    for cut in range(len(data)):
        with pytest.raises(CapturePacketError) as info:
            decode_any(data[:cut])
        assert info.value.reason == "truncated" and isinstance(info.value, InputError)


@pytest.mark.parametrize("name", PACKETS[:4])
def test_truncated_payload_with_matching_header_is_a_clear_error(packets, name):
    data = packets[name]
    for cut in range(4, len(data)):
        short = struct.pack("<HH", data[0], cut - 4) + data[4:cut]
        try:
            decode_any(short)
        except CapturePacketError as exc:
            assert exc.reason in ("truncated", "oversized", "bad_value", "unknown_id")


def test_oversized_and_unknown(packets):
    data = packets["mocapframe_packet_v3.bin"]
    with pytest.raises(CapturePacketError) as info:
        decode_any(data + b"\0")
    assert info.value.reason == "oversized"
    payload = data[4:] + b"\0" * 8
    with pytest.raises(CapturePacketError) as info:
        nn.decode_frame(payload, V3)
    assert info.value.reason == "oversized"
    with pytest.raises(CapturePacketError) as info:
        nn.split_message(b"\x63\x00\x00\x00")
    assert info.value.reason == "unknown_id"
    with pytest.raises(CapturePacketError) as info:
        nn.decode_frame(data[4:], (2, 9, 0, 0))
    assert info.value.reason == "unsupported_version"
    bad_type = i32(1, 42) + b"\0" * 8
    with pytest.raises(CapturePacketError) as info:
        nn.decode_model_definitions(bad_type, V3)
    assert info.value.reason == "unknown_id"


def test_huge_counts_do_not_allocate(packets):
    data = bytearray(packets["mocapframe_packet_v3.bin"])
    struct.pack_into("<i", data, 12, 0x7FFFFFF0)  # unlabelled marker count
    with pytest.raises(CapturePacketError):
        decode_any(bytes(data))


@pytest.mark.parametrize("name", PACKETS[:4])
def test_random_bit_flips_never_crash(packets, name):
    rng = np.random.default_rng(12)
    data = packets[name]
    for _ in range(3000):
        flipped = bytearray(data)
        for _ in range(rng.integers(1, 4)):
            bit = int(rng.integers(0, 8 * len(data)))
            flipped[bit // 8] ^= 1 << (bit % 8)
        try:
            decode_any(bytes(flipped))
        except CapturePacketError:
            pass


def test_the_checked_versions_stay_few_whatever_servers_announce():
    """Review 2026-12-25: every version a server-info datagram announced was kept, never freed (64 MiB after
    300,000 small datagrams)."""
    for minor in range(200):
        assert nn.check_version((4, minor % 256, minor // 256, 0)) == (4, minor % 256, minor // 256, 0)
    assert len(nn._CHECKED_VERSIONS) <= nn._CHECKED_VERSIONS_MAX
