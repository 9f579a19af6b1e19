"""The per-frame contraction solve, against scipy's bounded least squares and against contractions it must find."""

import numpy as np
import pytest
from scipy.optimize import lsq_linear
from scipy.spatial.transform import Rotation

from streamer import rigs
from streamer.core.muscles import JawRotation, Rig
from streamer.core.solve import ContractionSolver, box_qp
from streamer.errors import MarkerMismatchError, UsageError


@pytest.fixture(scope="module")
def face():
    return rigs.load_rig()


def _performer(points):
    """A performer 1.08 times the rig's size, turned and placed elsewhere, in cm."""
    rot = Rotation.from_rotvec([0.1, 0.3, -0.05]).as_matrix()
    return (1.08 * points @ rot.T + [120.0, 750.0, 40.0]) / 10.0


def _random_contractions(face, rng, active=0.5):
    lo, hi = face.ranges.T
    q = lo + rng.uniform(0, 1, size=len(lo)) * (hi - lo)
    return np.where(rng.uniform(size=len(lo)) < active, q, lo)


def test_box_qp_matches_scipy_bounded_least_squares():
    rng = np.random.default_rng(0)
    for trial in range(30):
        a = rng.normal(size=(40, 12))
        b = rng.normal(size=40) * 3
        lo, hi = -rng.uniform(0, 1, 12), rng.uniform(0, 1, 12)
        h, g = a.T @ a, -a.T @ b
        x, working, steps = box_qp(h, g, lo, hi, np.zeros(12))
        ref = lsq_linear(a, b, bounds=(lo, hi), method="bvls", tol=1e-14).x
        assert x == pytest.approx(ref, abs=1e-9), trial
        assert ((x >= lo) & (x <= hi)).all()
        # Started from its own answer and working set, it stops at once.
        again, _, steps_again = box_qp(h, g, lo, hi, x, working)
        assert again == pytest.approx(x, abs=1e-12) and steps_again == 1


def test_recovers_contractions_of_a_differently_sized_performer(face):
    markers = face.marker_set("animface")
    rest = _performer(markers.positions(face.vertices))
    # A tight jaw tolerance: the Gauss-Newton stop leaves an error of the order of the last jaw step times its
    # curvature (about 1.5 um at the default), and this checks the model is exact to 1 um.
    solver = ContractionSolver(face, markers.names, rest, jaw_tolerance=2e-4)
    assert solver.registration.scale == pytest.approx(10.0 / 1.08)
    rng = np.random.default_rng(1)
    span = face.ranges[:, 1] - face.ranges[:, 0]
    for _ in range(20):
        q = _random_contractions(face, rng)
        frame = _performer(markers.positions(face.deform(q)))
        est = solver.solve(frame)
        assert (np.abs(est - q) / span).max() < 5e-4       # the ridge's bias and the jaw's tolerance
        assert solver.forward(est) == pytest.approx(frame, abs=1e-4)    # back in the performer's cm (1 um)


def test_missing_markers_are_left_out(face):
    markers = face.marker_set("animface")
    rest = markers.positions(face.vertices)
    solver = ContractionSolver(face, markers.names, rest)
    rng = np.random.default_rng(2)
    span = face.ranges[:, 1] - face.ranges[:, 0]
    q = _random_contractions(face, rng, active=0.4)
    frame = markers.positions(face.deform(q))
    # Markers each of which has neighbours that see the same muscles.
    gone = ["ForeHead_M", "NoseTop", "Lcheek_Outside", "Chin_R2", "Mouth_Down", "Reye_Outside", "Chin", "NoseHead"]
    frame[[markers.names.index(n) for n in gone]] = np.nan
    est = solver.solve(frame, start=np.zeros(len(q)))
    assert (np.abs(est - q) / span).max() < 1e-3


def test_contractions_stay_in_their_declared_ranges(face):
    markers = face.marker_set("animface")
    rest = markers.positions(face.vertices)
    solver = ContractionSolver(face, markers.names, rest)
    q = face.contraction_vector(face.expressions["surprise"])
    target = rest + 4.0 * (markers.positions(face.deform(q)) - rest)    # far beyond what the ranges allow
    est = solver.solve(target)
    lo, hi = face.ranges.T
    assert ((est >= lo) & (est <= hi)).all()
    assert np.isclose(est, hi).sum() >= 3          # several channels pushed to the top of their range
    inverted = rest - (markers.positions(face.deform(q)) - rest)       # the opposite: channels pinned at low
    assert np.isclose(solver.solve(inverted), lo).sum() >= 5


def _jaw_stop_at_rest(face):
    """The rig with its jaw's range starting at 0 (shut at the neutral)."""
    jaw = JawRotation(face.jaw.name, face.jaw.pivot, face.jaw.axis, low=0.0, high=face.jaw.high)
    return Rig(face.name, face.vertices, face.triangles, face.muscles, jaw=jaw, jaw_weights=face.jaw_weights,
               deformable=face.deformable, landmarks=face.landmarks, marker_sets=face.marker_sets)


def test_with_the_jaw_shut_the_solve_is_scipys_bounded_linear_least_squares(face):
    # The project's jaw closes a little past the neutral (its range starts below 0); here its stop is put at the
    # neutral, where the rotation is still and the whole problem is linear.
    face = _jaw_stop_at_rest(face)
    markers = face.marker_set("animface")
    rest = markers.positions(face.vertices)
    solver = ContractionSolver(face, markers.names, rest, ridge=0.0)
    rng = np.random.default_rng(3)
    q = _random_contractions(face, rng)
    q[-1] = 0.0
    lo, hi = face.ranges.T
    # The rig's basis at rest (all channels 0), channel by channel, by finite differences on the mesh (the jaw
    # linearised there).
    h = 1e-6
    unit = np.eye(len(q))
    basis = np.stack([(markers.positions(face.deform(h * (hi[i] - lo[i]) * unit[i])) - rest) / (h * (hi[i] - lo[i]))
                      for i in range(len(q))], axis=-1)
    # Noisy targets that ask the jaw to close past its stop: it stays at 0, where the problem is linear.
    frame = markers.positions(face.deform(q)) + rng.normal(scale=0.5, size=rest.shape) - 0.05 * basis[:, :, -1]
    est = solver.solve(frame)
    ref = lsq_linear(basis.reshape(-1, len(q)), (frame - rest).ravel(), bounds=(lo, hi), method="bvls",
                     tol=1e-14).x
    assert est[-1] == 0.0 and ref[-1] == 0.0
    assert est == pytest.approx(ref, abs=1e-5 * (hi - lo).max())


def test_warm_start_gives_the_same_answer_and_markers_outside_the_rig_are_ignored(face):
    markers = face.marker_set("animface")
    rest = markers.positions(face.vertices)
    names = list(markers.names) + ["Extra_1", "Extra_2"]
    neutral = np.vstack([rest, [[0.0, 0.0, 500.0], [1.0, 2.0, 3.0]]])
    solver = ContractionSolver(face, names, neutral)
    assert solver.used.sum() == 41 and not solver.used[-2:].any()
    q = face.contraction_vector(face.expressions["happiness"])
    frame = np.vstack([markers.positions(face.deform(q)), [[9e9, 9e9, 9e9], [np.nan] * 3]])
    first = solver.solve(frame)
    second = solver.solve(frame)
    lo, hi = face.ranges.T
    # Gauss-Newton stops once the jaw barely moves (happiness closes the jaw a little: it is not at a stop).
    assert (np.abs(second - first) <= 1e-5 * (hi - lo)).all()
    solver.reset()
    assert solver.solve(frame) == pytest.approx(first, abs=1e-7)
    assert np.isnan(solver.forward(first)[-2:]).all()


def test_solver_refuses_what_it_cannot_use(face):
    markers = face.marker_set("animface")
    rest = markers.positions(face.vertices)
    with pytest.raises(MarkerMismatchError):
        ContractionSolver(face, ["a", "b", "c", "d", "e", "f"], np.zeros((6, 3)))
    solver = ContractionSolver(face, markers.names, rest)
    with pytest.raises(UsageError):
        solver.solve(rest[:10])
    with pytest.raises(UsageError):
        ContractionSolver(face, markers.names, rest[:10])


def test_set_neutral_re_registers(face):
    markers = face.marker_set("animface")
    rest = markers.positions(face.vertices)
    solver = ContractionSolver(face, markers.names, rest)
    q = face.contraction_vector(face.expressions["anger"])
    frame = markers.positions(face.deform(q))
    shifted = rest + [0.0, 0.0, 3.0]            # the performer leaned 3 mm forward (in the head frame)
    solver.set_neutral(shifted)
    span = face.ranges[:, 1] - face.ranges[:, 0]
    error = (solver.solve(frame + [0.0, 0.0, 3.0], start=np.zeros(len(q))) - q) / span
    assert np.abs(error).max() < 1e-4            # (of each channel's range: mm-ranged channels span 10-20)
    with pytest.raises(UsageError):
        solver.set_neutral(np.full_like(rest, np.nan))


def test_linearised_mode_is_the_bounded_linear_problem_scipy_solves(face):
    markers = face.marker_set("animface")
    rest = markers.positions(face.vertices)
    solver = ContractionSolver(face, markers.names, rest, linearised=True, ridge=0.0)
    rng = np.random.default_rng(5)
    for trial in range(5):
        q = _random_contractions(face, rng)
        frame = markers.positions(face.deform(q)) + rng.normal(scale=0.3, size=rest.shape)
        # Markers missing (the precomputed normal matrix minus theirs), each with neighbours that see its muscles.
        gone = ["ForeHead_M", "NoseTop", "Lcheek_Outside", "Chin_R2", "Mouth_Down"][:trial]
        frame[[markers.names.index(n) for n in gone]] = np.nan
        est = solver.solve(frame)
        a, b, lo, hi = solver.linear_problem(frame)
        assert a.shape == (3 * (41 - trial), len(q))
        ref = lsq_linear(a, b, bounds=(lo, hi), method="bvls", tol=1e-14).x
        assert est == pytest.approx(ref, abs=1e-7 * (hi - lo).max()), trial


def test_working_frame_is_the_frame_the_linear_problem_is_in(face):
    """``working_frame`` turns the linear problem's rows back into the rig's frame: there they are the rig's own
    linearised displacement basis at the marker points."""
    markers = face.marker_set("animface")
    rest = markers.positions(face.vertices)
    solver = ContractionSolver(face, markers.names, rest)
    frame = solver.working_frame
    np.testing.assert_allclose(frame @ frame.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(frame[0], face.jaw.axis, atol=1e-12)           # first axis along the hinge
    a = solver.linear_problem(rest)[0].reshape(len(rest), 3, -1)               # (K, 3, C) per unit contraction
    in_rig = np.einsum("ji,kjc->kic", frame, a)
    step = 1e-3
    for c in (face.channels.index("Left_Zygomatic_Major"), face.channels.index("Upper_Lip_Protrude")):
        q = np.zeros(len(face.channels))
        q[c] = step
        moved = (markers.positions(face.deform(q)) - rest) / step
        np.testing.assert_allclose(in_rig[:, :, c], moved, atol=1e-6)


def test_forward_of_many_frames_is_the_rigs_own_deformation_of_each(face):
    # The rig adaptation's batched forward against the rig's deformation of the whole mesh, frame by frame: with
    # the jaw shut and open, inside the ranges and far outside them (where the collapse guard acts).
    markers = face.marker_set("animface")
    solver = ContractionSolver(face, markers.names, markers.positions(face.vertices))
    rng = np.random.default_rng(8)
    lo, hi = face.ranges.T
    q = np.array([_random_contractions(face, rng) for _ in range(40)])
    q[::5, -1] = 0.0                                          # the jaw shut
    far = 30.0 * np.maximum(np.abs(lo[:-1]), np.abs(hi[:-1]))
    q[1::7, :-1], q[3::7, :-1] = far, -far                    # far outside, both ways: some scale collapses
    field = solver._field
    collapse_low = np.min(1.0 + q[:, : len(face.muscles), None] * field.collapse[None], axis=(1, 2))
    assert (collapse_low < 2.0 * field.guard_floor).any() and (collapse_low >= 2.0 * field.guard_floor).any()
    many = solver.forward_rig_many(q, chunk=16)
    for t, qq in enumerate(q):
        np.testing.assert_allclose(many[t], markers.positions(face.deform(qq)), rtol=0, atol=1e-9)
        if collapse_low[t] < 2.0 * field.guard_floor:         # (those frames go through forward_rig itself)
            np.testing.assert_array_equal(many[t], solver.forward_rig(qq))
        else:
            np.testing.assert_allclose(many[t], solver.forward_rig(qq), rtol=0, atol=1e-12)


def test_frames_alternating_between_two_sets_of_seen_markers_solve_as_a_fresh_solver_does(face):
    # The normal matrix's constant share is kept for the last set of seen markers and looked up by its bytes: a
    # stream whose missing markers come and go must get, on every frame, what a solver that never saw the other
    # set gets.
    markers = face.marker_set("animface")
    rest = markers.positions(face.vertices)
    rng = np.random.default_rng(5)
    frames = [markers.positions(face.deform(_random_contractions(face, rng, active=0.4))) for _ in range(6)]
    # Markers no jaw-moved vertex carries (their share is the constant one) that the muscles move.
    gone = [markers.names.index(n) for n in ("Leyebrow_Inside", "NoseHead_L", "Leye_Down")]
    for i in (1, 3, 4):
        frames[i][gone] = np.nan
    alternating = ContractionSolver(face, markers.names, rest)
    for frame in frames:
        fresh = ContractionSolver(face, markers.names, rest)
        start = np.zeros(len(face.channels))
        np.testing.assert_array_equal(alternating.solve(frame, start=start), fresh.solve(frame, start=start))


def test_the_compiled_rounds_solve_as_the_numpy_rounds_do(face):
    # The compiled Gauss-Newton takes the markers no jaw-moved vertex carries as a fixed share of the subproblem
    # and evaluates only the jaw-carried ones each round; the numpy rounds evaluate the whole model every round.
    # Frames with the jaw open and shut, muscles on, and markers of both kinds missing.
    markers = face.marker_set("animface")
    rest = markers.positions(face.vertices)
    rng = np.random.default_rng(11)
    jaw = face.channels.index("jaw")
    compiled = ContractionSolver(face, markers.names, rest)
    numpy_rounds = ContractionSolver(face, markers.names, rest)
    assert compiled._model is not None and compiled._model.static_markers.sum() < len(markers.names)
    jaw_carried = np.flatnonzero(~compiled._model.static_markers)
    static = np.flatnonzero(compiled._model.static_markers)
    lo, hi = face.ranges.T
    for i in range(12):
        q = _random_contractions(face, rng, active=0.4)
        q[jaw] = lo[jaw] + (hi[jaw] - lo[jaw]) * (i % 4) / 3
        frame = markers.positions(face.deform(q))
        if i % 3 == 1:
            frame[rng.choice(jaw_carried, 2, replace=False)] = np.nan
            frame[rng.choice(static, 2, replace=False)] = np.nan
        ours = compiled.solve(frame)
        reference = numpy_rounds._solve_numpy(frame)
        assert compiled.last_rounds == numpy_rounds.last_rounds
        np.testing.assert_allclose((ours - reference) / (hi - lo), 0.0, atol=1e-9)
