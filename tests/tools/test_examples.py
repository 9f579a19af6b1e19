"""The receiver examples in tools/examples run against datagrams our encoders make, over real UDP sockets."""

from __future__ import annotations

import importlib.util
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from streamer.formats.blendmap import ARKIT_52, load_vmc_map
from streamer.formats.osc_layouts import make_layout
from streamer.formats.vmc import VmcEncoder
from streamer.rigs import load_rig

EXAMPLES = Path(__file__).resolve().parents[2] / "tools" / "examples"
RIG = load_rig("streamer-face")
MARKERS = RIG.marker_set("animface").names
CHANNELS = RIG.channels


def free_port() -> int:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    return port


class Example:
    """An example script run as a process of its own; its JSON lines read as they come."""

    def __init__(self, script, *args):
        self.port = free_port()
        self.proc = subprocess.Popen([sys.executable, str(EXAMPLES / script), "--port", str(self.port), *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
        first = json.loads(self.proc.stdout.readline())
        assert "listening" in first

    def send(self, datagrams):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for datagram in datagrams:
            sock.sendto(datagram, ("127.0.0.1", self.port))
        sock.close()

    def lines(self):
        out, err = self.proc.communicate(timeout=20)
        assert self.proc.returncode == 0, err
        return [json.loads(line) for line in out.splitlines()]

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)


def f32(values):
    return np.asarray(values, dtype=np.float32).astype(np.float64)


@pytest.mark.parametrize("layout_name, max_datagram", [("typed", 1472), ("flat", 1472), ("flat", 400),
                                                       ("channels", 1472)])
def test_python_receiver_prints_what_each_layout_sends(layout_name, max_datagram):
    rng = np.random.default_rng(5)
    markers = rng.normal(scale=50.0, size=(len(MARKERS), 3))
    markers[2] = np.nan
    contractions = rng.uniform(0.0, 1.0, len(CHANNELS))
    layout = make_layout(layout_name, MARKERS, CHANNELS, prefix="/streamer/ann", max_datagram=max_datagram)
    example = Example("osc_receiver.py", "--prefix", "/streamer/ann", "--count", "4")
    try:
        datagrams = layout.names()
        for number in (10, 11):
            datagrams += layout.markers(number, number / 60, markers) + layout.muscles(number, number / 60,
                                                                                       contractions)
        if layout_name == "channels":  # the receiver prints a channels frame when the next one starts
            datagrams += layout.markers(12, 12 / 60, markers)
        example.send(datagrams)
        lines = example.lines()
    finally:
        example.close()
    assert [line["frame"] for line in lines] == [10, 10, 11, 11]
    for line in lines:
        assert line["time"] == pytest.approx(line["frame"] / 60, abs=1e-6)
        if "markers" in line:
            got = line["markers"]
            assert list(got) == list(MARKERS) and got[MARKERS[2]] is None
            for i, name in enumerate(MARKERS):
                if i != 2:
                    np.testing.assert_array_equal(got[name], f32(markers[i]))
        else:
            assert list(line["muscles"]) == list(CHANNELS)
            np.testing.assert_array_equal(list(line["muscles"].values()), f32(contractions))


def load_blender_script():
    spec = importlib.util.spec_from_file_location("blender_shape_keys", EXAMPLES / "blender_shape_keys.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class Key:
    def __init__(self):
        self.value = -1.0


def test_blender_driver_sets_shape_keys_at_apply_only():
    script = load_blender_script()
    arkit = load_vmc_map("arkit52", CHANNELS)
    q = RIG.contraction_vector(RIG.expressions["happiness"])
    values = arkit.apply(q)
    bundles = VmcEncoder(ARKIT_52, "mm", max_bundle=600).frame(1.0, values, np.eye(4))
    assert len(bundles) > 2
    keys = {name: Key() for name in ("mouthSmileLeft", "mouthSmileRight", "jawOpen", "cheekSquintLeft")}
    keys["notInTheStream"] = Key()
    driver = script.ShapeKeyDriver(keys)
    for bundle in bundles[:-1]:
        assert driver.feed(bundle) is None
    assert all(k.value == -1.0 for k in keys.values())       # nothing shown before Apply
    applied = driver.feed(bundles[-1])
    assert list(applied) == list(ARKIT_52)
    for name in ("mouthSmileLeft", "mouthSmileRight", "jawOpen", "cheekSquintLeft"):
        assert keys[name].value == pytest.approx(values[ARKIT_52.index(name)], abs=1e-7)
    assert keys["mouthSmileLeft"].value > 0.5
    assert keys["notInTheStream"].value == -1.0
    assert driver.feed(b"not osc at all") is None            # garbage is ignored


def test_blender_script_outside_blender_prints_what_it_would_set():
    arkit = load_vmc_map("arkit52", CHANNELS)
    encoder = VmcEncoder(ARKIT_52, "mm")
    frames = [arkit.apply(RIG.contraction_vector(RIG.expressions[e])) for e in ("happiness", "surprise")]
    example = Example("blender_shape_keys.py", "--count", "2", "--keys", "mouthSmileLeft,browInnerUp")
    try:
        example.send([d for i, v in enumerate(frames) for d in encoder.frame(i / 60, v, np.eye(4))])
        lines = example.lines()
    finally:
        example.close()
    assert [line["frame"] for line in lines] == [1, 2]
    for line, values in zip(lines, frames):
        for name in ("mouthSmileLeft", "browInnerUp"):
            assert line["shape_keys"][name] == pytest.approx(values[ARKIT_52.index(name)], abs=1e-6)


def test_blender_driver_takes_the_daemons_default_vmc_names():
    """With the shipped map the daemon's VMC output spells names as a VRM avatar's expressions (JawOpen); the
    Blender script must still move shape keys in Apple's spelling (jawOpen), and exactly named ones first."""
    from types import SimpleNamespace

    from live_helpers import live_files
    from streamer.daemon import DaemonConfig, build_session
    from streamer.live.outputs import VmcOutput

    files = live_files()
    session, _ = build_session(DaemonConfig(calibration=files["calibration"], rig="streamer-face",
                                            vmc_out=("127.0.0.1:39539",), vmc_map="arkit52", ws=None))
    output = next(o for o in session.outputs if isinstance(o, VmcOutput))
    assert output.name_style == "vrm"
    view = session.performers[next(iter(session.performers))]
    contractions = np.zeros(len(view.channels))
    contractions[list(view.channels).index("jaw")] = 0.3
    result = SimpleNamespace(time=0.5, contractions=contractions, head_pose=np.eye(4), number=1)
    keys = {"jawOpen": Key(), "mouthSmileLeft": Key()}
    driver = load_blender_script().ShapeKeyDriver(keys)
    for datagram in output.muscles(view, result):
        driver.feed(datagram)
    assert driver.frames == 1 and keys["jawOpen"].value > 0.1 and keys["mouthSmileLeft"].value == 0.0
