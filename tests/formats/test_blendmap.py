"""Blend shape maps: the file format (signed channels, positive and negative parts, unreached shapes), and the
shipped ARKit 52 map checked shape by shape on expressions of known contractions through the real muscle solve."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from streamer import rigs
from streamer.core.solve import ContractionSolver
from streamer.errors import UsageError
from streamer.formats.blendmap import ARKIT_52, BlendMap, load_vmc_map, parse_vmc_map


def test_signed_positive_and_negative_parts_and_unreached_shapes():
    channels = ("jaw", "slide", "lip")
    blend = parse_vmc_map('clamp = [0, 1]\n[blend]\njawOpen = "jaw"\n'
                          'left = { "slide+" = 0.1 }\nright = { "slide-" = 0.1 }\n'
                          'funnel = { "lip+" = 0.5, jaw = 0.25 }\nroll = { "lip-" = 0.2 }\ntongueOut = 0\n',
                          channels, "map.toml")
    assert blend.names == ("jawOpen", "left", "right", "funnel", "roll", "tongueOut")
    assert blend.unreached == ("tongueOut",)
    np.testing.assert_allclose(blend.apply([0.5, 4.0, 1.0]), [0.5, 0.4, 0.0, 0.625, 0.0, 0.0])
    np.testing.assert_allclose(blend.apply([-0.5, -4.0, -2.0]), [0.0, 0.0, 0.4, 0.0, 0.4, 0.0])
    # a plain name is the signed value: without the clamp its negative half shows
    plain = parse_vmc_map('[blend]\na = { lip = 0.5, jaw = 1.0 }\n', channels)
    np.testing.assert_allclose(plain.apply([1.0, 0.0, -2.0]), [0.0])
    assert plain.positive is None and plain.negative is None and plain.low is None


@pytest.mark.parametrize("parts", [False, True])
def test_apply_is_the_documented_formula_with_missing_contractions(parts):
    """``clip(matrix @ c + positive @ max(c, 0) + negative @ max(-c, 0), low, high)`` computed with numpy here, for
    random maps and contractions; a NaN contraction makes every value NaN (numpy's products propagate it)."""
    rng = np.random.default_rng(11)
    shapes, channels = 7, 5
    matrix = rng.normal(size=(shapes, channels))
    positive = rng.normal(size=(shapes, channels)) if parts else None
    negative = rng.normal(size=(shapes, channels)) if parts else None
    for low, high in ((None, None), (0.0, 1.0), (-0.5, None)):
        blend = BlendMap(tuple("abcdefg"), matrix, low, high, "m", positive, negative)
        for _ in range(20):
            c = rng.normal(size=channels) * 2
            c[rng.integers(channels)] = 0.0
            want = matrix @ c
            if parts:
                want = want + positive @ np.maximum(c, 0) + negative @ np.maximum(-c, 0)
            want = np.clip(want, -np.inf if low is None else low, np.inf if high is None else high)
            np.testing.assert_allclose(blend.apply(c), want, rtol=1e-12, atol=1e-12)
        c[2] = np.nan
        assert np.isnan(blend.apply(c)).all()
        with pytest.raises(UsageError, match="expected 5 contractions, got 4"):
            blend.apply(c[:4])


def test_select_orders_the_shapes_for_a_fixed_list():
    blend = parse_vmc_map('[blend]\nb = "y"\na = "x"\n', ("x", "y"))
    chosen = blend.select(("a", "c", "b"))
    assert chosen.names == ("a", "c", "b") and chosen.unreached == ("c",)
    np.testing.assert_allclose(chosen.apply([1.0, 2.0]), [1.0, 0.0, 2.0])
    identity = BlendMap.identity(("x", "y"))
    np.testing.assert_allclose(identity.apply([3.0, -1.0]), [3.0, -1.0])


@pytest.mark.parametrize("text, problem", [
    ("[blend]\na = 'nope'\n", "uses channel 'nope'"),
    ("[blend]\na = { 'x*' = 1 }\n", "NAME\\+ and NAME- take"),
    ("[blend]\na = { x = 'one' }\n", "weight of 'x' must be a number"),
    ("[blend]\na = 1\n", "a channel name, a table"),
    ("[blend]\na = {}\n", "a channel name, a table"),
    ("blend = 3\n", "non-empty \\[blend\\]"),
    ("clamp = [1, 0]\n[blend]\na = 'x'\n", "clamp must be"),
    ("colour = 1\n[blend]\na = 'x'\n", "unknown keys colour"),
    ("[blend\n", "not valid TOML"),
])
def test_bad_maps_name_the_file_and_the_problem(text, problem):
    with pytest.raises(UsageError, match="^map.toml: .*" + problem):
        parse_vmc_map(text, ("x",), "map.toml")


def test_map_files_that_cannot_be_read(tmp_path):
    with pytest.raises(UsageError, match="absent.toml: cannot read"):
        load_vmc_map(tmp_path / "absent.toml", ("x",))
    (tmp_path / "latin.toml").write_bytes(b"[blend]\n\xe9 = 'x'\n")
    with pytest.raises(UsageError, match="latin.toml: .*not UTF-8"):
        load_vmc_map(tmp_path / "latin.toml", ("x",))


# --------------------------------------------------------------------------------------- the ARKit 52 map


@pytest.fixture(scope="module")
def face():
    return rigs.load_rig("streamer-face")


@pytest.fixture(scope="module")
def arkit(face):
    return load_vmc_map("arkit52", face.channels)


def test_the_arkit_map_has_all_52_shapes_in_apples_order_and_0_to_1(face, arkit):
    assert arkit.names == ARKIT_52 and len(set(ARKIT_52)) == 52
    assert set(arkit.unreached) == {*(f"eyeLook{d}{s}" for d in ("Down", "In", "Out", "Up") for s in ("Left", "Right")),
                                    "eyeWideLeft", "eyeWideRight", "mouthClose", "mouthLeft", "mouthRight",
                                    "tongueOut"}
    assert (arkit.low, arkit.high) == (0.0, 1.0)
    # Every channel at either end of its range, one at a time and all together, and random contractions: values
    # stay in 0..1, and with every channel at one end of its range every reached shape gives at least 0.95 (the
    # weights follow the ranges).
    rng = np.random.default_rng(0)
    lo, hi = face.ranges.T
    samples = np.vstack([hi, lo, np.diag(hi), np.diag(lo), lo + rng.uniform(size=(500, len(lo))) * (hi - lo)])
    values = np.array([arkit.apply(q) for q in samples])
    assert values.min() >= 0.0 and values.max() <= 1.0
    reached = [i for i, n in enumerate(ARKIT_52) if n not in arkit.unreached]
    top = dict(zip((ARKIT_52[i] for i in reached), values[:2, reached].max(axis=0)))
    half = {"mouthDimpleLeft", "mouthDimpleRight", "mouthPressLeft", "mouthPressRight"}  # a share of a channel
    assert min(v for n, v in top.items() if n not in half) >= 0.95
    assert all(top[n] == pytest.approx(0.5, abs=0.01) for n in half)
    assert values[:, [ARKIT_52.index(n) for n in arkit.unreached]].max() == 0.0


def _both(name, value):
    return {f"Left_{name}": value, f"Right_{name}": value}


#: (expression, contractions within the rig's ranges, shapes it must drive). Sides are the subject's own, as in ARKit
#: and the rig.
CASES = [
    ("smile", _both("Zygomatic_Major", 2.0), ["mouthSmileLeft", "mouthSmileRight"]),
    ("jaw opening", {"jaw": 0.4}, ["jawOpen"]),
    ("brow raise", {**_both("Frontalis_Inner", 3.0), **_both("Frontalis_Major", 4.0),
                    **_both("Frontalis_Outer", 3.5), **_both("Secondary_Frontalis", 3.0)},
     ["browInnerUp", "browOuterUpLeft", "browOuterUpRight"]),
    ("blink", _both("Orbicularis_Oculi", 0.3), ["eyeBlinkLeft", "eyeBlinkRight"]),
    ("left blink", {"Left_Orbicularis_Oculi": 0.3}, ["eyeBlinkLeft"]),
    ("squint", _both("Orbicularis_Oculi_Orbital", 1.5), ["eyeSquintLeft", "eyeSquintRight"]),
    ("frown", _both("Angular_Depressor", 0.45), ["mouthFrownLeft", "mouthFrownRight"]),
    ("jaw forward", {"jaw_forward": 10.0}, ["jawForward"]),
    ("jaw to the left", {"jaw_left": 8.0}, ["jawLeft"]),
    ("jaw to the right", {"jaw_left": -8.0}, ["jawRight"]),
    ("pucker", {"Orbicularis_Oris": 0.8}, ["mouthPucker", "mouthPressLeft", "mouthPressRight"]),
    ("lips pushed out", {"Upper_Lip_Protrude": 9.0, "Lower_Lip_Protrude": 9.0},
     ["mouthFunnel", "mouthShrugUpper", "mouthShrugLower"]),
    ("lips rolled in", {"Upper_Lip_Protrude": -4.0, "Lower_Lip_Protrude": -4.0},
     ["mouthRollUpper", "mouthRollLower"]),
    ("stretch", _both("Risorius", 1.8), ["mouthStretchLeft", "mouthStretchRight", "mouthDimpleLeft",
                                          "mouthDimpleRight"]),
    ("lower lip down", _both("Platysma", 0.6), ["mouthLowerDownLeft", "mouthLowerDownRight"]),
    ("upper lip up", _both("Labi_Nasi", 3.0), ["mouthUpperUpLeft", "mouthUpperUpRight"]),
    ("sneer", _both("Inner_Labi_Nasi", 3.3), ["noseSneerLeft", "noseSneerRight"]),
    ("brow down", _both("Lateral_Corigator", 2.0), ["browDownLeft", "browDownRight"]),
    ("cheeks blown", _both("Cheek_Puff", 10.0), ["cheekPuff"]),
    ("cheeks raised", _both("Cheek_Raise", 10.0), ["cheekSquintLeft", "cheekSquintRight"]),
]


@pytest.fixture(scope="module")
def performer(face):
    """The rig's markers on a performer 1.08 times its size, turned and placed elsewhere, in cm, with 0.05 mm of
    noise, and a solver fitted to that performer's rest."""
    markers = face.marker_set("animface")
    rot = Rotation.from_rotvec([0.1, 0.3, -0.05]).as_matrix()
    rng = np.random.default_rng(4)

    def observe(q):
        points = markers.positions(face.deform(q))
        return (1.08 * points @ rot.T + [120.0, 750.0, 40.0]) / 10.0 + rng.normal(scale=0.005, size=points.shape)

    rest = observe(face.contraction_vector({}))
    return observe, ContractionSolver(face, markers.names, rest)


@pytest.mark.parametrize("label, contractions, shapes", CASES, ids=[c[0] for c in CASES])
def test_each_expression_drives_its_arkit_shapes_through_the_solve(face, arkit, performer, label, contractions,
                                                                   shapes):
    observe, solver = performer
    q = face.contraction_vector(contractions)
    solver.reset()
    estimate = solver.solve(observe(q))
    got, expected = arkit.apply(estimate), arkit.apply(q)
    for shape in shapes:
        assert got[ARKIT_52.index(shape)] >= 0.4, shape               # the shape moves ...
    np.testing.assert_allclose(got, expected, atol=0.05)             # ... as the truth does, and nothing else does
    assert got[expected == 0.0].max() < 0.05                         # shapes no active channel feeds stay still
    if label == "left blink":
        assert got[ARKIT_52.index("eyeBlinkRight")] < 0.02


@pytest.mark.parametrize("expression", ["surprise", "fear", "disgust", "anger", "happiness", "sadness"])
def test_the_rigs_expressions_come_out_as_their_arkit_values(face, arkit, performer, expression):
    observe, solver = performer
    q = face.contraction_vector(face.expressions[expression])
    solver.reset()
    got, expected = arkit.apply(solver.solve(observe(q))), arkit.apply(q)
    np.testing.assert_allclose(got, expected, atol=0.05)
    assert expected.max() > 0.5


def test_a_map_name_with_a_control_character_is_refused():
    with pytest.raises(UsageError, match="control character"):
        parse_vmc_map('[blend]\n"jaw\\u0000Open" = "jaw"\n', ["jaw"], "my.toml")
    with pytest.raises(UsageError, match="my.toml"):
        parse_vmc_map('[blend]\n"jaw\\tOpen" = "jaw"\n', ["jaw"], "my.toml")
