#!/usr/bin/env python
"""Benchmark of the preview page during a 120 Hz replay, in headless Chromium (the browser test's flags: no GPU,
WebGL through SwiftShader), beside the page as it was at ``--peer`` (a git revision), in the same browser, on the
same daemon and stream, alternating.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_preview.py [--peer 1241645] [--rounds 3] [--seconds 6]
        [--query "?scale=0.75"]

The stream: JawMoCap frames 300:480 (the browser test's excerpt) replayed in a loop at twice its 60 Hz, into
``streamer serve`` on the calibration the live tests use (frames 0:400, rank 8, the rig adapted), Θ = 2. Each side
opens the page fresh, waits for the bulk data (basis and warp), settles for two seconds, then samples
``preview.stats`` every half second. The peer's page is its ``streamer/web`` (the page, its scripts, from ``git
show PEER:...``) served in place of the working tree's where they differ (the workers' scripts cannot be: see
``WORKERS``). Per side and round: frames received and drawn per second (median of the half-second samples of the
page's one-second windows, and the lowest), the frame clock (requestAnimationFrame calls per second; the page's own
figure, where it has one), frame numbers missed while measuring, the page's own JavaScript per drawn frame (on its
main thread, and in the faces' worker where it has one), the render scale, and the CPU the browser's processes
spent per drawn frame (renderer and GPU process apart, from /proc), with the load average: the machine is shared,
and a software rasteriser's rate follows the CPU it gets.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import urlparse

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
JAW = REPO / "tests" / "data" / "animface" / "JawMoCap.c3d"
WEB = "streamer/web"
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
#: tests/test_preview_browser.py's flags: a machine without a GPU, WebGL through SwiftShader.
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--enable-unsafe-swiftshader"]
READY = ("window.preview && preview.hello && preview.drawCount > 10 && "
         "preview.basisReceived === preview.hello.mesh.basis_channels && "
         "preview.warpReceived === preview.hello.mesh.warp.markers.length")
TICKS_PER_SECOND = os.sysconf("SC_CLK_TCK")
#: requestAnimationFrame's rate on a page that clears a WebGL canvas each call and does nothing else.
IDLE_CLOCK = """() => new Promise((done) => {
  const canvas = document.createElement("canvas"); document.body.appendChild(canvas);
  const gl = canvas.getContext("webgl"); let calls = 0; const start = performance.now();
  function tick(now) { calls += 1; gl.clearColor(calls % 2, 0, 0, 1); gl.clear(gl.COLOR_BUFFER_BIT);
    if (now - start < 3000) requestAnimationFrame(tick); else done(calls / ((now - start) / 1000)); }
  requestAnimationFrame(tick); })"""


def build_inputs(folder: Path) -> tuple[Path, Path]:
    """The live tests' calibration and excerpt (tests/live_helpers.py), written into ``folder``."""
    from streamer.core.calibration import calibrate
    from streamer.formats.calibration import save_calibration
    from streamer.formats.takes import read_take, write_take
    from streamer.rigs import load_rig

    take = read_take(JAW)
    marker_set = load_rig("streamer-face").marker_sets["animface"]
    calibration = calibrate(take.slice(0, 400), components=8, max_iter=200, neutral=(0, 30),
                            regions=dict(zip(marker_set.names, marker_set.regions)), rig=load_rig("streamer-face"))
    save_calibration(calibration, folder / "jaw.npz")
    write_take(take.slice(300, 480), folder / "excerpt.npz")
    return folder / "jaw.npz", folder / "excerpt.npz"


def descendants(root: int) -> list[int]:
    parents = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            parents[int(entry)] = int(fields[1])
    found, frontier = [], [root]
    while frontier:
        pid = frontier.pop()
        children = [p for p, parent in parents.items() if parent == pid]
        found += children
        frontier += children
    return found


def browser_cpu() -> dict[str, float]:
    """CPU seconds so far of this process's Chromium processes, by kind (renderer, gpu, other)."""
    totals = {"renderer": 0.0, "gpu": 0.0, "other": 0.0}
    for pid in descendants(os.getpid()):
        try:
            command = Path(f"/proc/{pid}/cmdline").read_bytes()   # Chromium rewrites its children's: one string
            if b"chrom" not in command.split(b"\0")[0].split(b" ")[0]:
                continue
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        kind = ("renderer" if b"--type=renderer" in command else "gpu" if b"--type=gpu-process" in command
                else "other")
        totals[kind] += (int(fields[11]) + int(fields[12])) / TICKS_PER_SECOND
    return totals


#: The page's Worker scripts: a worker whose script a Playwright route fulfils never opens its WebSocket (seen
#: with Playwright 1.66 and Chromium 156), so a peer can be served only where these are the working tree's.
WORKERS = ("stream.js", "face.js")


def web_files(revision: str) -> dict[str, bytes]:
    """The preview page's files (``streamer/web``'s .html and .js) at a git revision that differ from the working
    tree's: {name: bytes}."""
    names = subprocess.run(["git", "-C", str(REPO), "ls-tree", "--name-only", f"{revision}:{WEB}"], check=True,
                           capture_output=True, text=True).stdout.split()
    files = {name: subprocess.run(["git", "-C", str(REPO), "show", f"{revision}:{WEB}/{name}"], check=True,
                                  capture_output=True).stdout
             for name in names if name.endswith((".html", ".js"))}
    files = {name: body for name, body in files.items()
             if not (REPO / WEB / name).exists() or (REPO / WEB / name).read_bytes() != body}
    if set(files) & set(WORKERS):
        raise SystemExit(f"the page at {revision} has its own {', '.join(sorted(set(files) & set(WORKERS)))}: "
                         "a worker script cannot be served through a route")
    return files


def has_face_worker(revision: str | None) -> bool:
    """Whether the page (at ``revision``; None: the working tree) shapes its faces in a worker (``face.js``): its
    ``computeMs`` is then the worker's time, not a part of ``drawMs``."""
    if revision is None:
        return (REPO / WEB / "face.js").exists()
    return subprocess.run(["git", "-C", str(REPO), "cat-file", "-e", f"{revision}:{WEB}/face.js"],
                          capture_output=True).returncode == 0


def measure(context, files: dict[str, bytes] | None, address: str, query: str, seconds: float,
            face_worker: bool) -> dict:
    """One side's run; ``files``: the page's files to serve instead of the daemon's (None: the daemon's own)."""
    page = context.new_page()
    errors = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    if files is not None:
        def serve(route):
            path = urlparse(route.request.url).path
            name = "index.html" if path == "/" else path.lstrip("/")
            if name not in files:
                return route.continue_()
            kind = "text/html" if name.endswith(".html") else "text/javascript"
            return route.fulfill(body=files[name], content_type=kind)

        context.route("**/*", serve)
    page.goto(f"http://{address}/{query}")
    page.wait_for_function(READY, timeout=120000)
    page.wait_for_timeout(2000)
    gaps, draws, cpu, start = (page.evaluate("preview.gaps"), page.evaluate("preview.drawCount"), browser_cpu(),
                               time.monotonic())
    samples = []
    phases = {}
    for _ in range(int(seconds * 2)):
        page.wait_for_timeout(500)
        samples.append(page.evaluate("[preview.stats.fps, preview.stats.drawFps, preview.stats.clockHz || null, "
                                     "preview.stats.drawMs, preview.stats.renderScale || 1, "
                                     "preview.stats.computeMs === undefined ? null : preview.stats.computeMs]"))
    phases = page.evaluate("preview.stats.phases || {}")
    elapsed, cpu_after = time.monotonic() - start, browser_cpu()
    drawn = page.evaluate("preview.drawCount") - draws
    missed = page.evaluate("preview.gaps") - gaps
    page.close()
    if files is not None:
        context.unroute("**/*")
    if errors:
        raise SystemExit(f"the page raised: {errors}")
    per_draw = {kind: 1000 * (cpu_after[kind] - cpu[kind]) / max(1, drawn) for kind in cpu}
    return {"received": statistics.median(s[0] for s in samples), "drawn": statistics.median(s[1] for s in samples),
            "drawn_min": min(s[1] for s in samples), "drawn_mean": drawn / elapsed,
            "clock": statistics.median(s[2] for s in samples) if samples[0][2] is not None else None,
            "missed": missed, "js_ms": statistics.median(s[3] for s in samples if s[3] is not None),
            "worker_ms": (statistics.median(s[5] for s in samples if s[5] is not None)
                          if face_worker and any(s[5] is not None for s in samples) else None),
            "scale": statistics.median(s[4] for s in samples), "cpu": per_draw, "load": os.getloadavg()[0],
            "phases": phases}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--peer", default="1241645", help="the git revision whose page to compare against")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=6.0)
    parser.add_argument("--query", action="append", default=None,
                        help="appended to this page's address (e.g. ?scale=0.75); several: one side each")
    parser.add_argument("--no-peer", action="store_true", help="only this page's sides")
    args = parser.parse_args(argv)
    from playwright import sync_api as playwright

    sides = {("this page " + query).strip(): (None, query, has_face_worker(None)) for query in (args.query or [""])}
    if not args.no_peer:
        sides[f"page at {args.peer}"] = (web_files(args.peer), "", has_face_worker(args.peer))
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with tempfile.TemporaryDirectory() as folder:
        calibration, take = build_inputs(Path(folder))
        daemon = subprocess.Popen([sys.executable, "-m", "streamer", "serve", "-c", str(calibration), "--rig",
                                   "streamer-face", "--stats", "frozen", "--rate", "2.0", "--osc-in", "127.0.0.1:0",
                                   "--ws", "127.0.0.1:0", "--input-backlog", "256"], stdout=subprocess.PIPE,
                                  stderr=subprocess.DEVNULL, text=True, env=env, cwd=REPO)
        replay = None
        try:
            if not select.select([daemon.stdout], [], [], 60)[0]:
                raise SystemExit("the daemon did not start")
            listening = json.loads(daemon.stdout.readline())
            replay = subprocess.Popen([sys.executable, "-m", "streamer", "replay", str(take), "--to",
                                       listening["osc_in"], "--loop", "--speed", "2"], stderr=subprocess.DEVNULL,
                                      env=env)
            rows = []
            with playwright.sync_playwright() as p:
                context = p.chromium.launch_persistent_context(str(Path(folder) / "profile"), executable_path=CHROMIUM,
                                                               args=FLAGS, headless=True,
                                                               viewport={"width": 1280, "height": 560})
                try:
                    blank = context.new_page()
                    idle_clock = blank.evaluate(IDLE_CLOCK)
                    blank.close()
                    for round_ in range(args.rounds):
                        order = list(sides) if round_ % 2 == 0 else list(reversed(sides))   # alternating
                        for name in order:
                            files, query, face_worker = sides[name]
                            rows.append((name, round_ + 1, measure(context, files, listening["ws"], query,
                                                                   args.seconds, face_worker)))
                finally:
                    context.close()
        finally:
            if replay is not None:
                replay.terminate()
                replay.wait(5)
            daemon.terminate()
            daemon.wait(10)
    print(f"The preview page, 1280 x 560, three faces, a 120 Hz stream; {args.seconds:g} s a side, "
          f"{os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}")
    print(f"| side | round | received/s | drawn/s (lowest) | clock Hz | missed | page JS ms/draw main (+ worker) "
          f"| scale | CPU ms/draw renderer + GPU + other | load |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, round_, r in sorted(rows, key=lambda row: (row[0], row[1])):
        clock = "" if r["clock"] is None else f"{r['clock']:.0f}"
        worker = "" if r["worker_ms"] is None else f" (+ {r['worker_ms']:.1f})"
        print(f"| {name} | {round_} | {r['received']:.0f} | {r['drawn']:.0f} ({r['drawn_min']:.0f}) | {clock} "
              f"| {r['missed']} | {r['js_ms']:.1f}{worker} | {r['scale']:.2f} | {r['cpu']['renderer']:.1f} + "
              f"{r['cpu']['gpu']:.1f} + {r['cpu']['other']:.1f} | {r['load']:.1f} |")
    print(f"\nThe frame clock on an idle page (a WebGL canvas cleared each call): {idle_clock:.1f} Hz")
    print("The page's own JavaScript per drawn frame, by step (ms, running means at the end of each side's run):")
    for name, round_, r in sorted(rows, key=lambda row: (row[0], row[1])):
        if r["phases"]:
            print(f"  {name}, round {round_}: " + ", ".join(f"{k} {v:.2f}" for k, v in r["phases"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
