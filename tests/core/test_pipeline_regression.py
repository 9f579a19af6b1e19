"""The compiled per-frame pipeline gives today's results: the real Jaw take through ``Pipeline.push`` with the rig's
solver (statistics running, the daemon's default) against the outputs of the numpy code it replaced (commit
7475aeb), recorded in tests/core/data by that commit itself:

    git worktree add ../perf-baseline 7475aeb
    (cd ../perf-baseline && python -m streamer -q calibrate JawMoCap.c3d --neutral 0:30 \\
        -o tests/core/data/jaw-7475aeb-calibration.npz)
    python tools/process_frames.py --root ../perf-baseline --calibration tests/core/data/jaw-7475aeb-calibration.npz \\
        --take tests/data/animface/JawMoCap.c3d --solve --frames 400 --save tests/core/data/jaw-7475aeb-push.npz

(The calibration is the old code's too, so only the per-frame code differs; the rig is the one 7475aeb had, kept
in tests/core/data/streamer-face-7475aeb: before the mouth's core, the lids' closing along y and the ranges pulled
in to where each channel alone leaves the face intact, docs/design.md.) Equal to float64 round-off: the kernels
sum in another order than numpy's, nothing else.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def recorded():
    return np.load(DATA / "jaw-7475aeb-push.npz")


@pytest.fixture(scope="module")
def replayed(animface, recorded):
    from streamer.core.adaptation import performer_rig
    from streamer.core.frames import MarkerFrame
    from streamer.core.pipeline import Pipeline
    from streamer.core.solve import ContractionSolver
    from streamer.formats.calibration import load_calibration
    from streamer.formats.takes import read_take
    from streamer.rigs import load_rig

    cal = load_calibration(DATA / "jaw-7475aeb-calibration.npz")
    take = read_take(animface / "JawMoCap.c3d")
    rig, _ = performer_rig(load_rig(DATA / "streamer-face-7475aeb"), cal.rig_adaptation)
    solver = ContractionSolver(rig, cal.markers, cal.neutral)
    pipeline = Pipeline(cal, rate=1.5, stats="running", solver=solver)
    frames = take.reorder(cal.markers).frames[: len(recorded["exaggerated"])]
    results = [pipeline.push(MarkerFrame(i, i / take.rate, f)) for i, f in enumerate(frames)]
    residual = np.array([np.nansum((solver.forward(r.contractions) - r.exaggerated_head) ** 2) for r in results])
    return results, residual


def test_markers_weights_and_contractions_equal_the_numpy_code(recorded, replayed):
    results, _ = replayed
    exaggerated = np.array([r.exaggerated for r in results])
    np.testing.assert_array_equal(np.isnan(exaggerated), np.isnan(recorded["exaggerated"]))
    # Positions are ~1000 mm from the capture origin: 1e-9 mm is a few ulps of float64 there.
    np.testing.assert_allclose(exaggerated, recorded["exaggerated"], rtol=0, atol=1e-9)
    np.testing.assert_allclose([r.weights for r in results], recorded["weights"], rtol=0, atol=1e-8)
    np.testing.assert_allclose([r.contractions for r in results], recorded["contractions"], rtol=0, atol=1e-9)


def test_solve_residual_no_worse_than_the_numpy_code(recorded, replayed):
    _, residual = replayed
    assert residual.sum() <= recorded["residual"].sum() * (1 + 1e-12)
    np.testing.assert_allclose(residual, recorded["residual"], rtol=1e-9, atol=1e-9)
