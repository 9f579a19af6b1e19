"""The session's outputs: OSC and VMC payloads decoded by python-osc (an independent parser), performer prefixes,
layouts, and the rate cap per performer (the cap itself: tests/formats/test_osc_layouts.py)."""

from types import SimpleNamespace

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage as PyOscMessage

from streamer.errors import UsageError
from streamer.formats.blendmap import BlendMap
from streamer.live.outputs import OscOutput, VmcOutput


def view(name, markers=("a", "b"), channels=("jaw", "smile")):
    return SimpleNamespace(name=name, markers=markers, channels=channels)


def result(number, t, exaggerated, contractions=None):
    return SimpleNamespace(number=number, time=t, exaggerated=np.asarray(exaggerated, dtype=float),
                           contractions=None if contractions is None else np.asarray(contractions, dtype=float),
                           head_pose=np.eye(4))


def test_osc_output_frames_and_names():
    performer = view("jaw")
    output = OscOutput("osc x", ("127.0.0.1", 9), [performer], several=False)
    names = [PyOscMessage(d) for d in output.names(performer)]
    frame = result(3, 0.25, [[1, 2, 3], [4, 5, np.nan]], [0.1, 0.2])
    markers = [PyOscMessage(d) for d in output.markers(performer, frame)]
    muscles = [PyOscMessage(d) for d in output.muscles(performer, frame)]
    assert [m.address for m in names] == ["/streamer/markers/names", "/streamer/muscles/names"]
    assert names[0].params == ["a", "b"] and names[1].params == ["jaw", "smile"]
    assert markers[0].address == "/streamer/markers"
    assert markers[0].params[:7] == [3, 0.25, 1, 2, 3, 4, 5] and np.isnan(markers[0].params[7])
    assert muscles[0].address == "/streamer/muscles"
    assert muscles[0].params == [3, 0.25, pytest.approx(0.1), pytest.approx(0.2)]
    assert output.muscles(performer, result(4, 0.3, np.zeros((2, 3)))) == []  # no contractions: markers only


def test_osc_output_prefixes_each_performer_among_several_and_serves_the_ones_named():
    alice, bob = view("alice"), view("bob", markers=("c",), channels=())
    output = OscOutput("osc x", ("127.0.0.1", 9), [alice, bob], several=True)
    assert PyOscMessage(output.markers(alice, result(1, 0.0, np.zeros((2, 3))))[0]).address == "/streamer/alice/markers"
    assert PyOscMessage(output.markers(bob, result(1, 0.0, np.zeros((1, 3))))[0]).address == "/streamer/bob/markers"
    assert [PyOscMessage(d).address for d in output.names(bob)] == ["/streamer/bob/markers/names"]
    only_bob = OscOutput("osc y", ("127.0.0.1", 9), [alice, bob], several=True, performers=("bob",))
    assert only_bob.serves("bob") and not only_bob.serves("alice")


def test_vmc_output_one_apply_per_frame():
    blend = BlendMap(("jawOpen", "mouthSmileLeft"), np.array([[2.0, 0.0], [0.0, 1.0]]), 0.0, 1.0)
    performer = view("jaw")
    output = VmcOutput("vmc x", ("127.0.0.1", 9), blend, "jaw", "mm", np.zeros((2, 3)))
    first = output.muscles(performer, result(1, 0.5, np.zeros((2, 3)), [0.2, 1.7]))
    assert output.muscles(performer, result(2, 0.6, np.zeros((2, 3)))) == []  # no contractions: nothing
    third = output.muscles(performer, result(3, 0.7, np.zeros((2, 3)), [0.7, -0.1]))
    frames = [[(m.address, m.params) for d in sends for m in OscBundle(d)] for sends in (first, third)]
    for frame in frames:
        assert frame[0] == ("/VMC/Ext/OK", [1]) and frame[-1] == ("/VMC/Ext/Blend/Apply", [])
        assert [a for a, _ in frame].count("/VMC/Ext/Root/Pos") == 1   # the head, at rest here
    assert frames[0][1] == ("/VMC/Ext/T", [0.5])
    values = [[p for a, p in frame if a == "/VMC/Ext/Blend/Val"] for frame in frames]
    assert values[0] == [["jawOpen", pytest.approx(0.4)], ["mouthSmileLeft", 1.0]]
    assert values[1] == [["jawOpen", 1.0], ["mouthSmileLeft", 0.0]]
    assert output.markers(performer, result(1, 0.5, np.zeros((2, 3)))) == []


def test_vmc_output_spells_names_as_asked():
    blend = BlendMap(("jawOpen", "mouthSmileLeft"), np.eye(2), 0.0, 1.0)
    performer = view("jaw")
    sent = {}
    for style in ("vrm", "map"):
        output = VmcOutput("vmc x", ("127.0.0.1", 9), blend, "jaw", "mm", np.zeros((2, 3)), names=style)
        frame = [m for d in output.muscles(performer, result(1, 0.5, np.zeros((2, 3)), [0.2, 0.3]))
                 for m in OscBundle(d)]
        sent[style] = [m.params[0] for m in frame if m.address == "/VMC/Ext/Blend/Val"]
        assert output.describe()["names"] == style
    assert sent == {"vrm": ["JawOpen", "MouthSmileLeft"], "map": ["jawOpen", "mouthSmileLeft"]}
    with pytest.raises(UsageError, match="two blend shapes under one name"):
        VmcOutput("vmc x", ("127.0.0.1", 9), BlendMap(("jawOpen", "JawOpen"), np.eye(2), 0.0, 1.0), "jaw", "mm",
                  np.zeros((2, 3)), names="vrm")


def test_outputs_cap_each_performer_on_its_own():
    alice, bob = view("alice"), view("bob")
    output = OscOutput("osc x", ("127.0.0.1", 9), [alice, bob], several=True, max_rate=60)
    sent = {"alice": 0, "bob": 0}
    for k in range(240):        # one second of a 240 Hz stream each
        for name in sent:
            sent[name] += output.admit(name, k / 240)
    assert sent == {"alice": 60, "bob": 60}
    assert all(OscOutput("osc y", ("127.0.0.1", 9), [alice], several=False).admit("alice", k / 240)
               for k in range(240))


def test_osc_output_layouts_and_prefix():
    performer = view("jaw")
    flat = OscOutput("osc x", ("127.0.0.1", 9), [performer], several=False, layout="flat")
    message = PyOscMessage(flat.markers(performer, result(3, 0.25, np.zeros((2, 3))))[0])
    assert message.address == "/streamer/markers" and [type(p) for p in message.params[:2]] == [int, float]
    channels = OscOutput("osc y", ("127.0.0.1", 9), [performer], several=False, layout="channels", prefix="/face")
    addresses = [m.address for d in channels.markers(performer, result(3, 0.25, np.zeros((2, 3))))
                 for m in OscBundle(d)]
    assert addresses == ["/face/frame", "/face/markers/a", "/face/markers/b"]
    assert flat.describe()["layout"] == "flat"


def test_warm_up_compiles_the_outputs_kernels_in_a_fresh_process():
    """In a process that has compiled nothing (here every test shares one), the outputs' warm-up leaves the blend
    map's kernel (one specialisation: signed or in parts is an argument) and the Live Link packet's compiled."""
    import subprocess
    import sys

    code = ("from streamer.formats import blendmap, livelink\n"
            "assert not blendmap._blend_values.signatures and not livelink._packet_values.signatures\n"
            "from streamer.live.outputs import warm_up\nwarm_up()\n"
            "print(len(blendmap._blend_values.signatures), len(livelink._packet_values.signatures))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["1", "1"]
