#!/usr/bin/env python
"""The method comparison of docs/methods.md: runs `streamer compare` same-take and cross-take on the AnimFace
takes and on two synthetic takes (gaps, head motion, noise), at Θ = 1.5, and prints the tables as Markdown.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/method_tables.py [--data tests/data/animface] [-o OUT_DIR]

Same-take: calibrate on the take, neutral = its frames 0:30. Cross-take: calibrate on the other take (neutral its
0:30), re-capture the neutral from the exaggerated take's 0:30, as a performer does before a live session.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import contextlib  # noqa: E402

from streamer.cli import main as _streamer  # noqa: E402


def streamer(argv) -> int:
    """Run a streamer command in this process, its own output (JSON lines, report paths) silenced."""
    with open(os.devnull, "w") as quiet, contextlib.redirect_stdout(quiet):
        return _streamer(argv)

METHODS = ("selective", "paper", "caricature", "uniform", "cartoon", "cartoon-causal")
DEFAULT_DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "animface"


def quality_rows(report: Path, rate: str = "1.5") -> dict:
    """method -> {column: cell} from the Θ table of a compare report (one take per report)."""
    section = report.read_text().split(f"### Θ = {rate}")[1].split("\n### ")[0]
    lines = []
    for line in section.strip().splitlines():  # the first table of the section only
        if not line.startswith("|"):
            if lines:
                break
            continue
        lines.append(line)
    header = [h.strip() for h in lines[0].strip("|").split("|")]
    rows = {}
    for line in lines[2:]:
        cells = dict(zip(header, (c.strip() for c in line.strip("|").split("|"))))
        rows[cells["method"]] = cells
    return rows


def column(rows: dict, key_start: str) -> dict:
    return {m: next(v for k, v in r.items() if k.startswith(key_start)) for m, r in rows.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("-o", "--output", type=Path, default=None, help="keep the compare reports here")
    ap.add_argument("--from-reports", action="store_true", help="only print the tables of reports already in -o")
    args = ap.parse_args(argv)
    out = args.output or Path(tempfile.mkdtemp(prefix="method-tables-"))
    out.mkdir(parents=True, exist_ok=True)
    methods = ",".join(METHODS)
    jaw, cheeks = args.data / "JawMoCap.c3d", args.data / "CheeksMoCap.c3d"
    common = ["--methods", methods, "--rates", "1.0,1.5", "--neutral", "0:30"]
    synth1, synth2 = out / "synth1.c3d", out / "synth2.c3d"
    for seed, path in ((1, synth1), (2, synth2)):
        if not args.from_reports and streamer(["-q", "synth", "--seed", str(seed), "-o", str(path)]):
            return 1
    runs = []
    if jaw.exists() and cheeks.exists():
        runs += [
            ("Jaw", [str(jaw)], []), ("Cheeks", [str(cheeks)], []),
            ("Jaw ← Cheeks", [str(jaw)], ["--calibrate-on", str(cheeks), "--calibration-neutral", "0:30"]),
            ("Cheeks ← Jaw", [str(cheeks)], ["--calibrate-on", str(jaw), "--calibration-neutral", "0:30"]),
        ]
    else:
        print(f"(no AnimFace takes in {args.data}: synthetic columns only)")
    runs += [
        ("synth", [str(synth1)], []),
        ("synth 2 ← synth 1", [str(synth2)], ["--calibrate-on", str(synth1), "--calibration-neutral", "0:30"]),
    ]
    results = {}
    for label, takes, extra in runs:
        folder = out / label.replace(" ← ", "-from-").replace(" ", "-")
        if not args.from_reports and streamer(["-q", "compare", *takes, *common, *extra, "-o", str(folder)]):
            return 1
        results[label] = quality_rows(folder / "report.md")
    labels = [label for label, _, _ in runs]
    print("Peak gain (min–max over the 8 movers) / pop ratio / subtle-motion gain, Θ = 1.5:\n")
    print("| method | " + " | ".join(labels) + " |")
    print("|---|" + "---|" * len(labels))
    for m in METHODS:
        cells = []
        for label in labels:
            peak = column(results[label], "peak gain")[m]
            lo, _, hi = peak.partition("–")
            cells.append(f"{lo if lo == hi else peak} / {column(results[label], 'pop ratio')[m]} / "
                         f"{column(results[label], 'subtle gain')[m].split(' ')[0]}")
        print(f"| `{m}` | " + " | ".join(cells) + " |")
    print("\nStable-marker drift mm at Θ = 1.5 (at Θ = 1) / Θ = 1 identity error mm / lip crossings / ms per frame:\n")
    print("| method | " + " | ".join(labels) + " |")
    print("|---|" + "---|" * len(labels))
    for m in METHODS:
        cells = [f"{column(results[l], 'stable drift')[m]} / {column(results[l], 'Θ = 1 identity')[m]} / "
                 f"{column(results[l], 'lip crossings')[m]} / {column(results[l], 'ms / frame')[m]}" for l in labels]
        print(f"| `{m}` | " + " | ".join(cells) + " |")
    print(f"\nreports: {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
