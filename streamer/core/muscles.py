"""Waters' muscle model, pure: linear muscles, sphincters, the jaw rotation and slides, tissue regions (what no
muscle pulling skin toward a bone produces: :class:`TissueRegion`), and a face rig built from them.

Two forms of the forward model (docs/design.md section 3):

* **sequential** (the book's code): each linear muscle acts on the face as the previous one left it,
  ``P' = T + (1 + A R)(P - T)``. Not linear in the contractions. :meth:`Rig.deform_sequential` reproduces the
  book exactly when the collapse guard is off.
* **summed** (what the solve inverts): every muscle's displacement is computed on the rest face and the
  displacements are added, so the mesh is linear in the contractions until the guard acts; the jaw then rotates
  the lower face. :class:`MuscleField` precomputes this form on a fixed set of rest points (the whole mesh, or only
  the vertices that carry markers) so that each evaluation costs a few array operations.

The collapse guard. The book's formula moves a vertex toward the muscle's tail by the factor ``1 + A R``, and
nothing stops that factor from reaching zero (the vertex sits on the tail) or going negative (it passes through).
We write every muscle's effect on a point as ``phi(k) v``: ``v`` (3,) is the displacement per unit contraction and
``c`` (a number <= 0 where the muscle pulls toward a fixed point) says what fraction of the distance to that point
one unit of contraction covers, so ``1 + k c`` is the fraction left. The guard replaces ``1 + k c`` by a smooth,
increasing function that equals it above ``2 floor`` and never goes below ``floor``; hence
``phi(k) = (guard(1 + k c) - 1) / c``. For a linear muscle ``c = A R / k`` and ``v = c (P - T)``; for a sphincter
the point is the ellipse's centre and ``c`` is the radial part of the in-plane squeeze.

The tissue's bulge (an extension beyond the book, per linear muscle; ``bulge = 0``, the default and Waters' face,
is the book's muscle exactly). A real muscle and the fat over it keep their volume: as the muscle shortens, its
belly thickens and lifts the skin over it (the cheek rises and comes forward in a smile, over the zygomatic's
origin, where Waters' pull toward the bone barely moves it). Model: a core of tissue of radius ``bulge_radius``
around the tail -> head line loses the fraction ``strain = (1 / cos zone - 1) R(D)`` of its length per unit
contraction (Waters' own pull on the axis, with his radial fall-off R at the distance D from the tail); its
thickness grows by ``bulge`` (the tissue's Poisson ratio: 0.5 for incompressible tissue) times that strain, so the
skin over the core rises by ``bulge * strain * radius`` along ``outward`` (made square to the line), and beside it
by ``bulge * strain * radius^2 / r`` at distance r from the line (the surrounding tissue shares the rise). The rise
is linear in the contraction, so it simply adds to ``v``; it never moves a point toward the tail, so ``c`` (the
collapse guard's coefficient) is the pull's alone.

Coordinates: rigs use x toward the subject's left, y up, z forward (out of the face). Sphincters squeeze in the
rig's x-y plane. Contraction of the jaw is its opening angle in radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse
from numba import njit

from streamer.errors import UsageError

#: Default guard floor: a vertex keeps at least this fraction of its distance to the point a muscle pulls it to.
GUARD_FLOOR = 0.05
#: From this many points on (a whole face, not a solver's few dozen marker points, where the dense sums cost less
#: than a sparse product's overhead), :meth:`MuscleField.deform` sums the muscles' own fields over their nonzeros
#: only and turns only the points the jaw moves: each muscle moves its own patch (nine tenths of the built rig's
#: fields are zeros) and three quarters of the vertices are off the jaw (docs/performance.md).
SPARSE_FROM_POINTS = 500
#: The fields with a performer's corrections (an adaptation) are summed over their nonzeros too while at most this
#: share of them is nonzero; an adaptation's corrections cover most of the face, and the dense sum is then faster.
SPARSE_DENSITY = 0.25


def _vec3(value, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise UsageError(f"{what} must be 3 finite numbers, got {value!r}")
    arr.setflags(write=False)
    return arr


def _unit_vec3(value, what: str) -> np.ndarray:
    """A read-only unit 3-vector from ``value``; a zero vector is a UsageError naming ``what``."""
    v = _vec3(value, what).copy()
    norm = np.linalg.norm(v)
    if norm == 0:
        raise UsageError(f"{what} is zero")
    v /= norm
    v.setflags(write=False)
    return v


def _check_range(name: str, low: float, high: float) -> tuple[float, float]:
    low, high = float(low), float(high)
    if not (math.isfinite(low) and math.isfinite(high) and low < high):
        raise UsageError(f"{name}: contraction range must be finite with low < high, got [{low}, {high}]")
    return low, high


def guard(x: np.ndarray, floor: float) -> np.ndarray:
    """Smooth lower bound: ``x`` where ``x >= 2 floor``, else ``floor (1 + exp((x - 2 floor) / floor))``.

    Continuous with its first derivative at the knee, increasing, and always above ``floor``.
    """
    knee = 2.0 * floor
    below = x < knee
    if not below.any():
        return x
    out = np.array(x, dtype=np.float64, copy=True)
    out[below] = floor * (1.0 + np.exp((out[below] - knee) / floor))
    return out


def guard_slope(x: np.ndarray, floor: float) -> np.ndarray:
    """Derivative of :func:`guard` with respect to ``x``."""
    knee = 2.0 * floor
    return np.where(x < knee, np.exp(np.minimum(x - knee, 0.0) / floor), 1.0)


@dataclass(frozen=True, eq=False)
class LinearMuscle:
    """A Waters linear muscle.

    Attributes:
        name: channel name.
        head: (3,) skin end (the book's "head").
        tail: (3,) bone end, the fixed point the skin is pulled toward.
        fall_start, fall_end: radial fall-off starts at this distance from the tail and reaches zero at fall_end.
        zone_deg: half-angle of the zone of influence around the tail -> head axis, degrees (0 < zone < 90).
        clamp: the book's ``clampv``, kept as data; the book's code never applies it and neither do we.
        low, high: the declared valid contraction range.
        bulge: Poisson ratio of the soft tissue around the muscle (0 = Waters' muscle exactly; 0.5 = incompressible
            tissue): how much the tissue's cross-section widens for the length it loses (module docstring).
        bulge_radius: radius of that tissue core around the muscle's line (rig units): the muscle and the soft
            tissue between it and the skin. Needed (> 0) when ``bulge`` is.
        outward: (3,) the direction the skin over the muscle rises (out of the face; made square to the muscle's
            line and normalised); default the rig's forward axis +z.
    """

    name: str
    head: np.ndarray
    tail: np.ndarray
    fall_start: float
    fall_end: float
    zone_deg: float
    clamp: float = 1.0
    low: float = 0.0
    high: float = 1.0
    bulge: float = 0.0
    bulge_radius: float = 0.0
    outward: np.ndarray = (0.0, 0.0, 1.0)
    kind = "linear"

    def __post_init__(self):
        object.__setattr__(self, "head", _vec3(self.head, f"{self.name}: head"))
        object.__setattr__(self, "tail", _vec3(self.tail, f"{self.name}: tail"))
        if not (0.0 <= self.fall_start < self.fall_end):
            raise UsageError(f"{self.name}: need 0 <= fall_start < fall_end, got {self.fall_start}, {self.fall_end}")
        if not (0.0 < self.zone_deg < 90.0):
            raise UsageError(f"{self.name}: zone angle must lie in (0, 90) degrees, got {self.zone_deg}")
        if not np.linalg.norm(self.head - self.tail) > 0:
            raise UsageError(f"{self.name}: head and tail coincide")
        low, high = _check_range(self.name, self.low, self.high)
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        bulge, radius = float(self.bulge), float(self.bulge_radius)
        if not (0.0 <= bulge <= 0.5 and math.isfinite(radius) and radius >= 0.0) or (bulge > 0 and radius == 0):
            raise UsageError(f"{self.name}: need 0 <= bulge <= 0.5 and a bulge radius > 0 with it, "
                             f"got {self.bulge}, {self.bulge_radius}")
        object.__setattr__(self, "bulge", bulge)
        object.__setattr__(self, "bulge_radius", radius)
        outward = _vec3(self.outward, f"{self.name}: outward").copy()
        axis = (self.head - self.tail) / np.linalg.norm(self.head - self.tail)
        if bulge and not np.linalg.norm(outward - (outward @ axis) * axis) > 1e-6:
            raise UsageError(f"{self.name}: outward must not lie along the muscle")
        if not np.linalg.norm(outward) > 0:
            raise UsageError(f"{self.name}: outward is zero")
        outward /= np.linalg.norm(outward)
        outward.setflags(write=False)
        object.__setattr__(self, "outward", outward)

    def _radial(self, dist: np.ndarray) -> np.ndarray:
        """Waters' radial fall-off R (N,) at distances ``dist`` from the tail (zero beyond fall_end)."""
        ramp = (dist - self.fall_start) / (self.fall_end - self.fall_start)
        radial = np.where(dist < self.fall_start, 1.0, np.cos(0.5 * np.pi * np.minimum(ramp, 1.0)))
        return np.where(dist <= self.fall_end, radial, 0.0)

    def factors(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-unit-contraction factors at ``points`` (N, 3).

        Returns ``(c, b)``: c (N,) is ``A R / k`` (<= 0; zero outside the zone), b (N, 3) is ``P - T``.
        The book's vertex moves to ``T + (1 + k c) b``.
        """
        a = self.head - self.tail
        b = points - self.tail
        dist = np.sqrt(np.einsum("ij,ij->i", b, b))
        cos_zone = math.cos(math.radians(self.zone_deg))
        with np.errstate(invalid="ignore", divide="ignore"):
            cos_alpha = (b @ a) / (np.linalg.norm(a) * dist)
        inside = (dist > 0) & (cos_alpha >= cos_zone) & (dist <= self.fall_end)
        angular = np.where(inside, 1.0 - cos_alpha / cos_zone, 0.0)
        ramp = (dist - self.fall_start) / (self.fall_end - self.fall_start)
        radial = np.where(dist < self.fall_start, 1.0, np.cos(0.5 * np.pi * ramp))
        c = np.where(inside, angular * radial, 0.0)
        return c, b

    def apply(self, points: np.ndarray, contraction: float, guard_floor: float | None = None) -> np.ndarray:
        """The book's step: ``points`` (N, 3) moved by this muscle at ``contraction``; a new array.

        ``guard_floor=None`` is the book exactly (no collapse guard).
        """
        c, b = self.factors(points)
        scale = 1.0 + contraction * c
        if guard_floor is not None:
            scale = guard(scale, guard_floor)
        moved = self.tail + scale[:, None] * b
        if self.bulge:
            moved += contraction * self.bulge_field(points)
        return moved

    def bulge_field(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) the skin's rise over the thickening muscle per unit contraction at ``points`` (N, 3); zeros when
        ``bulge`` is 0 (module docstring: ``bulge * strain * radius`` along ``outward`` within ``radius`` of the
        line, ``bulge * strain * radius^2 / r`` beyond; behind the tail, r is the distance to the tail itself)."""
        if not self.bulge:
            return np.zeros_like(points, dtype=np.float64)
        a = self.head - self.tail
        axis = a / np.linalg.norm(a)
        out = self.outward - (self.outward @ axis) * axis      # out of the skin, square to the muscle's line
        out /= np.linalg.norm(out)
        b = points - self.tail
        dist = np.sqrt(np.einsum("ij,ij->i", b, b))
        along = np.maximum(b @ axis, 0.0)
        away = b - along[:, None] * axis                    # from the nearest point of the core's line (or tail)
        r = np.sqrt(np.einsum("ij,ij->i", away, away))
        strain = (1.0 / math.cos(math.radians(self.zone_deg)) - 1.0) * self._radial(dist)
        radius = self.bulge_radius
        rise = np.where(r <= radius, radius, radius**2 / np.maximum(r, radius))
        return (self.bulge * strain * rise)[:, None] * out

    def field(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(v, c)``: v (N, 3) displacement per unit contraction, c (N,) collapse coefficient (module docstring).

        v is Waters' pull toward the tail plus the tissue's widening (:meth:`bulge_field`, zero for Waters' face);
        c is the pull's alone (the widening moves points away from the line, never onto the tail)."""
        c, b = self.factors(points)
        v = c[:, None] * b
        if self.bulge:
            v = v + self.bulge_field(points)
        return v, c


@dataclass(frozen=True, eq=False)
class SphincterMuscle:
    """A sphincter (orbicularis oris, orbicularis oculi): squeezes an ellipse toward its centre.

    The published variant docs/design.md section 3 describes: for ``p = P - C``, ``f = 1 - sqrt(x^2/lx^2 + y^2/ly^2)``,
    affected where ``f >= 0``, ``P' = P - k f (lx x / |p|, ly y / |p|, 0)``, plus a forward push for the lips.
    Here ``|p|`` is the in-plane distance, the depth semi-axis ``lz`` (default infinite: the published 2D form)
    lets a rig keep the squeeze off the back of a head, and ``push`` moves the points forward (+z) by
    ``k f push``.

    The orbital ring (optional, an extension beyond the published sphincter; ``ring_pull = 0``, the default, is the
    published sphincter exactly). Orbicularis oculi has two parts on one nerve: the palpebral part in the lids (the
    ellipse above: it moves points most at its centre, closing the lids) and the orbital part, a ring of fibres over
    the bony orbit's rim reaching onto the cheek and under the brow. Shortening, that ring draws the skin over it
    toward the eye (the cheek up, the outer corner in: the squint of a real smile), most on the ring and not at all
    at the centre. Model: at the in-plane distance ``d = rho (1 - 1 / s)`` of a point from the ring (measured along
    the ray from the centre, ``s`` the point's elliptic radius on the ring's semi-axes ``ring_axes``), the weight
    ``w = cos^2(pi d / (2 ring_width))`` for ``|d| < ring_width`` (0 beyond), faded to 0 between ``ring_depth / 2``
    and ``ring_depth`` behind the centre (the ring lies on the face's front, not on the side of the head); the point
    moves ``ring_pull w`` of its 3D distance to the centre per unit contraction, toward it (on the curved face that
    is up and forward below the eye). Linear in the contraction, so it adds to ``v``; its in-plane radial part adds
    to ``c`` (the collapse guard's coefficient), as the palpebral squeeze's does.

    Attributes:
        centre: (3,) centre of the ellipse.
        semi_axes: (3,) lx, ly, lz (lz may be ``inf``).
        push: forward push per unit contraction at the centre, in rig units.
        ring_axes: (2,) in-plane semi-axes of the orbital ring (its mid-line), rig units; needed when ``ring_pull``.
        ring_width: half-width of the ring's band (rig units, > 0 with ``ring_pull``).
        ring_pull: fraction of the distance to the centre that a point on the ring covers per unit contraction.
        ring_depth: how far behind the centre the ring reaches (rig units; ``inf``: everywhere).
        ring_anchor: signed x offset from the centre of the ring's bony anchor (0: none). The orbital fibres arise
            from the medial orbital margin and loop back to it, so the skin there stays and the pull is drawn toward
            the nose's side: the weight fades smoothly from the centre's x to zero at the anchor's x and beyond.
        core: in-plane radius (rig units) inside which the squeeze fades linearly to nothing at the centre (0, the
            default: the published sphincter). The published squeeze moves every point inside the ellipse by
            ``k f lx`` whatever its distance from the centre, so points either side of the centre are pulled
            through one another: the lips' midline, which sits on the mouth's centre, folds at any contraction.
            Dividing by ``max(|p|, core)`` instead of ``|p|`` makes the field continuous there (a uniform squeeze
            of the core, which the collapse guard bounds like any other).
        x_squeeze: the share of the squeeze's in-plane part along the ellipse's x axis kept (1, the default: the
            published sphincter). A lid closes by the upper lid coming down and the lower one up, the eye's corners
            staying where they are; the published squeeze also draws the corners toward the centre (by ``k f lx``,
            as far as the lids move), which crushes the skin between them and the centre, and the lids fold there.
            At 0 the points move only along y, toward the line through the centre along x, where the lids meet.
    """

    name: str
    centre: np.ndarray
    semi_axes: np.ndarray
    push: float = 0.0
    low: float = 0.0
    high: float = 1.0
    ring_axes: tuple = (1.0, 1.0)
    ring_width: float = 1.0
    ring_pull: float = 0.0
    ring_depth: float = math.inf
    ring_anchor: float = 0.0
    core: float = 0.0
    x_squeeze: float = 1.0
    kind = "sphincter"

    def __post_init__(self):
        object.__setattr__(self, "centre", _vec3(self.centre, f"{self.name}: centre"))
        axes = np.asarray(self.semi_axes, dtype=np.float64).reshape(-1)
        if axes.shape == (2,):
            axes = np.array([axes[0], axes[1], np.inf])
        if axes.shape != (3,) or not (axes > 0).all() or not np.isfinite(axes[:2]).all():
            raise UsageError(f"{self.name}: semi-axes must be lx, ly > 0 (finite) and lz > 0, got {self.semi_axes!r}")
        axes.setflags(write=False)
        object.__setattr__(self, "semi_axes", axes)
        low, high = _check_range(self.name, self.low, self.high)
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        ring = np.asarray(self.ring_axes, dtype=np.float64).reshape(-1)
        width, pull, depth = float(self.ring_width), float(self.ring_pull), float(self.ring_depth)
        if (ring.shape != (2,) or not (np.isfinite(ring).all() and (ring > 0).all()) or not math.isfinite(pull)
                or pull < 0 or not (math.isfinite(width) and width > 0) or not depth > 0):
            raise UsageError(f"{self.name}: the orbital ring needs 2 semi-axes > 0, a width > 0, a pull >= 0 and a "
                             f"depth > 0, got {self.ring_axes!r}, {self.ring_width}, {self.ring_pull}, "
                             f"{self.ring_depth}")
        ring.setflags(write=False)
        object.__setattr__(self, "ring_axes", ring)
        object.__setattr__(self, "ring_width", width)
        object.__setattr__(self, "ring_pull", pull)
        object.__setattr__(self, "ring_depth", depth)
        anchor = float(self.ring_anchor)
        if not math.isfinite(anchor):
            raise UsageError(f"{self.name}: the orbital ring's anchor must be finite, got {self.ring_anchor}")
        object.__setattr__(self, "ring_anchor", anchor)
        core = float(self.core)
        if not (math.isfinite(core) and core >= 0):
            raise UsageError(f"{self.name}: the core radius must be finite and >= 0, got {self.core}")
        object.__setattr__(self, "core", core)
        x_squeeze = float(self.x_squeeze)
        if not 0.0 <= x_squeeze <= 1.0:
            raise UsageError(f"{self.name}: the squeeze's x share must be between 0 and 1, got {self.x_squeeze}")
        object.__setattr__(self, "x_squeeze", x_squeeze)

    def ring_weight(self, points: np.ndarray) -> np.ndarray:
        """(N,) the orbital ring's weight ``w`` at ``points`` (N, 3) (class docstring); zeros without a ring."""
        if not self.ring_pull:
            return np.zeros(len(points))
        p = points - self.centre
        rho = np.hypot(p[:, 0], p[:, 1])
        s = np.hypot(p[:, 0] / self.ring_axes[0], p[:, 1] / self.ring_axes[1])
        with np.errstate(invalid="ignore", divide="ignore"):
            d = np.where(s > 0, rho * (1.0 - 1.0 / s), -np.inf)      # in-plane distance from the ring, outward > 0
        near = np.abs(d) < self.ring_width
        w = np.where(near, np.cos(0.5 * np.pi * np.where(near, d, 0.0) / self.ring_width) ** 2, 0.0)
        if math.isfinite(self.ring_depth):
            behind = np.clip((-p[:, 2] - 0.5 * self.ring_depth) / (0.5 * self.ring_depth), 0.0, 1.0)
            w = w * np.cos(0.5 * np.pi * behind) ** 2
        if self.ring_anchor:
            # Tied to bone at the anchor: the weight fades (smoothstep) from the centre's x to the anchor's.
            t = np.clip(1.0 - p[:, 0] / self.ring_anchor, 0.0, 1.0)
            w = w * t * t * (3.0 - 2.0 * t)
        return w

    def field(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(v, c)`` as for :meth:`LinearMuscle.field`; c is the radial (in-plane) part of the squeeze (and of the
        orbital ring's pull, when there is one)."""
        p = points - self.centre
        lx, ly, lz = self.semi_axes
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        rho = np.hypot(x, y)
        f = 1.0 - np.sqrt((x / lx) ** 2 + (y / ly) ** 2 + (z / lz) ** 2)
        inside = (f >= 0) & (rho > 0)
        f = np.where(inside, f, 0.0)
        safe_rho = np.where(inside, rho, 1.0)
        reach = np.maximum(safe_rho, self.core)       # the published form: |p|; inside the core: the core
        v = np.zeros_like(p)
        v[:, 0] = -f * lx * x / reach * self.x_squeeze
        v[:, 1] = -f * ly * y / reach
        v[:, 2] = f * self.push
        c = np.where(inside, (v[:, 0] * x + v[:, 1] * y) / safe_rho**2, 0.0)
        if self.ring_pull:
            pull = self.ring_pull * self.ring_weight(points)
            v -= pull[:, None] * p          # toward the centre, by that fraction of the 3D distance
            c = c - pull                    # its in-plane radial part: exactly -pull of the in-plane distance
        return v, c

    def apply(self, points: np.ndarray, contraction: float, guard_floor: float | None = None) -> np.ndarray:
        """The sphincter acting alone on ``points`` (N, 3); a new array."""
        v, c = self.field(points)
        return points + _phi(contraction, c, guard_floor)[:, None] * v


def _phi(k: float, c: np.ndarray, guard_floor: float | None) -> np.ndarray:
    """Guarded multiple of ``v`` for contraction ``k`` (module docstring); ``k`` where the guard is off or inert."""
    if guard_floor is None:
        return np.full_like(c, k)
    scale = 1.0 + k * c
    guarded = guard(scale, guard_floor)
    if guarded is scale:
        return np.full_like(c, k)
    return _guarded_factors(k, c, guarded)


def _guarded_factors(k, c: np.ndarray, guarded: np.ndarray) -> np.ndarray:
    """Each point's multiple of its field for contraction ``k`` where the guard acts: ``(guarded - 1) / c`` from the
    guarded scales ``guard(1 + k c)``, and ``k`` where the collapse coefficient ``c`` is 0."""
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (guarded - 1.0) / c
    return np.where(c != 0.0, out, k)


@dataclass(frozen=True, eq=False)
class JawRotation:
    """The jaw: a rotation of the lower face about a hinge axis, each vertex by its weight times the angle.

    Attributes:
        pivot: (3,) a point on the hinge axis.
        axis: (3,) hinge direction (normalised here); a positive angle opens the mouth.
        low, high: the declared valid opening range, radians.
    """

    name: str
    pivot: np.ndarray
    axis: np.ndarray
    low: float = 0.0
    high: float = 0.4
    kind = "jaw"

    def __post_init__(self):
        object.__setattr__(self, "pivot", _vec3(self.pivot, f"{self.name}: pivot"))
        object.__setattr__(self, "axis", _unit_vec3(self.axis, f"{self.name}: axis"))
        low, high = _check_range(self.name, self.low, self.high)
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    def rotate(self, points: np.ndarray, angles: np.ndarray) -> np.ndarray:
        """Each of ``points`` (N, 3) rotated about the hinge by its own angle ``angles`` (N,) (Rodrigues)."""
        rel = points - self.pivot
        a = self.axis
        cos, sin = np.cos(angles)[:, None], np.sin(angles)[:, None]
        cross = np.cross(a, rel)
        along = (rel @ a)[:, None] * a
        return self.pivot + rel * cos + cross * sin + along * (1.0 - cos)


@dataclass(frozen=True, eq=False)
class JawSlide:
    """A translation of the jaw's region: protrusion or a lateral shift, the other ways a mandible moves.

    Each vertex moves by its jaw weight times the contraction along ``direction`` (normalised here); the
    contraction is a length in rig units. It is a channel like a muscle's (listed with the muscles, before the
    jaw's rotation, which then turns the slid points with the rest), linear in its contraction and never guarded.
    """

    name: str
    direction: np.ndarray
    low: float = -5.0
    high: float = 5.0
    kind = "slide"

    def __post_init__(self):
        object.__setattr__(self, "direction", _unit_vec3(self.direction, f"{self.name}: direction"))
        low, high = _check_range(self.name, self.low, self.high)
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    def field(self, points: np.ndarray, jaw_weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(v, c)``: v = jaw weight x direction per unit contraction, c = 0 (nothing to collapse toward)."""
        w = np.asarray(jaw_weights, dtype=np.float64).reshape(len(points))
        return w[:, None] * self.direction, np.zeros(len(points))


@dataclass(frozen=True, eq=False)
class TissueRegion:
    """A region of soft tissue moved as a whole: what no muscle pulling skin toward a bone produces.

    Three facial actions move tissue this way and every face rig has them (FACS AU 33-35 cheek blow, puff and
    suck; AU 6's bunching of the cheek's fat pad; AU 18/22's lips pushed forward). Air pressure in the mouth
    pushes the cheek's wall outward from the mouth's cavity; the malar fat pad, squeezed by orbicularis oculi's
    orbital part and zygomatic major, rides up over the cheekbone and bulges forward; orbicularis oris' marginal
    part everts the lips forward. Model: a smooth weight ``w = (1 - r^2)^2`` over the ellipsoid ``centre``,
    ``semi_axes`` (r its elliptic radius; 0 outside) times a displacement ``direction + outward * u(p)``, u(p) the
    unit vector from ``source`` to the point, scaled so that one unit of contraction moves the centre 1 rig unit.
    Linear in the contraction and never guarded (it pulls toward no point). A negative contraction moves the
    tissue the other way (the cheeks sucked in, the lips rolled in).

    Attributes:
        name: channel name.
        centre: (3,) the region's centre (on the skin).
        semi_axes: (3,) the ellipsoid's semi-axes, rig units.
        direction: (3,) the fixed part of the displacement (may be zero).
        outward: weight of the part pointing away from ``source``.
        source: (3,) the point the outward part points away from (the mouth's cavity, the head's inside).
        low, high: the declared valid range (rig units moved at the centre).
    """

    name: str
    centre: np.ndarray
    semi_axes: np.ndarray
    direction: np.ndarray = (0.0, 0.0, 0.0)
    outward: float = 0.0
    source: np.ndarray = (0.0, 0.0, 0.0)
    low: float = 0.0
    high: float = 10.0
    kind = "region"

    def __post_init__(self):
        object.__setattr__(self, "centre", _vec3(self.centre, f"{self.name}: centre"))
        axes = _vec3(self.semi_axes, f"{self.name}: semi_axes")
        if not (axes > 0).all():
            raise UsageError(f"{self.name}: semi_axes must be > 0, got {self.semi_axes!r}")
        object.__setattr__(self, "semi_axes", axes)
        object.__setattr__(self, "direction", _vec3(self.direction, f"{self.name}: direction"))
        object.__setattr__(self, "source", _vec3(self.source, f"{self.name}: source"))
        outward = float(self.outward)
        if not math.isfinite(outward):
            raise UsageError(f"{self.name}: outward must be finite, got {self.outward!r}")
        object.__setattr__(self, "outward", outward)
        if np.linalg.norm(self._raw(self.centre[None])[0]) < 1e-9:
            raise UsageError(f"{self.name}: the region does not move its centre (zero direction and outward part)")
        low, high = _check_range(self.name, self.low, self.high)
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    def _raw(self, points: np.ndarray) -> np.ndarray:
        away = points - self.source
        norm = np.linalg.norm(away, axis=1, keepdims=True)
        away = np.divide(away, norm, out=np.zeros_like(away), where=norm > 0)
        return self.direction[None] + self.outward * away

    def weight(self, points: np.ndarray) -> np.ndarray:
        """(N,) the region's smooth weight at ``points`` (1 at the centre, 0 on and beyond the ellipsoid)."""
        r2 = np.sum(((np.asarray(points, dtype=np.float64) - self.centre) / self.semi_axes) ** 2, axis=1)
        return np.where(r2 < 1.0, (1.0 - r2) ** 2, 0.0)

    def field(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(v, c)``: v the displacement per unit contraction, c = 0 (nothing to collapse toward)."""
        points = np.asarray(points, dtype=np.float64)
        scale = 1.0 / np.linalg.norm(self._raw(self.centre[None])[0])
        return self.weight(points)[:, None] * self._raw(points) * scale, np.zeros(len(points))

    def apply(self, points: np.ndarray, k: float, guard_floor=None) -> np.ndarray:
        """``points`` moved by contraction ``k`` (the sequential form's step; unguarded, it is linear)."""
        return points + k * self.field(points)[0]


Muscle = LinearMuscle | SphincterMuscle | JawSlide | TissueRegion


@dataclass(frozen=True, eq=False)
class SurfacePoints:
    """Named points on a mesh, each a barycentric blend of three vertices (markers, landmarks).

    Attributes:
        names: K names.
        vertices: (K, 3) int vertex indices.
        weights: (K, 3) float blend weights (each row sums to 1).
        regions: K region names ("" where none is given).
    """

    names: tuple[str, ...]
    vertices: np.ndarray
    weights: np.ndarray
    regions: tuple[str, ...] = ()
    description: str = ""

    def __post_init__(self):
        names = tuple(str(n) for n in self.names)
        vertices = np.asarray(self.vertices, dtype=np.int64).reshape(len(names), 3)
        weights = np.asarray(self.weights, dtype=np.float64).reshape(len(names), 3)
        regions = tuple(str(r) for r in self.regions) or ("",) * len(names)
        if len(regions) != len(names):
            raise UsageError(f"{len(names)} point names but {len(regions)} regions")
        if len(set(names)) != len(names):
            raise UsageError("duplicate point names")
        if not np.allclose(weights.sum(axis=1), 1.0, atol=1e-6):
            raise UsageError("surface point weights must sum to 1")
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "weights", weights)
        object.__setattr__(self, "regions", regions)

    def positions(self, mesh_vertices: np.ndarray) -> np.ndarray:
        """(K, 3) the points on a mesh with these vertex positions (V, 3)."""
        return np.einsum("kj,kjd->kd", self.weights, mesh_vertices[self.vertices])

    def subset(self, names) -> "SurfacePoints":
        index = {n: i for i, n in enumerate(self.names)}
        idx = [index[n] for n in names]
        return SurfacePoints(tuple(names), self.vertices[idx], self.weights[idx],
                             tuple(self.regions[i] for i in idx), self.description)


class _SparseFieldSums:
    """A whole face's muscle sums over the fields' nonzeros, term for term the dense sums' (a zero term adds
    nothing, and each point's terms are added in channel order as the dense sums add them: bit for bit for finite
    contractions, tests/core/test_muscles.py; a NaN contraction makes its own muscle's patch NaN, where the dense
    sums' 0 x NaN made the whole face NaN).

    ``summed(k)``: the displacement ``sum_m k_m v_m`` by the fields with their corrections (only where
    ``fields`` is not None: those fields are at most ``SPARSE_DENSITY`` nonzero). ``guarded(k, floor)``: by the
    muscles' own fields, each point's factor the collapse guard's where the guard acts (computed only where a
    muscle's collapse coefficient is not 0; elsewhere the factor is the contraction), without the corrections."""

    def __init__(self, field: "MuscleField"):
        m, n = field.collapse.shape
        flat = field.directions.reshape(m, n * 3).T
        self.shape = field.points.shape
        self.rows = n * 3
        #: (3N, M) the fields with their corrections, compressed, or None where too dense to gain.
        self.fields = None
        if np.count_nonzero(flat) <= SPARSE_DENSITY * flat.size:
            self.fields = scipy.sparse.csr_matrix(flat)
        own = scipy.sparse.csr_matrix(field._own.reshape(m, n * 3).T)
        own.sort_indices()
        # Index arrays of one type, as the compiled sum's one variant takes them (compiled.warm_up compiles it).
        self.indptr, self.own = own.indptr.astype(np.intp), own.data
        self.muscle_of = own.indices.astype(np.intp)                                   # each entry's channel
        #: Each entry's row (a point's coordinate) ...
        self.row_of = np.repeat(np.arange(n * 3), np.diff(own.indptr)).astype(np.intp)
        point_of = self.row_of // 3                                                    # ... and its point
        self.collapse_muscle, collapse_point = np.nonzero(field.collapse)
        self.collapse = field.collapse[self.collapse_muscle, collapse_point]
        where = np.full((m, n), -1, dtype=np.intp)
        where[self.collapse_muscle, collapse_point] = np.arange(len(self.collapse))
        #: Each entry's index among the nonzero collapse coefficients, or -1 (its factor is the contraction).
        self.entry_collapse = where[self.muscle_of, point_of]
        self.no_collapse = np.full(len(self.own), -1, dtype=np.intp)

    def summed(self, k: np.ndarray) -> np.ndarray:
        return (self.fields @ k).reshape(self.shape)

    def of_muscles(self, chosen: np.ndarray) -> "_SparseFieldSums":
        """These sums restricted to the ``chosen`` (M,) muscles' own fields: ``guarded`` then sums only their
        entries (a face along a segment where the guard acts on a few muscles only)."""
        part = object.__new__(_SparseFieldSums)
        keep = chosen[self.muscle_of]
        part.shape, part.rows, part.fields = self.shape, self.rows, None
        counts = np.bincount(self.row_of[keep], minlength=self.rows)
        part.indptr = np.concatenate(([0], np.cumsum(counts))).astype(np.intp)
        part.row_of = self.row_of[keep]
        part.own = np.ascontiguousarray(self.own[keep])
        part.muscle_of = np.ascontiguousarray(self.muscle_of[keep])
        # Their collapse coefficients only (the guard's factors are computed for those), renumbered.
        kept = chosen[self.collapse_muscle]
        renumbered = np.cumsum(kept) - 1
        part.collapse_muscle, part.collapse = self.collapse_muscle[kept], self.collapse[kept]
        entry = self.entry_collapse[keep]
        part.entry_collapse = np.ascontiguousarray(np.where(entry >= 0, renumbered[entry], -1), dtype=np.intp)
        part.no_collapse = np.full(len(part.own), -1, dtype=np.intp)
        return part

    def plain(self, k: np.ndarray) -> np.ndarray:
        """``sum_m k_m v_m`` over the muscles' own fields (no guard, no corrections), over their nonzeros."""
        k = np.array(k, dtype=np.float64)
        out = np.empty(self.rows)
        _guarded_row_sums(self.indptr, self.own, self.muscle_of, self.no_collapse, k, np.zeros(1), out)
        return out.reshape(self.shape)

    def guarded(self, k: np.ndarray, floor: float) -> np.ndarray:
        # The same element-wise steps as on the dense (M, N) scales, on the nonzero coefficients only. ``k`` copied:
        # a read-only or strided view would make the compiled sum compile a variant of its own on this call.
        k = np.array(k, dtype=np.float64)
        phi = (guard(1.0 + k[self.collapse_muscle] * self.collapse, floor) - 1.0) / self.collapse
        out = np.empty(self.rows)
        _guarded_row_sums(self.indptr, self.own, self.muscle_of, self.entry_collapse, k, phi, out)
        return out.reshape(self.shape)


@njit(cache=True)
def _guarded_row_sums(indptr, own, muscle_of, entry_collapse, k, phi, out):
    """``out[i]``: the sum over compressed row i's entries (in column order, from 0) of the entry's field value
    times its factor: the guard's ``phi`` where it has a collapse coefficient, else its muscle's contraction."""
    for i in range(out.shape[0]):
        acc = 0.0
        for j in range(indptr[i], indptr[i + 1]):
            c = entry_collapse[j]
            acc += own[j] * (phi[c] if c >= 0 else k[muscle_of[j]])
        out[i] = acc


def _channel_sum(k: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """``sum_m k_m flat[m]`` for (M,) ``k`` and (M, P) ``flat``, compiled: each column's terms added in channel
    order from 0, as numpy's ``einsum("m,mk->k")`` adds them (the same bits, tests/core/test_muscles.py), in about
    a quarter less time on a whole face's dense fields (0.11 against 0.155 ms, docs/performance.md)."""
    out = np.empty(flat.shape[1])
    _channel_sum_into(np.ascontiguousarray(k, dtype=np.float64), np.ascontiguousarray(flat, dtype=np.float64), out)
    return out


@njit(cache=True)
def _channel_sum_into(k, flat, out):
    n = flat.shape[1]
    for j in range(n):
        out[j] = 0.0
    for m in range(flat.shape[0]):
        km = k[m]
        for j in range(n):
            out[j] += km * flat[m, j]


@njit(cache=True)
def _turn_about_hinge(points, turning, weights, angle, pivot, axis, out):
    """``out``: ``points`` (N, 3) with those listed in ``turning`` turned about the hinge (``pivot``, unit ``axis``)
    by ``weights[i] * angle`` as :meth:`JawRotation.rotate` turns them (Rodrigues, its terms in its order), the
    others ``pivot + (p - pivot)`` (the rotation by 0)."""
    for i in range(points.shape[0]):
        for d in range(3):
            out[i, d] = pivot[d] + (points[i, d] - pivot[d])
    a0, a1, a2 = axis[0], axis[1], axis[2]
    for j in range(turning.shape[0]):
        i = turning[j]
        theta = weights[i] * angle
        cos, sin = np.cos(theta), np.sin(theta)
        r0, r1, r2 = points[i, 0] - pivot[0], points[i, 1] - pivot[1], points[i, 2] - pivot[2]
        along = r0 * a0 + r1 * a1 + r2 * a2
        out[i, 0] = pivot[0] + r0 * cos + (a1 * r2 - a2 * r1) * sin + along * a0 * (1.0 - cos)
        out[i, 1] = pivot[1] + r1 * cos + (a2 * r0 - a0 * r2) * sin + along * a1 * (1.0 - cos)
        out[i, 2] = pivot[2] + r2 * cos + (a0 * r1 - a1 * r0) * sin + along * a2 * (1.0 - cos)


class MuscleField:
    """The summed forward model precomputed at fixed rest points.

    ``deform(q)`` for contractions q (C,) in channel order (muscles, then the jaw if any) returns the points moved:
    ``P + sum_i phi_i(q_i) v_i`` (muscles only where ``deformable``), then rotated about the jaw hinge by
    ``jaw_weights * q_jaw``.

    Args:
        muscles: the rig's muscles, in channel order.
        points: (N, 3) rest positions.
        deformable: (N,) bool, points the muscles may move (default all).
        jaw: the jaw, or None.
        jaw_weights: (N,) weight of the jaw rotation at each point (needed with ``jaw``).
        guard_floor: the collapse guard's floor, or None for the unguarded formula.
        corrections: (M, N, 3) displacement per unit contraction added to each muscle's own (a performer's rig
            adaptation, :mod:`streamer.core.adaptation`), or None. They move no point toward a muscle's fixed
            point, so they leave the collapse coefficients alone.
    """

    def __init__(self, muscles, points, deformable=None, jaw=None, jaw_weights=None, guard_floor=GUARD_FLOOR,
                 corrections=None):
        points = np.asarray(points, dtype=np.float64)
        n = points.shape[0]
        self.points = points
        self.muscles = tuple(muscles)
        self.jaw = jaw
        self.guard_floor = guard_floor
        mask = np.ones(n, bool) if deformable is None else np.asarray(deformable, bool)
        vs = np.zeros((len(self.muscles), n, 3))
        cs = np.zeros((len(self.muscles), n))
        for i, muscle in enumerate(self.muscles):
            if muscle.kind == "slide":
                # The jaw's slides move what its rotation moves (by the jaw weights), skin or not.
                if jaw_weights is None:
                    raise UsageError(f"{muscle.name}: a jaw slide needs the jaw's weights")
                vs[i], cs[i] = muscle.field(points, jaw_weights)
                continue
            v, c = muscle.field(points)
            vs[i] = np.where(mask[:, None], v, 0.0)
            cs[i] = np.where(mask, c, 0.0)
        # The guard scales the muscles' own fields only: a correction is not a pull toward a fixed point.
        self._own = vs
        self._corrections = None
        if corrections is not None:
            corrections = np.asarray(corrections, dtype=np.float64)
            if corrections.shape != vs.shape:
                raise UsageError(f"corrections must be {vs.shape} (muscles, points, 3), got {corrections.shape}")
            self._corrections = corrections
            vs = vs + corrections
        #: (M, N, 3) displacement per unit contraction (with the corrections); (M, N) collapse coefficients.
        self.directions = vs
        self._flat_directions = None
        self._sparse_sums = None
        self._jaw_moved = None
        self.collapse = cs
        # Each muscle's smallest and largest collapse coefficient: 1 + k c is monotone in c for a given k (under
        # rounding too), so these two give the smallest scale over all points without forming the (M, N) scales.
        self._collapse_ends = ((cs.min(axis=1), cs.max(axis=1)) if cs.shape[1] else
                               (np.zeros(len(cs)), np.zeros(len(cs))))
        if jaw is not None:
            if jaw_weights is None:
                raise UsageError("a jaw needs per-point jaw weights")
            self.jaw_weights = np.asarray(jaw_weights, dtype=np.float64).reshape(n)
        else:
            self.jaw_weights = None
        self.n_channels = len(self.muscles) + (jaw is not None)
        #: Whether the guard acted at the last :meth:`deform_with_jacobian` (its Jacobian then differs).
        self.guard_active = False

    def _muscle_part(self, q: np.ndarray, jacobian: bool = False):
        """(N, 3) displaced points before the jaw, and (M, N) the guard's slope for the Jacobian (None where the
        guard is inert; without ``jacobian``, always None: :meth:`deform` has no use for it)."""
        m = len(self.muscles)
        k = q[:m]
        whole_face = self._whole_face_sums()
        if self.guard_floor is None or self._guard_inert(k):  # the common case inside the declared ranges
            # Every point's factor is its channel's contraction, so one sum over the channels of the flattened
            # fields (on a whole face over their nonzeros, when they are sparse enough): the same sums as over
            # broadcast (M, N) factors (bit for bit on the shipped rig, 300 random contractions), in a third less
            # time; not BLAS, whose threads cost more than they save on one face when the machine is busy.
            return self.points + self._linear_sum(k), None
        slope = None
        if whole_face is not None and not jacobian:
            moved = self.points + whole_face.guarded(k, self.guard_floor)
        else:
            scale = 1.0 + k[:, None] * self.collapse
            phi = _guarded_factors(k[:, None], self.collapse, guard(scale, self.guard_floor))
            moved = self.points + np.einsum("mn,mnd->nd", phi, self._own)
            if jacobian:
                slope = guard_slope(scale, self.guard_floor)
        if self._corrections is not None:
            if whole_face is not None:
                moved = moved + _channel_sum(k, self._corrections.reshape(m, -1)).reshape(moved.shape)
            else:
                moved = moved + np.einsum("m,mnd->nd", k, self._corrections)
        return moved, slope

    def _whole_face_sums(self):
        """The sums over the fields' nonzeros (:class:`_SparseFieldSums`) for a field on a whole face, or None."""
        if self.points.shape[0] < SPARSE_FROM_POINTS:
            return None
        if self._sparse_sums is None:
            self._sparse_sums = _SparseFieldSums(self)
        return self._sparse_sums

    def _guard_acting(self, k: np.ndarray) -> np.ndarray:
        """(M,) bool: the muscles at least one of whose scales ``1 + k_m c_mn`` is below the guard's knee (from
        each muscle's two extreme coefficients, as :meth:`_guard_inert`)."""
        low, high = self._collapse_ends
        knee = 2.0 * self.guard_floor
        # Each end tested on its own (not their minimum, which would carry a NaN through: an infinite contraction
        # times a zero coefficient), as the guard tests every scale.
        return (1.0 + k * low < knee) | (1.0 + k * high < knee)

    def _guard_inert(self, k: np.ndarray) -> bool:
        """Whether :func:`guard` leaves every scale ``1 + k_m c_mn`` as it is (none below its knee): the scales at
        each muscle's two extreme coefficients decide it exactly, in 2 M operations instead of M N."""
        return not self._guard_acting(k).any()

    def deform(self, contractions) -> np.ndarray:
        """(N, 3) the points at ``contractions`` (C,)."""
        q = np.asarray(contractions, dtype=np.float64)
        moved, _ = self._muscle_part(q)
        return self._turned(moved, q)

    def deform_adding(self, contractions, displacement) -> np.ndarray:
        """(N, 3) the points at ``contractions`` (C,) with ``displacement`` (N, 3) added to the muscles' part
        before the jaw turns it, as a correction is added (a share of one, for
        :func:`~streamer.core.adaptation.intact_corrections`)."""
        q = np.asarray(contractions, dtype=np.float64)
        moved, _ = self._muscle_part(q)
        return self._turned(moved + np.asarray(displacement, dtype=np.float64), q)

    def along(self, contractions, step):
        """A face deformed cheaply along a segment of contractions: ``at(c, g)``, the points at ``c`` (C,) when
        ``c`` is ``contractions - g * step`` (g in [0, 1]), the same as :meth:`deform`'s to rounding; None on a
        field of fewer than ``SPARSE_FROM_POINTS`` points (its sums are cheap) or for contractions that are not
        finite.

        What is linear in the contractions is summed twice here, at the start and for the step, and combined
        at each face (``A - g B``) instead of being summed over every channel's field again. A muscle the collapse
        guard leaves alone at both ends of the segment is left alone all along it (each scale ``1 + k c`` is
        linear in g, and rounding keeps it monotone), so its part is linear; so are the corrections (the guard
        scales the muscles' own fields only). Only the own fields of the muscles the guard acts on (at either
        end) are summed with it at each face, over their nonzeros as :meth:`deform` sums them. Each face is then
        turned about the hinge by ``c``'s own jaw channel as :meth:`deform` turns it (tests/core/test_muscles.py
        compares the two, the guard inert and acting)."""
        q = np.asarray(contractions, dtype=np.float64)
        d = np.asarray(step, dtype=np.float64)
        m = len(self.muscles)
        far = q[:m] - d[:m]
        whole_face = self._whole_face_sums()
        if whole_face is None or not (np.isfinite(q).all() and np.isfinite(far).all()):
            return None
        if self.guard_floor is None or (self._guard_inert(q[:m]) and self._guard_inert(far)):
            start = self.points + self._linear_sum(q[:m])
            change = self._linear_sum(d[:m])

            def at(c, g: float) -> np.ndarray:
                return self._turned(start - float(g) * change, np.asarray(c, dtype=np.float64))

            return at
        # The muscles the guard acts on somewhere along the segment (at either end: each scale is linear in g) are
        # summed with it at each face, over their own fields' nonzeros; the others, and every muscle's
        # correction (the guard does not scale corrections), are linear along the segment.
        acting = self._guard_acting(q[:m]) | self._guard_acting(far)
        floor = self.guard_floor
        guarded = whole_face.of_muscles(acting)
        # Every channel's linear sum, less the acting muscles' own fields' (sparse), is the linear part. (``guarded``
        # holds the acting muscles' entries only: the other channels' contractions are never read there.)
        start = self.points + self._linear_sum(q[:m]) - guarded.plain(q[:m])
        change = self._linear_sum(d[:m]) - guarded.plain(d[:m])

        def at_guarded(c, g: float) -> np.ndarray:
            c = np.asarray(c, dtype=np.float64)
            return self._turned(start - float(g) * change + guarded.guarded(c[:m], floor), c)

        return at_guarded

    def _linear_sum(self, k: np.ndarray) -> np.ndarray:
        """(N, 3) ``sum_m k_m v_m`` over the fields with their corrections (the muscles' part where the guard is
        inert), the way :meth:`_muscle_part` sums it."""
        whole_face = self._whole_face_sums()
        if whole_face is not None and whole_face.fields is not None:
            return whole_face.summed(k)
        flat = self._flat_directions
        if flat is None:
            flat = self._flat_directions = self.directions.reshape(len(self.muscles), self.points.size)
        return _channel_sum(k, flat).reshape(self.points.shape)

    def _turned(self, moved: np.ndarray, q: np.ndarray) -> np.ndarray:
        """``moved`` (N, 3) turned about the hinge by the jaw channel of ``q`` (as it is when the jaw is shut)."""
        if self.jaw is not None and q[-1] != 0.0:
            if self.points.shape[0] < SPARSE_FROM_POINTS:
                return self.jaw.rotate(moved, self.jaw_weights * q[-1])
            # The turn computed only where the jaw moves a point (a point of jaw weight 0 turns by the angle 0,
            # which :meth:`JawRotation.rotate` makes pivot + (p - pivot)), compiled: for a finite angle the same bits
            # as the rotation of every point (tests/core/test_muscles.py).
            if self._jaw_moved is None:
                self._jaw_moved = (np.flatnonzero(self.jaw_weights != 0.0), np.ascontiguousarray(self.jaw_weights),
                                   np.array(self.jaw.pivot), np.array(self.jaw.axis))
            turning, weights, pivot, axis = self._jaw_moved
            turned = np.empty_like(moved)
            _turn_about_hinge(moved, turning, weights, float(q[-1]), pivot, axis, turned)
            return turned
        return moved

    def deform_dense(self, contractions) -> np.ndarray:
        """:meth:`deform` with every term dense, as the docstring writes the model: where the collapse guard is
        inert, each channel's field (with its correction) times its contraction; where it acts, each point's
        factor the guard's (the contraction where the muscle's collapse coefficient is 0) times the muscle's own
        field, plus the contraction times the correction; summed over the channels at every point, then every point
        turned about the hinge by its own angle. The reference the whole face's sums over the nonzeros are tested
        (bit for bit) and benchmarked (``tools/bench_deform.py``) against."""
        q = np.asarray(contractions, dtype=np.float64)
        m = len(self.muscles)
        k = q[:m, None]
        scale = 1.0 + k * self.collapse
        guarded = scale if self.guard_floor is None else guard(scale, self.guard_floor)
        if guarded is scale:
            # As the dense sums were before the sums over the nonzeros: one sum over the flattened fields.
            flat = self.directions.reshape(m, self.points.size)
            moved = self.points + np.einsum("m,mk->k", q[:m], flat).reshape(self.points.shape)
        else:
            phi = _guarded_factors(k, self.collapse, guarded)
            moved = self.points + np.einsum("mn,mnd->nd", phi, self._own)
            if self._corrections is not None:
                moved = moved + np.einsum("m,mnd->nd", q[:m], self._corrections)
        if self.jaw is not None and q[-1] != 0.0:
            moved = self.jaw.rotate(moved, self.jaw_weights * q[-1])
        return moved

    def deform_with_jacobian(self, contractions) -> tuple[np.ndarray, np.ndarray]:
        """``(points (N, 3), jacobian (N, 3, C))`` at ``contractions`` (C,)."""
        q = np.asarray(contractions, dtype=np.float64)
        moved, slope = self._muscle_part(q, jacobian=True)
        self.guard_active = slope is not None
        if slope is None:
            cols = self.directions
        else:
            cols = self._own * slope[:, :, None]
            if self._corrections is not None:
                cols = cols + self._corrections
        jac = np.empty((moved.shape[0], 3, self.n_channels))
        m = len(self.muscles)
        if self.jaw is None:
            jac[:, :, :m] = cols.transpose(1, 2, 0)
            return moved, jac
        angles = self.jaw_weights * q[-1]
        if q[-1] != 0.0:
            moved = self.jaw.rotate(moved, angles)
            # The rotation is linear in the point it rotates: apply it to each muscle's column.
            a = self.jaw.axis
            cos, sin = np.cos(angles)[None, :, None], np.sin(angles)[None, :, None]
            along = (cols @ a)[:, :, None] * a
            cols = cols * cos + np.cross(a, cols) * sin + along * (1.0 - cos)
        jac[:, :, :m] = cols.transpose(1, 2, 0)
        jac[:, :, m] = self.jaw_weights[:, None] * np.cross(self.jaw.axis, moved - self.jaw.pivot)
        return moved, jac

    def basis(self) -> np.ndarray:
        """(N, 3, C) the linearised displacement basis at rest (Jacobian at zero contraction)."""
        return self.deform_with_jacobian(np.zeros(self.n_channels))[1]


@dataclass(frozen=True, eq=False)
class Rig:
    """A face rig: a mesh, its muscles and jaw, landmarks, marker sets and expression presets.

    Attributes:
        name: the rig's name.
        vertices: (V, 3) rest positions, in ``units``.
        triangles: (F, 3) int vertex indices, counter-clockwise seen from outside unless the rig says otherwise.
        muscles: linear muscles, sphincters, jaw slides and tissue regions, in channel order.
        jaw: the jaw rotation (its channel comes last), or None.
        jaw_weights: (V,) jaw weight per vertex (zeros without a jaw).
        deformable: (V,) bool, vertices the muscles move (eyeballs, teeth: False).
        landmarks: named surface points.
        marker_sets: name -> :class:`SurfacePoints` with regions.
        expressions: name -> {channel: contraction} presets.
        units: length unit of the mesh.
        corrections: (M, V, 3) per muscle (the jaw's rotation has none) a displacement per unit contraction added
            to the muscle's own at every vertex, or None (the rig as built). A performer's rig adaptation
            (:mod:`streamer.core.adaptation`) sets them; rig files never hold them.
    """

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    muscles: tuple
    jaw: JawRotation | None = None
    jaw_weights: np.ndarray | None = None
    deformable: np.ndarray | None = None
    landmarks: SurfacePoints | None = None
    marker_sets: dict = field(default_factory=dict)
    expressions: dict = field(default_factory=dict)
    units: str = "mm"
    description: str = ""
    meta: dict = field(default_factory=dict)
    corrections: np.ndarray | None = None

    def __post_init__(self):
        vertices = np.asarray(self.vertices, dtype=np.float64)
        triangles = np.asarray(self.triangles, dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.isfinite(vertices).all():
            raise UsageError(f"rig {self.name}: vertices must be finite (V, 3), got {vertices.shape}")
        if triangles.ndim != 2 or triangles.shape[1] != 3:
            raise UsageError(f"rig {self.name}: triangles must be (F, 3), got {triangles.shape}")
        if triangles.size and (triangles.min() < 0 or triangles.max() >= len(vertices)):
            raise UsageError(f"rig {self.name}: a triangle names a vertex that does not exist")
        n = len(vertices)
        jaw_weights = np.zeros(n) if self.jaw_weights is None else np.asarray(self.jaw_weights, np.float64)
        deformable = np.ones(n, bool) if self.deformable is None else np.asarray(self.deformable, bool)
        if jaw_weights.shape != (n,) or deformable.shape != (n,):
            raise UsageError(f"rig {self.name}: jaw_weights and deformable need one value per vertex")
        if self.jaw is None and any(m.kind == "slide" for m in self.muscles):
            raise UsageError(f"rig {self.name}: jaw slides need a jaw (its weights say what slides)")
        names = [m.name for m in self.muscles] + ([self.jaw.name] if self.jaw is not None else [])
        if len(set(names)) != len(names):
            raise UsageError(f"rig {self.name}: duplicate channel names")
        for set_name, points in self.marker_sets.items():
            if points.vertices.size and points.vertices.max() >= n:
                raise UsageError(f"rig {self.name}: marker set {set_name} names a vertex that does not exist")
        for expr, values in self.expressions.items():
            unknown = set(values) - set(names)
            if unknown:
                raise UsageError(f"rig {self.name}: expression {expr} names unknown channels {sorted(unknown)}")
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "triangles", triangles)
        object.__setattr__(self, "muscles", tuple(self.muscles))
        object.__setattr__(self, "jaw_weights", jaw_weights)
        object.__setattr__(self, "deformable", deformable)
        if self.corrections is not None:
            corrections = np.asarray(self.corrections, dtype=np.float64)
            if corrections.shape != (len(self.muscles), n, 3) or not np.isfinite(corrections).all():
                raise UsageError(f"rig {self.name}: corrections must be finite ({len(self.muscles)}, {n}, 3), "
                                 f"got {corrections.shape}")
            object.__setattr__(self, "corrections", corrections)

    @property
    def channels(self) -> tuple[str, ...]:
        """Contraction channel names: the muscles in order, then the jaw."""
        return tuple(m.name for m in self.muscles) + ((self.jaw.name,) if self.jaw is not None else ())

    @cached_property
    def ranges(self) -> np.ndarray:
        """(C, 2) declared valid range [low, high] of each channel, read-only (made once: every whole-face
        deformation clips to it)."""
        parts = list(self.muscles) + ([self.jaw] if self.jaw is not None else [])
        ranges = np.array([[p.low, p.high] for p in parts], dtype=np.float64)
        ranges.setflags(write=False)
        return ranges

    def contraction_vector(self, values: dict) -> np.ndarray:
        """(C,) contractions from a {channel: value} mapping (absent channels are zero)."""
        index = {c: i for i, c in enumerate(self.channels)}
        q = np.zeros(len(index))
        for name, value in values.items():
            if name not in index:
                raise UsageError(f"rig {self.name} has no channel {name!r}")
            q[index[name]] = value
        return q

    def field_at(self, points, deformable=None, jaw_weights=None, guard_floor=GUARD_FLOOR) -> MuscleField:
        """A :class:`MuscleField` of this rig's muscles at arbitrary rest points (N, 3), without
        :attr:`corrections` (they live on the vertices; use :meth:`field_on` there)."""
        return MuscleField(self.muscles, points, deformable=deformable, jaw=self.jaw,
                           jaw_weights=jaw_weights if self.jaw is not None else None, guard_floor=guard_floor)

    def field_on(self, vertex_ids=None, guard_floor=GUARD_FLOOR) -> MuscleField:
        """The summed model on the vertices ``vertex_ids`` (all when None), with the rig's corrections."""
        ids = slice(None) if vertex_ids is None else np.asarray(vertex_ids, dtype=np.int64)
        return MuscleField(self.muscles, self.vertices[ids], deformable=self.deformable[ids], jaw=self.jaw,
                           jaw_weights=self.jaw_weights[ids] if self.jaw is not None else None,
                           guard_floor=guard_floor,
                           corrections=None if self.corrections is None else self.corrections[:, ids])

    @cached_property
    def mesh_field(self) -> MuscleField:
        """The summed model on every vertex (built on first use)."""
        return self.field_on()

    def deform(self, contractions) -> np.ndarray:
        """(V, 3) vertices at ``contractions`` (C,), summed form with the collapse guard."""
        q = self._check_contractions(contractions)
        return self.mesh_field.deform(q)

    def deform_sequential(self, contractions, guard_floor: float | None = None) -> np.ndarray:
        """(V, 3) the book's form: each muscle in channel order acts on the face the previous one left, then the
        jaw. ``guard_floor=None`` (default) is the book's formula exactly. :attr:`corrections`, if any, are added
        with each muscle's step."""
        q = self._check_contractions(contractions)
        points = self.vertices.copy()
        mask = self.deformable
        for i, (muscle, k) in enumerate(zip(self.muscles, q)):
            if k == 0.0:
                continue
            if muscle.kind == "slide":
                points += float(k) * self.jaw_weights[:, None] * muscle.direction
            else:
                points[mask] = muscle.apply(points[mask], float(k), guard_floor)
            if self.corrections is not None:
                points += float(k) * self.corrections[i]
        if self.jaw is not None and q[-1] != 0.0:
            points = self.jaw.rotate(points, self.jaw_weights * q[-1])
        return points

    def marker_positions(self, contractions, marker_set: str) -> np.ndarray:
        """(K, 3) the markers of ``marker_set`` on the deformed mesh (summed form)."""
        return self.marker_set(marker_set).positions(self.deform(contractions))

    def marker_set(self, name: str) -> SurfacePoints:
        try:
            return self.marker_sets[name]
        except KeyError:
            known = ", ".join(self.marker_sets) or "none"
            raise UsageError(f"rig {self.name} has no marker set {name!r} (has: {known})") from None

    def _check_contractions(self, contractions) -> np.ndarray:
        q = np.asarray(contractions, dtype=np.float64).reshape(-1)
        if q.shape != (len(self.channels),):
            raise UsageError(f"rig {self.name} has {len(self.channels)} channels, got {q.shape[0]} contractions")
        return q
