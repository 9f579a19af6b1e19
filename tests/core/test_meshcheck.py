"""streamer/core/meshcheck.py: each kind of torn geometry is found, and a mesh moved rigidly or at rest is not."""

from __future__ import annotations

import numpy as np

from streamer.core.meshcheck import STRETCH_LIMIT, MeshChecker, _inside
from streamer.rigs import load_rig


def sheet():
    """A 3 x 3 grid of vertices (two triangles a square) in the z = 0 plane, facing +z."""
    xy = np.array([(x, y) for y in range(3) for x in range(3)], dtype=np.float64)
    vertices = np.column_stack([xy, np.zeros(9)])
    tris = []
    for y in range(2):
        for x in range(2):
            a = 3 * y + x
            tris += [(a, a + 1, a + 4), (a, a + 4, a + 3)]
    return vertices, np.array(tris), np.ones(9, bool)


def test_rest_and_a_rigid_motion_are_not_torn():
    v, t, d = sheet()
    check = MeshChecker(v, t, d)
    assert not check.check(v).torn
    turn = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert not check.check(v @ turn.T + 5.0).torn


def test_a_fold_a_tear_and_a_crush_are_found():
    v, t, d = sheet()
    check = MeshChecker(v, t, d)
    folded = v.copy()
    folded[4, 0] = 3.0                  # the centre vertex dragged past its neighbours: triangles turn over
    assert check.check(folded).flipped > 0
    torn = v.copy()
    torn[8] = [2.0 + STRETCH_LIMIT * 1.5, 2.0, 0.0]    # a corner pulled far out: its edges stretched
    faults = check.check(torn)
    assert faults.stretched > 0 and faults.worst_stretch > STRETCH_LIMIT
    crushed = v.copy()
    crushed[1] = [0.05, 0.0, 0.0]       # an edge squeezed to a twentieth
    assert check.check(crushed).stretched > 0


def test_a_lid_pushed_into_its_eyeball_is_found():
    rig = load_rig("streamer-face")
    check = MeshChecker(rig.vertices, rig.triangles, rig.deformable)
    assert not check.check(rig.vertices).torn
    centre, radius, lids = check.balls[0][0], check.balls[0][1], check.balls[0][2]
    pushed = rig.vertices.copy()
    v = lids[0]
    pushed[v] = centre + (pushed[v] - centre) * (radius - 1.0) / np.linalg.norm(pushed[v] - centre)
    faults = check.check(pushed)
    assert faults.lid_inside >= 1 and abs(faults.deepest - 1.0) < 1e-9


def test_hold_leaves_an_intact_mesh_exactly_as_it_was():
    v, t, d = sheet()
    check = MeshChecker(v, t, d)
    moved = v + np.array([0.3, -0.2, 0.5])          # a rigid shift: intact
    moved[4] += [0.2, 0.1, 0.0]
    assert np.array_equal(check.hold_intact(moved), moved)


def test_hold_unfolds_a_fold_and_keeps_the_far_skin():
    """A strip of 2 x 20 squares whose left end is dragged across its neighbours: held, it is intact by the
    checker, the fold is scaled back toward rest, and the far end's displacement is untouched."""
    xy = np.array([(x, y) for y in range(3) for x in range(21)], dtype=np.float64)
    v = np.column_stack([xy, np.zeros(len(xy))])
    tris = []
    for y in range(2):
        for x in range(20):
            a = 21 * y + x
            tris += [(a, a + 1, a + 22), (a, a + 22, a + 21)]
    check = MeshChecker(v, np.array(tris), np.ones(len(v), bool))
    deformed = v.copy()
    deformed[:, 2] += 0.01 * v[:, 0]                # a gentle tilt everywhere, which must survive
    deformed[21, 0] = 3.5                           # the middle row's first vertex dragged past three others
    assert check.check(deformed).torn
    held = check.hold_intact(deformed)
    assert not check.check(held).torn
    assert 0.0 <= held[21, 0] < 1.0                 # pulled back toward its rest x of 0
    far = v[:, 0] >= 15
    assert np.array_equal(held[far], deformed[far])


def test_hold_takes_a_lid_out_of_its_eyeball():
    rig = load_rig("streamer-face")
    check = MeshChecker(rig.vertices, rig.triangles, rig.deformable)
    centre, radius, lids = check.balls[0][0], check.balls[0][1], check.balls[0][2]
    pushed = rig.vertices.copy()
    v = lids[0]
    pushed[v] = centre + (pushed[v] - centre) * (radius - 1.0) / np.linalg.norm(pushed[v] - centre)
    held = check.hold_intact(pushed)
    faults = check.check(held)
    assert not faults.torn
    assert np.linalg.norm(held[v] - centre) >= radius


def test_faulty_vertices_are_the_holds_faulty_elements_vertices():
    """The compiled pass decides as the hold's numpy tests do, on the rig's face torn in every way at once (many
    channels at the top of their ranges) and at rest, with the lid guard and without it (the guard keeps the lid
    points out of the eyeballs, so only without it are any inside)."""
    import math

    from streamer import faces
    from streamer.core.meshcheck import HOLD_FLIP_DEGREES

    rig = load_rig("streamer-face")
    check = faces.skin_checker(rig)
    lo, hi = rig.ranges[:, 0], rig.ranges[:, 1]
    rng = np.random.default_rng(5)
    torn_faces = lids_inside = 0
    for q in [np.clip(0.0, lo, hi)] + [lo + np.sqrt(rng.random(len(lo))) * (hi - lo) for _ in range(3)]:
        deformed = faces.deform(rig, q)
        for v in (faces.lid_guard(rig).apply(deformed), deformed):
            expected = np.zeros(len(v), dtype=bool)
            for elements, test, _ in check._faulty(v, math.cos(math.radians(HOLD_FLIP_DEGREES))):
                expected[elements.ravel()] = True
                lids_inside += test is _inside
            np.testing.assert_array_equal(check.faulty_vertices(v), expected)
            torn_faces += bool(expected.any())
    assert torn_faces == 6 and lids_inside > 0


def test_the_part_near_some_vertices_checks_the_elements_that_touch_them_and_only_those():
    """MeshChecker.near: the triangles, edges and lid points with a vertex among the given ones (the boolean
    selection, in the same order), checked by the same tests: on a torn face, the part near its faulty vertices
    finds exactly them, and the part near vertices far from any fault finds nothing."""
    from streamer import faces

    rig = load_rig("streamer-face")
    check = faces.skin_checker(rig)
    rng = np.random.default_rng(2)
    for share in (0.001, 0.02, 0.3):
        mask = rng.random(len(rig.vertices)) < share
        part = check.near(mask)
        np.testing.assert_array_equal(part.triangles, check.triangles[mask[check.triangles].any(axis=1)])
        np.testing.assert_array_equal(part.edges, check.edges[mask[check.edges].any(axis=1)])
        expected = [(e[mask[e].any(axis=1)], f[mask[e].any(axis=1)]) for _, e, f in check.lid_points if
                    mask[e].any()]
        assert len(part.lid_points) == len(expected)
        for (_, elements, floor), (e, f) in zip(part.lid_points, expected):
            np.testing.assert_array_equal(elements, e)
            np.testing.assert_array_equal(floor, f)
    lo, hi = rig.ranges[:, 0], rig.ranges[:, 1]
    v = faces.deform(rig, lo + np.sqrt(rng.random(len(lo))) * (hi - lo))      # torn in many places
    bad = check.faulty_vertices(v)
    assert 0 < bad.sum() < len(bad) // 2
    np.testing.assert_array_equal(check.near(bad).faulty_vertices(v), bad)
    # Vertices two rings or more away from every faulty vertex: nothing near them is faulty.
    ring = bad.copy()
    for _ in range(2):
        ring[check.edges[ring[check.edges].any(axis=1)].ravel()] = True
    far = ~ring & rig.deformable
    assert far.any() and not check.near(far).faulty_vertices(v).any()
