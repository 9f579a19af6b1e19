"""A bounded, deterministic subset of a long take's frames that spans its motion.

A range-of-motion take of half an hour at 120 Hz holds 216,000 frames, most of them near another one (the face
moves slowly against the frame rate). The calibration's two costly fits (the NMF basis and the rig adaptation)
need the range of poses, not every frame, so above a cap they learn from a subset:

- the extremes: for each coordinate of each marker's displacement (x, y, z), the ``extremes`` frames where it is
  largest and the ``extremes`` where it is smallest, so that no pose at the edge of the take's range (the widest
  jaw opening, the highest brow) is left out however briefly it is held;
- a stride: frames evenly spaced over the take fill the rest of the cap, so the subset keeps the take's mix of
  poses (how often each is held), which a subset of extremes alone would not.

Takes at or below the cap are used whole, so their calibration is exactly what it was without a cap. Pure: an
array in, sorted frame indices out.
"""

from __future__ import annotations

import numpy as np

from streamer.errors import UsageError

#: Extreme frames kept per coordinate and direction.
DEFAULT_EXTREMES = 2


def spanning_frames(rows: np.ndarray, cap: int, extremes: int = DEFAULT_EXTREMES) -> np.ndarray:
    """Sorted indices of at most ``cap`` frames of ``rows`` (T, n): one row per frame (e.g. the flattened
    displacement from neutral; NaN where a marker is missing), all T when T <= cap (module docstring)."""
    rows = np.asarray(rows)
    if rows.ndim != 2:
        raise UsageError(f"spanning_frames needs (frames, values), got shape {rows.shape}")
    cap = int(cap)
    if cap < 2:
        raise UsageError(f"a frame cap must be at least 2, got {cap}")
    total = rows.shape[0]
    if total <= cap:
        return np.arange(total)
    chosen = [np.array([0, total - 1])]
    k = max(0, min(int(extremes), total))
    if k:
        for c in range(rows.shape[1]):
            column = rows[:, c]
            seen = np.isfinite(column)
            if not seen.any():
                continue
            high = np.where(seen, column, -np.inf)
            low = np.where(seen, -column, -np.inf)
            for values in (high, low):
                top = np.argpartition(values, total - k)[total - k:]
                chosen.append(top[np.isfinite(values[top])])
    extreme = np.unique(np.concatenate(chosen))
    if extreme.size >= cap:
        # More extremes than room: keep an even share of them (still deterministic).
        return extreme[np.linspace(0, extreme.size - 1, cap).round().astype(int)]
    stride = np.linspace(0, total - 1, cap - extreme.size).round().astype(int)
    out = np.union1d(extreme, stride)
    if out.size < cap:
        # Stride frames that coincided with an extreme: fill up with frames between the stride's.
        spare = np.setdiff1d(np.linspace(0, total - 1, 2 * cap).round().astype(int), out)
        out = np.union1d(out, spare[np.linspace(0, spare.size - 1, min(cap - out.size, spare.size))
                                    .round().astype(int)] if spare.size else spare)
    return out[:cap] if out.size > cap else out
