"""VMC protocol output (the performer side of the VMC protocol, as VTuber renderers and their Unity/Unreal/Blender
receivers read it): blend shape values and the head's motion. Pure: a frame in, datagrams out.

Per frame, in this order, packed into as few bundles (timetag 1, "immediately") of at most ``max_bundle`` bytes
(default 1200, what the protocol's reference sender keeps to) as they fit in:

1. ``/VMC/Ext/OK`` ``i 1`` (loaded and tracking);
2. ``/VMC/Ext/T`` ``f`` time in seconds (once per frame: EVMC4U drops packets when more than 30 arrive in one
   engine frame, so cap the rate of a 240 Hz stream, :class:`streamer.formats.osc_layouts.RateCap`);
3. with a head pose: ``/VMC/Ext/Root/Pos`` ``s "root"``, ``f px py pz``, ``f qx qy qz qw``, then
   ``/VMC/Ext/Bone/Pos`` ``s "Neck"`` (only when ``neck_share`` > 0) and ``s "Head"``, each ``f px py pz qx qy qz
   qw``;
4. ``/VMC/Ext/Blend/Val`` ``s name``, ``f value`` per blend shape (a non-finite value is not sent: the receiver
   keeps the last one);
5. ``/VMC/Ext/Blend/Apply`` (no arguments), the last message of the last bundle, so a receiver applies a frame once,
   after all its values.

**The head.** ``head_pose`` is the pipeline's (4, 4) rigid transform from the head frame to capture space. The head
frame is the calibration's neutral pose, so the rotation part R is the head's rotation relative to the neutral head
pose (identity when the performer holds the pose the calibration took as neutral), and the motion of a point P of
the head (the *pivot*, in head-frame coordinates) is d = R P + t - P. We send:

* ``Root/Pos``: position d (the head's displacement from its neutral place, the avatar moved with it), rotation
  identity (0, 0, 0, 1);
* ``Bone/Pos Head``: rotation R relative to the neutral (the bone's local rotation: an avatar whose Head bone rests
  at identity under its parent turns as the performer's head does), position ``head_offset`` (the Head bone's local
  position under its parent, in metres: a receiver that applies bone positions, like EVMC4U with its position sync
  on, needs the avatar's own neck-to-head offset here; default 0, 0.09, 0);
* with ``neck_share`` = a in (0, 1]: ``Bone/Pos Neck`` carries R^a and Head R^(1-a) (the same axis, a share of
  the angle each; their product is R), ``neck_offset`` its local position.

The pivot should be where the avatar's head turns about (the top of the neck): :func:`head_pivot` puts it
behind and below the markers' centroid; with the pivot elsewhere the head's rotation is unchanged but part of it
shows up as root displacement.

**Conversion to VMC's convention.** VMC uses Unity's frame: left-handed, Y up, the avatar facing +Z, +X the
avatar's right, metres, quaternions (x, y, z, w). The calibration's axes (AnimFace-like data and the built-in rig)
are right-handed with x to the subject's left, y up, z forward (out of the face). So a vector v in calibration axes
is S v with S = diag(-1, 1, 1) in Unity (x flips: the subject's left is the avatar's left), times the unit's
metres; a rotation R is S R S, and a quaternion (x, y, z, w) becomes (x, -y, -z, w). Not mirrored: the avatar
turns to its own left when the performer turns to theirs (receivers have a mirror option for a mirror view).
"""

from __future__ import annotations

import math
import struct

import numpy as np

from streamer.errors import UsageError
from streamer.formats.osc import encode_message, message_header
from streamer.formats.osc_layouts import float32

VMC_OK = "/VMC/Ext/OK"
VMC_TIME = "/VMC/Ext/T"
VMC_ROOT = "/VMC/Ext/Root/Pos"
VMC_BONE = "/VMC/Ext/Bone/Pos"
VMC_BLEND_VAL = "/VMC/Ext/Blend/Val"
VMC_BLEND_APPLY = "/VMC/Ext/Blend/Apply"

#: The VMC reference sender's bundle size limit.
MAX_BUNDLE = 1200

#: Metres per calibration unit.
UNIT_METRES = {"mm": 0.001, "cm": 0.01, "m": 1.0, "in": 0.0254}

_BUNDLE_OVERHEAD = 16  # "#bundle\0" and the timetag


def unit_metres(units: str) -> float:
    """Metres per ``units`` (mm, cm, m, in); :class:`UsageError` for another unit."""
    try:
        return UNIT_METRES[units]
    except (KeyError, TypeError):
        raise UsageError(f"cannot convert {units!r} to metres; known units: {', '.join(UNIT_METRES)}") from None


def quaternion_xyzw(rotation) -> np.ndarray:
    """(4,) unit quaternion (x, y, z, w), w >= 0, of a (3, 3) rotation matrix (Shepperd's method)."""
    return np.array(_quaternion(*np.asarray(rotation, dtype=np.float64).reshape(9).tolist()))


def _quaternion(m00, m01, m02, m10, m11, m12, m20, m21, m22) -> tuple:
    # Plain floats: this runs per frame, and numpy's per-call overhead on 3 x 3 is many times the arithmetic.
    trace = m00 + m11 + m22
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = ((m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = (0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s)
    scale = (-1.0 if q[3] < 0 else 1.0) / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] * scale, q[1] * scale, q[2] * scale, q[3] * scale)


def quaternion_power(q: np.ndarray, share: float) -> np.ndarray:
    """q^share for a unit quaternion (x, y, z, w) with w >= 0: the same axis, ``share`` of the angle."""
    half = math.acos(min(1.0, float(q[3])))
    s = math.sin(half)
    if s < 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])
    axis = q[:3] / s
    return np.concatenate([axis * math.sin(share * half), [math.cos(share * half)]])


def head_pivot(neutral: np.ndarray, units: str) -> np.ndarray:
    """(3,) a pivot for the head's rotation in head-frame coordinates (calibration axes and units): the neutral
    markers' centroid moved 90 mm back (-z) and 60 mm down (-y), about where the skull sits on the neck for
    markers on the face. ``neutral``: (K, 3), NaN rows ignored."""
    centre = np.nanmean(np.asarray(neutral, dtype=np.float64), axis=0)
    return centre + np.array([0.0, -0.060, -0.090]) / unit_metres(units)


def head_to_unity(head_pose: np.ndarray, pivot, metres: float) -> tuple[np.ndarray, np.ndarray]:
    """The head's displacement from its neutral place (3,) in metres and its rotation relative to the neutral as
    a quaternion (x, y, z, w), both in Unity's frame (module docstring). ``pivot``: (3,) head-frame point."""
    position, rotation = _head_to_unity(np.asarray(head_pose, dtype=np.float64)[:3].reshape(12).tolist(),
                                        np.asarray(pivot, dtype=np.float64).reshape(3).tolist(), metres)
    return np.array(position), np.array(rotation)


def _head_to_unity(pose12: list, pivot: list, metres: float) -> tuple[tuple, tuple]:
    r00, r01, r02, t0, r10, r11, r12, t1, r20, r21, r22, t2 = pose12
    px, py, pz = pivot
    d0 = r00 * px + r01 * py + r02 * pz + t0 - px      # d = R P + t - P
    d1 = r10 * px + r11 * py + r12 * pz + t1 - py
    d2 = r20 * px + r21 * py + r22 * pz + t2 - pz
    # S d and S R S with S = diag(-1, 1, 1): x flips; the rotation's entries that mix x with y or z change sign.
    return ((-d0 * metres, d1 * metres, d2 * metres),
            _quaternion(r00, -r01, -r02, -r10, r11, r12, -r20, r21, r22))


class VmcEncoder:
    """One frame of blend shape values and the head as VMC bundles (see the module docstring).

    Args:
        blend_names: the B blend shape names, in the order of the values given to :meth:`frame`.
        units: the calibration's length unit (mm, cm, m, in): head positions are sent in metres.
        max_bundle: the largest bundle (datagram) to produce, bytes.
        head: send the head's Root and Bone messages when a frame has a head pose.
        pivot: (3,) the head-frame point whose motion is the head's (see :func:`head_pivot`); default the origin.
        neck_share: the share of the head's rotation the Neck bone takes (0: Head only, no Neck message).
        head_offset, neck_offset: (3,) the bones' local positions under their parents, metres, Unity frame.
    """

    def __init__(self, blend_names, units: str = "mm", max_bundle: int = MAX_BUNDLE, head: bool = True, *,
                 pivot=None, neck_share: float = 0.0, head_offset=(0.0, 0.09, 0.0), neck_offset=(0.0, 0.1, 0.0)):
        self.blend_names = tuple(blend_names)
        self.metres = unit_metres(units)
        if isinstance(max_bundle, bool) or not isinstance(max_bundle, int) or max_bundle < 128:
            raise UsageError(f"max_bundle must be an integer of at least 128 bytes, got {max_bundle!r}")
        if not (isinstance(neck_share, (int, float)) and 0.0 <= neck_share <= 1.0):
            raise UsageError(f"neck_share must be between 0 and 1, got {neck_share!r}")
        self.max_bundle = max_bundle
        self.head = bool(head)
        self.pivot = np.zeros(3) if pivot is None else _point(pivot, "pivot")
        self.neck_share = float(neck_share)
        self.head_offset = _point(head_offset, "head_offset")
        self.neck_offset = _point(neck_offset, "neck_offset")
        self._head_offset, self._neck_offset = self.head_offset.tolist(), self.neck_offset.tolist()
        self._pivot = self.pivot.tolist()
        self._ok = encode_message(VMC_OK, "i", [1])
        self._apply = encode_message(VMC_BLEND_APPLY, "", [])
        self._time_head = message_header(VMC_TIME, "f")
        self._root_head = message_header(VMC_ROOT, "sfffffff") + b"root\x00\x00\x00\x00"
        self._bone_heads = {name: message_header(VMC_BONE, "sfffffff") + _pad(name) for name in ("Head", "Neck")}
        # Each message with its bundle element size in front, so a frame only appends the values.
        self._ok = _sized(self._ok)
        self._apply = _sized(self._apply)
        self._time_head = struct.pack(">i", len(self._time_head) + 4) + self._time_head
        self._root_head = struct.pack(">i", len(self._root_head) + 28) + self._root_head
        self._bone_heads = {k: struct.pack(">i", len(v) + 28) + v for k, v in self._bone_heads.items()}
        self._val_heads = []
        for name in self.blend_names:
            head_bytes = message_header(VMC_BLEND_VAL, "sf") + _pad(name)
            if _BUNDLE_OVERHEAD + 4 + len(head_bytes) + 4 + len(self._apply) > max_bundle:
                raise UsageError(f"VMC blend name {name!r} is too long for a {max_bundle}-byte bundle")
            self._val_heads.append(struct.pack(">i", len(head_bytes) + 4) + head_bytes)
        self._templates: dict = {}  # head floats -> bundle templates (see _template)

    def _head_floats(self, head_pose) -> list[float]:
        """The Root message's 7 floats, the Neck's 7 (with a neck share), the Head's 7; none without a usable pose."""
        if not self.head or head_pose is None:
            return []
        pose = np.asarray(head_pose, dtype=np.float64)
        if pose.shape != (4, 4):
            return []
        pose12 = pose[:3].reshape(12).tolist()
        if not math.isfinite(math.fsum(pose12)):
            return []
        position, rotation = _head_to_unity(pose12, self._pivot, self.metres)
        out = [*position, 0.0, 0.0, 0.0, 1.0]
        if self.neck_share > 0.0:
            out += self._neck_offset + quaternion_power(np.array(rotation), self.neck_share).tolist()
            rotation = quaternion_power(np.array(rotation), 1.0 - self.neck_share).tolist()
        return out + self._head_offset + list(rotation)

    def _messages(self, time: float, head_floats: list, values: np.ndarray, finite: np.ndarray):
        """[(message with its element size in front, floats at its end)] of one frame, in order."""
        out = [(self._ok, 0), (self._time_head + struct.pack(">f", time), 1)]
        if head_floats:
            out.append((self._root_head + struct.pack(">7f", *head_floats[:7]), 7))
            bones = ("Neck", "Head") if len(head_floats) > 14 else ("Head",)
            for i, bone in enumerate(bones):
                out.append((self._bone_heads[bone] + struct.pack(">7f", *head_floats[7 + 7 * i:14 + 7 * i]), 7))
        raw = values.astype(">f4").tobytes()
        out.extend((head + raw[4 * i:4 * i + 4], 1) for i, head in enumerate(self._val_heads) if finite[i])
        out.append((self._apply, 0))
        return out

    def _pack(self, messages) -> list[list[int]]:
        """Message indices of each bundle: as many messages per bundle as fit in ``max_bundle``, in order."""
        bundles, current, size = [], [], _BUNDLE_OVERHEAD
        for index, (message, _) in enumerate(messages):
            if current and size + len(message) > self.max_bundle:
                bundles.append(current)
                current, size = [], _BUNDLE_OVERHEAD
            current.append(index)
            size += len(message)
        bundles.append(current)
        return bundles

    def _template(self, n_head: int):
        """For frames whose values are all finite (the usual case) with ``n_head`` head floats: every bundle's
        bytes one after the other as float32 words, the word slots of the time and head floats, those of the
        values, and each bundle's byte range, so a frame is two assignments and one copy out."""
        template = self._templates.get(n_head)
        if template is not None:
            return template
        values = np.zeros(len(self.blend_names))
        messages = self._messages(0.0, [0.0] * n_head, values, np.ones(len(values), bool))
        chunks, slots, cuts, start = [], [], [], 0
        for indices in self._pack(messages):
            data = _BUNDLE_HEAD + b"".join(messages[i][0] for i in indices)
            offset = start + len(_BUNDLE_HEAD)
            for i in indices:
                message, n_floats = messages[i]
                offset += len(message)
                slots.extend(range(offset // 4 - n_floats, offset // 4))
            chunks.append(data)
            cuts.append((start, start + len(data)))
            start += len(data)
        slots = np.array(slots, dtype=np.intp)  # time, head floats, values: the messages' order
        template = (np.frombuffer(b"".join(chunks), dtype=">f4").copy(), slots[:1 + n_head], slots[1 + n_head:],
                    cuts)
        self._templates[n_head] = template
        return template

    def head_messages(self, head_pose) -> list[bytes]:
        """The Root and Bone messages for one head pose (none if it is None or not finite), each without the
        bundle element size."""
        head_floats = self._head_floats(head_pose)
        return [m[4:] for m, _ in self._messages(0.0, head_floats, np.zeros(0), np.zeros(0, bool))[2:-1]]

    def frame(self, time: float, blend_values, head_pose=None) -> list[bytes]:
        """Datagrams (bundles) for one frame. ``blend_values``: (B,); ``head_pose``: (4, 4) or None."""
        values = np.asarray(blend_values, dtype=np.float64).reshape(-1)
        if values.size != len(self.blend_names):
            raise UsageError(f"VMC: expected {len(self.blend_names)} blend values, got {values.size}")
        time = float32(time) if math.isfinite(time) else 0.0
        head_floats = self._head_floats(head_pose)
        finite = np.isfinite(values)
        if not finite.all():  # rare: some values left out, bundles packed for this frame
            messages = self._messages(time, head_floats, values, finite)
            return [_BUNDLE_HEAD + b"".join(messages[i][0] for i in indices) for indices in self._pack(messages)]
        words, head_slots, value_slots, cuts = self._template(len(head_floats))
        words = words.copy()
        words[head_slots] = [time, *head_floats]
        words[value_slots] = values
        data = words.tobytes()
        return [data[start:stop] for start, stop in cuts]


def _point(value, what: str) -> np.ndarray:
    try:
        point = np.asarray(value, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise UsageError(f"VMC {what} must be three numbers, got {value!r}") from None
    if not np.isfinite(point).all():
        raise UsageError(f"VMC {what} must be finite, got {value!r}")
    return point


def _sized(message: bytes) -> bytes:
    return struct.pack(">i", len(message)) + message


_BUNDLE_HEAD = b"#bundle\x00" + struct.pack(">Q", 1)


def _pad(text: str) -> bytes:
    if "\x00" in text:
        # OSC ends a string at its first NUL: the receiver would read the rest as the value (garbage).
        raise UsageError(f"VMC cannot carry a name holding a NUL character: {text!r}")
    raw = text.encode("utf-8") + b"\x00"
    return raw + b"\x00" * (-len(raw) % 4)
