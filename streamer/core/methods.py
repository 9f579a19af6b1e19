"""Exaggeration methods: each one fits its parameters on calibration frames, then exaggerates one frame at a time.

Every method works in the head frame (after stabilisation) on (K, 3) marker positions, with a per-marker rate
Θ_k (the global rate, or the rate of the marker's region). All are causal except where ``causal`` is False.

* ``paper``: Chin & Lee's Eq. 5 and 6, exactly: NMF of the stabilised coordinates made non-negative by a
  per-row offset, weights' mean and standard deviation per row, hard 2σ switch, residual scaled by Θ.
* ``caricature``: Mo, Lewis & Neumann (2004): the same switch, residual scaled by 0.5 Θ (so Θ = 1 is f - 0.5 r).
* ``uniform``: every marker's displacement from neutral scaled by Θ (Brennan 1985; Calder et al. 1997).
* ``cartoon``: Wang et al.'s Cartoon Animation Filter (2006), centred kernel: offline only.
* ``cartoon-causal``: the same filter with the kernel's future cut, for live use (no added latency).
* ``selective`` (the default): the project's own. See :class:`SelectiveExaggerator`.

A method's fitted parameters are plain arrays (they go into the calibration file); its per-frame state lives in an
``Exaggerator`` object created from them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numba import njit

from streamer.core.nanstats import nan_median
from streamer.core.cartoon import CausalCartoonFilter, cartoon_exaggerate, dominant_frequency, sigma_for_frequency
from streamer.core.nmf import KLProjector, _kl_project, fit_nmf
from streamer.core.spanning import spanning_frames
from streamer.core.stats import WeightStats
from streamer.errors import UsageError

#: Floor for projection inputs: a live frame outside the calibration's range can go negative after the offset;
#: the weights are estimated from the clipped frame, the residual keeps the true one (so Θ = 1 stays exact).
_FLOOR = 1e-9


@dataclass(frozen=True)
class NMFOptions:
    """How a calibration factorises its matrix."""

    rank: int = 8
    max_iter: int = 400
    tol: float = 1e-6


@dataclass
class FittedModel:
    """What a method learnt from the calibration (all arrays, so it saves to NPZ).

    Attributes:
        basis: (n, r) NMF basis (n = 3K for ``paper``, 6K for ``selective``'s sign-split rows).
        weights: (r, m) the calibration frames' converged weights on the final basis.
        weight_mean, weight_std: (r,) row statistics of ``weights``.
        extra: method-specific arrays (``offset`` for ``paper``, ``marker_scale`` for ``selective``).
        divergence: (sweeps + 1,) the fit's D(M || BE) history.
    """

    basis: np.ndarray
    weights: np.ndarray
    weight_mean: np.ndarray
    weight_std: np.ndarray
    extra: dict
    divergence: np.ndarray
    #: Sweeps the NMF ran, when the model was just fitted (not stored: the divergence's length says it only when
    #: it was recorded after every sweep).
    sweeps: int | None = None
    #: Frames the NMF basis was learnt from, when the model was just fitted (all of them below the frame cap).
    basis_frames: int | None = None


def rows_present(head: np.ndarray) -> np.ndarray:
    """(3K,) bool rows of a flattened (K, 3) frame that are observed."""
    return np.repeat(np.isfinite(head[:, 0]), 3)


#: Sweeps between the calibration NMF's divergence evaluations (each costs a log per entry, as much as a sweep):
#: the convergence test asks the decrease over them to be below 10 x tol, as scikit-learn checks every 10.
NMF_CHECK_EVERY = 10
#: Frames the calibration NMF learns its basis from at most: a longer take gives the basis a subset that spans
#: its motion (:func:`streamer.core.spanning.spanning_frames`: each coordinate's extremes and an even stride);
#: every frame still gets its weights (and so the statistics and reference displacements). 16,000 frames are
#: 2.2 minutes at 120 Hz, ten times the AnimFace takes; a sweep's cost grows with the frames.
NMF_MAX_FRAMES = 16_000
#: Frames projected at once when the weights of a long take are found (bounds the sign-split copy's memory).
PROJECT_CHUNK = 16_384


def _fit_basis(matrix: np.ndarray, mask: np.ndarray, options: NMFOptions, progress):
    """The NMF of the calibration matrix (n, m): basis and divergence history."""
    return fit_nmf(matrix, options.rank, mask=mask, max_iter=options.max_iter, tol=options.tol, progress=progress,
                   check_every=NMF_CHECK_EVERY)


def _project_rows(basis: np.ndarray, frame_rows, t: int) -> np.ndarray:
    """(r, t) weights of t frames on ``basis``, each warm-started from the previous one; ``frame_rows(a, b)``
    gives frames a..b-1 as ((b - a, n) values, (b - a, n) present), built a chunk at a time."""
    projector = KLProjector(basis)
    weights = np.empty((basis.shape[1], t))
    last = None
    for a in range(0, t, PROJECT_CHUNK):
        b = min(t, a + PROJECT_CHUNK)
        values, present = frame_rows(a, b)
        chunk = projector.project_frames(values, present, last)
        weights[:, a:b] = chunk.T
        last = chunk[-1]
    return weights


def nmf_sweeps(model: "FittedModel") -> int:
    """Sweeps the calibration NMF ran (its divergence is recorded every few sweeps only)."""
    if model.sweeps is not None:
        return int(model.sweeps)
    return int(max(0, model.divergence.size - 1))


class Exaggerator:
    """Per-frame state of a method. ``step`` maps one head-frame frame to its exaggerated version."""

    causal: ClassVar[bool] = True

    def step(self, head: np.ndarray, rates: np.ndarray, time: float) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    @property
    def weights(self) -> np.ndarray:
        return np.zeros(0)

    def fill(self, head: np.ndarray) -> np.ndarray:
        """``head`` with missing markers filled from the model (methods without a basis leave them missing)."""
        return head

    def set_neutral(self, neutral: np.ndarray) -> None:
        self.neutral = np.array(neutral, dtype=np.float64)


class Method:
    """A method: its name, whether it runs live, how it fits and how it makes its per-frame state."""

    name: ClassVar[str]
    causal: ClassVar[bool] = True
    uses_nmf: ClassVar[bool] = True
    summary: ClassVar[str] = ""
    #: Basis rows per marker: x, y, z (the sign-split methods have two of each).
    rows_per_marker: ClassVar[int] = 3
    #: The method's tunable parameters and their defaults (changeable live, stored in the calibration).
    default_params: ClassVar[dict] = {}

    @classmethod
    def basis_rows(cls, n_markers: int) -> int:
        """The basis's row count n for ``n_markers`` markers."""
        return cls.rows_per_marker * int(n_markers)

    @classmethod
    def extra_shapes(cls, n_markers: int) -> dict[str, tuple[int, ...]]:
        """The shapes of the arrays :meth:`fit` puts in ``FittedModel.extra`` (what a calibration file must hold)."""
        return {}

    @classmethod
    def fit(cls, head: np.ndarray, neutral: np.ndarray, options: NMFOptions, progress=None) -> FittedModel:
        raise NotImplementedError

    @classmethod
    def exaggerator(cls, model: FittedModel, neutral: np.ndarray, params: dict, stats_time_constant=None,
                    stable=()) -> Exaggerator:
        """Per-frame state; ``stable`` are the skull-rigid marker indices (methods may leave them alone)."""
        raise NotImplementedError


# --------------------------------------------------------------------------------------------------- paper, caricature
class SwitchExaggerator(Exaggerator):
    """Eq. 6: f' = sum_i (m_i + t_i d_i) b_i + c Θ r, t_i = Θ where |d_i| >= 2 s_i else 1.

    ``residual_factor`` c is 1 for the seed paper and 0.5 for Mo et al.'s caricature rule.
    """

    def __init__(self, model: FittedModel, neutral, residual_factor: float, stats_time_constant=None):
        self.basis = model.basis
        self.offset = model.extra["offset"]
        self.projector = KLProjector(model.basis)
        self.stats = WeightStats(model.weight_mean, model.weight_std, stats_time_constant)
        self.residual_factor = residual_factor
        self.neutral = np.array(neutral, dtype=np.float64)
        self._weights: np.ndarray | None = None

    @property
    def weights(self) -> np.ndarray:
        return np.zeros(self.basis.shape[1]) if self._weights is None else self._weights

    def _project(self, head: np.ndarray):
        f = head.reshape(-1) + self.offset
        present = rows_present(head)
        all_present = present.all()
        fp = np.maximum(np.where(present, f, _FLOOR), _FLOOR)
        e = self.projector.project(fp, None if all_present else present, self._weights)
        self._weights = e
        return f, e

    def exaggerate_rows(self, f: np.ndarray, e: np.ndarray, theta: float) -> np.ndarray:
        """Eq. 6 for one rate on the offset frame f (n,) with weights e (r,)."""
        m = self.stats.mean
        d = e - m
        t = np.where(np.abs(d) >= 2.0 * self.stats.std, theta, 1.0)
        be = self.basis @ e
        residual = f - be
        return self.basis @ (m + t * d) + (self.residual_factor * theta) * residual

    def step(self, head, rates, time):
        f, e = self._project(head)
        self.stats.update(e, time)
        out = np.empty_like(f)
        row_rates = np.repeat(rates, 3)
        for theta in np.unique(rates):
            rows = row_rates == theta
            out[rows] = self.exaggerate_rows(f, e, float(theta))[rows]
        out = (out - self.offset).reshape(head.shape)
        out[~np.isfinite(head[:, 0])] = np.nan
        return out

    def fill(self, head):
        missing = ~np.isfinite(head[:, 0])
        if not missing.any():
            return head
        _, e = self._project(head)
        filled = head.copy()
        filled[missing] = ((self.basis @ e) - self.offset).reshape(head.shape)[missing]
        return filled


def _fit_offset_nmf(head, options, progress) -> FittedModel:
    t, k, _ = head.shape
    rows = head.reshape(t, 3 * k)                                   # one row per frame
    with np.errstate(invalid="ignore"):
        lo = np.nanmin(rows, axis=0)
        hi = np.nanmax(rows, axis=0)
    # Shift each row so its minimum sits a little above zero: KL needs positive data, and the margin keeps
    # ordinary frames of later takes (slightly outside the calibration's range) positive too.
    offset = -lo + 0.05 * (hi - lo) + 1e-3
    chosen = spanning_frames(rows, NMF_MAX_FRAMES)
    x = rows[chosen].T
    mask = np.isfinite(x)
    result = _fit_basis(np.where(mask, x + offset[:, None], 0.0), mask, options, progress)

    def frame_rows(a, b):
        part = rows[a:b]
        present = np.isfinite(part)
        return np.where(present, part + offset, 0.0), present

    weights = _project_rows(result.basis, frame_rows, t)
    return FittedModel(
        basis=result.basis, weights=weights, weight_mean=weights.mean(axis=1), weight_std=weights.std(axis=1),
        extra={"offset": offset}, divergence=result.divergence, sweeps=result.n_iter, basis_frames=len(chosen),
    )


class PaperMethod(Method):
    name = "paper"
    summary = "Chin & Lee Eq. 6 exactly: NMF of offset coordinates, hard 2σ switch, residual x Θ"

    @classmethod
    def extra_shapes(cls, n_markers):
        return {"offset": (3 * int(n_markers),)}

    @classmethod
    def fit(cls, head, neutral, options, progress=None):
        return _fit_offset_nmf(head, options, progress)

    @classmethod
    def exaggerator(cls, model, neutral, params, stats_time_constant=None, stable=()):
        return SwitchExaggerator(model, neutral, 1.0, stats_time_constant)


class CaricatureMethod(PaperMethod):
    name = "caricature"
    summary = "Mo, Lewis & Neumann 2004: the 2σ switch with the residual x 0.5 Θ"

    @classmethod
    def exaggerator(cls, model, neutral, params, stats_time_constant=None, stable=()):
        return SwitchExaggerator(model, neutral, 0.5, stats_time_constant)


# ------------------------------------------------------------------------------------------------------------ uniform
class UniformExaggerator(Exaggerator):
    def __init__(self, neutral):
        self.neutral = np.array(neutral, dtype=np.float64)

    def step(self, head, rates, time):
        return self.neutral + rates[:, None] * (head - self.neutral)


class UniformMethod(Method):
    name = "uniform"
    uses_nmf = False
    summary = "every displacement from neutral x Θ (Brennan 1985; Calder et al. 1997)"

    @classmethod
    def fit(cls, head, neutral, options, progress=None):
        empty = np.zeros((0,))
        return FittedModel(np.zeros((3 * head.shape[1], 0)), np.zeros((0, head.shape[0])), empty, empty, {}, empty)

    @classmethod
    def exaggerator(cls, model, neutral, params, stats_time_constant=None, stable=()):
        return UniformExaggerator(neutral)


# ---------------------------------------------------------------------------------------------------------- selective
def split_signs(delta_rows: np.ndarray) -> np.ndarray:
    """[max(Δ, 0); max(-Δ, 0)] along the first axis: a displacement as two non-negative halves."""
    return np.concatenate([np.maximum(delta_rows, 0.0), np.maximum(-delta_rows, 0.0)], axis=0)


def expander_gain(magnitude: np.ndarray, scale: np.ndarray, theta: np.ndarray, full_at: float, slope_margin: float,
                  knee_floor: np.ndarray | float = 0.0, knee_ratio: float | None = None):
    """Gain g(u) of the expander, so that out = g(u) u for a displacement of length u.

    h(u) = g(u) u is u below the knee a, Θ u from the full-gain point b = ``full_at`` x scale on, and straight in
    between. By default the knee is placed so that the straight part has slope s = Θ (1 + slope_margin) exactly
    (a = b (s - Θ) / (s - 1)); then neither h' nor h / u exceeds s, the map Δ -> g(|Δ|) Δ is Lipschitz with
    constant s, and no output step is more than s times the input step: the face cannot snap. A larger
    ``knee_ratio`` = a / b gives a harder knee (more selective, steeper: pair it with a slew limit on the output).
    For Θ < 1 the same shape with s = Θ / (1 + margin). ``knee_floor`` keeps the knee above the marker noise (the
    full-gain point moves out with it).

    Args:
        magnitude: (K,) |Δ_k|; scale: (K,) the marker's reference displacement; theta: (K,) rates;
        knee_floor: (K,) or scalar, the lowest knee.
    Returns:
        (K,) gains, exactly 1 where Θ = 1.
    """
    theta = np.asarray(theta, dtype=np.float64)
    return apply_expander(magnitude, theta, expander_curve(scale, theta, full_at, slope_margin, knee_floor, knee_ratio))


def expander_curve(scale, theta, full_at, slope_margin, knee_floor=0.0, knee_ratio=None):
    """The expander's shape per marker, (knee, full, slope): see :func:`expander_gain`. It depends only on the
    rates and the reference displacements, so the live path computes it once and again only when they change."""
    theta = np.asarray(theta, dtype=np.float64)
    up = theta >= 1.0
    s = np.where(up, theta * (1.0 + slope_margin), theta / (1.0 + slope_margin))
    with np.errstate(divide="ignore", invalid="ignore"):
        if knee_ratio is None:
            tie = np.where(np.abs(s - 1.0) > 1e-12, (s - theta) / (s - 1.0), 1.0)
        else:
            tie = np.full_like(theta, float(knee_ratio))
        knee = np.maximum(full_at * np.asarray(scale, dtype=np.float64) * tie, knee_floor)
        full = np.where(tie > 0, knee / tie, knee)
        slope = np.where(full > knee, (theta * full - knee) / (full - knee), theta)
    return knee, full, slope


def apply_expander(magnitude: np.ndarray, theta: np.ndarray, curve) -> np.ndarray:
    """(K,) gains for displacement lengths ``magnitude`` on a curve from :func:`expander_curve`."""
    knee, full, slope = curve
    h = np.where(
        magnitude <= knee,
        magnitude,
        np.where(magnitude >= full, theta * magnitude, knee + slope * (magnitude - knee)),
    )
    g = np.ones_like(magnitude)
    moving = magnitude > 0
    g[moving] = h[moving] / magnitude[moving]
    g[theta == 1.0] = 1.0
    return g


def marker_noise(head: np.ndarray) -> np.ndarray:
    """(K,) each marker's 3D jitter (RMS length of the noise vector), from second differences over time.

    x_t - (x_{t-1} + x_{t+1}) / 2 removes smooth motion and leaves noise with variance 1.5 σ² per coordinate;
    the median absolute value (/ 0.6745 for a normal) makes it robust to fast moves and gaps.
    """
    t, k, _ = head.shape
    mad = np.empty((k, 3))
    # One coordinate at a time: the same medians as over the whole (T, K, 3) array, without its temporaries (three
    # copies of a long take).
    for i in range(k):
        for d in range(3):
            x = head[:, i, d]
            second = x[1:-1] - 0.5 * (x[:-2] + x[2:])
            with np.errstate(invalid="ignore"):
                mad[i, d] = nan_median(np.abs(second)) / 0.6745
    sigma = mad / np.sqrt(1.5)
    return np.nan_to_num(np.sqrt((sigma**2).sum(axis=1)), nan=0.0)


class SelectiveExaggerator(Exaggerator):
    """The project's default: exaggerate what moves a lot, leave subtle motion alone, never snap.

    1. Δ = head - neutral per marker; its sign-split rows are projected on the NMF basis learnt from the
       calibration's displacements, so the weights are deviations from the neutral pose (the neutral's weights
       are zero) and their running statistics follow the performer (``--stats running``).
    2. Each marker has a reference displacement P_k: the 99.5th percentile of its displacement over the
       calibration as the basis reconstructs it (denoised). With running statistics P_k follows the weights'
       2σ thresholds m_i + 2 s_i (the seed's threshold, carried from weights to markers).
    3. An expander (:func:`expander_gain`) sets a target gain per marker: 1 up to the knee (``knee_ratio`` x
       ``full_at`` x P_k, and never below 3x the marker's noise), Θ from ``full_at`` x P_k on. Skull markers keep
       gain 1.
    4. A slew limit moves each marker's output toward its target by at most Θ (1 + ``slope_margin``) times the
       input's step, or, while the input rests, by ``catch_up`` calibrated ranges per second (capped by the
       marker's recent speed). So a hard knee — selective — never makes the face snap: no output step is more than
       Θ (1 + slope_margin) times the largest input step, and a held peak reaches Θ within a few frames.
    Θ = 1 returns the input exactly (the target is the input, and the limit never binds).
    """

    def __init__(self, model: FittedModel, neutral, params: dict, stats_time_constant=None, stable=()):
        self.basis = model.basis
        self.n_rows = model.basis.shape[0] // 2
        self.signed_basis = model.basis[: self.n_rows] - model.basis[self.n_rows :]
        self.abs_basis = model.basis[: self.n_rows] + model.basis[self.n_rows :]
        self.projector = KLProjector(model.basis)
        self.stats = WeightStats(model.weight_mean, model.weight_std, stats_time_constant)
        self.neutral = np.array(neutral, dtype=np.float64)
        self.full_at = float(params["full_at"])
        self.slope_margin = float(params["slope_margin"])
        self.calibrated_scale = np.asarray(model.extra["marker_scale"], dtype=np.float64)
        self.stats_scale_ratio = np.asarray(model.extra["stats_scale_ratio"], dtype=np.float64)
        self.knee_floor = NOISE_KNEE * np.asarray(model.extra["noise"], dtype=np.float64)
        # Skull-rigid markers define the head frame: what is left of them after stabilisation is noise.
        self.rigid = np.zeros(self.calibrated_scale.size, dtype=bool)
        self.rigid[np.asarray(stable, dtype=int)] = True
        knee_ratio = float(params.get("knee_ratio", 0.0))
        self.knee_ratio = knee_ratio if knee_ratio > 0 else None
        self.catch_up = float(params.get("catch_up", 0.0))
        self._weights: np.ndarray | None = None
        self._last_head: np.ndarray | None = None
        self._last_out: np.ndarray | None = None
        self._last_time: float | None = None
        self._settling: np.ndarray | None = None
        self._control = None
        self._recent_step: np.ndarray | None = None
        n_rows = self.n_rows
        self._split = np.empty(2 * n_rows)
        self._present2 = np.empty(2 * n_rows, dtype=bool)
        self._no_times = np.zeros(self.calibrated_scale.size)

    @property
    def weights(self):
        return np.zeros(self.basis.shape[1]) if self._weights is None else self._weights

    def set_neutral(self, neutral):
        # The output keeps its place (positions, not displacements, are remembered) and settles onto the targets
        # the new neutral gives: a re-captured neutral never makes the face jump.
        super().set_neutral(neutral)
        self._settling = None

    def marker_scale(self) -> np.ndarray:
        if self.stats.frozen:
            return self.calibrated_scale
        # Running: follow the weights' statistics, keeping the calibration's ratio between the robust peak and
        # the 2σ figure (the 2σ figure sums every component at once, so it overstates a marker's range). A long
        # rest shrinks the statistics toward zero; the range never falls below RUNNING_SCALE_FLOOR of the
        # calibration's, or the first expression after a rest would be exaggerated from its first millimetre.
        running = self.stats_scale_ratio * marker_scale_from_stats(self.abs_basis, self.stats.mean, self.stats.std)
        return np.maximum(running, RUNNING_SCALE_FLOOR * self.calibrated_scale)

    def _project(self, delta: np.ndarray) -> np.ndarray:
        all_present = _split_displacement(delta, self._split, self._present2)
        e = self.projector.project(self._split, None if all_present else self._present2, self._weights)
        self._weights = e
        return e

    def step(self, head, rates, time):
        rates = np.asarray(rates, dtype=np.float64)
        # After a control change (rate, parameters, neutral) the slew limit's cap is lifted until the output has
        # reached its new target, so a still face settles onto the new Θ within a few frames.
        control = (rates.tobytes(), self.full_at, self.slope_margin, self.knee_ratio, self.catch_up)
        if self._settling is None or control != self._control:
            self._settling = np.ones(head.shape[0], dtype=bool)
            self._control = control
        slew = self.knee_ratio is not None
        if slew and self._last_head is None:
            # Per marker: where it was last seen, what was output then, and when (a marker that drops out keeps
            # these, so on its return it is limited by how far it moved meanwhile instead of jumping to its target).
            self._last_head = np.full_like(head, np.nan)
            self._last_out = np.full_like(head, np.nan)
            self._last_time = np.full(head.shape[0], float(time))
            self._recent_step = np.zeros(head.shape[0])
        stats = self.stats
        alpha = stats.advance(time)
        projector = self.projector
        out = np.empty_like(head)
        e = np.empty(self.basis.shape[1])
        start = self._weights
        iterations, converged = _selective_frame(
            head, self.neutral, self._split, self._present2, projector.basis, start if start is not None else e,
            start is not None, projector.tol, projector.max_iter, projector.newton_stop, e,
            stats.mean, stats.var, alpha, not stats.frozen, self.abs_basis, self.stats_scale_ratio,
            self.calibrated_scale, RUNNING_SCALE_FLOOR, rates, self.full_at, self.slope_margin, self.knee_floor,
            self.knee_ratio if slew else 0.0, self.rigid, slew, self.catch_up, float(time), self._settling,
            self._last_head if slew else head, self._last_out if slew else head,
            self._last_time if slew else self._no_times, self._recent_step if slew else self._no_times,
            RECENT_SPEED_SECONDS, out)
        projector.last_iterations, projector.last_converged = iterations, converged
        self._weights = e
        return out

    def fill(self, head):
        missing = ~np.isfinite(head[:, 0])
        if not missing.any():
            return head
        e = self._project(head - self.neutral)
        filled = head.copy()
        filled[missing] = (self.neutral + (self.signed_basis @ e).reshape(head.shape))[missing]
        return filled



@njit(cache=True)
def _split_displacement(delta, split, present2):
    """split <- [max(Δ, 0); max(-Δ, 0)] of the (K, 3) displacement's rows (0 where missing), present2 <- the
    rows observed (both halves); returns whether every row is. :func:`split_signs` in one pass, in place."""
    k = delta.shape[0]
    n = 3 * k
    all_present = True
    for i in range(k):
        for c in range(3):
            v = delta[i, c]
            row = 3 * i + c
            ok = np.isfinite(v)
            all_present = all_present and ok
            present2[row] = ok
            present2[n + row] = ok
            if not ok:
                v = 0.0
            split[row] = max(v, 0.0)
            split[n + row] = max(-v, 0.0)
    return all_present


@njit(cache=True)
def _nan_maximum(a, b):
    """np.maximum of two floats (NaN if either is)."""
    if a != a or b != b:
        return np.nan
    return a if a >= b else b


@njit(cache=True)
def _nan_minimum(a, b):
    """np.minimum of two floats (NaN if either is)."""
    if a != a or b != b:
        return np.nan
    return a if a <= b else b


@njit(cache=True, error_model="numpy")
def _selective_output(head, delta, neutral, rates, scale, full_at, slope_margin, knee_floor, knee_ratio, rigid,
                      slew, catch_up, time, settling, last_head, last_out, last_time, recent_step, recent_seconds,
                      out):
    """Steps 3 and 4 of :class:`SelectiveExaggerator` for one frame, compiled: per marker the expander's curve
    (the formulas of :func:`expander_curve`) and gain (:func:`apply_expander`), the target, then the slew limit,
    without a numpy call per step. ``knee_ratio`` <= 0 is the default knee; with ``slew`` False the target is the
    output and the state arrays are not touched.

    The slew limit moves each marker's output toward its target by at most s = Θ (1 + slope_margin) times the
    input's step, or, while the input rests, by ``catch_up`` calibrated ranges per second, capped by s times the
    marker's recent speed (its largest input step, decaying with a time constant of ``recent_seconds``). The cap
    keeps every output step within s times the largest input step (the pop bound) however slow the take. While
    ``settling`` (after a control change) the cap is lifted until the output has reached its target. A NaN input
    step (missing now, or never seen) binds no limit, as in numpy's comparisons."""
    k = head.shape[0]
    for i in range(k):
        theta = rates[i]
        if theta >= 1.0:
            s = theta * (1.0 + slope_margin)
        else:
            s = theta / (1.0 + slope_margin)
        if knee_ratio <= 0.0:
            tie = (s - theta) / (s - 1.0) if abs(s - 1.0) > 1e-12 else 1.0
        else:
            tie = knee_ratio
        knee = _nan_maximum(full_at * scale[i] * tie, knee_floor[i])
        full = knee / tie if tie > 0 else knee
        slope = (theta * full - knee) / (full - knee) if full > knee else theta
        d0, d1, d2 = delta[i, 0], delta[i, 1], delta[i, 2]
        magnitude = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if magnitude <= knee:
            h = magnitude
        elif magnitude >= full:
            h = theta * magnitude
        else:
            h = knee + slope * (magnitude - knee)
        gain = h / magnitude if magnitude > 0 else 1.0
        if theta == 1.0 or rigid[i]:
            gain = 1.0                     # exactly the input at Θ = 1; skull markers are noise after stabilising
        t0 = neutral[i, 0] + gain * d0
        t1 = neutral[i, 1] + gain * d1
        t2 = neutral[i, 2] + gain * d2
        if not slew:
            out[i, 0], out[i, 1], out[i, 2] = t0, t1, t2
            continue
        s_limit = theta * (1.0 + slope_margin) if theta >= 1.0 else 1.0 + slope_margin
        dt = max(0.0, time - last_time[i])
        e0 = head[i, 0] - last_head[i, 0]
        e1 = head[i, 1] - last_head[i, 1]
        e2 = head[i, 2] - last_head[i, 2]
        step_in = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        decayed = recent_step[i] * np.exp(-dt / recent_seconds)
        if step_in != step_in:                     # np.fmax: the other one where one is NaN
            recent = decayed
        elif decayed != decayed:
            recent = step_in
        else:
            recent = max(step_in, decayed)
        catch = catch_up * scale[i] * dt
        other = catch if settling[i] else _nan_minimum(catch, s_limit * recent)
        limit = _nan_maximum(s_limit * step_in, other)
        w0 = t0 - last_out[i, 0]
        w1 = t1 - last_out[i, 1]
        w2 = t2 - last_out[i, 2]
        length = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        factor = limit / length if length > limit else 1.0
        if not np.isfinite(head[i, 0]):
            out[i, 0] = out[i, 1] = out[i, 2] = np.nan
            continue
        # A marker seen for the first time starts on its target: there is no earlier output to follow.
        first = not np.isfinite(last_out[i, 0])
        if first:
            out[i, 0], out[i, 1], out[i, 2] = t0, t1, t2
        else:
            out[i, 0] = last_out[i, 0] + factor * w0
            out[i, 1] = last_out[i, 1] + factor * w1
            out[i, 2] = last_out[i, 2] + factor * w2
        settling[i] = settling[i] and factor < 1.0 and not first
        last_head[i, 0], last_head[i, 1], last_head[i, 2] = head[i, 0], head[i, 1], head[i, 2]
        last_out[i, 0], last_out[i, 1], last_out[i, 2] = out[i, 0], out[i, 1], out[i, 2]
        last_time[i] = time
        recent_step[i] = recent



@njit(cache=True, error_model="numpy")
def _selective_frame(head, neutral, split, present2, basis, start, has_start, tol, max_iter, newton_stop, e,
                     stats_mean, stats_var, alpha, running, abs_basis, stats_scale_ratio, calibrated_scale,
                     scale_floor, rates, full_at, slope_margin, knee_floor, knee_ratio, rigid, slew, catch_up, time,
                     settling, last_head, last_out, last_time, recent_step, recent_seconds, out):
    """One frame of :class:`SelectiveExaggerator` in one compiled call (a live frame's Python and dispatch cost
    is paid once): the displacement and its sign-split rows (:func:`_split_displacement`), the weights e
    (:func:`~streamer.core.nmf._kl_project`, warm-started from ``start``), the running statistics' update with
    weight ``alpha`` (:meth:`WeightStats.update`'s arithmetic; 0: no update), the reference displacement per
    marker (:meth:`SelectiveExaggerator.marker_scale`), then the expander and slew limit
    (:func:`_selective_output`). Returns the projection's (iterations, converged)."""
    k = head.shape[0]
    delta = np.empty((k, 3))
    for i in range(k):
        for c in range(3):
            delta[i, c] = head[i, c] - neutral[i, c]
    all_present = _split_displacement(delta, split, present2)
    if all_present:
        present2[:] = True
    iterations, converged = _kl_project(basis, split, present2, start, has_start, tol, max_iter, newton_stop, e)
    r = e.size
    if running and alpha > 0.0:
        for j in range(r):
            d = e[j] - stats_mean[j]
            stats_mean[j] += alpha * d
            stats_var[j] = (1.0 - alpha) * (stats_var[j] + alpha * d * d)
    if running:
        # The 2σ figure per marker (marker_scale_from_stats), times the calibration's ratio, never below
        # scale_floor of the calibration's reference.
        threshold = np.empty(r)
        for j in range(r):
            threshold[j] = stats_mean[j] + 2.0 * np.sqrt(stats_var[j])
        scale = np.empty(k)
        for i in range(k):
            total = 0.0
            for c in range(3):
                v = 0.0
                for j in range(r):
                    v += abs_basis[3 * i + c, j] * threshold[j]
                total += v * v
            scale[i] = max(stats_scale_ratio[i] * np.sqrt(total), scale_floor * calibrated_scale[i])
    else:
        scale = calibrated_scale
    _selective_output(head, delta, neutral, rates, scale, full_at, slope_margin, knee_floor, knee_ratio, rigid,
                      slew, catch_up, time, settling, last_head, last_out, last_time, recent_step, recent_seconds,
                      out)
    return iterations, converged


def marker_scale_from_stats(abs_basis: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """(K,) displacement length of each marker with every component at its 2σ threshold m_i + 2 s_i.

    Uses |b+| + |b-| per row (a component moves a coordinate one way or the other, never both), combined over
    the three coordinates of the marker.
    """
    per_row = abs_basis @ (mean + 2.0 * std)
    return np.sqrt((per_row.reshape(-1, 3) ** 2).sum(axis=1))


SCALE_PERCENTILE = 99.5
#: With running statistics a marker's reference displacement stays above this fraction of the calibration's.
RUNNING_SCALE_FLOOR = 0.5
#: Memory of a marker's recent speed for the slew limiter's catch-up, in seconds.
RECENT_SPEED_SECONDS = 0.5
#: The expander's knee is never below this many times the marker's noise: jitter is never exaggerated.
NOISE_KNEE = 3.0


class SelectiveMethod(Method):
    name = "selective"
    summary = "NMF of displacements, per-marker 2σ reference, slope-limited expander (the default)"
    #: full_at: fraction of P_k from which the full rate applies (0.4: a performance reaching 40% of the
    #: calibrated range gets the full Θ at its peak). knee_ratio: where exaggeration begins, as a fraction of the
    #: full-gain point (0.5: at 20% of the range). slope_margin: no output step exceeds Θ (1 + 0.095) times the
    #: largest input step. catch_up: once the input rests, the output closes the rest of the gap at 4 calibrated
    #: ranges per second (never faster than its recent speed allows). On the AnimFace takes every value of
    #: full_at in 0.35-0.45, knee_ratio in 0.4-0.6 and catch_up in 2-8 meets the targets (README, methods).
    default_params: ClassVar[dict] = {"full_at": 0.4, "knee_ratio": 0.5, "slope_margin": 0.095, "catch_up": 4.0}
    rows_per_marker = 6

    @classmethod
    def extra_shapes(cls, n_markers):
        return {key: (int(n_markers),) for key in ("marker_scale", "stats_scale_ratio", "noise")}

    @classmethod
    def fit(cls, head, neutral, options, progress=None):
        t, k, _ = head.shape
        delta = (head - neutral).reshape(t, 3 * k)                  # one row per frame
        chosen = spanning_frames(delta, NMF_MAX_FRAMES)
        sub = delta[chosen].T
        mask = np.isfinite(sub)
        result = _fit_basis(split_signs(np.where(mask, sub, 0.0)), np.concatenate([mask, mask], axis=0), options,
                            progress)
        del sub, mask

        def frame_rows(a, b):
            part = delta[a:b]
            present = np.isfinite(part)
            values = np.where(present, part, 0.0)
            return (np.concatenate([np.maximum(values, 0.0), np.maximum(-values, 0.0)], axis=1),
                    np.concatenate([present, present], axis=1))

        weights = _project_rows(result.basis, frame_rows, t)
        mean, std = weights.mean(axis=1), weights.std(axis=1)
        abs_basis = result.basis[: 3 * k] + result.basis[3 * k :]
        signed = result.basis[: 3 * k] - result.basis[3 * k :]
        # Each marker's displacement as the basis reconstructs it, a chunk of frames at a time (bounded memory).
        length = np.empty((t, k))
        for a in range(0, t, PROJECT_CHUNK):
            b = min(t, a + PROJECT_CHUNK)
            recon = (signed @ weights[:, a:b]).T.reshape(b - a, k, 3)
            length[a:b] = np.sqrt((recon**2).sum(axis=2))
        scale = np.percentile(length, SCALE_PERCENTILE, axis=0)
        stats_scale = marker_scale_from_stats(abs_basis, mean, std)
        return FittedModel(
            basis=result.basis, weights=weights, weight_mean=mean, weight_std=std,
            extra={"marker_scale": scale, "stats_scale_ratio": scale / np.maximum(stats_scale, 1e-12),
                   "noise": marker_noise(head)},
            divergence=result.divergence, sweeps=result.n_iter, basis_frames=len(chosen),
        )

    @classmethod
    def exaggerator(cls, model, neutral, params, stats_time_constant=None, stable=()):
        merged = {**cls.default_params, **(params or {})}
        return SelectiveExaggerator(model, neutral, merged, stats_time_constant, stable)


# ------------------------------------------------------------------------------------------------------------ cartoon
def _dominant_sigma(head: np.ndarray, neutral: np.ndarray) -> float:
    return float(sigma_for_frequency(dominant_frequency(head - neutral)))


class CausalCartoonExaggerator(Exaggerator):
    """Wang et al.'s filter with the future side of the kernel cut (lookahead 0): no added latency, so each
    output belongs to the frame just pushed, but a constant-velocity motion comes out ``time_shift_frames`` early
    (see :mod:`streamer.core.cartoon`). A lookahead would delay every output by that many frames, which a
    frame-in, frame-out pipeline cannot carry, so it is not offered."""

    def __init__(self, model: FittedModel, neutral):
        self.neutral = np.array(neutral, dtype=np.float64)
        self.sigma = float(model.extra["sigma"][0])
        self.filter = None

    def step(self, head, rates, time):
        if self.filter is None:
            self.filter = CausalCartoonFilter(head.shape[0], self.sigma, rates, lookahead=0)
        self.filter.set_rate(rates)
        return self.neutral + self.filter.step(head - self.neutral)


class CartoonMethod(Method):
    """Wang, Drucker, Agrawala & Cohen 2006, as published: centred (non-causal) LoG kernel, width from the
    calibration's dominant frequency. Offline only."""

    name = "cartoon"
    causal = False
    uses_nmf = False
    summary = "Cartoon Animation Filter x - A (x * LoG), centred kernel (offline only)"

    @classmethod
    def extra_shapes(cls, n_markers):
        return {"sigma": (1,)}

    @classmethod
    def fit(cls, head, neutral, options, progress=None):
        empty = np.zeros((0,))
        return FittedModel(np.zeros((3 * head.shape[1], 0)), np.zeros((0, head.shape[0])), empty, empty,
                           {"sigma": np.array([_dominant_sigma(head, neutral)])}, empty)

    @classmethod
    def exaggerate_offline(cls, head: np.ndarray, neutral: np.ndarray, model: FittedModel, rates: np.ndarray):
        """(T, K, 3) head-frame frames -> exaggerated head-frame frames (the whole take at once)."""
        sigma = float(model.extra["sigma"][0])
        return neutral + cartoon_exaggerate(head - neutral, rates, sigma)


class CausalCartoonMethod(CartoonMethod):
    name = "cartoon-causal"
    causal = True
    summary = "Cartoon Animation Filter with the kernel's future cut: live, no added latency, leads motion"

    @classmethod
    def exaggerator(cls, model, neutral, params, stats_time_constant=None, stable=()):
        return CausalCartoonExaggerator(model, neutral)


METHODS: dict[str, type[Method]] = {
    m.name: m
    for m in (SelectiveMethod, PaperMethod, CaricatureMethod, UniformMethod, CartoonMethod, CausalCartoonMethod)
}
DEFAULT_METHOD = "selective"


def get_method(name: str) -> type[Method]:
    try:
        return METHODS[name]
    except KeyError:
        raise UsageError(f"unknown method {name!r}; known: {', '.join(METHODS)}") from None
