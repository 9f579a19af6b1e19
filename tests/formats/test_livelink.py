"""Live Link Face packets: the layout written out byte by byte, decoded by pylivelinkface (independent; where it
reads the packet differently, the difference is pinned here), head angles checked with scipy's Euler angles."""

from __future__ import annotations

import socket
import struct

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from streamer.errors import UsageError
from streamer.formats.blendmap import ARKIT_52
from streamer.formats.livelink import LiveLinkEncoder, frame_rate_fraction, yaw_pitch_roll

import pylivelinkface

DEVICE = "0f8fad5b-d9cb-469f-a165-70867728950e"       # a UUID string, as the app sends (36 characters)


def pose_of(rotation):
    p = np.eye(4)
    p[:3, :3] = rotation
    p[:3, 3] = [1.0, 1600.0, 2.0]
    return p


def test_packet_bytes_written_out():
    encoder = LiveLinkEncoder("ann", "dev1", 60)
    values = np.zeros(52)
    values[ARKIT_52.index("jawOpen")] = 0.5
    values[ARKIT_52.index("eyeBlinkLeft")] = 1.0
    packet = encoder.frame(7, 2.0 + 0.25 / 60, values, None)
    expected = (b"\x06"                                   # packet version 6
                b"\x00\x00\x00\x04" b"dev1"               # device id: length, UTF-8
                b"\x00\x00\x00\x03" b"ann"                # subject name: length, UTF-8
                b"\x00\x00\x00\x78"                       # frame 120 (2 s at 60 fps) ...
                b"\x3e\x80\x00\x00"                       # ... and a quarter (sub-frame 0.25, float32)
                b"\x00\x00\x00\x3c" b"\x00\x00\x00\x01"   # frame rate 60 / 1
                b"\x3d"                                   # 61 values follow
                + b"\x3f\x80\x00\x00"                     # eyeBlinkLeft 1.0 (index 0)
                + b"\x00\x00\x00\x00" * 16                # eyeLookDownLeft ... jawRight (1 to 16)
                + b"\x3f\x00\x00\x00"                     # jawOpen 0.5 (index 17)
                + b"\x00\x00\x00\x00" * (51 - 17)         # mouthClose ... tongueOut
                + b"\x00\x00\x00\x00" * 9)                # head and eyes: no head pose, 0
    assert packet == expected
    assert len(packet) == 270 + 4 + 3


def test_pylivelinkface_decodes_our_packet():
    encoder = LiveLinkEncoder("streamer", DEVICE, 60)
    values = np.linspace(0.0, 1.0, 52)
    rotation = Rotation.from_euler("YXZ", [0.2, -0.1, 0.05]).as_matrix()
    ok, face = pylivelinkface.PyLiveLinkFace.decode(encoder.frame(3, 10.5, values, pose_of(rotation)))
    assert ok
    assert face.name == "streamer"
    assert face._version == 6
    assert face.fps == 60 and face._denominator == 1
    assert face._frames == 630 and face._sub_frame == 0.0
    np.testing.assert_allclose(face._blend_shapes[:52], values, atol=1e-7)
    for name, value in zip(ARKIT_52, values):
        enum = pylivelinkface.FaceBlendShape[name[0].upper() + name[1:]]     # its names, its order
        assert face.get_blendshape(enum) == pytest.approx(value, abs=1e-7)
    yaw, pitch, roll = (face.get_blendshape(pylivelinkface.FaceBlendShape[n]) for n in ("HeadYaw", "HeadPitch",
                                                                                         "HeadRoll"))
    # Half turns (degrees / 180), the scale of Epic's own sender of this packet: 0.2 rad is 0.2 / π.
    assert (yaw, pitch, roll) == pytest.approx((0.2 / np.pi, -0.1 / np.pi, 0.05 / np.pi), abs=1e-6)
    assert face._blend_shapes[55:] == (0.0,) * 6                           # the eyes
    # Where pylivelinkface reads the header differently: it takes the version byte and the first three bytes of
    # the device id's length as one little-endian int (6 while the id is shorter than 256 bytes), then the
    # length's last byte (0x24 = "$" for a 36-character id) as the first character of a 37-byte id; so it reads
    # only 36-character ids, with a "$" in front.
    assert face.uuid == "$" + DEVICE


def test_pylivelinkfaces_own_encoder_differs_from_the_app_layout():
    # Pinned so that a fixed version of the package is noticed: its encoder writes the sub-frame as the integer
    # 1056060032 (the bits of the float 0.473...) and the frame rate denominator as int(fps / 60), 0 at 30 fps.
    theirs = pylivelinkface.PyLiveLinkFace("x", DEVICE, fps=30).encode()
    sub_frame_int, = struct.unpack_from(">I", theirs, 41 + 4 + 1 + 4)
    numerator, denominator = struct.unpack_from(">ii", theirs, 41 + 4 + 1 + 8)
    assert sub_frame_int == 1056060032 and (numerator, denominator) == (30, 0)
    ours = LiveLinkEncoder("x", DEVICE, 30).frame(0, 1.0, np.zeros(52))
    assert struct.unpack_from(">ii", ours, 1 + 4 + 36 + 4 + 1 + 8) == (30, 1)


def test_head_angles_are_scipys_intrinsic_yxz_euler_angles():
    rng = np.random.default_rng(0)
    for rotation in Rotation.random(50, random_state=rng):
        matrix = rotation.as_matrix()
        expected = rotation.as_euler("YXZ")                    # intrinsic: yaw about y, then pitch x, roll z
        assert yaw_pitch_roll(matrix) == pytest.approx(tuple(expected), abs=1e-9)
    # yaw > 0 turns the face (z, forward) toward the subject's left (+x)
    turned = Rotation.from_euler("YXZ", [0.3, 0.0, 0.0]).as_matrix()
    assert (turned @ [0, 0, 1])[0] > 0


def test_head_angles_go_out_as_degrees_over_180():
    # Epic's sender (AppleARKitFaceSupport, ToBlendShapeMap) writes FRotator.Yaw / 180: a head turned 20 degrees
    # is 0.111..., which a receiver made for the app reads back as 20 degrees (not 0.349 rad = 62.8 degrees).
    encoder = LiveLinkEncoder("s", DEVICE, 60)
    for degrees in (20.0, -45.0, 90.0, 179.0):
        rotation = Rotation.from_euler("YXZ", [degrees, 0.0, 0.0], degrees=True).as_matrix()
        packet = encoder.frame(0, 0.0, np.zeros(52), pose_of(rotation))
        yaw, pitch, roll = struct.unpack_from(">3f", packet, len(packet) - 9 * 4)
        assert yaw * 180 == pytest.approx(degrees, abs=1e-4)
        assert (pitch, roll) == pytest.approx((0.0, 0.0), abs=1e-7)
    packet = encoder.frame(0, 0.0, np.zeros(52), pose_of(Rotation.from_euler("YXZ", [0, 30, -10], degrees=True)
                                                          .as_matrix()))
    assert np.array(struct.unpack_from(">3f", packet, len(packet) - 9 * 4)) * 180 == pytest.approx([0, 30, -10],
                                                                                                  abs=1e-4)


def test_sub_frame_is_below_one_as_sent():
    # float64 remainders just below 1 round to 1.0 as float32; Unreal's FFrameTime needs 0 <= sub-frame < 1, so
    # such a time is the next frame at sub-frame 0 (31 / 60 s is frame 31, not frame 30 and a whole frame).
    encoder = LiveLinkEncoder("s", DEVICE, 60)
    assert encoder.frame_time(0, 31 * (1 / 60)) == (31, 0.0)
    rng = np.random.default_rng(3)
    times = np.concatenate([np.arange(40_000) / 60.0, np.arange(20_000) / 90.0, rng.uniform(0, 3600, 20_000)])
    for t in times:
        whole, sub = encoder.frame_time(0, float(t))
        sent, = struct.unpack(">f", struct.pack(">f", sub))
        assert 0.0 <= sent < 1.0
        assert abs((whole + sent) / 60 - t) < 1e-6


def test_frame_time_values_and_fps():
    assert frame_rate_fraction(60) == (60, 1)
    assert frame_rate_fraction(59.94) == (60000, 1001)
    assert frame_rate_fraction(29.97) == (30000, 1001)
    assert frame_rate_fraction(12.5) == (25, 2)
    encoder = LiveLinkEncoder("s", DEVICE, 59.94)
    assert encoder.frame_time(5, 1001 / 60000 * 10.5) == (10, pytest.approx(0.5))
    assert encoder.frame_time(5, float("nan")) == (5, 0.0)
    assert encoder.frame_time(2**32 + 9, 1e30) == (9, 0.0)          # too far out: the number, wrapped
    values = np.full(52, 0.5)
    values[[0, 1, 2]] = [np.nan, 2.0, -1.0]
    ok, face = pylivelinkface.PyLiveLinkFace.decode(encoder.frame(0, 0.0, values, np.full((4, 4), np.nan)))
    assert face._blend_shapes[:4] == (0.0, 1.0, 0.0, 0.5)       # NaN -> 0, clipped to 0..1
    assert face._blend_shapes[52:55] == (0.0, 0.0, 0.0)         # an unusable head pose: angles 0


@pytest.mark.parametrize("kwargs, problem", [
    ({"subject": "", "device_id": DEVICE, "fps": 60}, "subject name must not be empty"),
    ({"subject": "s", "device_id": "x" * 300, "fps": 60}, "device id is 300 bytes"),
    ({"subject": "s", "device_id": DEVICE, "fps": 0}, "fps must be a positive number"),
    ({"subject": "s", "device_id": DEVICE, "fps": float("nan")}, "fps must be a positive number"),
])
def test_bad_arguments_are_clear_errors(kwargs, problem):
    with pytest.raises(UsageError, match=problem):
        LiveLinkEncoder(**kwargs)
    with pytest.raises(UsageError, match="expected 52 ARKit values"):
        LiveLinkEncoder("s", DEVICE, 60).frame(0, 0.0, np.zeros(51))


def test_a_packet_over_a_real_udp_socket():
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(5)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    packet = LiveLinkEncoder("streamer", DEVICE, 60).frame(1, 0.5, np.full(52, 0.25))
    sender.sendto(packet, receiver.getsockname())
    data, _ = receiver.recvfrom(2048)
    sender.close()
    receiver.close()
    ok, face = pylivelinkface.PyLiveLinkFace.decode(data)
    assert ok and face._frames == 30 and face._blend_shapes[:52] == (0.25,) * 52
