"""Inverse muscle model: a frame of performer markers -> the rig's contractions, each inside its declared range.

For one frame the problem is ``min_q sum_k |x_k(q) - y_k|^2`` over the observed markers, with ``x_k(q)`` the rig's
marker points under contractions q (the summed Waters model, :class:`~streamer.core.muscles.MuscleField`, then the
jaw's rotation) and ``y_k`` the frame's markers carried into the rig's frame by the registration
(:mod:`streamer.core.registration`), subject to ``low <= q <= high``. Inside the declared ranges the muscles are
linear at the marker points (the rig is built so the collapse guard does not act there), so the problem is a
bounded linear least squares except for the jaw's rotation; Gauss-Newton handles that: linearise at the current
estimate, solve the bounded linear problem, repeat (usually one or two rounds; with the jaw shut it is exact in
one).

The bounded linear problem is a small convex box QP (about 22 unknowns), solved by projected Newton (Bertsekas):
variables on a bound that the gradient pushes outward are held, a Newton step on the rest is projected back into
the box with an Armijo backtrack; once the held set is the optimum's, the full step lands exactly on it. Each frame
starts from the previous frame's solution, so most frames need two or three steps even when several channels
move on or off their bounds (a primal active-set method changes one bound per step: three times as many steps
on the synthetic take). Gauss-Newton stops when a round moved the jaw by less than ``jaw_tolerance`` of its range
(the error left is of the order of that step times the jaw's curvature, 1e-4 of a range at the default). A tiny
ridge (relative to the normal matrix's scale) keeps nearly parallel muscle columns from wandering in the
directions the markers cannot see.

Everything that does not change from frame to frame is precomputed: the registration's Jacobians, the muscle
fields at the vertices that carry the markers, the blend of those vertices into marker points, and the channels'
scaling to [0, 1].
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.linalg.lapack import dposv as _dposv

from streamer.core.dense import REDUCE, cholesky, cholesky_substitute, dot as _dot
from streamer.core.muscles import GUARD_FLOOR, Rig
from streamer.core.registration import DEFAULT_STIFFNESS, register
from streamer.errors import MarkerMismatchError, UsageError

#: Ridge weight relative to the mean diagonal of the normal matrix (in range-normalised units).
DEFAULT_RIDGE = 1e-6


def _spd_solve(matrix, rhs):
    """``matrix^-1 rhs`` for a small symmetric positive definite matrix (LAPACK's dposv: a few microseconds,
    against about ten for numpy's general solver on 22 x 22); least squares if it is not positive definite."""
    _, x, info = _dposv(matrix, rhs)
    if info != 0:
        x = np.linalg.lstsq(matrix, rhs, rcond=None)[0]
    return x


def box_qp(hessian, gradient0, lower, upper, x0, working=None, max_steps=50, tol=1e-11):
    """``argmin 1/2 x^T H x + g^T x`` subject to ``lower <= x <= upper`` (H symmetric positive definite).

    Projected Newton (Bertsekas 1982) started at ``x0``: the variables sitting on a bound (within a small epsilon)
    that the gradient pushes outward are held; a Newton step on the others, projected back into the box, with an
    Armijo backtrack along the projection arc. Once the held set is the optimum's, the full step lands on the
    optimum, so a warm start from the previous frame typically needs two or three steps, however many channels
    change between resting on a bound and not. Stops when the projected gradient vanishes (relative ``tol``).
    ``working`` is accepted for interface stability and ignored (the held set is read off ``x``). Returns
    ``(x, held, steps)``: held is -1 / +1 for variables on their lower / upper bound at the end, else 0.
    """
    x = np.minimum(np.maximum(np.asarray(x0, dtype=np.float64), lower), upper)
    scale = tol * (1.0 + float(np.abs(gradient0).max()) + float(np.abs(hessian).max()))
    steps = 0
    grad = hessian @ x + gradient0
    while steps < max_steps:
        steps += 1
        projected = x - np.minimum(np.maximum(x - grad, lower), upper)
        gap = float(np.abs(projected).max())
        if gap <= scale:
            break
        eps = min(1e-3, gap)
        held = ((x <= lower + eps) & (grad > 0)) | ((x >= upper - eps) & (grad < 0))
        free = np.flatnonzero(~held)
        direction = np.zeros_like(x)
        if len(free):
            direction[free] = -_spd_solve(hessian.take(free, 0).take(free, 1), grad.take(free))
        direction[held] = -grad[held]          # held variables move (and are clipped) along the gradient
        value = 0.5 * x @ hessian @ x + gradient0 @ x
        alpha = 1.0
        for _ in range(30):
            trial = np.minimum(np.maximum(x + alpha * direction, lower), upper)
            change = trial - x
            trial_value = 0.5 * trial @ hessian @ trial + gradient0 @ trial
            if trial_value <= value + 1e-4 * float(grad @ change) + 1e-15 * abs(value):
                break
            alpha *= 0.5
        x = trial
        grad = hessian @ x + gradient0
    held = np.where(x <= lower, -1, np.where(x >= upper, 1, 0)).astype(np.int8)
    return x, held, steps


@njit(cache=True)
def _spd_solve_into(matrix, rhs, out, factor):
    """out <- matrix^-1 rhs for a small symmetric positive definite matrix, by Cholesky
    (:mod:`streamer.core.dense`); least squares if it is not positive definite, as :func:`_spd_solve`."""
    if cholesky(matrix, factor):
        cholesky_substitute(factor, rhs, out)
    else:
        out[:] = np.linalg.lstsq(np.ascontiguousarray(matrix), np.ascontiguousarray(rhs))[0]


@njit(cache=True, fastmath=REDUCE)
def _quadratic(hessian, gradient0, x):
    """1/2 x^T H x + g^T x."""
    n = x.size
    value = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += hessian[i, j] * x[j]
        value += 0.5 * x[i] * row + gradient0[i] * x[i]
    return value


@njit(cache=True, fastmath=REDUCE)
def _symmetric_product_into(hessian, x, gradient0, out):
    """out <- hessian x + gradient0 (a plain loop: at this size a BLAS call costs more than the arithmetic)."""
    n = x.size
    for i in range(n):
        value = gradient0[i]
        for j in range(n):
            value += hessian[i, j] * x[j]
        out[i] = value


@njit(cache=True)
def _box_qp_kernel(hessian, gradient0, lower, upper, x, max_steps, tol):
    """:func:`box_qp` compiled, in place on ``x`` (already inside the box); returns the steps taken. Its work
    arrays are made once a call (the free block and its factor in flat buffers reshaped to the free count)."""
    n = x.size
    g_max = 0.0
    h_max = 0.0
    for i in range(n):
        g_max = max(g_max, abs(gradient0[i]))
        for j in range(n):
            h_max = max(h_max, abs(hessian[i, j]))
    scale = tol * (1.0 + g_max + h_max)
    for i in range(n):
        x[i] = min(max(x[i], lower[i]), upper[i])
    grad = np.empty(n)
    _symmetric_product_into(hessian, x, gradient0, grad)
    direction = np.empty(n)
    trial = np.empty(n)
    free = np.empty(n, dtype=np.int64)
    sub_buffer = np.empty(n * n)
    factor_buffer = np.empty(n * n)
    rhs_buffer = np.empty(n)
    solved_buffer = np.empty(n)
    steps = 0
    while steps < max_steps:
        steps += 1
        gap = 0.0
        for i in range(n):
            gap = max(gap, abs(x[i] - min(max(x[i] - grad[i], lower[i]), upper[i])))
        if gap <= scale:
            break
        eps = min(1e-3, gap)
        n_free = 0
        for i in range(n):
            held = (x[i] <= lower[i] + eps and grad[i] > 0) or (x[i] >= upper[i] - eps and grad[i] < 0)
            if held:
                direction[i] = -grad[i]        # held variables move (and are clipped) along the gradient
            else:
                free[n_free] = i
                n_free += 1
        if n_free:
            sub = sub_buffer[: n_free * n_free].reshape((n_free, n_free))
            rhs = rhs_buffer[:n_free]
            for a in range(n_free):
                rhs[a] = grad[free[a]]
                for b in range(n_free):
                    sub[a, b] = hessian[free[a], free[b]]
            solved = solved_buffer[:n_free]
            _spd_solve_into(sub, rhs, solved, factor_buffer[: n_free * n_free].reshape((n_free, n_free)))
            for a in range(n_free):
                direction[free[a]] = -solved[a]
        value = _quadratic(hessian, gradient0, x)
        alpha = 1.0
        for _ in range(30):
            descent = 0.0
            for i in range(n):
                trial[i] = min(max(x[i] + alpha * direction[i], lower[i]), upper[i])
                descent += grad[i] * (trial[i] - x[i])
            if _quadratic(hessian, gradient0, trial) <= value + 1e-4 * descent + 1e-15 * abs(value):
                break
            alpha *= 0.5
        x[:] = trial
        _symmetric_product_into(hessian, x, gradient0, grad)
    return steps


@njit(cache=True)
def _gauss_newton(targets, seen, x, lower, upper, ridge, tolerance, jaw_tolerance, max_rounds, static_normal, m,
                  has_jaw, jawed, still_pos, still_jac, blend_ptr, blend_vertex, blend_weight, base_moving, dir_moving,
                  weights_moving, jaw_low, jaw_span):
    """The solve's Gauss-Newton rounds on the fast model (hinge frame), compiled; x (C,) is updated in place, kept
    within ``lower`` and ``upper`` (C,) (in the solve's units: 0 and 1 are each channel's range ends).
    Returns (rounds, steps). The same subproblem and stopping rule as :meth:`ContractionSolver.solve`. ``has_jaw``:
    the last channel is the jaw; ``jawed``: it moves some of the support vertices.

    A marker that no jaw-moved vertex carries ("static") is linear in the muscles with a constant Jacobian, so
    its whole share of the subproblem is fixed for the frame: of the normal matrix, ``static_normal`` (the upper
    triangle, for the markers seen, formed once per set of seen markers by the caller), and of the gradient,
    ``J^T (p0 - y)`` (formed here once a frame: its residual at x less its Jacobian times x is its rest position
    less its target, whatever x is). Each round evaluates only the jaw-carried markers (14 of AnimFace's 41) and
    adds their shares: the model as :meth:`_MarkerModel.evaluate` evaluates it, for those markers only."""
    k = targets.shape[0]
    c = x.size
    z = np.empty(c)
    hessian = np.empty((c, c))
    gradient0 = np.empty(c)
    static_gradient = np.zeros(c)
    dynamic = np.empty(k, dtype=np.int64)
    n_dynamic = 0
    for i in range(k):
        if not seen[i]:
            continue
        if jawed and blend_ptr[i + 1] > blend_ptr[i]:
            dynamic[n_dynamic] = i
            n_dynamic += 1
            continue
        for d in range(3):
            rest = still_pos[i, d] - targets[i, d]
            for j in range(m):
                static_gradient[j] += still_jac[i, d, j] * rest
    n_moving = base_moving.shape[0]
    turned = np.empty((n_moving, 3))
    cos_sin = np.empty((n_moving, 2))
    row = np.empty((3, c))
    rows_t = np.empty((c, 3 * max(n_dynamic, 1)))    # the jaw-carried markers' Jacobian rows, transposed
    p = np.empty(3)
    steps = 0
    rounds = 0
    for rounds in range(1, max_rounds + 1):
        # Subproblem in the step d: min |a d + r|^2 + ridge |x + d|^2, lower <= x + d <= upper; solved for
        # z = x + d: hessian = a^T a + ridge I, gradient0 = a^T (r - a x).
        hessian[:, :] = static_normal
        gradient0[:] = static_gradient
        if n_dynamic:
            jaw_angle = jaw_low + jaw_span * x[m]
            for v in range(n_moving):
                m0 = base_moving[v, 0] + _dot(dir_moving[v, 0], x, m)
                m1 = base_moving[v, 1] + _dot(dir_moving[v, 1], x, m)
                m2 = base_moving[v, 2] + _dot(dir_moving[v, 2], x, m)
                angle = weights_moving[v] * jaw_angle
                cos, sin = np.cos(angle), np.sin(angle)
                cos_sin[v, 0], cos_sin[v, 1] = cos, sin
                # Rotation about the first axis: (u, v, w) -> (u, v cos - w sin, v sin + w cos).
                turned[v, 0] = m0
                turned[v, 1] = cos * m1 - sin * m2
                turned[v, 2] = sin * m1 + cos * m2
        for a in range(n_dynamic):
            i = dynamic[a]
            # The marker's position and Jacobian rows: its still vertices' share, then its jaw-moved vertices'.
            for d in range(3):
                p[d] = still_pos[i, d] + _dot(still_jac[i, d], x, m)
                for j in range(m):
                    row[d, j] = still_jac[i, d, j]
            jaw1 = jaw2 = 0.0
            for entry in range(blend_ptr[i], blend_ptr[i + 1]):
                v = blend_vertex[entry]
                w = blend_weight[entry]
                cos, sin = cos_sin[v, 0], cos_sin[v, 1]
                p[0] += w * turned[v, 0]
                p[1] += w * turned[v, 1]
                p[2] += w * turned[v, 2]
                wc, ws = w * cos, w * sin
                for j in range(m):
                    d1, d2 = dir_moving[v, 1, j], dir_moving[v, 2, j]
                    row[0, j] += w * dir_moving[v, 0, j]
                    row[1, j] += wc * d1 - ws * d2
                    row[2, j] += ws * d1 + wc * d2
                # d/dtheta of the rotation by w theta: w * (0, -w', v') at the turned point (v', w').
                scale = w * weights_moving[v] * jaw_span
                jaw1 -= scale * turned[v, 2]
                jaw2 += scale * turned[v, 1]
            if has_jaw:
                row[0, m] = 0.0
                row[1, m] = jaw1
                row[2, m] = jaw2
            for d in range(3):
                rest = p[d] - targets[i, d] - _dot(row[d], x, c)
                for j in range(c):
                    gradient0[j] += row[d, j] * rest
                    rows_t[j, 3 * a + d] = row[d, j]
        # Their share of the normal matrix, rows^T rows, as dot products along the rows' contiguous columns.
        n_rows = 3 * n_dynamic
        for j in range(c):
            for q in range(j, c):
                hessian[j, q] += _dot(rows_t[j], rows_t[q], n_rows)
        for j in range(c):
            hessian[j, j] += ridge
            for q in range(j):
                hessian[j, q] = hessian[q, j]
        z[:] = x
        steps += _box_qp_kernel(hessian, gradient0, lower, upper, z, 50, 1e-11)
        change = 0.0
        for j in range(c):
            change = max(change, abs(z[j] - x[j]))
        jaw_change = abs(z[c - 1] - x[c - 1]) if has_jaw else 0.0
        x[:] = z
        # The muscles are linear where the guard is inert, so the model's Jacobian changes only with the jaw: if
        # the jaw did not move, the linearised optimum is the optimum.
        if change < tolerance or jaw_change < jaw_tolerance:
            break
    return rounds, steps


@njit(cache=True)
def _hinge_targets(markers, used, neutral, rig_points, jacobians, origin, frame, out, seen):
    """out <- the used markers carried into the rig by the registration (``rig_k + J_k (m_k - neutral_k)``,
    :meth:`Registration.to_rig`), in the hinge frame (``(p - origin) @ frame.T``); seen <- their x is finite.
    Returns how many are seen."""
    n_seen = 0
    for a in range(used.size):
        k = used[a]
        d0 = markers[k, 0] - neutral[a, 0]
        d1 = markers[k, 1] - neutral[a, 1]
        d2 = markers[k, 2] - neutral[a, 2]
        # Three scalars, not a small array: an allocation per marker cost more than its arithmetic.
        p0 = rig_points[a, 0] + (jacobians[a, 0, 0] * d0 + jacobians[a, 0, 1] * d1 + jacobians[a, 0, 2] * d2)
        p1 = rig_points[a, 1] + (jacobians[a, 1, 0] * d0 + jacobians[a, 1, 1] * d1 + jacobians[a, 1, 2] * d2)
        p2 = rig_points[a, 2] + (jacobians[a, 2, 0] * d0 + jacobians[a, 2, 1] * d1 + jacobians[a, 2, 2] * d2)
        p0 -= origin[0]
        p1 -= origin[1]
        p2 -= origin[2]
        for i in range(3):
            out[a, i] = p0 * frame[i, 0] + p1 * frame[i, 1] + p2 * frame[i, 2]
        seen[a] = np.isfinite(out[a, 0])
        n_seen += seen[a]
    return n_seen


class _MarkerModel:
    """Marker points and their Jacobian in range-normalised contractions, fast, for the solve's inner loop.

    Exact where the collapse guard is inert on the support vertices over the whole box (checked by the caller):
    then each support vertex moves by a fixed linear map of the muscles, and only the vertices the jaw moves need
    work per call. Those the jaw leaves still are blended into marker points once, here. Everything is held in the
    jaw's hinge frame (origin on the hinge, first axis along it), where the jaw's rotation only mixes the second
    and third coordinates; :meth:`to_frame` takes rig points there.
    """

    def __init__(self, field, blend_idx, blend_w, low, span):
        n = len(field.points)
        k = len(blend_idx)
        m = len(field.muscles)
        blend = np.zeros((k, n))
        np.add.at(blend, (np.repeat(np.arange(k), 3), blend_idx.ravel()), blend_w.ravel())
        if field.jaw is not None:
            axis = field.jaw.axis
            helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
            second = np.cross(axis, helper)
            second /= np.linalg.norm(second)
            self.frame = np.stack([axis, second, np.cross(axis, second)])         # rows: hinge frame axes
            self.origin = field.jaw.pivot.copy()
        else:
            self.frame, self.origin = np.eye(3), np.zeros(3)
        directions = (field.directions @ self.frame.T).transpose(1, 2, 0) * span[:m]   # (n, 3, M) per unit x
        base = self.to_frame(field.points + np.einsum("mnd,m->nd", field.directions, low[:m]))
        self.m, self.c = m, m + (field.jaw is not None)
        self.jaw = field.jaw
        moving = np.zeros(n, bool) if field.jaw is None else field.jaw_weights != 0
        still = ~moving
        self.still_pos = blend[:, still] @ base[still]                           # (K, 3)
        self.still_jac = np.einsum("kn,ndm->kdm", blend[:, still], directions[still])
        self.blend_moving = blend[:, moving]
        self.base_moving = base[moving]
        self.dir_moving = directions[moving]
        if field.jaw is not None:
            self.weights_moving = field.jaw_weights[moving]
            self._jaw_col = np.zeros((int(moving.sum()), 3))          # first column stays zero: along the hinge
            self.jaw_low, self.jaw_span = float(low[-1]), float(span[-1])
        # The same arrays, C-contiguous float64, in the order the compiled solve (:func:`_gauss_newton`) takes them.
        jawed = field.jaw is not None and bool(moving.any())
        empty = np.zeros((0, 3))
        rows, vertices = np.nonzero(self.blend_moving) if jawed else (np.zeros(0, int), np.zeros(0, int))
        #: (K,) markers no jaw-moved vertex carries: their Jacobian is constant.
        self.static_markers = ~np.isin(np.arange(k), rows)
        self.kernel_args = (
            self.m, field.jaw is not None, jawed,
            np.ascontiguousarray(self.still_pos), np.ascontiguousarray(self.still_jac),
            np.searchsorted(rows, np.arange(k + 1)).astype(np.int64), vertices.astype(np.int64),
            np.ascontiguousarray(self.blend_moving[rows, vertices], dtype=np.float64),
            np.ascontiguousarray(self.base_moving if jawed else empty),
            np.ascontiguousarray(self.dir_moving if jawed else np.zeros((0, 3, self.m))),
            np.ascontiguousarray(self.weights_moving if jawed else np.zeros(0), dtype=np.float64),
            float(self.jaw_low if field.jaw is not None else 0.0), float(self.jaw_span if field.jaw is not None else 0.0),
        )

    def to_frame(self, points):
        """Rig points (..., 3) in the hinge frame."""
        return (points - self.origin) @ self.frame.T

    def evaluate(self, x):
        """``(positions (K, 3), jacobian (K, 3, C))`` in the hinge frame at normalised contractions x (C,)."""
        xm = x[: self.m]
        pos = self.still_pos + self.still_jac @ xm
        jac = np.empty(pos.shape + (self.c,))
        jac[:, :, : self.m] = self.still_jac
        if self.jaw is None or not len(self.base_moving):
            return pos, jac
        moved = self.base_moving + self.dir_moving @ xm                          # (nJ, 3) before the jaw
        angles = self.weights_moving * (self.jaw_low + self.jaw_span * x[-1])
        cos, sin = np.cos(angles), np.sin(angles)
        # Rotation about the first axis: (u, v, w) -> (u, v cos - w sin, v sin + w cos), for points and columns.
        turned = np.empty_like(moved)
        turned[:, 0] = moved[:, 0]
        turned[:, 1] = cos * moved[:, 1] - sin * moved[:, 2]
        turned[:, 2] = sin * moved[:, 1] + cos * moved[:, 2]
        cols = np.empty_like(self.dir_moving)
        d = self.dir_moving
        cols[:, 0] = d[:, 0]
        cols[:, 1] = cos[:, None] * d[:, 1] - sin[:, None] * d[:, 2]
        cols[:, 2] = sin[:, None] * d[:, 1] + cos[:, None] * d[:, 2]
        pos += self.blend_moving @ turned
        jac[:, :, : self.m] += (self.blend_moving @ cols.reshape(len(cos), -1)).reshape(-1, 3, self.m)
        # d/dtheta of the rotation by w theta: w * (0, -w', v') at the turned point (v', w').
        scale = self.weights_moving * self.jaw_span
        jaw_col = self._jaw_col
        jaw_col[:, 1] = -scale * turned[:, 2]
        jaw_col[:, 2] = scale * turned[:, 1]
        jac[:, :, self.m] = self.blend_moving @ jaw_col
        return pos, jac


class ContractionSolver:
    """Per-frame solve of a rig's contractions from a performer's markers.

    Args:
        rig: the rig.
        marker_names: K names of the performer's markers, in the order frames give them.
        neutral_markers: (K, 3) the performer's neutral pose in the head frame (take units); NaN rows are markers
            the solve leaves out.
        marker_set: the rig's marker set to use (default: the one sharing the most names).
        stiffness: damping of the registration's non-rigid correction.
        ridge: ridge weight relative to the normal matrix's scale (range-normalised contractions).
        max_rounds: Gauss-Newton rounds per frame at most.
        linearised: solve the linearised problem instead (the rig's displacement basis at rest, the jaw's rotation
            replaced by its tangent): one bounded linear least squares per frame, with the normal matrix
            precomputed and only the missing markers' share taken out of it.

    Attributes:
        channels: C channel names; ranges: (C, 2) their declared ranges.
        used: (K,) bool, the markers the solve uses (in the rig's set and finite in the neutral pose).
        registration: the fitted performer -> rig map (for the used markers).
    """

    def __init__(self, rig: Rig, marker_names, neutral_markers, *, marker_set: str | None = None,
                 stiffness: float = DEFAULT_STIFFNESS, ridge: float = DEFAULT_RIDGE, max_rounds: int = 6,
                 tolerance: float = 1e-9, jaw_tolerance: float = 2e-3, linearised: bool = False):
        names = tuple(str(n) for n in marker_names)
        neutral = np.asarray(neutral_markers, dtype=np.float64)
        if neutral.shape != (len(names), 3):
            raise UsageError(f"neutral markers must be ({len(names)}, 3), got {neutral.shape}")
        if not rig.marker_sets:
            raise UsageError(f"rig {rig.name} has no marker set to solve from")
        if marker_set is None:
            marker_set = max(rig.marker_sets, key=lambda s: len(set(rig.marker_sets[s].names) & set(names)))
        points = rig.marker_set(marker_set)
        index = {n: i for i, n in enumerate(points.names)}
        used = np.array([n in index and np.isfinite(neutral[i]).all() for i, n in enumerate(names)])
        if used.sum() < 6:
            raise MarkerMismatchError(
                f"only {int(used.sum())} of the take's markers are in rig {rig.name}'s marker set {marker_set!r} "
                f"with a neutral position; the solve needs at least 6")
        self.rig = rig
        self.marker_names = names
        self.marker_set = marker_set
        self.used = used
        self._used_idx = np.flatnonzero(used)
        rig_idx = np.array([index[names[i]] for i in self._used_idx])
        surface = points.subset([points.names[i] for i in rig_idx])
        #: The used markers' points on the rig (in the order of the used markers).
        self.surface = surface
        self._stiffness = stiffness
        self._rig_points = surface.positions(rig.vertices)
        self.registration = register(neutral[used], self._rig_points, stiffness=stiffness)
        self.channels = rig.channels
        self.ranges = rig.ranges
        self._low, self._span = self.ranges[:, 0], self.ranges[:, 1] - self.ranges[:, 0]

        # Muscle fields at the vertices that carry the used markers, and the blend of those into marker points.
        support, inverse = np.unique(surface.vertices, return_inverse=True)
        self._blend_idx = inverse.reshape(-1, 3)
        self._blend_w = surface.weights
        self._field = rig.field_on(support, guard_floor=GUARD_FLOOR)
        self.rest_points = self._blend(rig.vertices[support])
        # The fast inner model is exact when the guard stays inert on the support over the whole box.
        knee = 2.0 * GUARD_FLOOR
        c = self._field.collapse                                                 # (M, n)
        m = len(rig.muscles)
        lo, hi = self.ranges[:m, 0][:, None], self.ranges[:m, 1][:, None]
        worst = np.minimum(1.0 + lo * c, 1.0 + hi * c).min() if m else 1.0
        self._model = _MarkerModel(self._field, self._blend_idx, self._blend_w, self._low, self._span) \
            if worst >= knee else None
        basis = self._jacobian_points(self._field.basis()) * self._span      # (K, 3, C), normalised channels
        flat = basis.reshape(-1, len(self.channels))
        self._ridge = ridge * float(np.mean(np.einsum("ij,ij->j", flat, flat)))
        self._tolerance = tolerance
        self._jaw_tolerance = jaw_tolerance
        self._max_rounds = int(max_rounds)
        # The linearised problem at rest (every channel at 0, or the nearest its range allows): positions and
        # Jacobian there, and each marker's share of the normal matrix, so a frame with markers missing subtracts
        # theirs instead of forming the matrix anew.
        self._q_rest = np.clip(0.0, self.ranges[:, 0], self.ranges[:, 1])
        self._x_rest = (self._q_rest - self._low) / self._span
        if self._model is not None:
            self._pos0, self._jac0 = self._model.evaluate(self._x_rest)
        else:
            pts, jac = self._field.deform_with_jacobian(self._q_rest)
            self._pos0, self._jac0 = self._blend(pts), self._jacobian_points(jac) * self._span
        self._normal_each = np.einsum("kdi,kdj->kij", self._jac0, self._jac0)
        self._normal_all = self._normal_each.sum(axis=0)
        self.linearised = bool(linearised)
        self._static_value = self._static_key = None
        self._zero01 = np.zeros(len(self.channels))
        self._one01 = np.ones(len(self.channels))
        self.reset()

    # -------------------------------------------------------------------------------------------- helpers

    def _blend(self, support_points):
        """(K, 3) marker points from the support vertices' positions (n, 3)."""
        return np.einsum("kj,kjd->kd", self._blend_w, support_points[self._blend_idx])

    def _jacobian_points(self, support_jac):
        """(K, 3, C) marker Jacobian from the support vertices' (n, 3, C)."""
        return np.einsum("kj,kjdc->kdc", self._blend_w, support_jac[self._blend_idx])

    def set_neutral(self, neutral_markers) -> None:
        """Re-register to a re-captured neutral pose (K, 3) of the same markers (head frame, take units).

        Markers the solve uses must be finite in it; markers it does not use are ignored.
        """
        neutral = np.asarray(neutral_markers, dtype=np.float64)
        if neutral.shape != (len(self.marker_names), 3):
            raise UsageError(f"neutral markers must be ({len(self.marker_names)}, 3), got {neutral.shape}")
        used = neutral[self._used_idx]
        if not np.isfinite(used).all():
            raise UsageError("the new neutral pose lacks markers the solve uses")
        self.registration = register(used, self._rig_points, stiffness=self._stiffness)

    def _solve_fast(self, markers) -> np.ndarray:
        """:meth:`solve` on the fast model from the warm start: the targets in the hinge frame and the Gauss-Newton
        rounds compiled (:func:`_hinge_targets`, :func:`_gauss_newton`)."""
        m = np.ascontiguousarray(markers, dtype=np.float64)
        if m.shape != (len(self.marker_names), 3):
            raise UsageError(f"a frame must be ({len(self.marker_names)}, 3), got {m.shape}")
        reg, model = self.registration, self._model
        y = np.empty((len(self._used_idx), 3))
        seen = np.empty(len(self._used_idx), dtype=bool)
        if _hinge_targets(m, self._used_idx, reg.neutral, reg.rig_points, reg.jacobians, model.origin, model.frame,
                          y, seen) < 3:
            return self._low + self._span * self._x
        x = self._x.copy()
        rounds, steps = _gauss_newton(y, seen, x, self._zero01, self._one01, self._ridge, self._tolerance,
                                      self._jaw_tolerance, self._max_rounds, self._static_normal(seen),
                                      *model.kernel_args)
        self._x = x
        self.last_rounds, self.last_steps = rounds, steps
        return self._low + self._span * x

    def _static_normal(self, seen: np.ndarray) -> np.ndarray:
        """The upper triangle of the normal matrix's constant share, sum of J_k^T J_k over the seen markers that no
        jaw-moved vertex carries (see :func:`_gauss_newton`), formed again only when the seen markers change."""
        # The seen markers compared as bytes (one small copy and a memcmp; np.array_equal is a dozen numpy calls,
        # paid on every frame).
        key = seen.tobytes()
        if key != self._static_key:
            model = self._model
            rows = seen & model.static_markers
            a = np.zeros((int(rows.sum()) * 3, len(self.channels)))
            a[:, : model.m] = model.still_jac[rows].reshape(-1, model.m)
            self._static_key = key
            self._static_value = np.ascontiguousarray(np.triu(a.T @ a))
        return self._static_value

    def reset(self):
        """Forget the warm start (the next frame starts from rest: every channel at 0, or nearest its range)."""
        self._x = self._x_rest.copy() if hasattr(self, "_x_rest") else np.zeros(len(self.channels))
        self._working = None
        self.last_rounds = 0
        self.last_steps = 0

    # ---------------------------------------------------------------------------------------------- solve

    def targets(self, markers) -> np.ndarray:
        """(K_used, 3) the frame's used markers carried into the rig's frame (NaN rows: missing)."""
        m = np.asarray(markers, dtype=np.float64)
        if m.shape != (len(self.marker_names), 3):
            raise UsageError(f"a frame must be ({len(self.marker_names)}, 3), got {m.shape}")
        return self.registration.to_rig(m[self._used_idx])

    def solve(self, markers, start=None) -> np.ndarray:
        """(C,) contractions for one frame of markers (K, 3) in the head frame, NaN rows missing.

        Starts from ``start`` (C,) if given, else from the previous frame's solution. With fewer than 3 markers
        observed, returns the warm start unchanged.
        """
        if start is not None:
            self._x = np.clip((np.asarray(start, dtype=np.float64) - self._low) / self._span, 0.0, 1.0)
            self._working = None
        if self._model is not None and not self.linearised:
            return self._solve_fast(markers)
        return self._solve_numpy(markers)

    def _solve_numpy(self, markers) -> np.ndarray:
        """:meth:`solve` in numpy from the warm start: the linearised problem, or the Gauss-Newton rounds on the
        rig's field (or on the fast model, for which :meth:`_solve_fast` runs the same rounds compiled)."""
        y = self.targets(markers)
        seen = np.isfinite(y[:, 0])
        if seen.sum() < 3:
            return self._low + self._span * self._x
        all_seen = bool(seen.all())
        if not all_seen:
            y = y[seen]
        if self._model is not None:
            y = self._model.to_frame(y)
        x = self._x
        working = self._working
        rounds = steps = 0
        n = len(x)
        if self.linearised:
            hessian = self._normal_all if seen.all() else self._normal_all - self._normal_each[~seen].sum(axis=0)
            hessian = hessian + self._ridge * np.eye(n)
            a = self._jac0[seen].reshape(-1, n)
            gradient0 = a.T @ ((self._pos0[seen] - y).reshape(-1) - a @ self._x_rest)
            x, working, steps = box_qp(hessian, gradient0, self._zero01, self._one01, x, working)
            self._x, self._working = x, working
            self.last_rounds, self.last_steps = 1, steps
            return self._low + self._span * x
        for rounds in range(1, self._max_rounds + 1):
            if self._model is not None:
                pos, jac = self._model.evaluate(x)                       # hinge frame: y is there too
                guard_active = False
            else:
                pts, jac = self._field.deform_with_jacobian(self._low + self._span * x)
                pos, jac = self._blend(pts), self._jacobian_points(jac) * self._span
                guard_active = self._field.guard_active
            if all_seen:
                a, r = jac.reshape(-1, n), (pos - y).reshape(-1)
            else:
                a, r = jac[seen].reshape(-1, n), (pos[seen] - y).reshape(-1)
            # Subproblem in the step d: min |a d + r|^2 + ridge |x + d|^2, 0 <= x + d <= 1; solved for z = x + d.
            hessian = a.T @ a
            hessian.flat[:: n + 1] += self._ridge
            gradient0 = a.T @ (r - a @ x)
            z, working, k = box_qp(hessian, gradient0, self._zero01, self._one01, x, working)
            steps += k
            change = float(np.abs(z - x).max())
            jaw_change = abs(z[-1] - x[-1]) if self._field.jaw is not None else 0.0
            x = z
            # The muscles are linear where the guard is inert, so the model's Jacobian changes only with the jaw:
            # if the jaw did not move, the linearised optimum is the optimum.
            if change < self._tolerance or (jaw_change < self._jaw_tolerance and not guard_active):
                break
        self._x, self._working = x, working
        self.last_rounds, self.last_steps = rounds, steps
        return self._low + self._span * x

    def solve_within(self, markers, low, high, start) -> np.ndarray:
        """(C,) contractions for one frame as :meth:`solve` finds them, but each channel kept within ``low`` and
        ``high`` (C,) (inside its range), starting from ``start`` (C,); the warm start of the next :meth:`solve`
        stays what it was. For a caller that narrows the box after a solve
        (:class:`~streamer.core.intact.IntactSolver`)."""
        keep = (self._x, self._working, self._zero01, self._one01)
        try:
            self._zero01 = np.clip((np.asarray(low, dtype=np.float64) - self._low) / self._span, 0.0, 1.0)
            self._one01 = np.clip((np.asarray(high, dtype=np.float64) - self._low) / self._span, self._zero01, 1.0)
            start = np.clip(np.asarray(start, dtype=np.float64), self._low + self._span * self._zero01,
                            self._low + self._span * self._one01)
            return self.solve(markers, start=start)
        finally:
            self._x, self._working, self._zero01, self._one01 = keep

    @property
    def working_frame(self) -> np.ndarray:
        """(3, 3) rows: the axes, in rig coordinates, of the frame the solve works in (the jaw's hinge frame when
        the fast model applies); :meth:`linear_problem`'s rows are in it."""
        return self._model.frame.copy() if self._model is not None else np.eye(3)

    def linear_problem(self, markers):
        """The frame's linearised problem in contraction units, for a peer solver: ``(A, b, lower, upper)`` with
        ``min |A q - b|^2, lower <= q <= upper`` the problem ``linearised=True`` solves (without the ridge).
        A is (3 K_seen, C), b (3 K_seen,)."""
        y = self.targets(markers)
        seen = np.isfinite(y[:, 0])
        y = y[seen] if self._model is None else self._model.to_frame(y[seen])
        a = self._jac0[seen].reshape(-1, len(self.channels)) / self._span
        b = (y - self._pos0[seen]).reshape(-1) + a @ self._q_rest
        return a, b, self.ranges[:, 0].copy(), self.ranges[:, 1].copy()

    def solve_take(self, frames) -> np.ndarray:
        """(T, C) contractions for frames (T, K, 3), solved in order with warm starts."""
        frames = np.asarray(frames, dtype=np.float64)
        out = np.empty((len(frames), len(self.channels)))
        for t, frame in enumerate(frames):
            out[t] = self.solve(frame)
        return out

    # -------------------------------------------------------------------------------------------- forward

    def forward_rig(self, contractions) -> np.ndarray:
        """(K_used, 3) the rig's marker points (rig frame and units) at ``contractions`` (C,)."""
        q = np.asarray(contractions, dtype=np.float64)
        return self._blend(self._field.deform(q))

    def forward_rig_many(self, contractions, chunk: int = 512) -> np.ndarray:
        """(T, K_used, 3) :meth:`forward_rig` of each row of ``contractions`` (T, C), a chunk of frames at a time
        with numpy's batched products instead of a Python call per frame (the rig adaptation's many forwards).
        Frames where the collapse guard acts go through :meth:`forward_rig` itself. Equal to it to rounding (the
        sums over the channels run in another order)."""
        q = np.asarray(contractions, dtype=np.float64)
        field = self._field
        m = len(field.muscles)
        out = np.empty((len(q), len(self._blend_w), 3))
        for a in range(0, len(q), chunk):
            qc = q[a:a + chunk]
            if field.guard_floor is None:
                inert = np.ones(len(qc), dtype=bool)
            else:
                # The guard is inert where every point's scale 1 + k c stays at or above its knee (2 floor).
                lowest = np.min(1.0 + qc[:, :m, None] * field.collapse[None], axis=(1, 2))
                inert = lowest >= 2.0 * field.guard_floor
            moved = field.points[None] + np.einsum("tm,mnd->tnd", qc[:, :m], field.directions)
            if field.jaw is not None:
                jaw = field.jaw
                turning = qc[:, -1] != 0.0
                rel = moved[turning] - jaw.pivot
                angles = field.jaw_weights[None, :] * qc[turning, -1:]
                cos, sin = np.cos(angles)[..., None], np.sin(angles)[..., None]
                along = (rel @ jaw.axis)[..., None] * jaw.axis
                moved[turning] = jaw.pivot + rel * cos + np.cross(jaw.axis, rel) * sin + along * (1.0 - cos)
            out[a:a + len(qc)] = np.einsum("kj,tkjd->tkd", self._blend_w, moved[:, self._blend_idx])
            for t in np.flatnonzero(~inert):
                out[a + t] = self.forward_rig(qc[t])
        return out

    def forward(self, contractions) -> np.ndarray:
        """(K, 3) where the contractions put the performer's markers (head frame, take units); NaN rows for the
        markers the solve does not use."""
        out = np.full((len(self.marker_names), 3), np.nan)
        out[self._used_idx] = self.registration.to_performer(self.forward_rig(contractions))
        return out
