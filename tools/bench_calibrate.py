#!/usr/bin/env python
"""Benchmark: ``streamer calibrate`` on a 30-minute range-of-motion take (41 markers, 120 Hz, 216,000 frames).

The take is built once from the two shared AnimFace takes (tests/data/animface, 60 Hz): each is resampled to
120 Hz and the pair is repeated until the take is long enough, every repetition perturbed deterministically (seeded
by its index): played 0.85 to 1.15 times as fast, its facial motion (each marker's offset from the take's first
frame, in the skull's frame) scaled by 0.8 to 1.2, the head moved rigidly by up to 3 degrees and 5 mm, and 0.05 mm
of marker noise added. It is written to a temporary C3D, and ``streamer calibrate`` is run on it as a user runs it
(a process of its own): with the rig adaptation off (``--no-rig-fit``) and on (``--rig streamer-face``). Printed:
wall time, the child's peak resident memory (``getrusage`` of the child), the calibration's own figures, and the
1-minute load average before each run.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_calibrate.py [--minutes 30] [--rate 120] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from streamer.core.stabilise import kabsch  # noqa: E402
from streamer.core.take import Take  # noqa: E402
from streamer.formats.takes import read_take, write_take  # noqa: E402

SKULL = ("ForeHead_M", "ForeHead_L", "ForeHead_R", "NoseTop")


def resample(frames: np.ndarray, factor: float) -> np.ndarray:
    """(T, K, 3) frames linearly interpolated onto ``factor`` times as many samples over the same span."""
    t = frames.shape[0]
    n = max(2, int(round((t - 1) * factor)) + 1)
    where = np.linspace(0.0, t - 1, n)
    low = np.floor(where).astype(int)
    high = np.minimum(low + 1, t - 1)
    frac = (where - low)[:, None, None]
    return frames[low] * (1.0 - frac) + frames[high] * frac


def rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    return (np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
            @ np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]))


def perturbed(frames: np.ndarray, skull: np.ndarray, rng: np.random.Generator, speed: float) -> np.ndarray:
    """One repetition of a take: re-timed by ``speed``, its facial motion scaled, the head moved, noise added."""
    frames = resample(frames, 1.0 / speed)
    ref = frames[0]
    out = np.empty_like(frames)
    gain = rng.uniform(0.8, 1.2)
    for i, f in enumerate(frames):
        # The face's motion in the skull's frame (so a scaled expression is still a face on a rigid head).
        r, t = kabsch(f[skull], ref[skull])
        head = f @ r.T + t
        head = ref + gain * (head - ref)
        head[skull] = ref[skull]
        out[i] = (head - t) @ r
    angles = np.radians(rng.uniform(-3.0, 3.0, 3))
    centre = ref.mean(axis=0)
    out = (out - centre) @ rotation(*angles).T + centre + rng.uniform(-5.0, 5.0, 3)
    return out + rng.normal(0.0, 0.05, out.shape)


def build_take(data_dir: Path, minutes: float, rate: float, seed: int = 0) -> Take:
    """The long take (module docstring), deterministic for a seed."""
    sources = [read_take(data_dir / f"{name}.c3d") for name in ("JawMoCap", "CheeksMoCap")]
    markers = sources[0].markers
    sources = [sources[0]] + [s.reorder(markers).in_units(sources[0].units) for s in sources[1:]]
    skull = np.array([markers.index(m) for m in SKULL])
    wanted = int(round(minutes * 60 * rate))
    pieces, total, rep = [], 0, 0
    while total < wanted:
        rng = np.random.default_rng([seed, rep])
        source = sources[rep % len(sources)]
        speed = rng.uniform(0.85, 1.15)
        piece = perturbed(resample(source.frames, rate / source.rate), skull, rng, speed)
        pieces.append(piece)
        total += len(piece)
        rep += 1
    frames = np.concatenate(pieces)[:wanted]
    return Take(markers=markers, frames=frames, rate=rate, units=sources[0].units,
                meta={"source": f"{rep} perturbed repetitions of the AnimFace takes"})


def run_calibrate(take_path: Path, out: Path, extra: list[str], root: Path = REPO) -> dict:
    """``streamer calibrate`` of checkout ``root`` in a child process: wall time, the child's own peak RSS
    (``wait4``), its summary."""
    cmd = [sys.executable, "-m", "streamer", "calibrate", str(take_path), "-o", str(out), *extra]
    load = os.getloadavg()[0]
    env = {**os.environ, "PYTHONPATH": str(root)}
    with tempfile.TemporaryFile("w+") as stdout, tempfile.TemporaryFile("w+") as stderr:
        started = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=stdout, stderr=stderr, text=True, cwd=root, env=env)
        _, status, usage = os.wait4(proc.pid, 0)       # this child's rusage alone (not the earlier runs')
        seconds = time.perf_counter() - started
        proc.returncode = os.waitstatus_to_exitcode(status)
        stdout.seek(0)
        stderr.seek(0)
        out_text, err_text = stdout.read(), stderr.read()
    if proc.returncode != 0:
        raise SystemExit(f"calibrate failed ({proc.returncode}): {err_text.strip()[-2000:]}")
    summary = json.loads(out_text.strip().splitlines()[-1])
    return {"seconds": seconds, "rss_mb": usage.ru_maxrss / 1024.0, "load": load, "summary": summary,
            "stdout": out_text, "stderr": err_text}


def report(label: str, side: str, r: dict) -> None:
    """One row of the table, and the lines where calibrate says what its fits learnt from."""
    s = r["summary"]
    fit = s.get("rig_fit")
    fit_text = (f", rig fit {fit['fit_ratio_template']:.3f} -> {fit['fit_ratio_adapted']:.3f} on {fit['frames']} "
                "frames" if isinstance(fit, dict) else "")
    # (the baseline's "nmf_sweeps" counted the divergence's entries, one every 10 sweeps)
    print(f"{label:42s} {side:14s} {r['seconds']:7.1f} {r['rss_mb']:11.0f} {r['load']:5.2f}  {s['frames']} frames, "
          f"nmf_sweeps {s['nmf_sweeps']}, D {s['divergence']:.6g}{fit_text}")
    for line in r["stdout"].splitlines():
        if line.startswith("NMF basis") or line.startswith("rig "):
            print(f"    {line}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=REPO / "tests" / "data" / "animface")
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=120.0)
    ap.add_argument("--keep", type=Path, help="folder to keep the take and calibrations in (default: a temporary one)")
    ap.add_argument("--skip", default="", help="comma-separated runs to skip: norig, rig")
    ap.add_argument("--baseline", type=Path,
                    help="another checkout (e.g. the code before this work: git archive d2d453d | tar -x -C DIR) to "
                         "run the same commands on, alternating with this one")
    args = ap.parse_args(argv)
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        take_path = folder / f"rom-{args.minutes:g}min-{args.rate:g}hz.c3d"
        started = time.perf_counter()
        if not take_path.exists():
            take = build_take(args.data, args.minutes, args.rate)
            write_take(take, take_path)
            del take
        print(f"take: {take_path.name}, built and written in {time.perf_counter() - started:.1f} s "
              f"({take_path.stat().st_size / 1e6:.0f} MB)")
        runs = [("norig", "rig adaptation off (--no-rig-fit)", ["--no-rig-fit"]),
                ("rig", "rig adaptation on (--rig streamer-face)", ["--rig", "streamer-face"])]
        sides = [("this checkout", REPO)] + ([("baseline", args.baseline.resolve())] if args.baseline else [])
        print(f"{'run':42s} {'side':14s} {'wall s':>7s} {'peak RSS MB':>11s} {'load':>5s}  calibration")
        for key, label, extra in runs:
            if key in skip:
                continue
            for side, root in sides:
                report(label, side, run_calibrate(take_path, folder / f"calib-{key}-{side[:4]}.npz", extra, root))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
