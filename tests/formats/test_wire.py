"""WebSocket JSON layout: literal expected messages (control decoding: tests/live/test_controls.py)."""

import json

import numpy as np
import pytest

from streamer.formats import wire


def test_frame_message_literal():
    text = wire.encode_frame(
        12, 0.2, original=np.array([[1.0, 2.0, 3.0], [np.nan, np.nan, np.nan]]),
        exaggerated=np.array([[1.123456789, 2.0, 3.0], [np.nan, np.nan, np.nan]]),
        head_pose=None, contractions=np.array([0.5, 0.0]), end_to_end_ms=0.123456, sent=1700000000.25,
        performer="jaw")
    assert text == (b'{"type":"frame","n":12,"t":0.2,"orig":[1.0,2.0,3.0,null,null,null],'
                    b'"exag":[1.1235,2.0,3.0,null,null,null],"head":null,"c":[0.5,0.0],"end_to_end_ms":0.1235,'
                    b'"sent":1700000000.25,"performer":"jaw"}')


def test_frame_message_parses_back_to_the_rounded_values():
    """Every float written parses back to the wire's rounding of the input, NaN as null, infinities as null."""
    rng = np.random.default_rng(3)
    original = rng.normal(0, 80, (41, 3))
    original[5] = np.nan
    exaggerated = original * 1.5
    exaggerated[7, 1] = np.inf
    contractions = rng.random(38) * 1e-3
    message = json.loads(wire.encode_frame(7, 1 / 240, original, exaggerated, None, contractions, 0.5, 1.0))
    for key, values, decimals in (("orig", original, wire.COORD_DECIMALS), ("exag", exaggerated, wire.COORD_DECIMALS),
                                  ("c", contractions, wire.CONTRACTION_DECIMALS)):
        expected = np.round(values.reshape(-1), decimals)
        got = np.array([np.nan if v is None else v for v in message[key]])
        finite = np.isfinite(expected)
        assert np.array_equal(np.isnan(got), ~finite), key
        assert np.array_equal(got[finite], expected[finite]), key


def test_frame_message_is_strict_json_with_head_pose():
    pose = np.eye(4)
    pose[:3, 3] = [10, 20, 30]
    message = json.loads(wire.encode_frame(1, 0.0, np.zeros((2, 3)), np.ones((2, 3)), pose, None, 0.0, 0.0))
    assert message["head"] == [1, 0, 0, 10, 0, 1, 0, 20, 0, 0, 1, 30, 0, 0, 0, 1]  # row-major
    assert message["c"] is None


def test_hello_layout():
    mesh = {"vertices": np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.5]]), "triangles": np.array([[0, 1, 2]]),
            "basis": np.array([[[0, 0, 0], [0.1, 0, 0], [0, 0, 0]]]), "to_mesh": np.eye(4),
            "jaw": {"channel": 1, "pivot": np.zeros(3), "axis": np.array([1.0, 0, 0]), "weights": np.array([0, 0, 1.0])}}
    hello = json.loads(wire.encode_hello(
        markers=("a", "b"), channels=("jaw",), units="mm", regions={"mouth": ("a",)},
        state={"rate": 1.5, "region_rates": {}, "method": np.str_("selective"), "x": np.float64(np.inf)},
        control=True, outputs=[{"name": "osc 127.0.0.1:9", "kind": "osc", "enabled": True}], mesh=mesh,
        performer="jaw", performers=("jaw", "cheeks")))
    assert hello["type"] == "hello" and hello["version"] == wire.WIRE_VERSION == 3
    assert hello["performer"] == "jaw" and hello["performers"] == ["jaw", "cheeks"]
    assert hello["markers"] == ["a", "b"] and hello["channels"] == ["jaw"] and hello["units"] == "mm"
    assert hello["regions"] == {"mouth": ["a"]} and hello["control"] is True
    assert hello["state"] == {"rate": 1.5, "region_rates": {}, "method": "selective", "x": None}
    assert hello["mesh"]["vertices"] == [0, 0, 0, 1, 0, 0, 0, 1, 0.5]
    assert hello["mesh"]["triangles"] == [0, 1, 2]
    assert hello["mesh"]["basis_channels"] == 1 and "basis" not in hello["mesh"]   # it follows, a channel a message
    basis = json.loads(wire.encode_basis(0, mesh["basis"][0]))
    assert basis == {"type": "basis", "channel": 0, "index": [1], "delta": [0.1, 0, 0]}  # sparse: only vertex 1
    assert hello["mesh"]["jaw"] == {"channel": 1, "pivot": [0, 0, 0], "axis": [1, 0, 0], "weights": [0, 0, 1]}
    assert len(hello["mesh"]["to_mesh"]) == 16
    assert json.loads(wire.encode_hello(markers=(), channels=(), units="mm", regions=None, state={},
                                        control=False, outputs=[]))["mesh"] is None




def test_warp_message_literal_and_the_hello_carries_the_marker_view():
    assert wire.encode_warp(3, np.array([0.0, 0.25, 0.000001, -1.0 / 3.0])) == \
        '{"type":"warp","marker":3,"index":[1,3],"weight":[0.25,-0.33333]}'   # sparse, at the wire's precision
    from streamer.core.registration import register
    from streamer.core.warp import marker_warp
    from streamer.rigs import load_rig

    rig = load_rig("streamer-face")
    points = rig.marker_set("animface")
    rest = points.positions(rig.vertices)
    registration = register(rest * 1.1 + 3.0, rest)
    warp = marker_warp(rig)
    mesh = {"vertices": rig.vertices, "triangles": rig.triangles, "basis": None, "to_mesh": None,
            "jaw": {"channel": 37, "pivot": np.zeros(3), "axis": np.array([1.0, 0, 0]),
                    "weights": rig.jaw_weights, "range": (-0.08, 0.6)},
            "colors": np.full((len(rig.vertices), 3), 0.5), "registration": registration, "warp": warp,
            "warp_markers": np.arange(len(points.names))}
    got = json.loads(wire.encode_mesh(mesh))
    assert got["jaw"]["range"] == [-0.08, 0.6] and got["colors"][:3] == [0.5, 0.5, 0.5]
    assert got["registration"]["neutral"] == pytest.approx((rest * 1.1 + 3.0).reshape(-1).tolist(), abs=1e-6)
    assert got["registration"]["jacobians"] == pytest.approx(registration.jacobians.reshape(-1).tolist(), abs=1e-9)
    assert got["warp"]["markers"] == list(range(len(points.names)))
    assert got["warp"]["support"] == points.vertices.reshape(-1).tolist()
    assert got["warp"]["blend"] == pytest.approx(points.weights.reshape(-1).tolist(), abs=1e-7)
    guard = got["warp"]["eye_guard"]
    assert guard["lids"] == warp.guard.lids.tolist() and len(guard["centres"]) == 6
    assert len(guard["rest"]) == len(guard["hold"]) == len(guard["floors"]) == len(guard["lids"])
    assert guard["upper"] == warp.guard.upper.tolist() and guard["soft"] == warp.guard.soft
    assert len(guard["upper_eye"]) == len(guard["upper_floor"]) == len(guard["upper"]) > 0


def test_ack_carries_the_request_as_applied():
    from streamer.live.controls import SetRegionRate

    assert json.loads(wire.encode_ack(SetRegionRate("mouth", 1.2))) == {
        "type": "ack", "request": {"type": "set_region_rate", "region": "mouth", "value": 1.2}}
