#!/usr/bin/env python3
"""What making the solved contractions intact costs and changes: every frame of both shared takes, Θ 1 and 2.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/bench_intact.py [--every 1] [--takes JawMoCap] [--rates 1,2]
        [--profile JawMoCap:2]

Each AnimFace take is calibrated here with defaults (as ``streamer calibrate`` does), exaggerated and solved on
the project's rig adapted to it, in the same process: by the contraction solver alone (the peer) and by it
through :class:`streamer.core.intact.IntactSolver` (``streamer solve --intact``), and a third time through it
with one re-solve in the narrowed box after each cut (``resolve_rounds=1``). Per side: the frames whose
contractions tear the face (the rig deformed by them, then the lid guard, checked by ``MeshChecker.check``), the
frames the pictures' hold would still move (``hold_intact``: by its tighter bounds), the markers' fit
(``fit_figures``: root mean square distance between the markers the contractions produce and the exaggerated
markers, mm), the solve's wall time per frame (p50 / p99), and how far the contractions move from one frame to
the next (the largest channel's step as a share of its range, p99 and max). For the limited side also the frames
it cut back and the largest change of a channel (the cut, or the re-solve making up for it) as a share of its
range. ``--profile TAKE:THETA`` instead runs the ``--intact`` side of one take under cProfile and prints where
its time goes.

``--idle SECONDS`` sleeps that long after each frame's solve (not timed), as a live worker idles between frames
(8 ms at 120 Hz): its caches are then as cold as a daemon's. ``--searches`` instead compares the limiter's search
three ways in one process, alternating ``--rounds`` times per take and Θ: every face deformed whole and checked
whole (the search before 2026-12-25), the faces made along the round's segment and checked whole, and along it
checked near the faults first (``IntactLimiter``'s default); per way the solve-and-cut time per frame, the faces
checked per cut frame, and the frames whose contractions differ from the first way's (and the largest difference
of a channel, as a share of its range).
"""

from __future__ import annotations

import argparse
import time

#: The sides, and the limited ones' re-solves after a cut (IntactSolver's resolve_rounds).
SIDES = {"solver alone": None, "with the limiter (--intact)": 0, "limiter, then solved again in the cut": 1}


class Timed:
    """A solver with each frame's solve timed (``seconds``), and ``idle`` seconds slept after it (not timed), as a
    live worker idles between frames."""

    def __init__(self, solver, idle: float = 0.0):
        self.solver, self.idle, self.seconds = solver, idle, []

    def __getattr__(self, name):
        if name == "solver" or name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.solver, name)

    def solve(self, markers, start=None):
        t0 = time.perf_counter()
        out = self.solver.solve(markers, start)
        self.seconds.append(time.perf_counter() - t0)
        if self.idle:
            time.sleep(self.idle)
        return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--every", type=int, default=1, help="check every Nth frame's face (default: all)")
    parser.add_argument("--profile", metavar="TAKE:THETA", help="instead: cProfile the --intact solve of one take "
                        "(e.g. JawMoCap:2) and print where its time goes, with the deformations it evaluated")
    parser.add_argument("--idle", type=float, default=0.0, metavar="SECONDS",
                        help="sleep this long after each frame's solve, as a live worker idles between frames")
    parser.add_argument("--searches", action="store_true", help="instead: the limiter's three ways of searching, "
                        "compared in one process (see the module's docstring)")
    parser.add_argument("--rates", default="1,2", help="Θ values (default 1,2)")
    parser.add_argument("--takes", default="", help="only these takes (comma-separated names, e.g. JawMoCap)")
    parser.add_argument("--rounds", type=int, default=2, help="alternations of --searches (default 2)")
    args = parser.parse_args(argv)
    if args.profile:
        return profile(*args.profile.split(":"))
    if args.searches:
        return searches(args)

    import numpy as np

    from shared_takes import calibrated_takes

    from streamer import faces
    from streamer.core.intact import IntactSolver
    from streamer.core.solve import ContractionSolver
    from streamer.core.solved import fit_figures, solve_take
    from streamer.core.take import unit_scale

    print("| take | Θ | side | frames checked | torn | held by the pictures | fit rms mm | solve p50 / p99 ms "
          "| step p99 / max | limited | largest change (share of range) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, take, calibration, rig in calibrated_takes(*([args.takes.split(",")] if args.takes else [])):
        checker, guard, limiter = faces.skin_checker(rig), faces.lid_guard(rig), faces.intact_limiter(rig)
        scale = unit_scale(calibration.units, "mm")
        span = rig.ranges[:, 1] - rig.ranges[:, 0]
        for rate in (float(r) for r in args.rates.split(",")):
            solved = {}
            for side, resolve_rounds in SIDES.items():
                base = ContractionSolver(rig, calibration.markers, calibration.neutral)
                intact = IntactSolver(base, limiter, resolve_rounds=resolve_rounds or 0)
                timed = Timed(base if side == "solver alone" else intact, args.idle)
                result = solve_take(take, calibration, timed, rate)
                solved[side] = result.contractions
                torn = held = 0
                for q in result.contractions[::args.every]:
                    before = guard.apply(faces.deform(rig, q))
                    torn += checker.check(before).torn
                    held += bool(np.abs(checker.hold_intact(before) - before).max() > 0)
                fit = fit_figures(result, base).fit_rms * scale
                ms = f"{1e3 * np.median(timed.seconds):.2f} / {1e3 * np.percentile(timed.seconds, 99):.2f}"
                # How far the contractions move from one frame to the next (the largest channel's, as a share of
                # its range): a limiter that made them jump would show here.
                step = (np.abs(np.diff(result.contractions, axis=0)) / span).max(axis=1)
                ms += f" | {np.percentile(step, 99):.3f} / {step.max():.3f}"
                extra = "| |"
                if side != "solver alone":
                    cut = np.abs(solved["solver alone"] - result.contractions) / span
                    extra = f"| {intact.limited} | {cut.max():.2f} |"
                checked = len(result.contractions[::args.every])
                print(f"| {name} | {rate:g} | {side} | {checked} | {torn} | {held} | {fit:.3f} "
                      f"| {ms} {extra}", flush=True)
    return 0


def searches(args) -> int:
    import numpy as np

    from shared_takes import calibrated_takes

    from streamer import faces
    from streamer.core.intact import IntactLimiter, IntactSolver
    from streamer.core.solve import ContractionSolver
    from streamer.core.solved import solve_take

    ways = ("whole faces, checked whole", "along the segment, checked whole", "along, checked near the faults first")
    print(f"# bench_intact --searches: idle {args.idle:g} s after each frame, {args.rounds} rounds, load before "
          f"{__import__('os').getloadavg()[0]:.2f}")
    print("| take | Θ | search | round | p50 / p99 ms a frame | frames cut | faces checked a cut frame | "
          "frames differing from the first way (largest difference, share of a range) |")
    print("|---|---|---|---|---|---|---|---|")
    for name, take, calibration, rig in calibrated_takes():
        shared = faces.intact_limiter(rig)
        shared.limit(shared.rest)      # what the first check builds, built before the first timed frame
        for rate in (float(r) for r in args.rates.split(",")):
            first = None
            for round_ in range(1, args.rounds + 1):
                for way in ways:
                    limiter = IntactLimiter(shared.checker, shared.deform, shared.rest, shared.influence,
                                            along=None if way == ways[0] else shared.along,
                                            near_first=way == ways[2], restorable=shared.restorable,
                                            ranges=shared.ranges)
                    solver = IntactSolver(ContractionSolver(rig, calibration.markers, calibration.neutral), limiter)
                    timed = Timed(solver, args.idle)
                    before = limiter.deformations
                    q = solve_take(take, calibration, timed, rate).contractions
                    if first is None:
                        first = q
                    faces_a_cut = (limiter.deformations - before - take.n_frames) / max(limiter.limited, 1) + 1
                    differing = (np.abs(q - first) / (rig.ranges[:, 1] - rig.ranges[:, 0])).max(axis=1)
                    print(f"| {name} | {rate:g} | {way} | {round_} | {1e3 * np.median(timed.seconds):.2f} / "
                          f"{1e3 * np.percentile(timed.seconds, 99):.2f} | {limiter.limited} | {faces_a_cut:.1f} | "
                          f"{int((differing > 0).sum())} ({differing.max():.3g}) |", flush=True)
    return 0


def profile(take_name: str, rate: str) -> int:
    import cProfile
    import pstats

    from shared_takes import calibrated_takes

    from streamer import faces
    from streamer.core.intact import IntactSolver
    from streamer.core.solve import ContractionSolver
    from streamer.core.solved import solve_take

    _, take, calibration, rig = next(calibrated_takes((take_name,)))
    limiter = faces.intact_limiter(rig)
    solver = IntactSolver(ContractionSolver(rig, calibration.markers, calibration.neutral), limiter)
    before = limiter.deformations
    profiler = cProfile.Profile()
    started = time.perf_counter()
    profiler.runcall(solve_take, take, calibration, solver, float(rate))
    print(f"{take_name} at Θ {rate}: {take.n_frames} frames, {solver.limited} cut, "
          f"{limiter.deformations - before} deformations checked, {time.perf_counter() - started:.2f} s "
          "(under cProfile)")
    pstats.Stats(profiler).sort_stats("tottime").print_stats(12)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
