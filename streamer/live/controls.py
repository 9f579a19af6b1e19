"""One vocabulary of control requests, decoded from OSC and from the WebSocket's JSON alike. Pure.

A request is one of the frozen dataclasses below. ``performer`` names whose pipeline it changes (None: the only
performer, or every performer for a rate). The session applies a request from the next frame on.

OSC (what a controller sends to the daemon's OSC input)::

    /streamer/rate                f          SetRate
    /streamer/rate/REGION         f          SetRegionRate
    /streamer/rate/REGION                    ClearRegionRate (no value: the region follows the global rate again)
    /streamer/neutral             i          CaptureNeutral (frames; a whole float is taken too)
    /streamer/param/NAME          f          SetParam
    /streamer/output              s i        SetOutput (output name, 0 or 1)
    /streamer/PERFORMER/...                  the same, for one performer of several

Numbers may come as ``i``, ``h``, ``f`` or ``d``. Where the daemon requires a control token (it listens beyond
loopback), the token is one more ``s`` argument at the end of any of these messages.

JSON (a WebSocket client; see :mod:`streamer.formats.wire`)::

    {"type": "set_rate", "value": 1.3}
    {"type": "set_region_rate", "region": "mouth", "value": 1.2}
    {"type": "clear_region_rate", "region": "mouth"}
    {"type": "capture_neutral", "frames": 30}
    {"type": "set_param", "name": NAME, "value": VALUE}
    {"type": "set_output", "name": OUTPUT NAME, "enabled": false}

each with an optional ``"performer": NAME``. (The WebSocket's token is given once, when connecting.)
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from numpy import float32 as _float32
from numpy import format_float_scientific as _format_float_scientific

from streamer.errors import OscRejected, WireRejected

#: Largest control message accepted over the WebSocket, in characters (a page never needs more).
MAX_CONTROL_CHARS = 4096

#: The second segment of a control address that is a command, not a performer's name.
COMMANDS = ("rate", "neutral", "param", "output")


@dataclass(frozen=True)
class SetRate:
    value: float
    performer: str | None = None
    type = "set_rate"


@dataclass(frozen=True)
class SetRegionRate:
    region: str
    value: float
    performer: str | None = None
    type = "set_region_rate"


@dataclass(frozen=True)
class ClearRegionRate:
    """The region's own rate forgotten: it follows the global rate again."""

    region: str
    performer: str | None = None
    type = "clear_region_rate"


@dataclass(frozen=True)
class CaptureNeutral:
    frames: int
    performer: str | None = None
    type = "capture_neutral"


@dataclass(frozen=True)
class SetParam:
    name: str
    value: float | int | str | bool
    performer: str | None = None
    type = "set_param"


@dataclass(frozen=True)
class SetOutput:
    name: str
    enabled: bool
    performer: str | None = None
    type = "set_output"


Control = SetRate | SetRegionRate | ClearRegionRate | CaptureNeutral | SetParam | SetOutput

#: JSON ``type`` -> request class.
CONTROL_TYPES = {cls.type: cls for cls in (SetRate, SetRegionRate, ClearRegionRate, CaptureNeutral, SetParam,
                                           SetOutput)}


def describe(request: Control) -> dict:
    """The request as plain JSON values (for acks and logs)."""
    out = {"type": request.type}
    for field in request.__dataclass_fields__:
        value = getattr(request, field)
        if value is not None:
            out[field] = value
    return out


# ------------------------------------------------------------------------------------------------------- OSC


def _osc_number(message, index: int, what: str) -> float:
    tag = message.types[index]
    if tag not in "ifdh":
        raise OscRejected("bad_types", f"expected a number for {what}, got ',{message.types}'", message.address)
    value = float(message.args[index])
    if not math.isfinite(value):
        raise OscRejected("non_finite", f"{what} is {value}", message.address)
    if tag == "f":
        # The shortest decimal that is this float32: a sender's 1.3 is 1.2999999523162842 as a float32, and the
        # log, /status and the page would show that instead of what was sent.
        value = float(_format_float_scientific(_float32(value), unique=True))
    return value


def split_token(message, token_required: bool = False) -> tuple[object, str | None]:
    """(the message without a trailing token argument, the token or None). A control message's arguments are
    numbers except ``/streamer/output``'s first, so a trailing string beyond those is the token. A region's clear
    has no value: a lone string there is its token where the daemon requires one (``token_required``), and
    elsewhere too unless it reads as a number, which stays an argument and is refused as one (a rate sent as a
    string must not clear the region; a token sent to a daemon that needs none is ignored, as with any request)."""
    from streamer.formats.osc import OscMessage

    types = message.types
    expected = 2 if message.address.endswith("/output") else 1
    has_token = len(types) == expected + 1 and types[-1] == "s"
    if not has_token and types == "s" and (token_required or not _reads_as_number(message.args[0])):
        has_token = _is_region_rate(message.address)
    if has_token:
        return OscMessage(message.address, types[:-1], message.args[:-1]), message.args[-1]
    return message, None


def _reads_as_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _is_region_rate(address: str) -> bool:
    """Whether ``address`` is ``/streamer/[PERFORMER/]rate/REGION``: what :func:`from_osc` reads as a region's
    clear when it comes with no value."""
    from streamer.formats.osc import OscMessage

    try:
        return isinstance(from_osc(OscMessage(address, "", ())), ClearRegionRate)
    except OscRejected:
        return False


def from_osc(message) -> Control:
    """Decode a control :class:`~streamer.formats.osc.OscMessage` (without its token); raises
    :class:`OscRejected`."""
    address = message.address
    parts = address.split("/")  # "", "streamer", ...
    if len(parts) < 3 or parts[0] or parts[1] != "streamer":
        raise OscRejected("unknown_address", "not a control address", address)
    performer = None
    rest = parts[2:]
    if rest[0] not in COMMANDS:
        performer, rest = rest[0], rest[1:]
        if not performer or not rest:
            raise OscRejected("unknown_address", "expected /streamer/[PERFORMER/]COMMAND", address)
    command, tail = rest[0], rest[1:]
    types = message.types
    if command == "output":
        if tail:
            raise OscRejected("unknown_address", "expected /streamer/output s NAME i ENABLED", address)
        if len(types) != 2:
            raise OscRejected("bad_count", f"expected an output name and 0 or 1, got {len(types)} arguments",
                              address)
        if types[0] != "s":
            raise OscRejected("bad_types", f"expected ',si', got ',{types}'", address)
        value = _osc_number(message, 1, "enabled")
        if value not in (0.0, 1.0):
            raise OscRejected("bad_value", f"enabled must be 0 or 1, got {value}", address)
        return SetOutput(message.args[0], bool(value), performer)
    if command == "rate" and len(tail) == 1 and tail[0] and not types:
        return ClearRegionRate(tail[0], performer)
    if len(types) != 1:
        raise OscRejected("bad_count", f"expected one value, got {len(types)} arguments", address)
    if command == "neutral":
        if tail:
            raise OscRejected("unknown_address", "expected /streamer/neutral", address)
        value = _osc_number(message, 0, "the frame count")
        if not value.is_integer():
            raise OscRejected("bad_value", f"frame count must be a whole number, got {value}", address)
        if value < 1:
            raise OscRejected("bad_value", f"frame count must be at least 1, got {value:g}", address)
        return CaptureNeutral(int(value), performer)
    if command == "rate":
        value = _osc_number(message, 0, "the rate")
        if not tail:
            return SetRate(value, performer)
        if len(tail) != 1 or not tail[0]:
            raise OscRejected("unknown_address", "expected /streamer/rate/REGION", address)
        return SetRegionRate(tail[0], value, performer)
    # command == "param"
    if len(tail) != 1 or not tail[0]:
        raise OscRejected("unknown_address", "expected /streamer/param/NAME", address)
    return SetParam(tail[0], _osc_number(message, 0, f"parameter {tail[0]}"), performer)


# ------------------------------------------------------------------------------------------------------ JSON


def _number(obj, key) -> float:
    value = obj.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise WireRejected("bad_value", f"{obj['type']}: {key!r} must be a number, got {value!r}")
    try:
        finite = math.isfinite(value)
    except OverflowError:  # JSON integers have no size limit: one beyond a float's range is refused, not fatal
        finite = False
    if not finite:
        raise WireRejected("bad_value", f"{obj['type']}: {key!r} must be finite")
    return value


def _name(obj, key) -> str:
    value = obj.get(key)
    if not isinstance(value, str) or not value:
        raise WireRejected("bad_value", f"{obj['type']}: {key!r} must be a non-empty string, got {value!r}")
    return value


def from_json(text) -> Control:
    """Decode a WebSocket client's control message; raises :class:`WireRejected`."""
    if not isinstance(text, str):
        raise WireRejected("malformed", "control messages are JSON text, not binary")
    if len(text) > MAX_CONTROL_CHARS:
        raise WireRejected("malformed", f"control message longer than {MAX_CONTROL_CHARS} characters")
    try:
        obj = json.loads(text)
    except RecursionError:  # thousands of nested arrays: the parser's own recursion limit, not a bug of ours
        raise WireRejected("malformed", "not a control message: nested too deeply") from None
    except ValueError as exc:
        raise WireRejected("malformed", f"not JSON: {exc}") from exc
    if not isinstance(obj, dict) or not isinstance(obj.get("type"), str):
        raise WireRejected("malformed", "a control message is a JSON object with a string 'type'")
    kind = obj["type"]
    performer = obj.get("performer")
    if performer is not None:
        performer = _name(obj, "performer")
    if kind == "set_rate":
        return SetRate(float(_number(obj, "value")), performer)
    if kind == "set_region_rate":
        return SetRegionRate(_name(obj, "region"), float(_number(obj, "value")), performer)
    if kind == "clear_region_rate":
        return ClearRegionRate(_name(obj, "region"), performer)
    if kind == "capture_neutral":
        frames = _number(obj, "frames")
        if frames != int(frames) or frames < 1:
            raise WireRejected("bad_value", f"capture_neutral: 'frames' must be a positive integer, got {frames}")
        return CaptureNeutral(int(frames), performer)
    if kind == "set_param":
        value = obj.get("value")
        if not isinstance(value, (int, float, str, bool)):
            raise WireRejected("bad_value", f"set_param: 'value' must be a number, string or boolean, got {value!r}")
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            value = _number(obj, "value")  # finite, and within a float's range (JSON integers have no limit)
        return SetParam(_name(obj, "name"), value, performer)
    if kind == "set_output":
        enabled = obj.get("enabled")
        if not isinstance(enabled, bool):
            raise WireRejected("bad_value", f"set_output: 'enabled' must be true or false, got {enabled!r}")
        return SetOutput(_name(obj, "name"), enabled, performer)
    raise WireRejected("unknown_type", f"unknown control message type {kind!r}; known: {', '.join(CONTROL_TYPES)}")
