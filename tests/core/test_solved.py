"""Exaggerate-then-solve (streamer/core/solved.py), for a live method and an offline-only one."""

from __future__ import annotations

import numpy as np
import pytest

from streamer.core.calibration import calibrate
from streamer.core.frames import MarkerFrame
from streamer.core.pipeline import Pipeline, exaggerate_take
from streamer.core.solve import ContractionSolver
from streamer.core.solved import fit_figures, solve_take
from streamer.core.stabilise import neutral_pose, stabilise_frames
from streamer.core.synth import SynthConfig, synthesize
from streamer.rigs import load_rig


@pytest.fixture(scope="module")
def rig():
    return load_rig("streamer-face")


@pytest.fixture(scope="module")
def take(rig):
    synth = synthesize(rig, SynthConfig(seconds=3.0, seed=2, gaps_per_marker_minute=0.0))
    return synth.take(rig.units, "test")


def test_a_live_method_is_solved_frame_by_frame_inside_the_pipeline(rig, take):
    cal = calibrate(take, components=4, max_iter=40)
    solved = solve_take(take, cal, ContractionSolver(rig, cal.markers, cal.neutral), 1.5)
    # The same frames pushed one by one through a pipeline of its own, with a solver of its own.
    pipeline = Pipeline(cal, rate=1.5, solver=ContractionSolver(rig, cal.markers, cal.neutral), live=False)
    work = take.reorder(cal.markers)
    pushed = [pipeline.push(MarkerFrame(i, float(t), f)) for i, (t, f) in enumerate(zip(work.times, work.frames))]
    np.testing.assert_array_equal(solved.contractions, [r.contractions for r in pushed])
    np.testing.assert_array_equal(solved.exaggerated_head, [r.exaggerated_head for r in pushed])
    head, _ = stabilise_frames(work.frames, cal.stabiliser())
    np.testing.assert_allclose(solved.original_head, head, atol=1e-9)
    np.testing.assert_array_equal(solved.neutral, cal.neutral)
    assert solved.output.n_frames == take.n_frames and solved.rate == 1.5


def test_an_offline_method_is_exaggerated_whole_then_solved_in_the_head_frame(rig, take):
    cal = calibrate(take, method="cartoon")
    assert not cal.causal
    solver = ContractionSolver(rig, cal.markers, cal.neutral)
    solved = solve_take(take, cal, solver, 1.5, neutral=(0, 20))
    work = take.reorder(cal.markers)
    reference, stabiliser = neutral_pose(work.frames, cal.stable, (0, 20))
    np.testing.assert_allclose(solved.neutral, reference, atol=1e-12)
    out = exaggerate_take(take, cal, 1.5, neutral=(0, 20)).reorder(cal.markers)
    np.testing.assert_array_equal(solved.output.frames, exaggerate_take(take, cal, 1.5, neutral=(0, 20)).frames)
    exaggerated_head, _ = stabilise_frames(out.frames, stabiliser)
    np.testing.assert_allclose(solved.exaggerated_head, exaggerated_head, atol=1e-9)
    assert solved.contractions.shape == (take.n_frames, len(solver.channels))
    figures = fit_figures(solved, solver)
    # The solve reproduces the exaggerated motion far better than standing still at neutral would.
    assert figures.fit_rms < 0.5 * figures.displacement_rms


def test_fit_figures_by_hand(rig, take):
    cal = calibrate(take, method="uniform")
    solver = ContractionSolver(rig, cal.markers, cal.neutral)
    solved = solve_take(take, cal, solver, 1.2)
    figures = fit_figures(solved, solver)
    fit, disp, n = 0.0, 0.0, 0
    for head, q in zip(solved.exaggerated_head, solved.contractions):
        model = solver.forward(q)
        for k in np.flatnonzero(solver.used):
            if np.isfinite(head[k, 0]):
                fit += float(np.sum((model[k] - head[k]) ** 2))
                disp += float(np.sum((head[k] - cal.neutral[k]) ** 2))
                n += 1
    assert figures.fit_rms == pytest.approx(np.sqrt(fit / n), rel=1e-9)
    assert figures.displacement_rms == pytest.approx(np.sqrt(disp / n), rel=1e-9)
    top = solver.ranges[:, 1]
    assert figures.at_upper_bound.tolist() == pytest.approx(
        [float(np.mean(np.abs(solved.contractions[:, c] - top[c]) <= 1e-9 * np.ptp(solver.ranges[c])))
         for c in range(len(top))])
