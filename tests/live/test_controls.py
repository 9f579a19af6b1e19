"""One vocabulary of control requests, decoded from OSC messages and from the WebSocket's JSON alike."""

import pytest

from streamer.errors import OscRejected, WireRejected
from streamer.formats.osc import OscMessage
from streamer.live import controls
from streamer.live.controls import (CaptureNeutral, ClearRegionRate, SetOutput, SetParam, SetRate,
                                    SetRegionRate)


@pytest.mark.parametrize("message, expected", [
    (OscMessage("/streamer/rate", "f", (1.3,)), SetRate(1.3)),
    (OscMessage("/streamer/rate", "i", (1,)), SetRate(1.0)),
    (OscMessage("/streamer/rate/mouth", "d", (1.2,)), SetRegionRate("mouth", 1.2)),
    (OscMessage("/streamer/neutral", "i", (30,)), CaptureNeutral(30)),
    (OscMessage("/streamer/neutral", "f", (30.0,)), CaptureNeutral(30)),
    (OscMessage("/streamer/param/gain_softness", "f", (0.5,)), SetParam("gain_softness", 0.5)),
    (OscMessage("/streamer/output", "si", ("vmc 127.0.0.1:39539", 0)), SetOutput("vmc 127.0.0.1:39539", False)),
    (OscMessage("/streamer/alice/rate", "f", (1.1,)), SetRate(1.1, "alice")),
    (OscMessage("/streamer/alice/rate/brows", "f", (1.0,)), SetRegionRate("brows", 1.0, "alice")),
    (OscMessage("/streamer/bob/neutral", "i", (60,)), CaptureNeutral(60, "bob")),
    (OscMessage("/streamer/rate/mouth", "", ()), ClearRegionRate("mouth")),
    (OscMessage("/streamer/bob/rate/mouth", "", ()), ClearRegionRate("mouth", "bob")),
    # a float32 is read as the shortest decimal that is it (1.3, not 1.2999999523162842); a double as it is
    (OscMessage("/streamer/rate", "f", (1.2999999523162842,)), SetRate(1.3)),
    (OscMessage("/streamer/rate", "d", (1.2999999523162842,)), SetRate(1.2999999523162842)),
])
def test_osc_controls(message, expected):
    assert controls.from_osc(message) == expected


@pytest.mark.parametrize("message, reason", [
    (OscMessage("/streamer/rate", "s", ("fast",)), "bad_types"),
    (OscMessage("/streamer/rate", "", ()), "bad_count"),
    (OscMessage("/streamer/rate", "ff", (1.0, 2.0)), "bad_count"),
    (OscMessage("/streamer/rate", "f", (float("nan"),)), "non_finite"),
    (OscMessage("/streamer/rate/", "f", (1.0,)), "unknown_address"),
    (OscMessage("/streamer/rate/a/b", "f", (1.0,)), "unknown_address"),
    (OscMessage("/streamer/neutral", "f", (2.5,)), "bad_value"),
    (OscMessage("/streamer/neutral", "i", (0,)), "bad_value"),
    (OscMessage("/streamer/output", "sf", ("x", 0.5)), "bad_value"),
    (OscMessage("/streamer/output", "ii", (1, 1)), "bad_types"),
    (OscMessage("/streamer/param", "f", (1.0,)), "unknown_address"),
    (OscMessage("/streamer/alice", "f", (1.0,)), "unknown_address"),
    (OscMessage("/streamer", "f", (1.0,)), "unknown_address"),
    (OscMessage("/other/rate", "f", (1.0,)), "unknown_address"),
])
def test_bad_osc_controls(message, reason):
    with pytest.raises(OscRejected) as info:
        controls.from_osc(message)
    assert info.value.reason == reason


def test_the_token_is_a_trailing_string():
    message, token = controls.split_token(OscMessage("/streamer/rate", "fs", (1.2, "abc")))
    assert message == OscMessage("/streamer/rate", "f", (1.2,)) and token == "abc"
    message, token = controls.split_token(OscMessage("/streamer/output", "sis", ("osc x", 1, "abc")))
    assert message.types == "si" and token == "abc"
    message, token = controls.split_token(OscMessage("/streamer/output", "si", ("osc x", 1)))
    assert message.types == "si" and token is None
    # A region's clear has no value: where the daemon requires a token, a lone string is it ...
    message, token = controls.split_token(OscMessage("/streamer/rate/mouth", "s", ("abc",)), token_required=True)
    assert controls.from_osc(message) == ClearRegionRate("mouth") and token == "abc"
    # ... and where it does not, a rate sent as a string is refused as one, never taken for a clear
    message, token = controls.split_token(OscMessage("/streamer/rate/mouth", "s", ("1.6",)))
    assert token is None
    with pytest.raises(OscRejected) as info:
        controls.from_osc(message)
    assert info.value.reason == "bad_types"
    message, token = controls.split_token(OscMessage("/streamer/rate", "s", ("1.6",)), token_required=True)
    assert token is None                                   # the global rate has no clear: refused as bad_types
    # a token sent to a daemon that needs none is ignored, as with any request: the clear is taken
    message, token = controls.split_token(OscMessage("/streamer/rate/mouth", "s", ("abc",)))
    assert controls.from_osc(message) == ClearRegionRate("mouth") and token == "abc"


@pytest.mark.parametrize("text, expected", [
    ('{"type":"set_rate","value":1.3}', SetRate(1.3)),
    ('{"type":"set_rate","value":1}', SetRate(1.0)),
    ('{"type":"set_rate","value":1.2,"performer":"alice"}', SetRate(1.2, "alice")),
    ('{"type":"set_region_rate","region":"mouth","value":1.2}', SetRegionRate("mouth", 1.2)),
    ('{"type":"clear_region_rate","region":"mouth","performer":"bob"}', ClearRegionRate("mouth", "bob")),
    ('{"type":"capture_neutral","frames":30}', CaptureNeutral(30)),
    ('{"type":"capture_neutral","frames":30.0}', CaptureNeutral(30)),
    ('{"type":"set_param","name":"gain_softness","value":0.5}', SetParam("gain_softness", 0.5)),
    ('{"type":"set_output","name":"vmc 127.0.0.1:39539","enabled":false}', SetOutput("vmc 127.0.0.1:39539", False)),
])
def test_json_controls(text, expected):
    assert controls.from_json(text) == expected


@pytest.mark.parametrize("text, reason", [
    (b'{"type":"set_rate","value":1.3}', "malformed"),
    ("not json", "malformed"),
    ("[1, 2]", "malformed"),
    ("[" * 2000 + "]" * 2000, "malformed"),                                       # nested past the parser's limit
    ('{"value": 1}', "malformed"),
    ('{"type":"set_rate","value":"1.3"}', "bad_value"),
    ('{"type":"set_rate","value":true}', "bad_value"),
    ('{"type":"set_rate","value":NaN}', "bad_value"),
    ('{"type":"set_rate","value":Infinity}', "bad_value"),
    ('{"type":"set_rate","value":1,"performer":""}', "bad_value"),
    ('{"type":"set_region_rate","value":1.2}', "bad_value"),
    ('{"type":"clear_region_rate"}', "bad_value"),
    ('{"type":"set_rate","value":1' + "0" * 400 + '}', "bad_value"),           # an int beyond a float's range
    ('{"type":"capture_neutral","frames":1' + "0" * 400 + '}', "bad_value"),
    ('{"type":"capture_neutral","frames":0}', "bad_value"),
    ('{"type":"capture_neutral","frames":2.5}', "bad_value"),
    ('{"type":"set_param","name":"x","value":[1]}', "bad_value"),
    ('{"type":"set_param","name":"x","value":1' + "0" * 400 + '}', "bad_value"),
    ('{"type":"set_output","name":"x","enabled":"no"}', "bad_value"),
    ('{"type":"shutdown"}', "unknown_type"),
    ('{"type":"set_rate","value":1.3,"pad":"' + "x" * 5000 + '"}', "malformed"),
])
def test_bad_json_controls(text, reason):
    with pytest.raises(WireRejected) as info:
        controls.from_json(text)
    assert info.value.reason == reason


def test_describe_names_only_what_is_set():
    assert controls.describe(SetRate(1.2)) == {"type": "set_rate", "value": 1.2}
    assert controls.describe(SetOutput("osc x", True, "bob")) == {"type": "set_output", "name": "osc x",
                                                                  "enabled": True, "performer": "bob"}
