"""Head stabilisation: remove the skull's rigid motion so that only facial deformation is exaggerated.

A few markers ride on the skull (forehead, nose bridge). Each frame, a weighted Kabsch fit maps their neutral
positions onto where they are seen; the inverse of that rigid transform brings the whole frame into the head's
frame (the neutral pose's frame). After exaggeration the head motion is put back with the same transform, so the
head moves exactly as captured and only the face is exaggerated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from streamer.core.nanstats import nan_mean, nan_std
from streamer.errors import InputError, UsageError

#: Fewest skull markers a rigid fit needs (three non-collinear points fix a rotation).
MIN_STABLE = 3


def kabsch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid transform (R, t) minimising sum |R @ source_i + t - target_i|^2.

    Args:
        source, target: (N, 3) corresponding points, N >= 3, no NaN.
    Returns:
        R (3, 3) proper rotation, t (3,).
    """
    # Written lean: it runs once per live frame, where numpy's generic mean/det wrappers cost more than the SVD.
    n = source.shape[0]
    cs = source.sum(axis=0) / n
    ct = target.sum(axis=0) / n
    h = (source - cs).T @ (target - ct)
    u, _, vt = np.linalg.svd(h)
    r = vt.T @ u.T
    if _det3(r) < 0:
        # A reflection fits better than any rotation (near-planar points): flip the axis of least variance.
        vt[2] = -vt[2]
        r = vt.T @ u.T
    return r, ct - r @ cs


def _det3(m: np.ndarray) -> float:
    return float(m[0, 0] * (m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1])
                 - m[0, 1] * (m[1, 0] * m[2, 2] - m[1, 2] * m[2, 0])
                 + m[0, 2] * (m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0]))


def choose_stable_markers(frames: np.ndarray, count: int = 4) -> np.ndarray:
    """Indices of the ``count`` markers whose mutual distances vary least over ``frames``.

    "Vary least" is measured as strain: the standard deviation of a pair's distance over its mean. Absolute
    spread would favour neighbours that move together (two markers on one eyelid keep their distance while the
    lid closes); strain favours markers far apart that keep their distance, which is what a rigid skull does.
    Greedy: start from the pair with the least strain, then add the marker whose largest strain to the chosen
    ones is least. Distances are only compared over frames where both markers are present.

    Args:
        frames: (T, K, 3) with NaN for missing markers.
    """
    t, k, _ = frames.shape
    if k < MIN_STABLE:
        raise UsageError(f"head stabilisation needs at least {MIN_STABLE} markers, the take has {k}")
    count = max(MIN_STABLE, min(count, k))
    # Subsample long takes: the variability of a distance is well estimated from a few hundred frames.
    step = max(1, t // 600)
    x = frames[::step]
    diff = x[:, :, None, :] - x[:, None, :, :]
    dist = np.sqrt(np.einsum("tijc,tijc->tij", diff, diff))
    with np.errstate(invalid="ignore", divide="ignore"):
        strain = nan_std(dist, axis=0) / nan_mean(dist, axis=0)
    seen = np.isfinite(dist).sum(axis=0)
    strain[(seen < max(3, x.shape[0] // 2)) | ~np.isfinite(strain)] = np.inf  # rarely seen: cannot anchor
    np.fill_diagonal(strain, np.inf)
    i, j = np.unravel_index(np.argmin(strain), strain.shape)
    chosen = [int(i), int(j)]
    while len(chosen) < count:
        score = strain[:, chosen].max(axis=1)
        score[chosen] = np.inf
        chosen.append(int(np.argmin(score)))
    return np.array(sorted(chosen), dtype=int)


@dataclass(frozen=True)
class HeadStabiliser:
    """Per-frame rigid fit of skull markers to their neutral positions.

    Attributes:
        stable: (S,) indices of the skull-rigid markers in the frame's marker order (may be empty: no
            stabilisation, the identity pose).
        reference: (S, 3) their neutral positions in the head frame.
    """

    stable: np.ndarray
    reference: np.ndarray

    def pose(self, positions: np.ndarray, previous: tuple[np.ndarray, np.ndarray] | None = None):
        """Head pose (R, t) of one frame: capture = R @ head + t.

        Missing stable markers are left out of the fit; with fewer than three present the previous pose is kept
        (identity if there is none), so a brief occlusion does not make the head jump.

        Args:
            positions: (K, 3) frame, NaN for missing.
            previous: the last frame's pose.
        Returns:
            (R (3, 3), t (3,), fitted: bool).
        """
        if self.stable.size == 0:
            return np.eye(3), np.zeros(3), True
        seen = positions[self.stable]
        ok = np.isfinite(seen[:, 0])
        if ok.sum() < MIN_STABLE:
            if previous is None:
                return np.eye(3), np.zeros(3), False
            return previous[0], previous[1], False
        r, t = kabsch(self.reference[ok], seen[ok])
        return r, t, True

    def to_head(self, positions: np.ndarray, r: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(K, 3) capture-space positions into the head frame."""
        return capture_to_head(positions, r, t)

    @staticmethod
    def to_capture(head_positions: np.ndarray, r: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(K, 3) head-frame positions back into capture space."""
        return head_to_capture(head_positions, r, t)


# The one definition of the head frame: a pose (R, t) maps head -> capture as x_capture = R x_head + t. Each takes
# one frame ((K, 3) points, R (3, 3), t (3,)) or a take ((T, K, 3), (T, 3, 3), (T, 3)).


def capture_to_head(points: np.ndarray, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Capture-space points into the head frame of the pose (``rotation``, ``translation``)."""
    return (points - translation[..., None, :]) @ rotation


def head_to_capture(points: np.ndarray, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Head-frame points into capture space by the pose (``rotation``, ``translation``)."""
    return points @ np.swapaxes(rotation, -1, -2) + translation[..., None, :]


def pose_parts(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rotation (..., 3, 3), translation (..., 3)) of (..., 4, 4) head -> capture poses."""
    return poses[..., :3, :3], poses[..., :3, 3]


def stabilise_frames(frames: np.ndarray, stabiliser: HeadStabiliser) -> tuple[np.ndarray, np.ndarray]:
    """Stabilise a whole take, frame by frame in order (the same causal rule the live path uses).

    Returns:
        head (T, K, 3) positions in the head frame, poses (T, 4, 4) head -> capture.
    """
    out = np.empty_like(frames)
    poses = np.tile(np.eye(4), (frames.shape[0], 1, 1))
    previous = None
    for i, positions in enumerate(frames):
        r, t, _ = stabiliser.pose(positions, previous)
        previous = (r, t)
        out[i] = stabiliser.to_head(positions, r, t)
        poses[i, :3, :3] = r
        poses[i, :3, 3] = t
    return out, poses


def neutral_pose(frames: np.ndarray, stable: np.ndarray, window: tuple[int, int], marker_names=None
                 ) -> tuple[np.ndarray, HeadStabiliser]:
    """The neutral pose: mean of the stabilised frames in ``window`` (start, end exclusive).

    The head frame is defined by the neutral pose itself, so this iterates: fit the window's frames to the
    first frame's skull markers, average, then refit to that average (twice is enough: the skull markers are
    rigid up to noise).

    Args:
        frames: (T, K, 3) capture-space frames.
        stable: skull marker indices.
        marker_names: K names, for error messages.
    Returns:
        neutral (K, 3), and the stabiliser whose reference is the neutral's skull markers.
    """
    start, end = window
    chunk = frames[start:end]
    if chunk.shape[0] == 0:
        raise UsageError(f"neutral range {start}:{end} holds no frames (the take has {frames.shape[0]})")
    if stable.size:
        with np.errstate(invalid="ignore"):
            reference = nan_mean(chunk[:, stable], axis=0)
        if not np.isfinite(reference).all():
            raise InputError(f"skull markers are missing in every frame of the neutral range {start}:{end}")
    else:
        reference = np.zeros((0, 3))
    for _ in range(2):
        stabiliser = HeadStabiliser(stable=stable, reference=reference)
        head, _ = stabilise_frames(chunk, stabiliser)
        with np.errstate(invalid="ignore"):
            neutral = nan_mean(head, axis=0)
        reference = neutral[stable]
    missing = np.flatnonzero(~np.isfinite(neutral[:, 0]))
    if missing.size:
        names = ", ".join(str(marker_names[i]) if marker_names is not None else f"#{i}" for i in missing[:8])
        raise InputError(f"{missing.size} marker{'s are' if missing.size > 1 else ' is'} missing in every frame of the"
                         f" neutral range {start}:{end}: {names}{' ...' if missing.size > 8 else ''}")
    return neutral, HeadStabiliser(stable=stable, reference=neutral[stable].copy())


def find_neutral_window(frames: np.ndarray, length: int) -> tuple[int, int]:
    """Guess the neutral range: the earliest still stretch of the take.

    Performers hold a rest face at the start of a take (a capture convention, and what this project asks of a
    live session); a held expression is still too, so stillness alone is not enough, and the take's median pose
    is no guide when most of a take is spent in expressions. So: among windows whose motion is in the stillest
    quarter, take the earliest.

    Args:
        frames: (T, K, 3) head-frame frames (stabilised roughly).
        length: window length in frames.
    Returns:
        (start, end) with end exclusive.
    """
    t = frames.shape[0]
    length = max(1, min(length, t))
    flat = frames.reshape(t, -1)
    with np.errstate(invalid="ignore"):
        step = np.r_[0.0, np.sqrt(nan_mean(np.diff(flat, axis=0) ** 2, axis=1))]
    step = np.nan_to_num(step, nan=np.inf)
    motion = np.convolve(step, np.ones(length) / length, mode="valid")
    finite = np.isfinite(motion)
    if not finite.any():
        return 0, length
    threshold = np.percentile(motion[finite], 25)
    start = int(np.argmax(motion <= threshold))
    return start, start + length
