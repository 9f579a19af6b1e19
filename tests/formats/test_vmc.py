"""VMC output: blend values, the head (Root and Bone) in Unity's frame, bundles within the size limit; checked by
python-osc, oscdump and scipy's rotations (independent of our quaternion code), and end to end on a synthetic take
of known head motion through calibrate and the live pipeline."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from osc_peers import oscdump  # noqa: F401  (the fixture)
from pythonosc.osc_bundle import OscBundle
from scipy.spatial.transform import Rotation

from streamer.core.calibration import calibrate
from streamer.core.frames import MarkerFrame
from streamer.core.pipeline import Pipeline
from streamer.core.take import Take
from streamer.errors import UsageError
from streamer.formats.vmc import MAX_BUNDLE, VmcEncoder, head_pivot

S = np.diag([-1.0, 1.0, 1.0])   # calibration axes (x subject's left) -> Unity's (x avatar's right)


def decode(bundles):
    """[(address, params)] of every bundle, in order, by python-osc."""
    out = []
    for bundle in bundles:
        assert OscBundle.dgram_is_bundle(bundle)
        assert bundle[8:16] == b"\x00" * 7 + b"\x01"          # timetag 1: immediately
        out.extend((m.address, list(m.params)) for m in OscBundle(bundle))
    return out


def pose(rotation, translation):
    p = np.eye(4)
    p[:3, :3] = rotation
    p[:3, 3] = translation
    return p


def test_frame_messages_in_order_with_the_head_in_unitys_frame():
    names = ["jawOpen", "mouthSmileLeft", "browInnerUp"]
    encoder = VmcEncoder(names, "mm", pivot=(0.0, 0.0, 0.0))
    # The head turned 10 degrees toward the subject's left (about +y, right-handed) and moved 5 mm to their left.
    rotation = Rotation.from_euler("y", 10, degrees=True).as_matrix()
    messages = decode(encoder.frame(2.5, [0.25, 1.0, np.nan], pose(rotation, (5.0, 0.0, 0.0))))
    addresses = [a for a, _ in messages]
    assert addresses == ["/VMC/Ext/OK", "/VMC/Ext/T", "/VMC/Ext/Root/Pos", "/VMC/Ext/Bone/Pos",
                         "/VMC/Ext/Blend/Val", "/VMC/Ext/Blend/Val", "/VMC/Ext/Blend/Apply"]
    assert messages[0][1] == [1] and messages[1][1] == [2.5]
    root, head = messages[2][1], messages[3][1]
    assert root[0] == "root"
    # 5 mm to the subject's left is 5 mm toward the avatar's left: -x in Unity, in metres
    np.testing.assert_allclose(root[1:4], [-0.005, 0.0, 0.0], atol=1e-7)
    assert root[4:] == [0.0, 0.0, 0.0, 1.0]
    assert head[0] == "Head"
    np.testing.assert_allclose(head[1:4], [0.0, 0.09, 0.0], atol=1e-7)
    # Turning to one's own left is, seen from above in Unity (y up, left-handed), a negative rotation about +y:
    expected = Rotation.from_euler("y", -10, degrees=True).as_quat()      # scipy: (x, y, z, w)
    np.testing.assert_allclose(head[4:], expected, atol=1e-6)
    # the blend value that is NaN is not sent; Apply comes last
    assert messages[4][1] == ["jawOpen", 0.25] and messages[5][1] == ["mouthSmileLeft", 1.0]


def test_without_a_head_pose_or_with_head_off_only_blends_go():
    encoder = VmcEncoder(["a"], "mm", head=False)
    assert [a for a, _ in decode(encoder.frame(0.0, [0.5], np.eye(4)))] == [
        "/VMC/Ext/OK", "/VMC/Ext/T", "/VMC/Ext/Blend/Val", "/VMC/Ext/Blend/Apply"]
    encoder = VmcEncoder(["a"], "mm")
    assert len(decode(encoder.frame(0.0, [0.5], None))) == 4
    assert len(decode(encoder.frame(0.0, [0.5], np.full((4, 4), np.nan)))) == 4


def test_the_neck_takes_a_share_of_the_rotation_and_the_product_is_the_head_rotation():
    rotation = Rotation.from_rotvec([0.1, -0.3, 0.2]).as_matrix()
    encoder = VmcEncoder(["a"], "cm", neck_share=0.4)
    messages = dict((p[0], p[1:]) for a, p in decode(encoder.frame(0.0, [0.0], pose(rotation, (0, 0, 0))))
                    if a == "/VMC/Ext/Bone/Pos")
    neck, head = Rotation.from_quat(messages["Neck"][3:]), Rotation.from_quat(messages["Head"][3:])
    whole = Rotation.from_matrix(S @ rotation @ S)
    assert ((neck * head).inv() * whole).magnitude() < 1e-6
    assert neck.magnitude() == pytest.approx(0.4 * whole.magnitude(), rel=1e-5)


@pytest.mark.parametrize("limit", [200, 600, MAX_BUNDLE])
def test_bundles_stay_within_the_limit_with_apply_last(limit):
    from streamer.formats.blendmap import ARKIT_52

    encoder = VmcEncoder(ARKIT_52, "mm", max_bundle=limit)
    values = np.linspace(0.0, 1.0, 52)
    bundles = encoder.frame(1.0, values, pose(np.eye(3), (1.0, 2.0, 3.0)))
    assert all(len(b) <= limit for b in bundles)
    assert len(bundles) > 1                    # 52 values never fit in one
    messages = decode(bundles)
    assert [a for a, _ in messages].count("/VMC/Ext/T") == 1
    assert messages[-1] == ("/VMC/Ext/Blend/Apply", [])
    vals = {p[0]: p[1] for a, p in messages if a == "/VMC/Ext/Blend/Val"}
    assert list(vals) == list(ARKIT_52)
    np.testing.assert_array_equal(list(vals.values()), values.astype(np.float32))


def test_bad_arguments_are_clear_errors():
    with pytest.raises(UsageError, match="metres"):
        VmcEncoder(["a"], "furlong")
    with pytest.raises(UsageError, match="max_bundle"):
        VmcEncoder(["a"], "mm", max_bundle=50)
    with pytest.raises(UsageError, match="too long"):
        VmcEncoder(["x" * 300], "mm", max_bundle=200)
    with pytest.raises(UsageError, match="neck_share"):
        VmcEncoder(["a"], "mm", neck_share=2)
    with pytest.raises(UsageError, match="pivot must be three numbers"):
        VmcEncoder(["a"], "mm", pivot=(1, 2))
    with pytest.raises(UsageError, match="head_offset must be finite"):
        VmcEncoder(["a"], "mm", head_offset=(0, float("nan"), 0))
    with pytest.raises(UsageError, match="expected 1 blend values"):
        VmcEncoder(["a"], "mm").frame(0.0, [1, 2], None)


def test_oscdump_reads_a_vmc_frame(oscdump):
    encoder = VmcEncoder(["jawOpen", "eyeBlinkLeft"], "mm", pivot=(0, 0, 0))
    rotation = Rotation.from_euler("x", 5, degrees=True).as_matrix()
    bundles = encoder.frame(3.0, [0.5, 0.125], pose(rotation, (0.0, 10.0, 0.0)))
    lines = oscdump(bundles, 7)
    got = [(parts[1], parts[2] if len(parts) > 2 else "", parts[3:]) for parts in lines]   # Apply: no types
    assert [g[0] for g in got] == ["/VMC/Ext/OK", "/VMC/Ext/T", "/VMC/Ext/Root/Pos", "/VMC/Ext/Bone/Pos",
                                   "/VMC/Ext/Blend/Val", "/VMC/Ext/Blend/Val", "/VMC/Ext/Blend/Apply"]
    assert got[2][1] == "sfffffff" and got[2][2][0] == '"root"'
    np.testing.assert_allclose([float(v) for v in got[2][2][1:4]], [0.0, 0.01, 0.0], atol=1e-6)
    assert got[3][2][0] == '"Head"'
    q = Rotation.from_euler("x", 5, degrees=True).as_quat()          # x rotations keep their sign under S
    np.testing.assert_allclose([float(v) for v in got[3][2][4:]], q, atol=1e-6)
    assert got[4][2] == ['"jawOpen"', "0.500000"] and got[5][2] == ['"eyeBlinkLeft"', "0.125000"]


# --------------------------------------------------------------------- end to end: known head motion


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """A 12 s synthetic take with head motion, written by ``streamer synth --truth``, calibrated, and run through the
    live pipeline: (truth NPZ, pipeline results, calibration)."""
    folder = tmp_path_factory.mktemp("synth")
    result = subprocess.run([sys.executable, "-m", "streamer", "synth", "-o", str(folder / "take.npz"),
                             "--truth", str(folder / "truth.npz"), "--seconds", "12", "--seed", "3"],
                            capture_output=True, text=True, timeout=300,
                            env={"OPENBLAS_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert result.returncode == 0, result.stderr
    from streamer.formats.takes import read_take

    take: Take = read_take(folder / "take.npz")
    truth = dict(np.load(folder / "truth.npz"))
    calibration = calibrate(take, components=6, max_iter=60, neutral=(0, 60))
    pipeline = Pipeline(calibration, rate=1.5)
    results = [pipeline.push(MarkerFrame(i, i / take.rate, take.frames[i])) for i in range(take.n_frames)]
    return truth, results, calibration


def test_head_motion_of_a_synthetic_take_arrives_within_half_a_degree_and_a_millimetre(synthetic):
    truth, results, calibration = synthetic
    true_pose = truth["head_pose"]                                        # rig frame -> capture, mm
    assert np.degrees(Rotation.from_matrix(true_pose[:, :3, :3]).magnitude()).max() > 3.0   # the head does turn
    # The calibration's head frame is the capture frame at the neutral (the head still, at true_pose[0]): in it the
    # true pose is (R, t - R o) with o the neutral's translation.
    origin = true_pose[0, :3, 3]
    pivot = head_pivot(calibration.neutral, calibration.units)
    encoder = VmcEncoder(["jawOpen"], calibration.units, pivot=pivot)
    angle_errors, position_errors = [], []
    for i, result in enumerate(results):
        messages = dict((p[0], p[1:]) for a, p in decode(encoder.frame(result.time, [0.0], result.head_pose))
                        if a in ("/VMC/Ext/Root/Pos", "/VMC/Ext/Bone/Pos"))
        rotation = true_pose[i, :3, :3]
        translation = true_pose[i, :3, 3] - rotation @ origin
        expected_position = S @ (rotation @ pivot + translation - pivot) / 1000.0      # metres, Unity axes
        expected_rotation = Rotation.from_matrix(S @ rotation @ S)
        got = Rotation.from_quat(messages["Head"][3:])
        angle_errors.append(np.degrees((got.inv() * expected_rotation).magnitude()))
        position_errors.append(np.linalg.norm(np.array(messages["root"][:3]) - expected_position))
    print("VMC head errors: max %.4f deg, %.4f mm" % (max(angle_errors), 1000 * max(position_errors)))
    assert max(angle_errors) < 0.5
    assert max(position_errors) < 0.001


def test_head_pivot_sits_behind_and_below_the_markers_in_their_units():
    neutral = np.array([[0.0, 0.0, 0.0], [2.0, 4.0, 6.0], [np.nan, np.nan, np.nan]])
    np.testing.assert_allclose(head_pivot(neutral, "cm"), [1.0, 2.0 - 6.0, 3.0 - 9.0])
    np.testing.assert_allclose(head_pivot(neutral * 10, "mm"), [10.0, 20.0 - 60.0, 30.0 - 90.0])


def test_a_blend_name_holding_a_nul_is_refused():
    with pytest.raises(UsageError, match="NUL"):
        VmcEncoder(["jaw\x00Open"], "mm", pivot=(0, 0, 0))
