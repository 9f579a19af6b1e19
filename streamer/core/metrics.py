"""Quality figures of an exaggeration (docs/design.md section 2) and the paper's validation curves (Fig. 2, Table 1).

Everything here is pure and works on head-frame arrays: ``(T, K, 3)`` marker positions after head stabilisation,
with NaN rows for missing markers, and the neutral pose ``(K, 3)`` in the same frame and units. "Distance" is the
Euclidean distance of a marker from its neutral position; "step" the distance a marker moves from one frame to the
next (a step touching a missing frame does not count).

The figures compare an exaggerated take with its input, the Θ = 1 reference: for a method that gives back its
input at Θ = 1 that is the same as comparing with the method's own Θ = 1 output, and for one that does not
(``caricature``) it measures what the user sees against what the performer did.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from streamer.core.take import unit_scale
from streamer.errors import UsageError

#: Subtle-motion frames: the mover is at least this far from neutral (millimetres) ...
SUBTLE_MIN_MM = 1.0
#: ... and at most this fraction of its own peak distance from neutral.
SUBTLE_MAX_FRACTION = 0.30
#: A mover counts for the subtle-motion gain only with more than this many subtle frames.
SUBTLE_MIN_FRAMES = 10


@dataclass(frozen=True)
class QualityFigures:
    """The quality figures of one exaggerated take (definitions in docs/design.md section 2).

    Attributes:
        rate: the exaggeration rate Θ the output was made with.
        movers: indices of the markers that move most in the input, most first (skull-rigid markers and markers
            that never move more than 1 mm from neutral left out).
        peak_gain: per mover, (max distance from neutral in the output) / (the same in the input).
        pop_ratio: max(pop_ratio_global, pop_ratio_movers); above 1 the output jumps harder than scaling would.
        pop_ratio_global: (largest step of any marker in the output) / (Θ x largest step of any marker in the input).
        pop_ratio_movers: the largest, over movers, of (mover's largest output step) / (Θ x its largest input step).
        subtle_gain: median over the qualifying movers of each one's median per-frame gain
            |out - n| / |in - n| on its subtle frames (NaN when no mover qualifies).
        subtle_movers: how many movers qualified (more than :data:`SUBTLE_MIN_FRAMES` subtle frames).
        stable_drift: largest distance of a skull-rigid marker from its neutral position in the output (NaN
            without stable markers), in the arrays' units.
        stable_drift_input: the same in the input (Θ = 1).
    """

    rate: float
    movers: tuple[int, ...]
    peak_gain: tuple[float, ...]
    pop_ratio: float
    pop_ratio_global: float
    pop_ratio_movers: float
    subtle_gain: float
    subtle_movers: int
    stable_drift: float
    stable_drift_input: float

    @property
    def peak_gain_min(self) -> float:
        return min(self.peak_gain) if self.peak_gain else float("nan")

    @property
    def peak_gain_max(self) -> float:
        return max(self.peak_gain) if self.peak_gain else float("nan")


@dataclass(frozen=True)
class IdentityCheck:
    """How far an output is from its input (the Θ = 1 identity).

    Attributes:
        max_error: largest |difference| of any coordinate present in both, in the arrays' units (0 when none).
        appeared: marker-frames missing in the input but present in the output.
        vanished: marker-frames present in the input but missing in the output.
    """

    max_error: float
    appeared: int
    vanished: int

    @property
    def missing_kept(self) -> bool:
        """Every missing marker is still missing and every present one still present."""
        return self.appeared == 0 and self.vanished == 0


def _check_frames(name: str, frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim != 3 or frames.shape[2] != 3:
        raise UsageError(f"{name} must be (T, K, 3), got {frames.shape}")
    return frames


def _check_pair(original, exaggerated, neutral=None):
    original = _check_frames("original", original)
    exaggerated = _check_frames("exaggerated", exaggerated)
    if original.shape != exaggerated.shape:
        raise UsageError(f"original {original.shape} and exaggerated {exaggerated.shape} differ in shape")
    if neutral is not None:
        neutral = np.asarray(neutral, dtype=np.float64)
        if neutral.shape != original.shape[1:]:
            raise UsageError(f"neutral must be (K, 3) = {original.shape[1:]}, got {neutral.shape}")
    return original, exaggerated, neutral


def _nanmax(values, axis=None):
    """nanmax that gives NaN, not a warning, where everything is missing (or nothing is there)."""
    values = np.asarray(values, dtype=np.float64)
    if axis is None:
        finite = values[~np.isnan(values)]
        return float(finite.max()) if finite.size else float("nan")
    if values.shape[axis] == 0:
        return np.full(np.delete(values.shape, axis), np.nan)
    best = np.where(np.isnan(values), -np.inf, values).max(axis=axis)
    return np.where(np.isneginf(best), np.nan, best)


def distances(frames: np.ndarray, neutral: np.ndarray) -> np.ndarray:
    """(T, K) distance of each marker from its neutral position (NaN where missing)."""
    frames = _check_frames("frames", frames)
    return np.linalg.norm(frames - np.asarray(neutral, dtype=np.float64)[None], axis=2)


def steps(frames: np.ndarray) -> np.ndarray:
    """(T - 1, K) distance each marker moves from frame t to t + 1 (NaN where either frame misses it)."""
    frames = _check_frames("frames", frames)
    return np.linalg.norm(np.diff(frames, axis=0), axis=2)


def max_distances(frames: np.ndarray, neutral: np.ndarray) -> np.ndarray:
    """(K,) each marker's largest distance from neutral over the take (the paper's Table 1); NaN if never seen."""
    return _nanmax(distances(frames, neutral), axis=0)


def change_rate(frames: np.ndarray, neutral: np.ndarray) -> np.ndarray:
    """(T,) distance of each frame from the neutral frame (the paper's Fig. 2 "change rate").

    It is the norm of the frame's whole displacement from neutral, sqrt(sum over markers of |x_k - n_k|^2), i.e.
    the Euclidean distance between the two frames as 3K-vectors. Missing markers are left out of the sum (so a gap
    lowers the curve); a frame with every marker missing gives NaN.
    """
    d = distances(frames, neutral)
    present = ~np.isnan(d)
    total = np.sqrt(np.where(present, d * d, 0.0).sum(axis=1))
    return np.where(present.any(axis=1), total, np.nan)


def curve_peaks(curve: np.ndarray, *, min_separation: int = 30, prominence: float = 0.25) -> np.ndarray:
    """Indices of the clear peaks of a curve such as :func:`change_rate`, in time order.

    A peak must stand out by ``prominence`` x (the curve's range) and be at least ``min_separation`` frames from
    a higher one. The curve's global maximum is always among them (when the curve has any finite value).
    """
    from scipy.signal import find_peaks

    curve = np.asarray(curve, dtype=np.float64)
    finite = np.isfinite(curve)
    if not finite.any():
        return np.zeros(0, dtype=int)
    filled = np.where(finite, curve, np.nanmin(curve))
    span = float(filled.max() - filled.min())
    # Pad with the minimum so a maximum at either end of the take counts as a peak.
    padded = np.concatenate([[filled.min()], filled, [filled.min()]])
    peaks, _ = find_peaks(padded, prominence=prominence * span if span > 0 else None,
                          distance=max(1, int(min_separation)))
    peaks = peaks - 1
    top = int(np.argmax(filled))
    if top not in peaks:
        peaks = np.sort(np.append(peaks, top))
    return peaks.astype(int)


def pick_movers(original: np.ndarray, neutral: np.ndarray, stable_idx=(), n_movers: int = 8,
                min_peak: float = 0.0) -> np.ndarray:
    """Indices of the ``n_movers`` markers with the largest peak distance from neutral, skull-rigid ones left out,
    largest first. Fewer when the take has fewer candidates: markers never seen, and markers whose peak distance
    is not above ``min_peak`` (a marker that does not move has a gain of noise over noise), are not candidates."""
    peak = max_distances(original, neutral)
    candidates = np.ones(peak.shape[0], dtype=bool)
    candidates[np.asarray(stable_idx, dtype=int)] = False
    candidates &= np.isfinite(peak) & (np.nan_to_num(peak) > min_peak)
    idx = np.flatnonzero(candidates)
    order = np.argsort(-peak[idx], kind="stable")
    return idx[order[: max(0, int(n_movers))]]


def quality_figures(original: np.ndarray, exaggerated: np.ndarray, neutral: np.ndarray, rate: float,
                    stable_idx=(), *, n_movers: int = 8, units: str = "mm") -> QualityFigures:
    """The quality figures of ``exaggerated`` against its input.

    Args:
        original: (T, K, 3) the input in the head frame (NaN rows missing).
        exaggerated: (T, K, 3) the output at ``rate`` in the same frame.
        neutral: (K, 3) the neutral pose the method used.
        rate: the exaggeration rate Θ (> 0).
        stable_idx: indices of the skull-rigid markers (left out of the movers; their drift is reported).
        n_movers: how many of the markers that move most to judge.
        units: length unit of the arrays (the subtle-motion band starts at 1 mm).
    """
    original, exaggerated, neutral = _check_pair(original, exaggerated, neutral)
    if not (np.isfinite(rate) and rate > 0):
        raise UsageError(f"rate must be positive, got {rate}")
    stable_idx = np.asarray(stable_idx, dtype=int).reshape(-1)
    one_mm = unit_scale("mm", units)

    d_in = distances(original, neutral)
    d_out = distances(exaggerated, neutral)
    movers = pick_movers(original, neutral, stable_idx, n_movers, min_peak=SUBTLE_MIN_MM * one_mm)

    peak_in = _nanmax(d_in, axis=0)
    peak_out = _nanmax(d_out, axis=0)
    peak_gain = tuple(float(peak_out[k] / peak_in[k]) if peak_in[k] > 0 else float("nan") for k in movers)

    step_in = _nanmax(steps(original), axis=0)
    step_out = _nanmax(steps(exaggerated), axis=0)
    pop_global = _ratio(_nanmax(step_out), rate * _nanmax(step_in))
    pop_movers = _nanmax(np.array([_ratio(step_out[k], rate * step_in[k]) for k in movers], dtype=float))
    pop = _nanmax(np.array([pop_global, pop_movers], dtype=float))

    mover_gains = []
    for k in movers:
        band = (d_in[:, k] >= SUBTLE_MIN_MM * one_mm) & (d_in[:, k] <= SUBTLE_MAX_FRACTION * peak_in[k])
        band &= np.isfinite(d_out[:, k])
        if band.sum() > SUBTLE_MIN_FRAMES:
            mover_gains.append(float(np.median(d_out[band, k] / d_in[band, k])))
    subtle = float(np.median(mover_gains)) if mover_gains else float("nan")

    if stable_idx.size:
        drift_out = _nanmax(d_out[:, stable_idx])
        drift_in = _nanmax(d_in[:, stable_idx])
    else:
        drift_out = drift_in = float("nan")

    return QualityFigures(
        rate=float(rate),
        movers=tuple(int(k) for k in movers),
        peak_gain=peak_gain,
        pop_ratio=float(pop),
        pop_ratio_global=float(pop_global),
        pop_ratio_movers=float(pop_movers),
        subtle_gain=subtle,
        subtle_movers=len(mover_gains),
        stable_drift=float(drift_out),
        stable_drift_input=float(drift_in),
    )


def _ratio(num: float, den: float) -> float:
    return float(num / den) if np.isfinite(num) and np.isfinite(den) and den > 0 else float("nan")


def identity_error(original: np.ndarray, output: np.ndarray) -> IdentityCheck:
    """Compare an output with its input coordinate by coordinate (the Θ = 1 identity check).

    Args:
        original, output: (T, K, 3) in the same frame and units (capture space or head frame).
    """
    original, output, _ = _check_pair(original, output)
    present_in = np.isfinite(original).all(axis=2)
    present_out = np.isfinite(output).all(axis=2)
    both = present_in & present_out
    err = float(np.abs(original[both] - output[both]).max()) if both.any() else 0.0
    return IdentityCheck(
        max_error=err,
        appeared=int((~present_in & present_out).sum()),
        vanished=int((present_in & ~present_out).sum()),
    )


def lip_crossing_frames(original: np.ndarray, exaggerated: np.ndarray, pairs: np.ndarray,
                        vertical: np.ndarray) -> np.ndarray:
    """(T,) bool: frames where some upper-lip marker is below its paired lower-lip marker along ``vertical`` in
    the output while it is not in the input. A pair with a marker missing in either array does not count there.

    Args:
        original, exaggerated: (T, K, 3) head-frame positions.
        pairs: (P, 2) from :func:`streamer.core.lips.pair_lip_markers`.
        vertical: (3,) unit vector up the face in the head frame.
    """
    original, exaggerated, _ = _check_pair(original, exaggerated)
    pairs = np.asarray(pairs, dtype=int).reshape(-1, 2)
    if pairs.shape[0] == 0:
        return np.zeros(original.shape[0], dtype=bool)
    v = np.asarray(vertical, dtype=np.float64)
    v = v / np.linalg.norm(v)
    gap_in = (original[:, pairs[:, 0]] - original[:, pairs[:, 1]]) @ v      # (T, P), > 0 when apart
    gap_out = (exaggerated[:, pairs[:, 0]] - exaggerated[:, pairs[:, 1]]) @ v
    crossed = (gap_out < 0) & (gap_in >= 0)                                   # NaN compares False: left out
    return crossed.any(axis=1)


def lip_crossings(original: np.ndarray, exaggerated: np.ndarray, pairs: np.ndarray, vertical: np.ndarray) -> int:
    """Number of frames where the output crosses the lips and the input does not (see :func:`lip_crossing_frames`)."""
    return int(lip_crossing_frames(original, exaggerated, pairs, vertical).sum())
