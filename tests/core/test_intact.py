"""streamer/core/intact.py: contractions that would tear the face are scaled back, only where they tear, to
nearly as far as the face stays intact; intact ones pass through untouched."""

from __future__ import annotations

import numpy as np
import pytest

from streamer.core.intact import LIMIT_BISECTIONS, IntactLimiter, IntactSolver
from streamer.core.meshcheck import MeshChecker


def two_sheets():
    """Two 3 x 3 grids (two triangles a square, facing +z), the second 10 units along x: channel 0 drags the
    first grid's centre vertex along +x (past its neighbours it folds the grid), channel 1 lifts the second's
    centre along z (harmless)."""
    xy = np.array([(x, y) for y in range(3) for x in range(3)], dtype=np.float64)
    grid = np.column_stack([xy, np.zeros(9)])
    vertices = np.concatenate([grid, grid + [10.0, 0.0, 0.0]])
    tris = []
    for base in (0, 9):
        for y in range(2):
            for x in range(2):
                a = base + 3 * y + x
                tris += [(a, a + 1, a + 4), (a, a + 4, a + 3)]
    directions = np.zeros((2, 18, 3))
    directions[0, 4, 0] = 1.0
    directions[1, 13, 2] = 1.0

    def deform(q):
        return vertices + np.einsum("c,cvd->vd", q, directions)

    checker = MeshChecker(vertices, np.array(tris), np.ones(18, bool))
    influence = np.linalg.norm(directions, axis=2)
    return IntactLimiter(checker, deform, np.zeros(2), influence), deform, checker


def largest_intact_drag(limiter):
    """The largest drag of channel 0 (channel 1 at rest) that no element is faulty at, by a fine scan."""
    scan = np.linspace(0.0, 2.0, 2001)
    intact = [not limiter.faulty_vertices(np.array([x, 0.0])).any() for x in scan]
    return scan[np.argmin(intact) - 1]


def test_intact_contractions_pass_through_with_one_deformation():
    limiter, _, _ = two_sheets()
    q = np.array([0.3, 0.5])
    before = limiter.deformations
    np.testing.assert_array_equal(limiter.limit(q), q)
    assert limiter.deformations == before + 1 and limiter.limited == 0


def test_only_the_channel_that_tears_is_scaled_back_and_nearly_as_far_as_it_can_go():
    limiter, deform, checker = two_sheets()
    q = np.array([2.0, 0.5])                      # the drag folds the first grid; the lift is harmless
    assert checker.check(deform(q)).torn
    out = limiter.limit(q)
    assert out[1] == 0.5                          # the second grid's channel moves nothing that tears: untouched
    assert 0.0 < out[0] < 2.0
    assert not limiter.faulty_vertices(out).any()
    assert not checker.check(deform(out)).torn
    # Within the search's resolution of the largest intact drag: the bracket below 1/2 of the way, halved
    # LIMIT_BISECTIONS times.
    best = largest_intact_drag(limiter)
    assert best - 2.0 * 0.5 / 2 ** LIMIT_BISECTIONS - 1e-3 <= out[0] <= best + 1e-3
    assert limiter.limited == 1
    # The pictures' hold has nothing left to do on the limited face.
    np.testing.assert_array_equal(checker.hold_intact(deform(out)), deform(out))


def test_a_drag_far_past_the_fold_goes_back_to_rest_and_leaves_the_rest_alone():
    limiter, deform, checker = two_sheets()
    # Twenty units: every fraction the search tests (down to half the way, then halves of the lower half down to
    # 2^-(LIMIT_BISECTIONS + 1), 1.25 units) folds the sheet, so the channel goes to rest, which is intact.
    out = limiter.limit(np.array([20.0, 0.5]))
    assert 20.0 * 2.0 ** -(LIMIT_BISECTIONS + 1) > largest_intact_drag(limiter)
    assert not checker.check(deform(out)).torn
    assert out[0] == 0.0 and out[1] == 0.5


@pytest.fixture(scope="module")
def rig_limiter():
    from streamer.faces import intact_limiter, lid_guard, skin_checker, deform
    from streamer.rigs import load_rig

    rig = load_rig("streamer-face")
    return rig, intact_limiter(rig), (lambda q: lid_guard(rig).apply(deform(rig, q))), skin_checker(rig)


@pytest.mark.parametrize("near_first", [True, False], ids=["checked near the faults first", "checked whole"])
def test_on_the_rig_combinations_that_tear_come_back_intact_and_between_rest_and_the_solve(rig_limiter, near_first):
    rig, shared, drawn, checker = rig_limiter
    limiter = IntactLimiter(shared.checker, shared.deform, shared.rest, shared.influence, along=shared.along,
                            near_first=near_first)
    lo, hi = rig.ranges[:, 0], rig.ranges[:, 1]
    rest = np.clip(0.0, lo, hi)
    rng = np.random.default_rng(1)
    torn_inputs = 0
    for _ in range(4):
        q = rest + np.sqrt(rng.random(len(lo))) * (hi - rest)      # many channels high at once: tears
        torn_inputs += checker.check(drawn(q)).torn
        out = limiter.limit(q)
        assert not checker.check(drawn(out)).torn
        np.testing.assert_array_equal(checker.hold_intact(drawn(out)), drawn(out))
        # Each channel kept on its way from rest to the solve, never pushed past it or the other way.
        assert np.all((out - rest) * (q - rest) >= 0) and np.all(np.abs(out - rest) <= np.abs(q - rest))
    assert torn_inputs == 4
    assert (limiter.checked_near > 0) == near_first


@pytest.mark.parametrize("resolve_rounds", [0, 1])
def test_the_solver_keeps_its_own_warm_start_and_every_frame_comes_back_intact(rig_limiter, animface,
                                                                               resolve_rounds):
    """The Jaw take's widest openings at Θ 2 (frames 300 to 420), solved with and without the limiter: the
    limited frames are intact, the others are the plain solve's exactly (the warm start is the solver's own)."""
    from streamer.core.calibration import calibrate
    from streamer.core.solve import ContractionSolver
    from streamer.core.solved import solve_take
    from streamer.formats.takes import read_take

    rig, limiter, drawn, checker = rig_limiter
    take = read_take(animface / "JawMoCap.c3d")
    cal = calibrate(take, stable="ForeHead_M,ForeHead_L,ForeHead_R,NoseTop", neutral=(0, 30))
    excerpt = take.slice(300, 420)
    plain = solve_take(excerpt, cal, ContractionSolver(rig, cal.markers, cal.neutral), 2.0).contractions
    intact = IntactSolver(ContractionSolver(rig, cal.markers, cal.neutral), limiter, resolve_rounds=resolve_rounds)
    limited = solve_take(excerpt, cal, intact, 2.0).contractions
    torn = np.array([checker.check(drawn(q)).torn for q in plain])
    assert torn.any()                                  # the test means something: some frames tear
    assert not any(checker.check(drawn(q)).torn for q in limited)
    intact_by_hold = np.array([not limiter.faulty_vertices(q).any() for q in plain])
    np.testing.assert_array_equal(limited[intact_by_hold], plain[intact_by_hold])
    assert intact.limited == int((~intact_by_hold).sum())
    if resolve_rounds == 0:
        # The cut alone only ever takes a channel part of its way back toward rest.
        rest = limiter.rest
        assert np.all((limited - rest) * (plain - rest) >= 0)
        assert np.all(np.abs(limited - rest) <= np.abs(plain - rest))


def test_the_faces_along_a_rounds_segment_decide_every_cut_as_the_faces_deformed_in_full(rig_limiter, animface):
    """The limiter's search deforms its faces along the round's segment (two sums, then one combination a face);
    on the Jaw take's widest openings at Θ 2 every frame's contractions are the same bits as with every face
    deformed in full."""
    from streamer.core.calibration import calibrate
    from streamer.core.solve import ContractionSolver
    from streamer.core.solved import solve_take
    from streamer.formats.takes import read_take

    rig, limiter, _, _ = rig_limiter
    assert limiter.along is not None
    in_full = IntactLimiter(limiter.checker, limiter.deform, limiter.rest, limiter.influence,
                            restorable=limiter.restorable, ranges=limiter.ranges)
    take = read_take(animface / "JawMoCap.c3d")
    cal = calibrate(take, stable="ForeHead_M,ForeHead_L,ForeHead_R,NoseTop", neutral=(0, 30))
    excerpt = take.slice(300, 420)
    along_before = limiter.deformed_along
    results = [solve_take(excerpt, cal, IntactSolver(ContractionSolver(rig, cal.markers, cal.neutral), lim),
                          2.0).contractions for lim in (limiter, in_full)]
    assert limiter.deformed_along - along_before > 100 and in_full.deformed_along == 0
    assert in_full.limited > 10
    np.testing.assert_array_equal(results[0], results[1])


def test_the_solver_wrapper_copies_and_pickles_without_recursing_into_itself():
    import copy
    import pickle

    limiter, _, _ = two_sheets()
    limiter.deform = None                  # the toy's deformation is a closure, which does not pickle
    solver = IntactSolver(ContractionsEcho(), limiter)
    for twin in (copy.copy(solver), pickle.loads(pickle.dumps(solver))):
        assert twin.channels == ("a", "b") and twin.limited == 0


class ContractionsEcho:
    """A stand-in solver with what the wrapper delegates (module level, so it pickles)."""

    channels = ("a", "b")


def hinge_and_drag():
    """The first of :func:`two_sheets`' grids with two channels: 0 drags its centre along +x (past its neighbours
    it folds the grid; range 0 to 2), 1 lifts the whole grid along z (a rigid move, which never tears; range 0 to
    10), so channel 1 reaches every vertex farther than channel 0 does without ever tearing anything, as the jaw's
    turn of the whole lower face does."""
    xy = np.array([(x, y) for y in range(3) for x in range(3)], dtype=np.float64)
    vertices = np.column_stack([xy, np.zeros(9)])
    tris = [(a, a + 1, a + 4) for a in (0, 1, 3, 4)] + [(a, a + 4, a + 3) for a in (0, 1, 3, 4)]
    directions = np.zeros((2, 9, 3))
    directions[0, 4, 0] = 1.0
    directions[1, :, 2] = 1.0
    ranges = np.array([[0.0, 2.0], [0.0, 10.0]])
    influence = np.linalg.norm(directions, axis=2) * ranges[:, 1:]

    def deform(q):
        return vertices + np.einsum("c,cvd->vd", q, directions)

    return MeshChecker(vertices, np.array(tris), np.ones(9, bool)), deform, influence, ranges


@pytest.mark.parametrize("restorable", [(), (1,)], ids=["as cut", "the hinge given back"])
def test_a_channel_that_reaches_everything_is_given_back_what_it_did_not_tear(restorable):
    """The shares go by reach, so the rounds take the far-reaching channel (the hinge) to rest for the drag's fold;
    given back, it returns all of its way, since the face is intact with it (on JawMoCap at Θ 2 the jaw fell
    from 0.52 to rest in one frame four times)."""
    checker, deform, influence, ranges = hinge_and_drag()
    limiter = IntactLimiter(checker, deform, np.zeros(2), influence, restorable=restorable, ranges=ranges)
    solved = np.array([2.0, 8.0])
    assert checker.check(deform(solved)).torn
    out = limiter.limit(solved)
    assert not checker.check(deform(out)).torn and 0.0 < out[0] < 2.0
    if restorable:
        assert out[1] == 8.0 and limiter.given_back == 1
    else:
        assert out[1] < 0.25 * 8.0 and limiter.given_back == 0


def test_restorable_channels_need_the_ranges():
    checker, deform, influence, _ = hinge_and_drag()
    with pytest.raises(ValueError, match="ranges"):
        IntactLimiter(checker, deform, np.zeros(2), influence, restorable=(1,))
