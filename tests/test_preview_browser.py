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
from streamer import faces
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


def open_page(p, tmp_path, url: str, width: int, errors: list):
    """Headless Chromium on ``url`` in a fresh profile, the page's script errors collected in ``errors``;
    (context, page): the caller closes the context."""
    context = p.chromium.launch_persistent_context(str(tmp_path / "profile"), executable_path=CHROMIUM, args=FLAGS,
                                                   headless=True, viewport={"width": width, "height": 560})
    page = context.new_page()
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(url)
    return context, page


def serve_replayed(files, rate: str, *daemon_args: str, speed: float | None = None):
    """A daemon on the live tests' calibration (rig streamer-face, frozen statistics, Θ = ``rate``, a page on
    127.0.0.1) with the take replayed into it in a loop (``speed``: replay's --speed); (daemon, replay), for
    :func:`stop`."""
    daemon = DaemonProcess("-c", files["calibration"], "--rig", "streamer-face", "--stats", "frozen", "--rate", rate,
                           "--osc-in", "127.0.0.1:0", "--ws", "127.0.0.1:0", "--input-backlog", "256", *daemon_args)
    faster = () if speed is None else ("--speed", f"{speed:g}")
    replay = subprocess.Popen(streamer_command("replay", files["take"], "--to", daemon.osc_in, "--loop", *faster),
                              stderr=subprocess.DEVNULL, env=child_env())
    return daemon, replay


#: The page has drawn, and has the mesh's bulk data: every channel's basis and every marker's warp column.
BULK_RECEIVED = ("window.preview && preview.hello && preview.drawCount > 10 && "
                 "preview.basisReceived === preview.hello.mesh.basis_channels && "
                 "preview.warpReceived === preview.hello.mesh.warp.markers.length")


def stop(replay, daemon) -> None:
    """End the replay feeding the daemon, then the daemon."""
    replay.terminate()
    replay.wait(5)
    daemon.stop()
    daemon.close()


def canvas_png(page) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(page.locator("#canvas").screenshot())).convert("L"), dtype=np.float64)


def test_page_shows_the_face_moving_and_its_slider_sets_the_rate(tmp_path):
    files = live_files()
    take, calibration = files["excerpt"], files["calibration_obj"]
    inputs = take.reorder(calibration.markers).frames
    collector = UdpCollector()
    daemon, replay = serve_replayed(files, "1.5", "--osc-out", collector.address)
    errors = []
    try:
        with playwright.sync_playwright() as p:
            context, page = open_page(p, tmp_path, f"http://{daemon.ws}/", 900, errors)
            try:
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
                # the slider reaches the range the daemon takes live (0 to 4); set to Θ = 1
                assert page.evaluate("[document.getElementById('rate').min, document.getElementById('rate').max]") \
                    == ["0", "4"]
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
                # A region's own Θ, then back to following the global one with its "follow Θ" button (there was
                # no way back once a region's slider had been touched).
                follow = "#regions button.follow[data-region=mouth]"
                assert page.is_hidden(follow)
                page.fill("#regions input[data-region=mouth]", "2.5")
                wait_for(lambda: daemon.status()["state"]["region_rates"] == {"mouth": 2.5}, 10, what="mouth's rate")
                page.wait_for_selector(follow, state="visible", timeout=10000)
                page.click("#regions label[for=rate-mouth]")       # the label's text is not the button
                page.wait_for_timeout(300)
                assert daemon.status()["state"]["region_rates"] == {"mouth": 2.5}
                page.click(follow)
                wait_for(lambda: daemon.status()["state"]["region_rates"] == {}, 10, what="mouth to follow Θ")
                page.wait_for_selector(follow, state="hidden", timeout=10000)
                assert page.evaluate("document.querySelector('#regions input[data-region=mouth]').value") == "1"
            finally:
                context.close()
    finally:
        stop(replay, daemon)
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


def _registered(frame, key, solver):
    """The frame's markers ``key`` (capture space) carried into the rig by the solver's registration, here."""
    head = np.asarray(frame["head"], dtype=np.float64).reshape(4, 4)
    capture = np.array([np.nan if v is None else v for v in frame[key]], dtype=np.float64).reshape(-1, 3)
    in_head = (capture - head[:3, 3]) @ head[:3, :3]        # the inverse of the rigid head pose
    return solver.targets(in_head)


def test_page_shows_marker_and_muscle_views_input_beside_exaggerated(tmp_path):
    from streamer.core.adaptation import performer_rig
    from streamer.core.solve import ContractionSolver
    from streamer.core.warp import marker_warp

    files = live_files()
    calibration = files["calibration_obj"]
    rig, _ = performer_rig(load_rig("streamer-face"), calibration.rig_adaptation)
    solver = ContractionSolver(rig, calibration.markers, calibration.neutral)
    surface = solver.surface
    warp = marker_warp(rig, surface.names, solver.marker_set)
    # The 60 Hz take replayed at twice its speed: a 120 Hz stream.
    daemon, replay = serve_replayed(files, "2.0", speed=2)
    errors = []
    try:
        with playwright.sync_playwright() as p:
            context, page = open_page(p, tmp_path, f"http://{daemon.ws}/", 1280, errors)
            try:
                page.wait_for_function(BULK_RECEIVED, timeout=60000)
                page.wait_for_timeout(500)
                assert page.evaluate("preview.views.map(v => v.name + ':' + v.visible)") == \
                    ["input:true", "markers:true", "muscles:true"]
                # Every view drawn, each a different face: the input's, the exaggerated markers', the muscles'.
                not_lids = np.array([not n.startswith(("Leye", "Reye")) for n in surface.names])
                gaps, mesh_gaps, held_gaps, spreads = [], [], [], []
                unstable = 0
                rng = np.random.default_rng(0)
                for _ in range(8):
                    page.wait_for_timeout(150)
                    got = page.evaluate("({markers: preview.viewVertices('markers'), "
                                        "input: preview.viewVertices('input'), "
                                        "muscles: preview.viewVertices('muscles'), frame: preview.lastDrawn, "
                                        "held: Object.fromEntries(preview.views.map(v => [v.name, v.heldMm]))})")
                    for view, key in (("markers", "exag"), ("input", "orig")):
                        vertices = np.asarray(got[view], dtype=np.float64).reshape(-1, 3)
                        targets = _registered(got["frame"], key, solver)
                        # The whole mesh is the pictures' (streamer.core.warp and the hold, run here), lids and all.
                        unheld = warp.unguarded(targets)
                        pictured = faces.intact(rig, unheld)
                        # The page shapes its faces in float32: where the hold's result turns on a tenth of a
                        # micrometre (a new fault made by a round of it, docs/preview.md), the page's face may
                        # fairly be the other one. Those faces are counted, and not compared.
                        # Probed with the input as float32 holds it and four small perturbations (two missed a
                        # face the page held otherwise, 3.8 mm apart, once in a CI run of 2026-12-25).
                        probes = [unheld.astype(np.float32).astype(np.float64)] + [
                            unheld + rng.normal(scale=1e-4, size=unheld.shape) for _ in range(4)]
                        if max(np.abs(faces.intact(rig, probe) - pictured).max() for probe in probes) > 0.25:
                            unstable += 1
                        else:
                            mesh_gaps.append(np.abs(vertices - pictured).max())
                            # What the page reports as held back on this face (its HUD names faces over 0.5 mm).
                            held_gaps.append(abs(got["held"][view] - np.linalg.norm(
                                pictured - warp.vertices(targets), axis=1).max()))
                        # Markers where the hold moved the skin (a tear held back) are off it by design.
                        kept = np.linalg.norm(surface.positions(pictured) - surface.positions(warp.vertices(targets)),
                                              axis=1) < 1e-9
                        gaps.append(np.nanmax(np.linalg.norm(surface.positions(vertices) - targets,
                                                             axis=1)[not_lids & kept]))
                    spreads.append((np.abs(np.subtract(got["markers"], got["input"])).max(),
                                    np.abs(np.subtract(got["markers"], got["muscles"])).max()))
                # The marker views' marker points sit on their markers (the registration computed here): 0.5 mm.
                assert max(gaps) < 0.5, gaps
                assert unstable <= 4, unstable                     # of the 16 faces compared
                assert max(mesh_gaps) < 0.5, mesh_gaps
                assert max(held_gaps) < 0.5, held_gaps
                assert max(s[0] for s in spreads) > 1.0 and max(s[1] for s in spreads) > 1.0, spreads
                ARTIFACTS.mkdir(exist_ok=True)
                page.screenshot(path=str(ARTIFACTS / "preview-views.png"))
                # The region gains: every region the hello names has one, the page's figure is the exaggerated
                # markers' distance from rest over the input's (rig frame, summed over the region), as computed here.
                got = page.evaluate("({gains: Object.assign({}, preview.gains), frame: preview.lastDrawn, "
                                    "regions: preview.hello.regions})")
                assert set(got["gains"]) == set(got["regions"])
                rest = surface.positions(rig.vertices)
                moved = {key: np.linalg.norm(_registered(got["frame"], key, solver) - rest, axis=1)
                         for key in ("orig", "exag")}
                for region, names in got["regions"].items():
                    cols = [surface.names.index(n) for n in names if n in surface.names]
                    din, dout = np.nansum(moved["orig"][cols]), np.nansum(moved["exag"][cols])
                    expected = None if din / max(1, len(names)) < 0.5 else dout / din
                    if expected is None:
                        assert got["gains"][region] is None, region
                    else:
                        assert got["gains"][region] == pytest.approx(expected, rel=1e-3), region
                assert max(g for g in got["gains"].values() if g is not None) > 1.05, got["gains"]
                # The frame rate: the page takes the 120 Hz stream at its rate, every frame (no gap in the frame
                # numbers it receives), and draws the newest at the rate the browser lets it (software GL here).
                page.wait_for_timeout(1000)
                gaps_before, rates = page.evaluate("preview.gaps"), []
                for _ in range(6):
                    page.wait_for_timeout(500)
                    rates.append(page.evaluate("[preview.stats.fps, preview.stats.drawFps, preview.stats.drawMs]"))
                print("page per second during the 120 Hz replay (received, drawn, ms per draw):", rates)
                assert np.median([r[0] for r in rates]) >= 100, rates      # a one-second window: jitter
                assert page.evaluate("preview.gaps") == gaps_before
                assert min(r[1] for r in rates) >= 5, rates
                # Toggling: the muscle view off leaves two faces, each wider; on again, three.
                before = canvas_png(page)
                page.click("#show-muscles")
                page.wait_for_function("!preview.views[2].visible && preview.views[0].visible", timeout=5000)
                two = canvas_png(page)
                assert np.mean(np.abs(two - before) > 8) > 0.02
                page.click("#show-muscles")
                page.wait_for_function("preview.views.every(v => v.visible)", timeout=5000)
                # ?views= opens the page with only the faces it names (a stage machine's bookmark).
                page.goto(f"http://{daemon.ws}/?views=markers")
                page.wait_for_function(BULK_RECEIVED, timeout=60000)
                page.wait_for_function("preview.views.some(v => v.drawn > 0)", timeout=10000)
                assert page.evaluate("preview.views.map(v => v.name + ':' + v.visible)") == \
                    ["input:false", "markers:true", "muscles:false"]
                assert page.evaluate("['input', 'markers', 'muscles'].map(n => "
                                     "document.getElementById('show-' + n).checked)") == [False, True, False]
                assert page.evaluate("preview.views.map(v => v.drawn > 0)") == [False, True, False]
                page.goto(f"http://{daemon.ws}/")
                page.wait_for_function(BULK_RECEIVED, timeout=60000)
                page.wait_for_function("preview.views.every(v => v.visible)", timeout=10000)
                # Orbiting: a drag turns every view together (one camera), the wheel zooms, a double-click resets.
                box = page.locator("#canvas").bounding_box()
                page.mouse.move(box["x"] + 200, box["y"] + 200)
                page.mouse.down()
                page.mouse.move(box["x"] + 320, box["y"] + 230, steps=5)
                page.mouse.up()
                camera = page.evaluate("({yaw: preview.camera.yaw, pitch: preview.camera.pitch})")
                assert camera["yaw"] == pytest.approx(-1.2, abs=0.05)
                assert camera["pitch"] == pytest.approx(0.3, abs=0.05)
                page.wait_for_timeout(300)
                page.screenshot(path=str(ARTIFACTS / "preview-orbit.png"))
                turned = canvas_png(page)
                assert np.mean(np.abs(turned - before) > 8) > 0.02
                page.mouse.move(box["x"] + 640, box["y"] + 280)
                page.mouse.wheel(0, -400)
                page.wait_for_function("preview.camera.zoom > 1.2", timeout=5000)
                page.dblclick("#canvas")
                assert page.evaluate("[preview.camera.yaw, preview.camera.pitch, preview.camera.zoom]") == [0, 0, 1]
            finally:
                context.close()
    finally:
        stop(replay, daemon)
    assert errors == []


def test_page_takes_every_frame_of_a_120_hz_stream_and_draws_the_newest_at_its_clock(tmp_path):
    """The stream's rate on the page: every frame of a 120 Hz replay received (no frame number missing, each counted
    once), the newest drawn at each tick of the browser's frame clock it has time for. The rates are printed, not
    asserted: they follow the CPU the machine gives the browser (docs/preview.md has the measured figures).

    The daemon keeps two seconds of frames for the page instead of its default 32 (a quarter of a second): the
    machine running the tests is shared, and at a load average of 10 on its two cores it held the whole browser
    off the CPU for over half a second (the daemon dropped 101 of 7,006 frames for the page in 40 s; at a load of
    5 to 7, 5 frames in one of eleven runs of this test). What is tested is the page: it takes in every frame it
    is sent."""
    files = live_files()
    daemon, replay = serve_replayed(files, "2.0", "--client-queue", "240", speed=2)
    counts = ("({received: preview.framesReceived, last: preview.lastReceivedFrame, gaps: preview.gaps, "
              "missed: preview.missedFrames.slice(), drawn: preview.drawCount, lastDrawn: preview.lastDrawnFrame})")
    errors = []
    try:
        with playwright.sync_playwright() as p:
            context, page = open_page(p, tmp_path, f"http://{daemon.ws}/", 1280, errors)
            try:
                page.wait_for_function(BULK_RECEIVED, timeout=60000)
                page.wait_for_timeout(1000)   # the bulk data's backlog drained
                before, samples = page.evaluate(counts), []
                for _ in range(8):
                    page.wait_for_timeout(500)
                    samples.append(page.evaluate("[preview.stats.fps, preview.stats.drawFps, preview.stats.clockHz, "
                                                 "preview.stats.renderScale, "
                                                 "preview.lastReceivedFrame - preview.lastDrawnFrame]"))
                after = page.evaluate(counts)
                renderer = page.evaluate("preview.renderer")
                status = daemon.status()
                # a fixed render scale: the canvas at the CSS size times the scale
                scaled = context.new_page()
                scaled.goto(f"http://{daemon.ws}/?scale=0.5")
                scaled.wait_for_function("window.preview && preview.drawCount > 2", timeout=60000)
                sizes = scaled.evaluate("(c => [c.width, c.clientWidth, c.height, c.clientHeight, "
                                        "preview.stats.renderScale])(document.getElementById('canvas'))")
            finally:
                context.close()
    finally:
        stop(replay, daemon)
    assert errors == []
    print("page per half second during the 120 Hz replay (received/s, drawn/s, clock Hz, render scale, frames "
          "received since the one drawn):", samples, renderer, "; missed before measuring:", before["gaps"])
    # Every frame the daemon sent while measuring reached the page: no number missing, none counted twice.
    assert after["missed"] == before["missed"] and after["gaps"] == before["gaps"], (after["missed"][:20], status)
    assert after["last"] > before["last"] + 100
    assert after["received"] - before["received"] == after["last"] - before["last"]
    assert status["rejected"] == {} and not any(status["dropped"].values()), status
    # Drawn: the newest frames, never more draws than ticks of the frame clock; the draws went on throughout.
    assert after["drawn"] > before["drawn"] + 8
    assert all(0 < drawn <= clock + 1 for _, drawn, clock, _, _ in samples), samples
    assert after["lastDrawn"] > before["last"]
    # Headless Chromium without a GPU draws through SwiftShader: no multisampling there; the scale within its range.
    assert renderer["software"] and renderer["antialias"] is False, renderer
    assert all(0.7 <= scale <= 1 for _, _, _, scale, _ in samples), samples
    width, css_width, height, css_height, scale = sizes
    assert scale == 0.5 and width == round(css_width * 0.5) and height == round(css_height * 0.5), sizes


def test_page_says_which_output_cannot_send(tmp_path):
    """An output whose name does not resolve keeps trying without stopping the daemon; the page's HUD says so."""
    files = live_files()
    outputs = [a for k in range(4) for a in ("--osc-out", f"engine-pc-{k}.invalid:9001")]
    daemon = DaemonProcess("-c", files["calibration"], "--rig", "streamer-face", "--stats", "frozen", "--osc-in",
                           "127.0.0.1:0", "--ws", "127.0.0.1:0", *outputs)
    replay = subprocess.Popen(streamer_command("replay", files["take"], "--to", daemon.osc_in, "--loop"),
                              stderr=subprocess.DEVNULL, env=child_env())
    errors = []
    try:
        with playwright.sync_playwright() as p:
            context, page = open_page(p, tmp_path, f"http://{daemon.ws}/", 900, errors)
            try:
                page.wait_for_function("window.preview && preview.outputProblems.length === 4", timeout=20000)
                page.wait_for_function("document.getElementById('hud').textContent.includes("
                                       "'cannot send to engine-pc-0.invalid:9001')", timeout=5000)
                hud = page.evaluate("document.getElementById('hud').textContent")
                assert "and 2 more outputs that cannot send" in hud and "engine-pc-3" not in hud
                # the HUD over the view never takes a click meant for the page's controls
                covered = page.evaluate("""[...document.querySelectorAll('input, button')]
                    .filter((e) => e.offsetParent !== null).map((e) => {
                      const r = e.getBoundingClientRect();
                      const hit = document.elementFromPoint(r.left + r.width / 2, r.top + r.height / 2);
                      return [e.id, hit === e || e.contains(hit) || (hit && hit.control === e)];
                    }).filter(([, ok]) => !ok)""")
                assert covered == [], covered
            finally:
                context.close()
    finally:
        stop(replay, daemon)
    assert errors == []
