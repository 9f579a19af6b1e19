"""Unreal Live Link output: the UDP packet the Live Link Face iPhone app sends (Unreal's Live Link source for it
listens on UDP 11111), so Unreal shows a subject and an ARKit-shaped face (a MetaHuman) moves with no plugin of
ours. Pure: a frame in, one datagram out.

The packet, byte by byte (network byte order, big-endian, except where said):

====== ============ ==========================================================================================
offset size         field
====== ============ ==========================================================================================
0      1            packet version, uint8 = 6
1      4            device id length N, int32
5      N            device id, UTF-8, no terminator (the app sends a UUID string: N = 36)
5+N    4            subject name length M, int32
9+N    M            subject name, UTF-8, no terminator
9+N+M  4            frame number, int32 (the frame time's whole frames at the frame rate below)
13+N+M 4            sub-frame, float32 in [0, 1) (the fraction of a frame)
17+N+M 4            frame rate numerator, int32
21+N+M 4            frame rate denominator, int32 (frames per second = numerator / denominator)
25+N+M 1            value count, uint8 = 61
26+N+M 61 x 4       float32 values: the 52 ARKit blend shapes (0 to 1) in :data:`~streamer.formats.blendmap.ARKIT_52`
                    order, then head yaw, pitch, roll, left eye yaw, pitch, roll, right eye yaw, pitch, roll
====== ============ ==========================================================================================

Total 270 + N + M bytes (314 for a 36-character id and the subject "streamer").

The strings are what Unreal's network serialisation writes for an ``FString``/``FName`` (a length, then the
characters); the frame time is an ``FQualifiedFrameTime`` (``FFrameTime`` frame and sub-frame, ``FFrameRate``
numerator and denominator).

**Head and eyes.** Head yaw, pitch and roll are the head's rotation relative to the calibration's neutral head pose
(the rotation part R of the pipeline's head pose, see :mod:`streamer.formats.vmc`), as the intrinsic rotations
R = Ry(yaw) Rx(pitch) Rz(roll) about the calibration's axes (x to the subject's left, y up, z forward): yaw > 0
turns the face toward the subject's left, pitch > 0 nods it down, roll > 0 tilts it toward the subject's right
shoulder. Each goes out as a fraction of half a turn (the angle in degrees / 180, so -1 to 1), the scale Epic's
own sender of this packet uses for its head and eye curves (it maps -180..180 degrees to -1..1); in radians a
receiver made for the app would turn the head π times too far. Markers on the face do not see the eyeballs: the
six eye angles are 0.

**Frame time.** From the frame's time stamp in seconds: frame = floor(time x fps), sub-frame = the remainder; the
frame rate is ``fps`` as a fraction (60 -> 60/1, 59.94 -> 60000/1001). Unreal requires 0 <= sub-frame < 1: a
remainder just below 1 that rounds to 1.0 as a float32 counts as the next frame with sub-frame 0 (else the frame
number, and any timecode made of it, would read a frame early). A non-finite time falls back to the frame
number (wrapped into int32) with sub-frame 0, and so does a time too far out for an int32 frame count.

A non-finite value is sent as 0 (the packet has no "missing"); values are clipped to ARKit's 0 to 1.

The ``pylivelinkface`` package (PyPI 0.1) reads this packet differently in places; where it does, this module
follows the layout above (see docs/engines/unreal.md and tests/formats/test_livelink.py for the differences).
"""

from __future__ import annotations

import math
import struct
from fractions import Fraction

import numpy as np
from numba import njit

from streamer.errors import UsageError
from streamer.formats.blendmap import ARKIT_52
from streamer.formats.osc_layouts import int32

PACKET_VERSION = 6
#: Values after the frame time: the 52 blend shapes, head yaw/pitch/roll, each eye's yaw/pitch/roll.
N_VALUES = 61
#: Unreal's Live Link Face source listens here by default.
DEFAULT_PORT = 11111

HEAD_ANGLES = ("headYaw", "headPitch", "headRoll", "leftEyeYaw", "leftEyePitch", "leftEyeRoll",
               "rightEyeYaw", "rightEyePitch", "rightEyeRoll")


def frame_rate_fraction(fps: float) -> tuple[int, int]:
    """(numerator, denominator) of a frame rate: 60 -> (60, 1), 59.94 -> (60000, 1001)."""
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise UsageError(f"Live Link fps must be a positive number, got {fps!r}")
    if float(fps).is_integer():
        return int(fps), 1
    ntsc = round(fps * 1.001)
    if abs(fps - ntsc / 1.001) < 0.005:  # 23.976, 29.97, 59.94: the NTSC rates n * 1000 / 1001
        return ntsc * 1000, 1001
    exact = Fraction(fps).limit_denominator(1000)
    if abs(float(exact) - fps) > 1e-6 * fps:
        raise UsageError(f"Live Link fps {fps} is not a ratio of integers with a denominator up to 1000")
    return exact.numerator, exact.denominator


def yaw_pitch_roll(rotation: np.ndarray) -> tuple[float, float, float]:
    """(yaw, pitch, roll) radians with R = Ry(yaw) Rx(pitch) Rz(roll) (module docstring); the packet carries each
    divided by π."""
    return _yaw_pitch_roll(np.ascontiguousarray(rotation, dtype=np.float64))


#: The subject of the only performer, unless the output names one (``?subject=``); among several performers each
#: is its performer's name.
DEFAULT_SUBJECT = "streamer"


def _string(text: str, what: str) -> bytes:
    raw = str(text).encode("utf-8")
    if not raw:
        raise UsageError(f"Live Link {what} must not be empty")
    if len(raw) > 255:
        raise UsageError(f"Live Link {what} is {len(raw)} bytes; keep it under 256")
    return struct.pack(">i", len(raw)) + raw


class LiveLinkEncoder:
    """One Live Link Face packet per frame (see the module docstring).

    Args:
        subject: the subject name Unreal lists (one per performer).
        device_id: the sender's id (the app uses a UUID string; Unreal tells sources apart by it).
        fps: the frame rate the frame time counts in.
    """

    def __init__(self, subject: str, device_id: str, fps: float = 60.0):
        self.subject = str(subject)
        self.device_id = str(device_id)
        self.fps = float(fps)
        self.numerator, self.denominator = frame_rate_fraction(fps)
        self._head = (struct.pack(">B", PACKET_VERSION) + _string(self.device_id, "device id")
                      + _string(self.subject, "subject name"))
        self._rate = struct.pack(">iiB", self.numerator, self.denominator, N_VALUES)

    def frame_time(self, number: int, time: float) -> tuple[int, float]:
        """(frame, sub-frame) of a frame at ``time`` seconds (``number`` when the time is not finite)."""
        if not math.isfinite(time):
            return int32(number), 0.0
        frames = time * self.numerator / self.denominator
        if not math.isfinite(frames) or not -2**31 <= frames < 2**31:
            return int32(number), 0.0
        whole = math.floor(frames)
        sub = float(np.float32(frames - whole))
        if sub >= 1.0:
            # Rounded up to 1.0 in float32, which Unreal's frame time does not allow. (Only where frames < 2^25 or
            # so: above, float64's spacing leaves no remainder that close to 1, so whole + 1 stays an int32.)
            return int(whole) + 1, 0.0
        return int(whole), sub

    def frame(self, number: int, time: float, arkit_values, head_pose=None) -> bytes:
        """The packet for one frame. ``arkit_values``: (52,) in :data:`ARKIT_52` order; ``head_pose``: (4, 4) (the
        head frame to capture space) or None (head angles 0)."""
        values = np.ascontiguousarray(arkit_values, dtype=np.float64).reshape(-1)
        if values.size != len(ARKIT_52):
            raise UsageError(f"Live Link: expected {len(ARKIT_52)} ARKit values, got {values.size}")
        pose = _NO_POSE
        if head_pose is not None:
            pose = np.ascontiguousarray(head_pose, dtype=np.float64)
            if pose.shape != (4, 4):
                pose = _NO_POSE
        out = np.empty(N_VALUES, dtype=np.float32)
        _packet_values(values, pose, out)
        whole, sub = self.frame_time(number, time)
        return self._head + struct.pack(">if", whole, sub) + self._rate + out.byteswap().tobytes()


#: "No head pose" for :func:`_packet_values` (a compiled kernel takes one array type).
_NO_POSE = np.zeros((0, 0))


@njit(cache=True)
def _yaw_pitch_roll(m):
    """:func:`yaw_pitch_roll` of the rotation in the top-left 3 x 3 of ``m``."""
    return math.atan2(m[0, 2], m[2, 2]), math.asin(max(-1.0, min(1.0, -m[1, 2]))), math.atan2(m[1, 0], m[1, 1])


@njit(cache=True)
def _packet_values(values, pose, out):
    """The packet's 61 values, native float32: the blend shapes with a non-finite value as 0, clipped to 0..1;
    the head's yaw, pitch and roll (:func:`yaw_pitch_roll`, in half turns) from a (4, 4) pose whose rotation is
    finite, else 0;
    the eyes' six angles 0. One compiled pass instead of a dozen numpy calls and a 61-argument pack."""
    for i in range(values.shape[0]):
        v = values[i]
        if not np.isfinite(v) or v < 0.0:
            v = 0.0
        elif v > 1.0:
            v = 1.0
        out[i] = v
    for i in range(values.shape[0], out.shape[0]):
        out[i] = 0.0
    if pose.shape[0] == 4 and np.isfinite(pose[:3, :3]).all():
        head = values.shape[0]
        yaw, pitch, roll = _yaw_pitch_roll(pose)
        # Half turns (degrees / 180), as Epic's sender scales them; each is within -1..1 by construction.
        out[head], out[head + 1], out[head + 2] = yaw / math.pi, pitch / math.pi, roll / math.pi
