"""The daemon end to end: a real take replayed through ``streamer serve`` (a child process) equals ``streamer
exaggerate`` of the same take frame for frame, as received by python-osc's server and by liblo's oscdump; VMC
carries one Apply per frame; the recorder and ``streamer record`` write what was streamed; signals stop it cleanly."""

import os
import re
import shutil
import signal
import socket
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage as PyOscMessage
from pythonosc.osc_server import BlockingOSCUDPServer

from live_helpers import (DaemonProcess, UdpCollector, child_env, expected_output, live_files, streamer_command,
                          wait_for)


class PythonOscReceiver:
    """python-osc's own UDP server on 127.0.0.1, collecting every message (an independent OSC parser)."""

    def __init__(self):
        self.messages = []
        dispatcher = Dispatcher()
        dispatcher.set_default_handler(lambda address, *args: self.messages.append((address, args)))
        self.server = BlockingOSCUDPServer(("127.0.0.1", 0), dispatcher)
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self.thread.start()

    @property
    def address(self):
        return "127.0.0.1:%d" % self.server.server_address[1]

    def markers(self) -> dict:
        return {args[0]: (args[1], np.array(args[2:], dtype=np.float32).reshape(-1, 3))
                for address, args in list(self.messages) if address == "/streamer/markers"}

    def close(self):
        self.server.shutdown()
        self.server.server_close()


class OscDump:
    """liblo's ``oscdump`` (a second, independent OSC implementation) printing what it receives.

    oscdump can only listen on every interface (given a host, liblo takes it for a multicast group), so this one
    receiver binds 0.0.0.0 on a free port; the daemon still sends to 127.0.0.1.
    """

    def __init__(self, tmp_path):
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        self.port = probe.getsockname()[1]
        probe.close()
        self.out_path = tmp_path / "oscdump.txt"
        self.out = open(self.out_path, "w")
        self.proc = subprocess.Popen(["oscdump", "-L", str(self.port)], stdout=self.out, stderr=subprocess.STDOUT)
        wait_for(self._listening, 10, what="oscdump to listen")

    def _listening(self):
        hex_port = ":%04X " % self.port
        with open("/proc/net/udp") as table:
            return any(hex_port in line for line in table)

    @property
    def address(self):
        return f"127.0.0.1:{self.port}"

    def markers(self) -> dict:
        """{frame: (time, (K, 3))} parsed from oscdump's text: 'TIMETAG ADDRESS TYPES ARG ARG ...'."""
        out = {}
        for line in self.out_path.read_text().splitlines():
            parts = line.split()
            if len(parts) > 3 and parts[1] == "/streamer/markers":
                assert parts[2] == "id" + "f" * (len(parts) - 5)
                out[int(parts[3])] = (float(parts[4]), np.array([float(v) for v in parts[5:]]).reshape(-1, 3))
        return out

    def close(self):
        self.proc.terminate()
        self.proc.wait(5)
        self.out.close()


def replay(take, to, *extra, speed=3.0):
    result = subprocess.run(streamer_command("replay", take, "--to", to, "--speed", speed, *extra),
                            capture_output=True, text=True, env=child_env(), timeout=60)
    assert result.returncode == 0, result.stderr


@pytest.mark.skipif(shutil.which("oscdump") is None, reason="liblo-tools (oscdump) is not installed")
def test_replay_through_the_daemon_equals_exaggerate(tmp_path):
    from streamer.core.adaptation import performer_rig
    from streamer.core.solve import ContractionSolver
    import pylivelinkface

    from streamer.formats.blendmap import ARKIT_52, load_vmc_map
    from streamer.rigs import load_rig

    files = live_files()
    take, calibration = files["excerpt"], files["calibration_obj"]
    rig, status = performer_rig(load_rig("streamer-face"), calibration.rig_adaptation)
    assert status == "adapted"            # so the contractions below are the adapted rig's, as the daemon's must be
    results = []
    expected = expected_output(take, calibration, 1.5, results=results,
                               solver=ContractionSolver(rig, calibration.markers, calibration.neutral))
    expected_contractions = np.array([r.contractions for r in results])
    numbers = take.frame_numbers
    pyosc, dump, vmc, livelink, flat = (PythonOscReceiver(), OscDump(tmp_path), UdpCollector(), UdpCollector(),
                                        UdpCollector())
    # (no --rig: the daemon takes the rig the calibration was adapted for)
    daemon = DaemonProcess("-c", files["calibration"], "--stats", "frozen", "--rate", "1.5",
                           "--osc-in", "127.0.0.1:0", "--ws", "127.0.0.1:0", "--osc-out", pyosc.address,
                           "--osc-out", dump.address, "--osc-out", flat.address + "?layout=flat",
                           "--vmc-out", vmc.address, "--vmc-map", "arkit52",
                           "--livelink-out", livelink.address + "?subject=Jaw", "--input-backlog", "256")
    try:
        replay(files["take"], daemon.osc_in)
        wait_for(lambda: len(pyosc.markers()) >= take.n_frames and len(dump.markers()) >= take.n_frames, 20,
                 what="every frame at both receivers")
        wait_for(lambda: sum(d.endswith(b"/VMC/Ext/Blend/Apply\x00\x00\x00\x00,\x00\x00\x00")
                             for d in vmc.snapshot()) >= take.n_frames, 10, what="every VMC frame")
        wait_for(lambda: len(livelink.snapshot()) >= take.n_frames, 10, what="every Live Link frame")
        status = daemon.status()
    finally:
        code, _ = daemon.stop()
        for receiver in (pyosc, dump, vmc, livelink, flat):
            receiver.close()
        daemon.close()
    assert code == 0
    # muscles: one message per frame, the same contractions as the offline solve of the same frames
    muscles = {args[0]: np.array(args[2:]) for address, args in pyosc.messages if address == "/streamer/muscles"}
    assert sorted(muscles) == list(numbers)
    np.testing.assert_allclose(np.array([muscles[n] for n in numbers]), expected_contractions, atol=1e-5)
    channel_names = [args for address, args in pyosc.messages if address == "/streamer/muscles/names"]
    assert list(channel_names[0]) == list(rig.channels)
    assert np.ptp(expected_contractions[:, rig.channels.index("jaw")]) > 0.05  # the jaw opens in this excerpt
    # VMC: per frame OK, T, the head (Root and Head bone), one Val per blend shape, then exactly one Apply, each
    # datagram a bundle of at most 1200 bytes (the reference sender's size)
    blend = load_vmc_map("arkit52", rig.channels)
    vmc_messages = []
    for datagram in vmc.snapshot():
        assert len(datagram) <= 1200
        vmc_messages.extend((m.address, m.params) for m in OscBundle(datagram))
    applies = [i for i, (address, _) in enumerate(vmc_messages) if address == "/VMC/Ext/Blend/Apply"]
    assert len(applies) == take.n_frames
    start = 0
    for i, end in enumerate(applies):
        frame = vmc_messages[start:end]
        assert frame[0] == ("/VMC/Ext/OK", [1]) and frame[1][0] == "/VMC/Ext/T"
        assert frame[1][1][0] == pytest.approx(take.times[i], abs=1e-4)
        assert "/VMC/Ext/Root/Pos" in [a for a, _ in frame] and ["Head"] in [p[:1] for a, p in frame
                                                                               if a == "/VMC/Ext/Bone/Pos"]
        values = dict(params for address, params in frame if address == "/VMC/Ext/Blend/Val")
        # The shipped map's ARKit names go out as a perfect-sync VRM avatar's expressions are named (EyeBlinkLeft)
        clips = [n[0].upper() + n[1:] for n in blend.names]
        assert list(values) == clips and len(values) == 52 and clips[ARKIT_52.index("jawOpen")] == "JawOpen"
        np.testing.assert_allclose([values[b] for b in clips], blend.apply(expected_contractions[i]), atol=1e-5)
        start = end + 1
    assert status["frames_in"] == status["frames_out"] == take.n_frames and status["rejected"] == {}
    for name, got in (("python-osc", pyosc.markers()), ("oscdump", dump.markers())):
        assert sorted(got) == list(numbers), name  # every frame, each once, numbers kept
        for i, n in enumerate(numbers):
            t, values = got[n]
            assert t == pytest.approx(take.times[i], abs=1e-6), name
            # python-osc gets the float32 exactly; oscdump prints 6 decimals
            np.testing.assert_allclose(values, expected[i], rtol=0, atol=1e-4 if name == "python-osc" else 2e-4,
                                       err_msg=f"{name}, frame {n}")
    names = [args for address, args in pyosc.messages if address == "/streamer/markers/names"]
    assert names and list(names[0]) == list(calibration.markers)
    # the flat layout (time as f, only i and f arguments): the same markers, decoded by python-osc
    flat_frames = {}
    for datagram in flat.snapshot():
        message = PyOscMessage(datagram)
        if message.address == "/streamer/markers":
            flat_frames[message.params[0]] = np.array(message.params[2:]).reshape(-1, 3)
    assert sorted(flat_frames) == list(numbers)
    np.testing.assert_allclose(np.array([flat_frames[n] for n in numbers]), expected, atol=1e-4)
    # Live Link, decoded by pylivelinkface: one packet per frame, the subject, the 52 values of the same map
    arkit = blend.select(ARKIT_52)
    faces = [pylivelinkface.PyLiveLinkFace.decode(d) for d in livelink.snapshot()]
    assert len(faces) == take.n_frames and all(ok and face.name == "Jaw" for ok, face in faces)
    for i, (_, face) in enumerate(faces):
        np.testing.assert_allclose(face._blend_shapes[:52], arkit.apply(expected_contractions[i]), atol=1e-5)
    # and the exaggeration did something: at Θ = 1.5 the output is not the input
    assert np.nanmax(np.abs(expected - take.reorder(calibration.markers).frames)) > 1.0


def test_intact_contractions_live_equal_the_offline_limited_solve(tmp_path):
    """``serve --intact``: the muscles the daemon sends are the offline solve's through the same limiter, frame for
    frame, on an excerpt where the limiter acts (at Θ 2 the jaw's widest openings tear the face as solved)."""
    from streamer.core.adaptation import performer_rig
    from streamer.core.intact import IntactSolver
    from streamer.core.solve import ContractionSolver
    from streamer.faces import intact_limiter
    from streamer.rigs import load_rig

    files = live_files()
    take, calibration = files["excerpt"], files["calibration_obj"]
    rig, _ = performer_rig(load_rig("streamer-face"), calibration.rig_adaptation)
    solver = IntactSolver(ContractionSolver(rig, calibration.markers, calibration.neutral), intact_limiter(rig))
    results = []
    expected_output(take, calibration, 2.0, results=results, solver=solver)
    expected = np.array([r.contractions for r in results])
    assert solver.limited > 0              # the limiter acts on this excerpt, so the comparison means something
    receiver = PythonOscReceiver()
    daemon = DaemonProcess("-c", files["calibration"], "--stats", "frozen", "--rate", "2", "--intact",
                           "--osc-in", "127.0.0.1:0", "--ws", "127.0.0.1:0", "--osc-out", receiver.address,
                           "--input-backlog", "256")
    try:
        replay(files["take"], daemon.osc_in)
        wait_for(lambda: len(receiver.markers()) >= take.n_frames, 30, what="every frame")
        status = daemon.status()
    finally:
        code, _ = daemon.stop()
        receiver.close()
        daemon.close()
    assert code == 0 and status["rejected"] == {}
    (performer,) = status["performers"].values()
    assert performer["intact_limited"] == solver.limited
    muscles = {args[0]: np.array(args[2:]) for address, args in receiver.messages if address == "/streamer/muscles"}
    assert sorted(muscles) == list(take.frame_numbers)
    np.testing.assert_allclose(np.array([muscles[n] for n in take.frame_numbers]), expected, atol=1e-5)


def test_sigint_and_sigterm_stop_cleanly_and_flush_the_recorder(tmp_path):
    files = live_files()
    take = files["excerpt"].slice(0, 60)
    for sig in (signal.SIGINT, signal.SIGTERM):
        collector = UdpCollector()
        record = tmp_path / f"recorded-{sig.name}.npz"
        daemon = DaemonProcess("-c", files["calibration"], "--stats", "frozen", "--osc-in", "127.0.0.1:0",
                               "--ws", "127.0.0.1:0", "--osc-out", collector.address, "--record", record,
                               "--input-backlog", "256")
        try:
            from streamer.formats.takes import write_take

            write_take(take, tmp_path / "short.npz")
            replay(tmp_path / "short.npz", daemon.osc_in, speed=4.0)
            wait_for(lambda: daemon.status()["frames_out"] == 60, 20, what="60 frames out")
            code, _ = daemon.stop(sig)  # a hang fails by stop's own timeout
        finally:
            collector.close()
            daemon.close()
        assert code == 0, daemon.stderr()
        from streamer.formats.takes import read_take

        recorded = read_take(record)
        streamed = collector.frames()
        assert recorded.n_frames == 60 and recorded.first_frame == take.first_frame
        assert recorded.rate == pytest.approx(60.0)
        for i, n in enumerate(recorded.frame_numbers):
            np.testing.assert_allclose(recorded.frames[i], streamed[n][1], atol=1e-4)


def test_streamer_record_writes_what_the_daemon_streams(tmp_path):
    files = live_files()
    take = files["excerpt"].slice(0, 90)
    from streamer.formats.takes import read_take, write_take

    write_take(take, tmp_path / "short.npz")
    out = tmp_path / "recorded.trc"
    recorder = subprocess.Popen(streamer_command("record", "--from", "127.0.0.1:0", "-o", out, "--frames", "90"),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env())
    try:
        line = recorder.stdout.readline()
        port = re.match(r"listening 127\.0\.0\.1:(\d+)", line).group(1)
        daemon = DaemonProcess("-c", files["calibration"], "--stats", "frozen", "--osc-in", "127.0.0.1:0",
                               "--ws", "off", "--osc-out", f"127.0.0.1:{port}", "--input-backlog", "256")
        try:
            # no wait needed for the names: the daemon sends them before it announces it is listening
            replay(tmp_path / "short.npz", daemon.osc_in, speed=4.0)
            assert recorder.wait(20) == 0, recorder.stderr.read()
        finally:
            daemon.stop()
            daemon.close()
    finally:
        if recorder.poll() is None:
            recorder.kill()
        recorder.wait()
    recorded = read_take(out)
    calibration = files["calibration_obj"]
    assert recorded.markers == calibration.markers and recorded.n_frames == 90
    np.testing.assert_allclose(recorded.frames, expected_output(take, calibration, 1.5), atol=1e-3)  # TRC text


def test_config_file_keys_and_flags_that_override_them(tmp_path):
    files = live_files()
    collector = UdpCollector()
    out_address = collector.address
    config = tmp_path / "live.toml"
    config.write_text(f'calibration = "{files["calibration"]}"\nrate = 1.2\nstats = "frozen"\n'
                      f'osc_in = "127.0.0.1:0"\nws = "127.0.0.1:0"\nosc_out = ["{collector.address}"]\n'
                      f'status_interval = 0.2\n')
    daemon = DaemonProcess("--config", config, "--rate", "1.0")
    try:
        status = daemon.status()
        wait_for(lambda: "status: in 0, rejected {}" in daemon.stderr(), 10, what="a periodic status line")
    finally:
        daemon.stop()
        collector.close()
        daemon.close()
    assert status["state"]["rate"] == 1.0 and status["state"]["stats"] == "frozen"  # the flag won
    assert [o["name"] for o in status["outputs"]] == [f"osc {out_address}"]
    for key in ("frames_in", "frames_out", "rejected", "dropped", "latency_ms"):
        assert key in status
    assert set(status["latency_ms"]) == {"processing", "end_to_end"}


def test_bad_config_is_a_usage_error(tmp_path):
    config = tmp_path / "bad.toml"
    config.write_text('calibraton = "x.npz"\n')
    result = subprocess.run(streamer_command("serve", "--config", config), capture_output=True, text=True,
                            env=child_env(), timeout=60)
    assert result.returncode == 2 and "unknown keys calibraton" in result.stderr


def test_usage_errors_at_start(tmp_path):
    files = live_files()

    def serve(*args):
        return subprocess.run(streamer_command("serve", *args), capture_output=True, text=True, env=child_env(),
                              timeout=60)

    result = serve("-c", files["calibration"], "--rig", "none", "--osc-in", "127.0.0.1:0", "--ws", "off",
                   "--vmc-out", "127.0.0.1:9")
    assert result.returncode == 2 and "VMC needs muscle channels" in result.stderr
    result = serve("-c", files["calibration"], "--osc-in", "127.0.0.1:0", "--ws", "off", "--osc-out",
                   "127.0.0.1:9?max_rate=fast")
    assert result.returncode == 2 and "max_rate must be a number" in result.stderr
    result = serve("-c", tmp_path / "absent.npz", "--ws", "off")
    assert result.returncode == 1 and "absent.npz" in result.stderr
    result = serve("-c", files["calibration"], "--osc-in", "127.0.0.1:0", "--ws", "off", "--osc-out", "nowhere")
    assert result.returncode == 2 and "expected HOST:PORT" in result.stderr
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        result = serve("-c", files["calibration"], "--osc-in", "127.0.0.1:%d" % busy.getsockname()[1], "--ws", "off")
    finally:
        busy.close()
    assert result.returncode == 2 and "cannot listen" in result.stderr


@pytest.mark.parametrize("rate", [0, 0.0, 1, 2.5, 4.0])
def test_config_takes_every_rate_the_pipeline_takes(tmp_path, rate):
    """Θ = 0 (the neutral face) is a valid rate live; a config must not refuse what the pipeline accepts."""
    from streamer.daemon import DaemonConfig

    assert DaemonConfig(calibration=tmp_path / "c.npz", rate=rate, region_rates={"jaw": rate}).rate == rate


@pytest.mark.parametrize("values", [{"rate": -0.1}, {"rate": 4.01}, {"rate": True}, {"rate": "1.5"},
                                    {"rate": float("nan")}, {"region_rates": {"jaw": 9.0}},
                                    {"region_rates": {"jaw": False}}])
def test_config_refuses_rates_the_pipeline_refuses(tmp_path, values):
    from streamer.daemon import DaemonConfig
    from streamer.errors import UsageError

    with pytest.raises(UsageError, match="rate"):
        DaemonConfig(calibration=tmp_path / "c.npz", **values)


def test_record_refuses_an_unknown_format_before_listening(tmp_path):
    """The recorder starts at the first frame; a typo in -o must fail at once, not after a whole session."""
    for command in (("record", "--from", "127.0.0.1:0", "-o", tmp_path / "take.mp4"),
                    ("serve", "-c", tmp_path / "absent.npz", "--ws", "off", "--record", tmp_path / "take.mp4")):
        result = subprocess.run(streamer_command(*command), capture_output=True, text=True, env=child_env(),
                                timeout=30)
        assert "cannot record to a .mp4" in result.stderr, (command, result.stderr)
        assert result.returncode == 2, command


def test_the_daemon_solves_and_shows_the_rig_adapted_to_the_performer():
    """A calibration holding a rig adaptation: the daemon's solver runs on the adapted rig, and the preview's mesh
    basis (what the page deforms the face with) carries the corrections; one for another rig is not applied."""
    import dataclasses

    from streamer.core.adaptation import RigAdaptation, rig_fingerprint
    from streamer.core.calibration import calibrate
    from streamer.core.synth import SynthConfig, synthesize
    from streamer.core.take import Take
    from streamer.daemon import build_solver
    from streamer.rigs import load_rig

    rig = load_rig("streamer-face")
    synth = synthesize(rig, SynthConfig(seconds=4, seed=1))
    take = Take(markers=synth.markers, frames=synth.frames, rate=synth.rate, units="mm")
    cal = calibrate(take, stable="ForeHead_M,ForeHead_L,ForeHead_R,NoseTop", neutral=(0, 30), max_iter=20)
    points = rig.marker_set("animface")
    m = len(rig.muscles)
    corrections = np.zeros((m, len(points.names), 3))
    # (Small enough that the muscle alone keeps the face intact: a larger one would be scaled back, see
    # tests/core/test_adaptation.py.)
    corrections[rig.channels.index("Left_Zygomatic_Major"), points.names.index("Lcheek_Up")] = (0.0, 0.5, 0.25)
    adaptation = RigAdaptation(rig=rig.name, fingerprint=rig_fingerprint(rig, "animface"), marker_set="animface",
                               markers=points.names, channels=rig.channels[:m], corrections=corrections)
    solver, mesh = build_solver("streamer-face", dataclasses.replace(cal, rig_adaptation=adaptation))
    assert solver.rig.corrections is not None
    cheek = points.vertices[points.names.index("Lcheek_Up")]
    change = mesh["basis"] - rig.mesh_field.directions
    assert solver.rig.meta["adapted"]["intact_scaled"] == {}
    np.testing.assert_allclose(change[rig.channels.index("Left_Zygomatic_Major"), cheek], [[0.0, 0.5, 0.25]] * 3)
    others = [c for c in range(m) if c != rig.channels.index("Left_Zygomatic_Major")]
    assert np.all(change[others] == 0) and np.abs(change).max() < 1.1 * 0.5   # smooth around it, no more
    solver, mesh = build_solver("streamer-face",
                                dataclasses.replace(cal, rig_adaptation=dataclasses.replace(adaptation, rig="other")))
    assert solver.rig.corrections is None
    np.testing.assert_array_equal(mesh["basis"], rig.mesh_field.directions)


def test_a_config_nested_too_deeply_is_a_usage_error(tmp_path):
    from streamer.errors import UsageError
    from streamer.live.config import load_config

    config = tmp_path / "deep.toml"
    config.write_text("rate = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(UsageError, match="nested too deeply"):
        load_config(config)


def test_config_file_forms_of_the_input_and_the_page(tmp_path):
    from streamer.errors import UsageError
    from streamer.live.config import load_config, make_config

    files = live_files()
    config = tmp_path / "c.toml"
    config.write_text(f'calibration = "{files["calibration"]}"\ninput = "osc://127.0.0.1:9100"\nws = "off"\n')
    made = make_config(load_config(config), {})
    assert made.input is None and made.osc_in == "127.0.0.1:9100" and made.ws is None
    config.write_text(f'calibration = "{files["calibration"]}"\ninput_units = "m"\n')
    with pytest.raises(UsageError, match="need a natnet:// or qtm:// input"):
        make_config(load_config(config), {})
    config.write_text(f'calibration = "{files["calibration"]}"\nrealtime = true\n')
    assert make_config(load_config(config), {}).realtime is True
    assert make_config(load_config(config), {"realtime": None}).realtime is True  # the flag not given
    config.write_text(f'calibration = "{files["calibration"]}"\nrealtime = "yes"\n')
    with pytest.raises(UsageError, match="realtime must be true or false"):
        make_config(load_config(config), {})


def test_workers_in_the_config_file_and_the_flag(tmp_path):
    from streamer.commands.serve import add_arguments, config_from_args
    from streamer.errors import UsageError
    from streamer.live.config import load_config, make_config, worker_count

    files = live_files()
    config = tmp_path / "c.toml"
    performers = "".join(f'[performers.{n}]\ncalibration = "{files["calibration"]}"\n' for n in "abc")
    config.write_text("workers = 0\n" + performers)
    made = make_config(load_config(config), {"workers": None})
    assert made.workers == 0 and worker_count(made, cores=2) == 2 and worker_count(made, cores=8) == 3
    import argparse

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert config_from_args(parser.parse_args(["--config", str(config), "--workers", "1"])).workers == 1
    single = make_config({}, {"calibration": files["calibration"], "workers": 4})
    assert worker_count(single, cores=2) == 1  # one performer: one process, whatever was asked
    assert make_config({}, {"calibration": files["calibration"]}).workers == 1  # the default: today's daemon
    for bad in ('"2"', "-1", "true", "1.5", "1000"):
        config.write_text(f"workers = {bad}\n" + performers)
        with pytest.raises(UsageError, match="workers must be a whole number"):
            make_config(load_config(config), {})


def test_intact_in_the_config_file_the_flag_and_every_worker(tmp_path):
    import argparse

    from streamer.commands.serve import add_arguments, config_from_args
    from streamer.daemon import build_performer
    from streamer.errors import UsageError
    from streamer.live.config import load_config, make_config
    from streamer.workers import worker_configs

    files = live_files()
    config = tmp_path / "c.toml"
    performers = "".join(f'[performers.{n}]\ncalibration = "{files["calibration"]}"\n' for n in "ab")
    config.write_text("intact = true\nworkers = 2\n" + performers)
    made = make_config(load_config(config), {})
    assert made.intact and all(c.intact for c in worker_configs(made, 2))
    # Each performer's pipeline solves through the limiter, on its own solver.
    solvers = [build_performer(made, p).pipeline.solver for p in made.performer_configs()]
    assert all(type(s).__name__ == "IntactSolver" for s in solvers) and solvers[0].solver is not solvers[1].solver
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert config_from_args(parser.parse_args(["-c", str(files["calibration"]), "--intact"])).intact
    assert not config_from_args(parser.parse_args(["-c", str(files["calibration"])])).intact
    plain = make_config({}, {"calibration": files["calibration"]})
    assert type(build_performer(plain, plain.performer_configs()[0]).pipeline.solver).__name__ == "ContractionSolver"
    config.write_text('intact = "yes"\n' + performers)
    with pytest.raises(UsageError, match="intact must be true or false"):
        make_config(load_config(config), {})


def _scheduling_policies(pid: int) -> dict[int, tuple[int, int]]:
    """{thread id: (scheduling policy, real-time priority)} of a process's threads, from /proc (fields 41 and 40 of
    each task's stat)."""
    policies = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        policies[int(task.name)] = (int(fields[41 - 3]), int(fields[40 - 3]))
    return policies


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads thread policies from Linux's /proc")
def test_realtime_raises_the_frame_path_only():
    """--realtime puts the daemon's main thread (input, pipeline, outputs) at SCHED_RR 20 and the web thread at a
    lower SCHED_RR 10, and leaves the other threads as they were; where the machine refuses it, the daemon says how
    to allow it and runs."""
    files = live_files()
    daemon = DaemonProcess("-c", files["calibration"], "--osc-in", "127.0.0.1:0", "--ws", "127.0.0.1:0",
                           "--realtime")
    try:
        daemon.status()  # the web thread is up and answering
        policies = _scheduling_policies(daemon.proc.pid)
        log = daemon.stderr()
    finally:
        daemon.stop()
        daemon.close()
    assert len(policies) >= 2  # the main thread and the web thread at least
    others = sorted(policy for tid, policy in policies.items() if tid != daemon.proc.pid)
    if "runs at SCHED_RR priority" in log:
        assert policies[daemon.proc.pid] == (os.SCHED_RR, 20)
        assert others.count((os.SCHED_RR, 10)) == 1, policies  # the web thread
        assert set(others) <= {(os.SCHED_RR, 10), (os.SCHED_OTHER, 0)}, policies
    else:
        assert "realtime: the frame path stays at normal priority" in log and "CAP_SYS_NICE" in log, log
        assert set(policies.values()) == {(os.SCHED_OTHER, 0)}, policies


def test_osc_datagrams_to_an_ipv6_destination_fit_one_ethernet_frame_over_ipv6():
    """IPv6's header is 20 bytes longer than IPv4's: a 1472-byte datagram (IPv4's largest in a 1500-byte frame)
    goes out in fragments over IPv6. An IPv6 destination's layout keeps to 1452."""
    from streamer.daemon import DaemonConfig, build_session
    from streamer.formats import osc

    files = live_files()
    session, _ = build_session(DaemonConfig(calibration=files["calibration"], rig="none",
                                            osc_out=("[::1]:9001", "127.0.0.1:9001", "engine-pc:9001"), ws=None))
    largest = {output.name: {layout.max_datagram for layout in output._layouts.values()}
               for output in session.outputs}
    # a name may resolve to IPv6 only: only an IPv4 address is sure to go out over IPv4
    assert largest == {"osc [::1]:9001": {osc.MAX_DATAGRAM_IPV6}, "osc 127.0.0.1:9001": {osc.MAX_DATAGRAM},
                       "osc engine-pc:9001": {osc.MAX_DATAGRAM_IPV6}}
    assert osc.MAX_DATAGRAM_IPV6 == 1500 - 40 - 8 and osc.MAX_DATAGRAM == 1500 - 20 - 8


def test_live_link_subject_is_streamer_for_the_only_performer_and_the_name_among_several():
    """docs/engines/unreal.md tells the user to look for the subject ``streamer``; the daemon named it after the
    calibration file."""
    from streamer.daemon import DaemonConfig, build_session
    from streamer.live.config import PerformerConfig

    files = live_files()
    session, _ = build_session(DaemonConfig(calibration=files["calibration"], ws=None,
                                            livelink_out=("127.0.0.1:11111", "127.0.0.1:11112?subject=Face")))
    assert [o.subject for o in session.outputs] == ["streamer", "Face"]
    performers = (PerformerConfig("alice", files["calibration"]), PerformerConfig("bob", files["calibration"]))
    session, _ = build_session(DaemonConfig(performers=performers, ws=None,
                                            livelink_out=("127.0.0.1:11111?performer=bob",)))
    assert [o.subject for o in session.outputs] == ["bob"]


def test_an_unknown_region_is_refused_before_the_rig_loads_naming_the_performer(tmp_path, monkeypatch):
    """A typo in region_rates is said at once (it came after the rig's few seconds of loading), naming the performer
    and where region rates are set; a known region builds."""
    from streamer import daemon
    from streamer.errors import UsageError
    from streamer.live.config import load_config, make_config

    files = live_files()
    config = tmp_path / "c.toml"
    config.write_text(f'[performers.alice]\ncalibration = "{files["calibration"]}"\nregion_rates = {{ mouht = 2.0 }}\n')
    made = make_config(load_config(config), {})
    loaded = []
    monkeypatch.setattr(daemon, "build_solver", lambda *a, **k: loaded.append(a) or (None, None))
    with pytest.raises(UsageError, match=r"alice: region_rates .*unknown region 'mouht'; this calibration's regions"):
        daemon.build_performer(made, made.performer_configs()[0])
    assert loaded == []
    config.write_text(f'[performers.alice]\ncalibration = "{files["calibration"]}"\nregion_rates = {{ mouth = 2.0 }}\n')
    made = make_config(load_config(config), {})
    assert daemon.build_performer(made, made.performer_configs()[0]).pipeline.state()["region_rates"] == {"mouth": 2.0}
