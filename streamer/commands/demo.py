"""streamer demo: the main job end to end on the built-in default: a synthetic performance on the project's own
rig, calibrated, exaggerated, solved into muscle contractions, reported and rendered.

It is a script of the other commands, each printed as it runs so a newcomer sees the commands to use on their
own takes.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from streamer.commands import calibrate, exaggerate, render, report, solve, synth
from streamer.commands._common import invoke

#: The commands the demo runs, by name.
STEP_COMMANDS = {module.NAME: module for module in (synth, calibrate, exaggerate, solve, report, render)}

NAME = "demo"
HELP = "run the whole job on the built-in demo take and rig: synth, calibrate, exaggerate, solve, report, render"


def add_arguments(p):
    p.add_argument("-o", "--output", default="demo-out", help="folder for everything the demo writes (default demo-out)")
    p.add_argument("--rate", type=float, default=1.5, help="exaggeration rate Θ (default 1.5)")
    p.add_argument("--seconds", type=float, default=40.0, help="length of the synthetic take (default 40)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the synthetic take (default 0)")
    p.add_argument("--no-render", action="store_true", help="skip the rendered grid (no OpenGL needed)")


def steps(args) -> list[list[str]]:
    out = Path(args.output)
    take = str(out / "demo-take.c3d")
    calib = str(out / "demo-calibration.npz")
    rate = str(args.rate)
    plan = [
        ["synth", "--seconds", str(args.seconds), "--seed", str(args.seed), "-o", take,
         "--truth", str(out / "demo-truth.npz")],
        ["calibrate", take, "-o", calib],
        ["exaggerate", take, "-c", calib, "--rate", rate, "-o", str(out / "demo-exaggerated.c3d")],
        ["solve", take, "-c", calib, "--rate", rate, "-o", str(out / "demo-contractions.csv")],
        ["report", take, "-c", calib, "-o", str(out / "report")],
    ]
    if not args.no_render:
        plan.append(["render", take, "-c", calib, "--grid", "--truth", str(out / "demo-truth.npz"),
                     "-o", str(out / "demo-grid.png")])
    return plan


def run_step(argv: list[str]) -> int:
    """One step, ``streamer ARGV`` as the command line runs it (its own parser, errors as one line)."""
    module = STEP_COMMANDS[argv[0]]
    parser = argparse.ArgumentParser(prog=f"streamer {module.NAME}", description=module.HELP)
    module.add_arguments(parser)
    return invoke(module.NAME, lambda: module.run(parser.parse_args(argv[1:])))


def run(args) -> int:
    from streamer.commands._common import check_output_folder

    check_output_folder(args.output).mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    for argv in steps(args):
        print(f"\n$ streamer {shlex.join(argv)}", flush=True)
        status = run_step(argv)
        sys.stdout.flush()
        if status:
            print(f"streamer demo: step `streamer {argv[0]}` failed (exit {status})", file=sys.stderr)
            return status
    print(f"\ndemo finished in {time.monotonic() - started:.1f} s; results in {args.output}/ "
          f"(report: {args.output}/report/report.md)")
    return 0
