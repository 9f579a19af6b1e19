"""The session's outputs: OSC and VMC payloads decoded by python-osc (an independent parser), performer prefixes,
and the rate cap."""

from types import SimpleNamespace

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage as PyOscMessage

from streamer.live.outputs import OscOutput, RateCap, VmcOutput
from streamer.sinks import BlendMap


def view(name, markers=("a", "b"), channels=("jaw", "smile")):
    return SimpleNamespace(name=name, markers=markers, channels=channels)


def result(number, t, exaggerated, contractions=None):
    return SimpleNamespace(number=number, time=t, exaggerated=np.asarray(exaggerated, dtype=float),
                           contractions=None if contractions is None else np.asarray(contractions, dtype=float))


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
    output = VmcOutput("vmc x", ("127.0.0.1", 9), blend, "jaw")
    first = output.muscles(performer, result(1, 0.5, np.zeros((2, 3)), [0.2, 1.7]))
    assert output.muscles(performer, result(2, 0.6, np.zeros((2, 3)))) == []  # no contractions: nothing
    third = output.muscles(performer, result(3, 0.7, np.zeros((2, 3)), [0.7, -0.1]))
    frames = [[(m.address, m.params) for m in OscBundle(d[0])] for d in (first, third)]
    assert frames[0] == [("/VMC/Ext/OK", [1]), ("/VMC/Ext/T", [0.5]),
                         ("/VMC/Ext/Blend/Val", ["jawOpen", pytest.approx(0.4)]),
                         ("/VMC/Ext/Blend/Val", ["mouthSmileLeft", 1.0]), ("/VMC/Ext/Blend/Apply", [])]
    assert frames[1][2:4] == [("/VMC/Ext/Blend/Val", ["jawOpen", 1.0]), ("/VMC/Ext/Blend/Val", ["mouthSmileLeft", 0.0])]
    assert output.markers(performer, result(1, 0.5, np.zeros((2, 3)))) == []


@pytest.mark.parametrize("stream_hz, cap_hz, every", [(240, 60, 4), (120, 60, 2), (240, 30, 8), (60, 60, 1),
                                                     (100, 60, 2)])
def test_rate_cap_sends_the_newest_frame_steadily(stream_hz, cap_hz, every):
    cap = RateCap(cap_hz)
    jitter = np.random.default_rng(1).uniform(-0.1, 0.1, 2400) / stream_hz  # arrivals +-10% of an interval
    sent = [k for k in range(2400) if cap.admit(k / stream_hz + jitter[k])]
    gaps = np.diff(sent)
    assert np.median(gaps) == every
    assert len(sent) <= 2400 / stream_hz * cap_hz * 1.02 + 1      # never above the cap
    assert gaps.max() <= every + 1                                 # no long holes


def test_no_cap_admits_everything():
    cap = RateCap(None)
    assert all(cap.admit(k * 1e-6) for k in range(100))
