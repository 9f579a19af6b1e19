"""Exaggerate a whole take and solve a rig's muscle contractions for it: what ``streamer solve``, ``streamer
render`` and the tools share.

A live-capable method runs the pipeline frame by frame with the solver inside it (each frame solved against the
neutral it was exaggerated with). An offline-only method (:attr:`Method.causal` False) exaggerates the whole take
at once; its output is then brought into the head frame and solved frame by frame, against the same neutral.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from streamer.core.calibration import Calibration
from streamer.core.pipeline import exaggerate_take, recaptured_neutral, working_take
from streamer.core.stabilise import capture_to_head, pose_parts, stabilise_frames
from streamer.core.take import Take


@dataclass(frozen=True, eq=False)
class SolvedTake:
    """A take exaggerated at one rate and solved on one rig.

    Attributes:
        rate: Θ.
        output: the exaggerated take, as :func:`~streamer.core.pipeline.exaggerate_take` returns it.
        neutral: (K, 3) the head-frame neutral pose used (re-captured, or the calibration's).
        original_head: (T, K, 3) the input markers in the head frame (calibration order and units).
        exaggerated_head: (T, K, 3) the exaggerated markers in the head frame, what was solved.
        contractions: (T, C) per frame, the solver's channel order.
    """

    rate: float
    output: Take
    neutral: np.ndarray
    original_head: np.ndarray
    exaggerated_head: np.ndarray
    contractions: np.ndarray


def solve_take(take: Take, calibration: Calibration, solver, rate: float,
               neutral: tuple[int, int] | None = None) -> SolvedTake:
    """Exaggerate ``take`` at ``rate`` and solve ``solver``'s contractions for every frame (``neutral``: frames of
    the take to re-capture the neutral pose from, else the calibration's)."""
    work = working_take(take, calibration)
    reference = recaptured_neutral(work, calibration, neutral)
    reference = calibration.neutral if reference is None else reference
    results: list = []
    output = exaggerate_take(take, calibration, rate, solver=solver, results=results, neutral=neutral)
    if results:
        poses = np.array([r.head_pose for r in results])
        original_head = capture_to_head(np.array([r.original for r in results]), *pose_parts(poses))
        exaggerated_head = np.array([r.exaggerated_head for r in results])
        contractions = np.array([r.contractions for r in results])
    else:
        stabiliser = calibration.stabiliser(reference)
        original_head, _ = stabilise_frames(work.frames, stabiliser)
        exaggerated_head, _ = stabilise_frames(working_take(output, calibration).frames, stabiliser)
        solver.set_neutral(reference)
        contractions = solver.solve_take(exaggerated_head)
    return SolvedTake(rate=float(rate), output=output, neutral=reference, original_head=original_head,
                      exaggerated_head=exaggerated_head, contractions=contractions)


@dataclass(frozen=True)
class FitFigures:
    """How well the solved contractions reproduce the exaggerated markers (in the calibration's units, over the
    observed markers the solver uses): ``fit_rms`` the RMS distance between the markers the contractions produce
    and the exaggerated ones, ``displacement_rms`` that between the exaggerated markers and the neutral pose,
    ``at_upper_bound`` (C,) the fraction of frames each channel sits at the top of its range."""

    fit_rms: float
    displacement_rms: float
    at_upper_bound: np.ndarray


def fit_figures(solved: SolvedTake, solver) -> FitFigures:
    head, contractions = solved.exaggerated_head, solved.contractions
    model = np.array([solver.forward(q) for q in contractions])
    seen = np.isfinite(head[..., 0]) & solver.used[None, :]
    if seen.any():
        fit = float(np.sqrt(np.mean(np.sum((model - head) ** 2, axis=-1)[seen])))
        disp = float(np.sqrt(np.mean(np.sum((head - solved.neutral) ** 2, axis=-1)[seen])))
    else:
        fit = disp = float("nan")
    lo, hi = solver.ranges[:, 0], solver.ranges[:, 1]
    at_bound = np.isclose(contractions, hi[None, :], rtol=0, atol=1e-9 * (hi - lo)).mean(axis=0)
    return FitFigures(fit_rms=fit, displacement_rms=disp, at_upper_bound=at_bound)
