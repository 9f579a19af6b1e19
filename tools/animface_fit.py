#!/usr/bin/env python
"""How closely the rig's muscle solve follows the real AnimFace takes: the fit ratio ``streamer solve`` prints.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/animface_fit.py [--data tests/data/animface] [--rates 1.0,1.5]

For each take, each calibration (the skull markers named as tests/data/README.md names them with the neutral frames
0:30, or a plain ``streamer calibrate`` that finds both itself) and each rig (adapted to the performer by the
calibration, or as built with ``--no-rig-fit``), the commands a user would run (in this process, their own output
silenced):

    streamer calibrate TAKE -o cal.npz [--stable ForeHead_M,ForeHead_L,ForeHead_R,NoseTop --neutral 0:30] [--no-rig-fit]
    streamer solve TAKE -c cal.npz --rate Θ -o q.csv

and prints fit_rms_mm / displacement_rms_mm (head frame, take units) per Θ, with both figures at the last Θ.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from in_process import streamer  # noqa: E402

SKULL = "ForeHead_M,ForeHead_L,ForeHead_R,NoseTop"
DEFAULT_DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "animface"
CALIBRATIONS = {
    "named (ForeHead_M/L/R, NoseTop), 0:30": ["--stable", SKULL, "--neutral", "0:30"],
    "plain `calibrate` (auto)": [],
}
RIGS = {"adapted": [], "as built (`--no-rig-fit`)": ["--no-rig-fit"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--rates", default="1.0,1.5", help="comma-separated Θ")
    args = ap.parse_args(argv)
    rates = args.rates.split(",")
    print("| take | skull markers, neutral | rig | " + " | ".join(f"Θ = {r}" for r in rates)
          + f" | Θ = {rates[-1]}: fit / displacement mm |")
    print("|---|---|---|" + "---|" * (len(rates) + 1))
    with tempfile.TemporaryDirectory(prefix="animface-fit-") as tmp:
        folder = Path(tmp)
        for take_name in ("JawMoCap", "CheeksMoCap"):
            take = args.data / f"{take_name}.c3d"
            for rig_label, rig_flags in RIGS.items():
                for cal_label, cal_flags in CALIBRATIONS.items():
                    cal = folder / "cal.npz"
                    streamer(["-q", "calibrate", take, "-o", cal, *cal_flags, *rig_flags])
                    cells, last = [], None
                    for rate in rates:
                        printed = streamer(["solve", take, "-c", cal, "--rate", rate, "-o", folder / "q.csv"])
                        last = json.loads(printed.strip().splitlines()[-1])
                        cells.append(f"{last['fit_rms_mm'] / last['displacement_rms_mm']:.3f}")
                    print(f"| {take_name} | {cal_label} | {rig_label} | " + " | ".join(cells)
                          + f" | {last['fit_rms_mm']:.2f} / {last['displacement_rms_mm']:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
