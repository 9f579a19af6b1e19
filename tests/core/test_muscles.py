"""Waters' muscle model against answers worked out by hand from the formulas of docs/design.md section 3."""

import math

import numpy as np
import pytest

from streamer.core import muscles as mm
from streamer.core.muscles import JawRotation, LinearMuscle, MuscleField, Rig, SphincterMuscle, SurfacePoints
from streamer.errors import UsageError


def _muscle(zone=45.0, fs=1.0, fe=4.0, **kw):
    # Tail at the origin, head on +x: the muscle's axis is the x axis.
    return LinearMuscle("m", head=(2.0, 0.0, 0.0), tail=(0.0, 0.0, 0.0), fall_start=fs, fall_end=fe,
                        zone_deg=zone, **kw)


def test_linear_muscle_on_axis_inside_fall_start_moves_by_the_book_factor():
    m = _muscle(zone=45.0)
    p = np.array([[0.5, 0.0, 0.0]])
    k = 0.4
    # cos(alpha) = 1 on the axis, R = 1 inside fall_start: P' = T + (1 + k (1 - 1/cos 45)) (P - T).
    expected = 0.5 * (1.0 + k * (1.0 - 1.0 / math.cos(math.radians(45.0))))
    out = m.apply(p, k)
    assert out[0, 0] == pytest.approx(expected, abs=1e-15)
    assert out[0, 1:] == pytest.approx([0.0, 0.0], abs=1e-15)


def test_linear_muscle_off_axis_and_in_fall_off():
    m = _muscle(zone=60.0, fs=1.0, fe=3.0)
    # A point at distance 2 (halfway through the fall-off), 30 degrees off the axis.
    angle = math.radians(30.0)
    p = np.array([[2.0 * math.cos(angle), 2.0 * math.sin(angle), 0.0]])
    k = 0.7
    a_factor = k * (1.0 - math.cos(angle) / math.cos(math.radians(60.0)))
    r_factor = math.cos(0.5 * math.pi * 0.5)
    expected = (1.0 + a_factor * r_factor) * p[0]
    assert m.apply(p, k)[0] == pytest.approx(expected, abs=1e-14)


def test_linear_muscle_leaves_points_outside_its_zone_alone():
    m = _muscle(zone=30.0, fe=4.0)
    points = np.array([
        [0.0, 0.0, 0.0],          # the tail itself (D = 0)
        [1.0, 1.0, 0.0],          # 45 degrees off a 30 degree zone
        [-1.0, 0.0, 0.0],         # behind the tail
        [4.5, 0.0, 0.0],          # beyond fall_end
    ])
    assert np.array_equal(m.apply(points, 2.0), points)


def test_unguarded_formula_collapses_and_the_guard_prevents_it():
    # docs/design.md section 3: at 65 degrees a vertex inside fall_start reaches the tail at k = 1 / (1/cos 65 - 1) ~ 0.73.
    m = _muscle(zone=65.0, fs=1.0, fe=4.0)
    p = np.array([[0.5, 0.0, 0.0]])
    k_tail = 1.0 / (1.0 / math.cos(math.radians(65.0)) - 1.0)
    assert k_tail == pytest.approx(0.73, abs=0.01)
    assert m.apply(p, k_tail)[0, 0] == pytest.approx(0.0, abs=1e-12)
    assert m.apply(p, 1.0)[0, 0] < 0.0            # passed through the tail: the book's formula allows it
    floor = 0.05
    previous = p[0, 0]
    for k in np.linspace(0.1, 20.0, 60):
        x = m.apply(p, k, guard_floor=floor)[0, 0]
        assert floor * 0.5 <= x < previous + 1e-15   # never reaches the tail, still moves monotonically toward it
        previous = x
    # Far from the tail the guard changes nothing.
    assert m.apply(p, 0.2, guard_floor=floor)[0, 0] == m.apply(p, 0.2)[0, 0]


def test_guard_is_smooth_and_bounded():
    floor = 0.1
    x = np.linspace(-5, 2, 2001)
    g = mm.guard(x, floor)
    assert (g >= floor).all()                       # far below, exp underflows and g rounds to the floor itself
    assert (g[x > 0.0] > floor).all()
    assert np.array_equal(g[x >= 2 * floor], x[x >= 2 * floor])
    assert (np.diff(g) >= 0).all() and (np.diff(g[x > -0.5]) > 0).all()
    # First derivative continuous at the knee: both one-sided slopes are 1.
    h = 1e-7
    knee = 2 * floor
    left = (mm.guard(np.array([knee]), floor) - mm.guard(np.array([knee - h]), floor)) / h
    assert left[0] == pytest.approx(1.0, rel=1e-5)
    assert mm.guard_slope(np.array([knee - 1e-12, knee + 1e-12]), floor) == pytest.approx([1.0, 1.0])


def test_sphincter_by_hand():
    s = SphincterMuscle("oris", centre=(1.0, 2.0, 0.0), semi_axes=(4.0, 2.0), push=3.0)
    k = 0.2
    points = np.array([
        [1.0 + 2.0, 2.0, 0.0],     # on the x axis at lx / 2: f = 0.5
        [1.0, 2.0 + 1.0, 0.0],     # on the y axis at ly / 2: f = 0.5
        [1.0 + 4.5, 2.0, 0.0],     # outside the ellipse
    ])
    out = s.apply(points, k)
    assert out[0] == pytest.approx(points[0] + k * 0.5 * np.array([-4.0, 0.0, 3.0]), abs=1e-14)
    assert out[1] == pytest.approx(points[1] + k * 0.5 * np.array([0.0, -2.0, 3.0]), abs=1e-14)
    assert np.array_equal(out[2], points[2])


def test_sphincter_guard_keeps_points_from_crossing_the_centre():
    s = SphincterMuscle("oculi", centre=(0.0, 0.0, 0.0), semi_axes=(10.0, 10.0))
    p = np.array([[1.0, 0.0, 0.0]])      # f = 0.9: unguarded it moves 9 k toward the centre
    assert s.apply(p, 0.5)[0, 0] < 0.0   # passed the centre
    for k in (0.1, 0.5, 2.0, 10.0):
        assert s.apply(p, k, guard_floor=0.05)[0, 0] > 0.0


def test_sphincter_depth_axis_limits_reach():
    s = SphincterMuscle("oris", centre=(0.0, 0.0, 0.0), semi_axes=(4.0, 4.0, 2.0))
    points = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, -3.0]])   # the second is behind the depth semi-axis
    out = s.apply(points, 0.3)
    assert out[0, 0] < 1.0
    assert np.array_equal(out[1], points[1])


def test_jaw_rotates_each_point_by_its_weight():
    jaw = JawRotation("jaw", pivot=(0.0, 0.0, -10.0), axis=(2.0, 0.0, 0.0))   # axis normalised on the way in
    points = np.array([[0.0, 0.0, 0.0], [0.0, 5.0, 0.0], [3.0, -2.0, 1.0]])
    angle = 0.3
    weights = np.array([1.0, 0.0, 0.5])
    out = jaw.rotate(points, weights * angle)
    # Point 0 sits 10 in front of the pivot; turning about +x (right-hand rule) by 0.3 rad takes it down to
    # (0, -10 sin, 10 cos - 10): a hinge behind the chin with this axis opens the mouth.
    assert out[0] == pytest.approx([0.0, -10.0 * math.sin(angle), 10.0 * math.cos(angle) - 10.0], abs=1e-14)
    assert np.array_equal(out[1], points[1])
    rel_in, rel_out = points[2] - jaw.pivot, out[2] - jaw.pivot
    assert rel_out[0] == pytest.approx(rel_in[0])
    turned = math.atan2(rel_out[2], rel_out[1]) - math.atan2(rel_in[2], rel_in[1])
    assert turned == pytest.approx(0.5 * angle)


def _small_rig():
    rng = np.random.default_rng(4)
    vertices = rng.uniform(-3, 3, size=(300, 3))
    tris = np.array([[i, i + 1, i + 2] for i in range(0, 297, 3)])
    lin = [LinearMuscle("a", head=(1.0, 0.5, 0.0), tail=(-2.0, 0.0, 0.0), fall_start=1.0, fall_end=4.0,
                        zone_deg=50.0, high=2.0),
           LinearMuscle("b", head=(0.0, -1.0, 0.5), tail=(0.5, 2.0, 0.0), fall_start=0.5, fall_end=3.5,
                        zone_deg=40.0, high=2.0),
           SphincterMuscle("s", centre=(0.0, -1.0, 0.0), semi_axes=(2.5, 1.5, 3.0), push=0.5, high=1.0)]
    jaw = JawRotation("jaw", pivot=(0.0, 1.0, -4.0), axis=(1.0, 0.0, 0.0), high=0.5)
    jaw_w = np.clip(-vertices[:, 1] / 2.0, 0.0, 1.0)
    deformable = np.ones(300, bool)
    deformable[:10] = False
    return Rig("small", vertices, tris, tuple(lin), jaw=jaw, jaw_weights=jaw_w, deformable=deformable)


def test_summed_form_is_linear_in_k_and_matches_the_book_for_one_muscle():
    rig = _small_rig()
    q = np.array([0.3, 0.0, 0.0, 0.0])
    one = rig.deform(q) - rig.vertices
    two = rig.deform(2 * q) - rig.vertices
    assert two == pytest.approx(2 * one, abs=1e-12)
    assert rig.deform(q) == pytest.approx(rig.deform_sequential(q), abs=1e-12)
    both = np.array([0.3, 0.4, 0.0, 0.0])
    summed = rig.deform(both) - rig.vertices
    assert summed == pytest.approx(one + (rig.deform([0, 0.4, 0, 0]) - rig.vertices), abs=1e-12)
    # The book's sequential form is not the sum: the second muscle acts on the moved face.
    assert not np.allclose(rig.deform_sequential(both), rig.deform(both), atol=1e-6)
    # Muscles leave non-deformable vertices alone; the jaw still moves them.
    assert np.array_equal(rig.deform([2.0, 2.0, 1.0, 0.0])[:10], rig.vertices[:10])


def test_jacobian_matches_finite_differences_with_guard_and_jaw_active():
    rig = _small_rig()
    field = rig.field_at(rig.vertices, rig.deformable, rig.jaw_weights)
    for q in (np.zeros(4), np.array([1.5, 1.8, 0.9, 0.35])):   # the second drives points into the guard
        points, jac = field.deform_with_jacobian(q)
        assert points == pytest.approx(field.deform(q), abs=1e-13)
        h = 1e-6
        for c in range(4):
            dq = np.zeros(4)
            dq[c] = h
            numeric = (field.deform(q + dq) - field.deform(q - dq)) / (2 * h)
            assert jac[:, :, c] == pytest.approx(numeric, abs=1e-6)
    scale = 1.0 + np.array([1.5, 1.8, 0.9])[:, None] * field.collapse
    assert (scale < 2 * mm.GUARD_FLOOR).any()      # the guard really was active in the second case


def test_surface_points_blend_vertices():
    vertices = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 2, 0], [5.0, 5, 5]])
    pts = SurfacePoints(("p", "q"), [[0, 1, 2], [3, 3, 3]], [[0.5, 0.25, 0.25], [1.0, 0.0, 0.0]], ("a", "b"))
    assert pts.positions(vertices) == pytest.approx(np.array([[0.25, 0.5, 0.0], [5.0, 5.0, 5.0]]))
    with pytest.raises(UsageError):
        SurfacePoints(("p",), [[0, 1, 2]], [[0.5, 0.5, 0.5]])


def test_rig_validates_its_parts():
    rig = _small_rig()
    assert rig.channels == ("a", "b", "s", "jaw")
    assert rig.ranges.tolist() == [[0.0, 2.0], [0.0, 2.0], [0.0, 1.0], [0.0, 0.5]]
    with pytest.raises(UsageError):
        rig.deform([0.1, 0.2])
    with pytest.raises(UsageError):
        Rig("bad", rig.vertices, [[0, 1, 999]], rig.muscles)
    with pytest.raises(UsageError):
        LinearMuscle("x", head=(0, 0, 0), tail=(0, 0, 0), fall_start=0.1, fall_end=1.0, zone_deg=40)
    with pytest.raises(UsageError):
        LinearMuscle("x", head=(1, 0, 0), tail=(0, 0, 0), fall_start=0.1, fall_end=1.0, zone_deg=40, low=1, high=0)


def test_jaw_slide_moves_the_jaws_region_by_its_weights_and_rotates_with_it():
    rig = _small_rig()
    slide = mm.JawSlide("jaw_forward", direction=(0.0, 0.0, 2.0), low=-3.0, high=8.0)
    assert slide.direction == pytest.approx([0.0, 0.0, 1.0])
    with_slide = Rig("slid", rig.vertices, rig.triangles, rig.muscles + (slide,), jaw=rig.jaw,
                     jaw_weights=rig.jaw_weights, deformable=rig.deformable)
    assert with_slide.channels == ("a", "b", "s", "jaw_forward", "jaw")
    q = np.array([0.0, 0.0, 0.0, 5.0, 0.0])
    moved = with_slide.deform(q)
    # Each vertex moves 5 mm forward times its jaw weight, non-deformable ones too (the jaw carries them).
    assert moved - rig.vertices == pytest.approx(5.0 * rig.jaw_weights[:, None] * [0.0, 0.0, 1.0], abs=1e-12)
    assert with_slide.deform_sequential(q) == pytest.approx(moved, abs=1e-12)
    # Slide, then rotate: the rotation turns the slid points.
    q2 = np.array([0.4, 0.0, 0.3, 5.0, 0.25])
    slid = with_slide.deform(np.r_[q2[:4], 0.0])
    expected = rig.jaw.rotate(slid, rig.jaw_weights * 0.25)
    assert with_slide.deform(q2) == pytest.approx(expected, abs=1e-12)
    field = with_slide.mesh_field
    _, jac = field.deform_with_jacobian(q2)
    h = 1e-6
    for c in range(5):
        dq = np.zeros(5)
        dq[c] = h
        numeric = (field.deform(q2 + dq) - field.deform(q2 - dq)) / (2 * h)
        assert jac[:, :, c] == pytest.approx(numeric, abs=1e-6)
    with pytest.raises(UsageError):       # a slide without a jaw has no weights to slide by
        Rig("bad", rig.vertices, rig.triangles, (slide,))


def test_bulge_lifts_the_skin_over_the_core_by_the_tissue_strain_worked_by_hand():
    # Axis along x from the tail at the origin; zone 45 degrees: the pull's on-axis strain is 1/cos 45 - 1.
    strain = 1.0 / math.cos(math.radians(45.0)) - 1.0
    waters = _muscle(zone=45.0, fs=1.0, fe=4.0)
    # outward (1, 0, 1) is made square to the line: the skin rises along +z.
    bulging = _muscle(zone=45.0, fs=1.0, fe=4.0, bulge=0.5, bulge_radius=0.5, outward=(1.0, 0.0, 1.0))
    points = np.array([
        [0.5, 0.0, 0.25],     # over the core (r = 0.25 <= radius), D < fall_start: rise 0.5 * strain * 0.5
        [0.5, 0.0, 1.0],      # beside it (r = 1), D = sqrt(1.25) in the fall-off: 0.5 * strain * R * 0.5^2 / 1
        [-0.3, 0.0, 0.4],     # behind the tail: r = |P - T| = 0.5 (the core's end cap), D = 0.5
        [6.0, 0.0, 0.0],      # beyond fall_end: nothing
    ])
    ramp = (math.sqrt(1.25) - 1.0) / 3.0
    rise = 0.5 * strain * np.array([0.5, math.cos(0.5 * math.pi * ramp) * 0.25, 0.5, 0.0])
    expected = np.zeros((4, 3))
    expected[:, 2] = rise
    k = 0.8
    assert bulging.apply(points, k) - waters.apply(points, k) == pytest.approx(k * expected, abs=1e-14)
    v_bulge, c_bulge = bulging.field(points)
    v_waters, c_waters = waters.field(points)
    assert v_bulge - v_waters == pytest.approx(expected, abs=1e-14)
    assert np.array_equal(c_bulge, c_waters)              # the rise never moves a point toward the tail


def test_zero_bulge_is_waters_muscle_and_bad_bulges_are_refused():
    points = np.random.default_rng(1).uniform(-3, 3, (50, 3))
    assert np.array_equal(_muscle(bulge=0.0, bulge_radius=2.0).apply(points, 0.6), _muscle().apply(points, 0.6))
    for kw in ({"bulge": 0.3}, {"bulge": 0.7, "bulge_radius": 1.0}, {"bulge": -0.1, "bulge_radius": 1.0},
               {"bulge": 0.3, "bulge_radius": 1.0, "outward": (1.0, 0.0, 0.0)}):
        with pytest.raises(UsageError):
            _muscle(**kw)


def test_sphincter_orbital_ring_pulls_the_ring_toward_the_centre():
    # Known answers by construction: ring semi-axes 10 x 5 about the origin, band half-width 2, pull 0.3.
    plain = SphincterMuscle("oculi", centre=(0.0, 0.0, 0.0), semi_axes=(4.0, 3.0))
    ring = SphincterMuscle("oculi", centre=(0.0, 0.0, 0.0), semi_axes=(4.0, 3.0), ring_axes=(10.0, 5.0),
                           ring_width=2.0, ring_pull=0.3)
    on_ring = np.array([[10.0, 0.0, -2.0], [0.0, -5.0, 1.0]])
    v, c = ring.field(on_ring)
    np.testing.assert_allclose(v, -0.3 * on_ring)                       # weight 1 on the ring: toward the centre
    np.testing.assert_allclose(c, [-0.3, -0.3])
    # Half way across the band (1 from the ring along the ray), the weight is cos^2(pi / 4) = 1 / 2.
    v, _ = ring.field(np.array([[11.0, 0.0, 0.0], [0.0, 4.0, 0.0]]))
    np.testing.assert_allclose(v, [[-0.15 * 11.0, 0, 0], [0, -0.15 * 4.0, 0]], atol=1e-12)
    # Inside the palpebral ellipse and away from the band, the published sphincter exactly; beyond the band, still.
    inner = np.array([[1.0, 0.5, 0.0], [0.0, 0.0, 0.0], [13.0, 0.0, 0.0]])
    for a, b in zip(ring.field(inner), plain.field(inner)):
        np.testing.assert_array_equal(a, b)
    # Depth: full up to half the depth behind the centre, gone at the depth; the anchor ties the -x side.
    deep = SphincterMuscle("oculi", centre=(0.0, 0.0, 0.0), semi_axes=(4.0, 3.0), ring_axes=(10.0, 5.0),
                           ring_width=2.0, ring_pull=0.3, ring_depth=8.0, ring_anchor=-10.0)
    w = deep.ring_weight(np.array([[10.0, 0.0, -4.0], [10.0, 0.0, -6.0], [10.0, 0.0, -8.0], [-10.0, 0.0, 0.0],
                                   [-5.0, 0.0 + 5.0 * np.sqrt(0.75), 0.0]]))
    np.testing.assert_allclose(w, [1.0, 0.5, 0.0, 0.0, 0.5], atol=1e-12)


def test_sphincter_orbital_ring_checks_its_parameters():
    with pytest.raises(UsageError):
        SphincterMuscle("oculi", centre=(0.0, 0.0, 0.0), semi_axes=(4.0, 3.0), ring_axes=(10.0, 0.0), ring_pull=0.3)
    with pytest.raises(UsageError):
        SphincterMuscle("oculi", centre=(0.0, 0.0, 0.0), semi_axes=(4.0, 3.0), ring_width=0.0, ring_pull=0.3)


def test_tissue_region_moves_its_centre_one_unit_per_contraction_and_fades_to_its_edge():
    region = mm.TissueRegion("puff", centre=(10.0, 0.0, 0.0), semi_axes=(4.0, 2.0, 2.0), outward=1.0,
                             source=(0.0, 0.0, 0.0), low=-2.0, high=5.0)
    points = np.array([[10.0, 0.0, 0.0], [12.0, 0.0, 0.0], [10.0, 1.0, 0.0], [14.0, 0.0, 0.0], [10.0, 3.0, 0.0]])
    v, c = region.field(points)
    assert np.all(c == 0)
    np.testing.assert_allclose(v[0], [1.0, 0.0, 0.0], atol=1e-15)           # away from the source, 1 unit
    np.testing.assert_allclose(v[1], [(1 - 0.25) ** 2, 0.0, 0.0], atol=1e-15)  # half way out: (1 - r^2)^2
    away = np.array([10.0, 1.0, 0.0]) / np.hypot(10.0, 1.0)
    np.testing.assert_allclose(v[2], (1 - 0.25) ** 2 * away, atol=1e-15)
    assert np.all(v[3:] == 0)                                                # on and past the ellipsoid
    np.testing.assert_allclose(region.apply(points, -2.0), points - 2.0 * v)   # linear, either way
    fixed = mm.TissueRegion("up", centre=(0.0, 0.0, 0.0), semi_axes=(1.0, 1.0, 1.0), direction=(0.0, 2.0, 0.0))
    np.testing.assert_allclose(fixed.field(np.zeros((1, 3)))[0], [[0.0, 1.0, 0.0]])
    with pytest.raises(UsageError, match="does not move"):
        mm.TissueRegion("nothing", centre=(0.0, 0.0, 0.0), semi_axes=(1.0, 1.0, 1.0))
    with pytest.raises(UsageError, match="semi_axes"):
        mm.TissueRegion("flat", centre=(0.0, 0.0, 0.0), semi_axes=(1.0, 0.0, 1.0), outward=1.0, source=(0, 0, -1))


def test_sphincter_core_keeps_the_centre_whole():
    """The published squeeze moves a point beside the centre as far as one on the rim, so the two sides of a
    mouth's midline cross at any contraction; inside ``core`` the squeeze is uniform and nothing crosses."""
    published = SphincterMuscle("oris", centre=(0.0, 0.0, 0.0), semi_axes=(40.0, 20.0))
    cored = SphincterMuscle("oris", centre=(0.0, 0.0, 0.0), semi_axes=(40.0, 20.0), core=40.0)
    pair = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])       # either side of the centre, 2 apart
    crossed = published.apply(pair, 0.05)                        # 0.05 * f * 40 = 1.95 each way
    assert crossed[0, 0] > crossed[1, 0]
    for k in (0.05, 0.3, 0.9):
        held = cored.apply(pair, k, guard_floor=0.05)
        assert held[0, 0] < 0.0 < held[1, 0]
        # Uniform inside the core: both move by k f (x lx / core) = k * 0.975 * 1 toward the centre.
        assert held[1, 0] == pytest.approx(1.0 - k * (1.0 - 1.0 / 40.0), abs=1e-12)
    # Outside the core the two forms agree.
    far = np.array([[0.0, 10.0, 0.0], [25.0, 5.0, 0.0]])
    small = SphincterMuscle("oris", centre=(0.0, 0.0, 0.0), semi_axes=(40.0, 20.0), core=8.0)
    assert np.array_equal(small.apply(far, 0.2), published.apply(far, 0.2))
    with pytest.raises(UsageError):
        SphincterMuscle("oris", centre=(0.0, 0.0, 0.0), semi_axes=(40.0, 20.0), core=-1.0)


def test_sphincter_without_its_x_squeeze_closes_toward_its_line_and_leaves_the_corners():
    """``x_squeeze = 0``: points move only along y, by the published squeeze's y part; the corners (on the line
    y = 0) stay, where the published squeeze draws them toward the centre by k f lx."""
    published = SphincterMuscle("eye", centre=(0.0, 0.0, 0.0), semi_axes=(25.0, 21.0))
    lids = SphincterMuscle("eye", centre=(0.0, 0.0, 0.0), semi_axes=(25.0, 21.0), x_squeeze=0.0)
    corners = np.array([[-15.0, 0.0, 0.0], [15.0, 0.0, 0.0]])
    np.testing.assert_array_equal(lids.apply(corners, 0.3), corners)
    # The published form: 0.3 * (1 - 15/25) * 25 = 3 toward the centre.
    np.testing.assert_allclose(published.apply(corners, 0.3)[:, 0], [-12.0, 12.0], atol=1e-12)
    lid = np.array([[3.0, 4.0, 0.0]])                            # |p| = 5, f = 1 - sqrt(0.0144 + 0.0363)
    f = 1.0 - np.hypot(3.0 / 25.0, 4.0 / 21.0)
    moved = lids.apply(lid, 0.3)
    np.testing.assert_allclose(moved, [[3.0, 4.0 - 0.3 * f * 21.0 * 4.0 / 5.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(moved[0, 1], published.apply(lid, 0.3)[0, 1], atol=1e-12)
    for bad in (-0.1, 1.5):
        with pytest.raises(UsageError):
            SphincterMuscle("eye", centre=(0.0, 0.0, 0.0), semi_axes=(25.0, 21.0), x_squeeze=bad)


@pytest.mark.parametrize("corrected", [0.0, 0.05, 0.8], ids=["as built", "corrections on a patch", "corrections"
                                                                 " over most of the face"])
def test_a_whole_face_deforms_on_the_fields_nonzeros_bit_for_bit_as_the_dense_sums(corrected):
    from streamer.rigs import load_rig

    rig = load_rig()
    built = rig.mesh_field
    assert len(built.points) >= mm.SPARSE_FROM_POINTS  # else this test would not reach the sparse sums
    rng = np.random.default_rng(7)
    own = built.directions
    # A performer's adaptation: small corrections on a share of the vertices (an adaptation's real ones cover
    # most of the face, where the dense sums are used for the channels' fields; a patch keeps them sparse).
    patch = rng.random(len(built.points)) < corrected
    corrections = np.where(patch[None, :, None], rng.normal(0.0, 0.05, own.shape), 0.0)
    field = MuscleField(built.muscles, built.points, rig.deformable, built.jaw, built.jaw_weights,
                        corrections=corrections if corrected else None)
    low, high = rig.ranges[:, 0], rig.ranges[:, 1]
    # From rest to past the ranges' ends: the collapse guard inert and acting.
    cases = [low + rng.random(len(low)) * (high - low) * reach for reach in np.linspace(0.05, 1.5, 60)]
    for q in cases[::3]:
        q[-1] = 0.0  # the jaw at rest: no rotation at all
    for q in cases[1::3]:
        q[rng.random(len(q)) < 0.5] = 0.0  # half the channels at rest
    # The fields with their corrections are summed over their nonzeros unless the corrections make them dense.
    assert (field._whole_face_sums().fields is None) == (corrected > mm.SPARSE_DENSITY)
    m = len(field.muscles)
    acting = 0
    for q in cases:
        scale = 1.0 + q[:m, None] * field.collapse
        acting += mm.guard(scale, field.guard_floor) is not scale
        np.testing.assert_array_equal(field.deform(q), field.deform_dense(q))
    assert 10 < acting < 50  # both paths were taken


@pytest.mark.parametrize("corrected", [0.0, 0.8], ids=["as built", "corrections over most of the face"])
def test_a_face_along_a_segment_of_contractions_is_the_deformed_face_to_rounding(corrected):
    """``MuscleField.along`` (the contraction limiter's faces along one round's segment, from two sums) gives
    what ``deform`` gives at every point of the segment, to rounding, with the guard inert all along and with it
    acting, and the jaw turned by each face's own contraction."""
    from streamer.rigs import load_rig

    rig = load_rig()
    built = rig.mesh_field
    rng = np.random.default_rng(5)
    patch = rng.random(len(built.points)) < corrected
    corrections = np.where(patch[None, :, None], rng.normal(0.0, 0.05, built.directions.shape), 0.0)
    field = MuscleField(built.muscles, built.points, rig.deformable, built.jaw, built.jaw_weights,
                        corrections=corrections if corrected else None)
    low, high = rig.ranges[:, 0], rig.ranges[:, 1]
    rest = np.clip(0.0, low, high)
    m = len(field.muscles)
    paths = {True: 0, False: 0}
    for reach in np.linspace(0.1, 1.0, 12):
        q = rest + rng.random(len(low)) * (high - rest) * reach
        share = np.where(rng.random(len(low)) < 0.5, rng.random(len(low)), 0.0)
        step = share * (q - rest)
        at = field.along(q, step)
        paths[field._guard_inert(q[:m]) and field._guard_inert(q[:m] - step[:m])] += 1
        for g in (0.0, 0.0625, 0.5, 0.8125, 1.0):
            c = q - g * step
            np.testing.assert_allclose(at(c, g), field.deform(c), rtol=0, atol=1e-9)
    assert paths[True] and paths[False]  # the guard inert along some segments and acting on others
    # Not on a few points (a solver's marker support: its sums are cheap), nor for contractions that are not finite.
    few = MuscleField(built.muscles, built.points[:50], None, built.jaw, built.jaw_weights[:50])
    assert few.along(rest, rest) is None
    assert field.along(np.full(len(low), np.nan), rest) is None


def test_the_guards_shortcut_says_inert_exactly_where_the_guard_changes_no_scale():
    from streamer.rigs import load_rig

    rig = load_rig()
    field = rig.mesh_field
    m = len(field.muscles)
    rng = np.random.default_rng(11)
    low, high = rig.ranges[:m, 0], rig.ranges[:m, 1]
    verdicts = []
    for reach in np.linspace(0.0, 1.6, 81):  # inside the ranges, to their ends and past them
        k = low + rng.random(m) * (high - low) * reach
        scale = 1.0 + k[:, None] * field.collapse
        inert = mm.guard(scale, field.guard_floor) is scale
        assert field._guard_inert(k) == inert
        verdicts.append(inert)
    assert any(verdicts) and not all(verdicts)  # both answers were asked for
    # Non-finite contractions (inf times a zero coefficient is NaN, which the guard does not count as below).
    for value in (np.inf, -np.inf, np.nan):
        for channel in (0, m // 2, m - 1):
            k = np.zeros(m)
            k[channel] = value
            with np.errstate(invalid="ignore"):  # inf x 0, in the guard's scales as in the shortcut's
                scale = 1.0 + k[:, None] * field.collapse
                inert = mm.guard(scale, field.guard_floor) is scale
                assert field._guard_inert(k) == inert, (value, channel)
