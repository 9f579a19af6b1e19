"""The preview page in a real headless Chromium (Debian's, driven by playwright): it draws the rig's face moving while
a take replays, and moving its Θ slider changes the rate of the very next frames on OSC."""

import io
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from playwright import sync_api as playwright  # a test dependency; the browser itself is a system package

from live_helpers import REPO, DaemonProcess, UdpCollector, child_env, live_files, streamer_command, wait_for
from streamer.core.frames import MarkerFrame
from streamer.core.pipeline import Pipeline
from streamer.rigs import load_rig

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
#: The flags headless Chromium needs on a machine without a GPU: WebGL runs through SwiftShader, which recent
#: Chromium enables with --disable-gpu only together with --enable-unsafe-swiftshader.
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--enable-unsafe-swiftshader"]
ARTIFACTS = REPO / "test-artifacts"
#: Frames the selective method's slew limit takes to reach a new rate's output on this take: at most 38 after a
#: switch from 1.5 to 1 (measured for switches every 6 frames of the looped excerpt), so identity is checked after.
SETTLE_FRAMES = 50

pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no Chromium at {CHROMIUM}")


def canvas_png(page) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(page.locator("#canvas").screenshot())).convert("L"), dtype=np.float64)


def test_page_shows_the_face_moving_and_its_slider_sets_the_rate(tmp_path):
    files = live_files()
    take, calibration = files["excerpt"], files["calibration_obj"]
    inputs = take.reorder(calibration.markers).frames
    collector = UdpCollector()
    daemon = DaemonProcess("-c", files["calibration"], "--rig", "streamer-face", "--stats", "frozen", "--rate", "1.5",
                           "--osc-in", "127.0.0.1:0", "--ws", "127.0.0.1:0", "--osc-out", collector.address,
                           "--input-backlog", "256")
    replay = subprocess.Popen(streamer_command("replay", files["take"], "--to", daemon.osc_in, "--loop"),
                              stderr=subprocess.DEVNULL, env=child_env())
    errors = []
    try:
        with playwright.sync_playwright() as p:
            context = p.chromium.launch_persistent_context(
                str(tmp_path / "profile"), executable_path=CHROMIUM, args=FLAGS, headless=True,
                viewport={"width": 900, "height": 560})
            try:
                page = context.new_page()
                page.on("pageerror", lambda exc: errors.append(str(exc)))
                page.goto(f"http://{daemon.ws}/")
                page.wait_for_function("window.preview && preview.hello && preview.drawCount > 10 && "
                                       "preview.basisReceived === preview.hello.mesh.basis_channels", timeout=30000)
                hello = page.evaluate("({control: preview.hello.control, mesh: !!preview.hello.mesh, "
                                      "channels: preview.hello.channels.length, gl: preview.lastError})")
                assert hello == {"control": True, "mesh": True, "gl": None,
                                 "channels": len(load_rig("streamer-face").channels)}
                # the face moves: its vertices leave the rest pose by changing amounts, and the pixels change
                motions, shots = [], []
                for _ in range(6):
                    page.wait_for_timeout(350)
                    motions.append(page.evaluate("preview.meshMotion"))
                    shots.append(canvas_png(page))
                assert max(motions) - min(motions) > 0.2, motions   # mm of mean vertex displacement
                changed = max(np.mean(np.abs(a - b) > 8) for a in shots for b in shots)
                assert changed > 0.005, changed                       # share of the canvas's pixels that changed
                stats = page.evaluate("preview.stats")
                assert stats["daemonMs"] is not None  # the page shows the daemon's latency
                ARTIFACTS.mkdir(exist_ok=True)
                page.screenshot(path=str(ARTIFACTS / "preview.png"))
                # the slider reaches the range the daemon takes live (0 to 3); set to Θ = 1
                assert page.evaluate("[document.getElementById('rate').min, document.getElementById('rate').max]") \
                    == ["0", "3"]
                page.fill("#rate", "1")
                assert page.evaluate("document.getElementById('rate').value") == "1"
                changed_after = int(wait_for(lambda: re.search(r"rate 1.5 -> 1.0 after frame (\d+)", daemon.stderr()),
                                             10, what="the daemon to take the new rate").group(1))
                wait_for(lambda: max(collector.frames()) > changed_after + SETTLE_FRAMES + 10, 10,
                         what="the output to settle at the new rate")
                page.screenshot(path=str(ARTIFACTS / "preview-rate-1.png"))
                # the neutral-capture button: the daemon averages the next 30 frames into a new neutral pose
                page.click("#neutral")
                wait_for(lambda: "neutral pose re-captured" in daemon.stderr(), 10, what="the neutral capture")
                neutral_after = int(re.search(r"capturing the neutral pose from the next 30 frames, after frame (\d+)",
                                              daemon.stderr()).group(1))
                status = daemon.status()
            finally:
                context.close()
    finally:
        replay.terminate()
        replay.wait(5)
        daemon.stop()
        daemon.close()
        collector.close()
    assert errors == []
    out = collector.frames()
    first = take.first_frame
    assert status["rejected"] == {} and sorted(out)[:1] == [first]
    assert sorted(out) == list(range(first, max(out) + 1))  # nothing lost: the reference below sees the same frames

    def source(n):
        return inputs[(n - first) % take.n_frames]

    # The reference: the pipeline fed the same frames, Θ set to 1 after the frame the daemon logged. Every frame on
    # OSC up to the neutral capture must be its output: Θ = 1.5 before, the new rate from the very next frame on.
    reference, unchanged = (Pipeline(calibration, rate=1.5, stats="frozen") for _ in range(2))
    assert neutral_after - changed_after > SETTLE_FRAMES
    for n in range(first, neutral_after + 1):
        if n == changed_after + 1:
            reference.set_rate(1.0)
        frame = MarkerFrame(n, (n - first) / take.rate + take.start_time, source(n))
        expected = reference.push(frame).exaggerated
        kept = unchanged.push(frame).exaggerated
        np.testing.assert_allclose(out[n][1], expected.astype(np.float32), atol=1e-4, err_msg=f"frame {n}")
        if n > changed_after:
            assert np.nanmax(np.abs(expected - kept)) > 1e-3, n  # the new rate shows from the next frame
    # and Θ = 1 does what it says once the method has caught up with the new rate: the input comes back
    for n in range(changed_after + SETTLE_FRAMES, neutral_after + 1):
        np.testing.assert_allclose(out[n][1], source(n).astype(np.float32), atol=0.01, err_msg=f"frame {n}")
