"""Head stabilisation: remove the skull's rigid motion so that only facial deformation is exaggerated.

A few markers ride on the skull (forehead, nose bridge). Each frame, a weighted Kabsch fit maps their neutral
positions onto where they are seen; the inverse of that rigid transform brings the whole frame into the head's
frame (the neutral pose's frame). After exaggeration the head motion is put back with the same transform, so the
head moves exactly as captured and only the face is exaggerated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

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


@njit(cache=True)
def _det3(m: np.ndarray) -> float:
    return (m[0, 0] * (m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1])
                 - m[0, 1] * (m[1, 0] * m[2, 2] - m[1, 2] * m[2, 0])
                 + m[0, 2] * (m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0]))


_IDENTITY = np.eye(3)
_ORIGIN = np.zeros(3)
_NO_HEAD = np.zeros((0, 3))


@njit(cache=True)
def _head_frame(positions, stable, reference, prev_r, prev_t, r, t, head, want_head):
    """The head pose of one frame (:meth:`HeadStabiliser.pose`: a Kabsch fit of the seen skull markers to their
    neutral positions, or the previous pose with fewer than ``MIN_STABLE`` seen) into r, t, and the frame in the head
    frame, (positions - t) @ r, into ``head``. Compiled: it runs once per live frame, where numpy's small-array
    calls cost more than the 3 x 3 SVD. Returns whether the pose was fitted."""
    fitted = True
    n_stable = stable.size
    if n_stable == 0:
        for a in range(3):
            t[a] = 0.0
            for b in range(3):
                r[a, b] = 1.0 if a == b else 0.0
    else:
        n = 0
        for a in range(n_stable):
            if np.isfinite(positions[stable[a], 0]):
                n += 1
        if n < MIN_STABLE:
            fitted = False
            for a in range(3):
                t[a] = prev_t[a]
                for b in range(3):
                    r[a, b] = prev_r[a, b]
        else:
            cs = np.zeros(3)
            ct = np.zeros(3)
            for a in range(n_stable):
                if np.isfinite(positions[stable[a], 0]):
                    for c in range(3):
                        cs[c] += reference[a, c]
                        ct[c] += positions[stable[a], c]
            cs /= n
            ct /= n
            h = np.zeros((3, 3))
            for a in range(n_stable):
                if np.isfinite(positions[stable[a], 0]):
                    for i in range(3):
                        src = reference[a, i] - cs[i]
                        for j in range(3):
                            h[i, j] += src * (positions[stable[a], j] - ct[j])
            u, _, vt = np.linalg.svd(h)
            rot = vt.T @ u.T
            if _det3(rot) < 0:
                # A reflection fits better than any rotation (near-planar points): flip the axis of least variance.
                vt[2] = -vt[2]
                rot = vt.T @ u.T
            for a in range(3):
                t[a] = ct[a] - (rot[a, 0] * cs[0] + rot[a, 1] * cs[1] + rot[a, 2] * cs[2])
                for b in range(3):
                    r[a, b] = rot[a, b]
    if want_head:
        for k in range(positions.shape[0]):
            p0, p1, p2 = positions[k, 0] - t[0], positions[k, 1] - t[1], positions[k, 2] - t[2]
            for c in range(3):
                head[k, c] = p0 * r[0, c] + p1 * r[1, c] + p2 * r[2, c]
    return fitted


@njit(cache=True)
def _clean_head_frame(positions, clean, stable, reference, prev_r, prev_t, r, t, head):
    """See :meth:`HeadStabiliser.clean_pose_into`."""
    any_bad = False
    for k in range(positions.shape[0]):
        ok = np.isfinite(positions[k, 0]) and np.isfinite(positions[k, 1]) and np.isfinite(positions[k, 2])
        for c in range(3):
            clean[k, c] = positions[k, c] if ok else np.nan
        any_bad = any_bad or not ok
    _head_frame(clean, stable, reference, prev_r, prev_t, r, t, head, True)
    return any_bad


@njit(cache=True)
def capture_into(head, r, t, out, pose):
    """out <- (K, 3) head-frame positions in capture space, head @ r.T + t (:meth:`HeadStabiliser.to_capture`), and
    pose <- the (4, 4) head -> capture matrix; compiled for the live path."""
    for k in range(head.shape[0]):
        h0, h1, h2 = head[k, 0], head[k, 1], head[k, 2]
        for c in range(3):
            out[k, c] = h0 * r[c, 0] + h1 * r[c, 1] + h2 * r[c, 2] + t[c]
    for a in range(4):
        for b in range(4):
            pose[a, b] = 0.0
    for a in range(3):
        for b in range(3):
            pose[a, b] = r[a, b]
        pose[a, 3] = t[a]
    pose[3, 3] = 1.0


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

    def __post_init__(self):
        # The compiled fit takes one array type (a list or int32 indices would compile a variant of their own).
        object.__setattr__(self, "stable", np.ascontiguousarray(self.stable, dtype=np.int64).reshape(-1))
        object.__setattr__(self, "reference", np.ascontiguousarray(self.reference, dtype=np.float64).reshape(-1, 3))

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
        r, t = np.empty((3, 3)), np.empty(3)
        fitted = self.pose_into(np.ascontiguousarray(positions, dtype=np.float64), previous, r, t, None)
        return r, t, fitted

    def pose_into(self, positions: np.ndarray, previous, r: np.ndarray, t: np.ndarray,
                  head: np.ndarray | None) -> bool:
        """:meth:`pose` into ``r`` (3, 3) and ``t`` (3,), and the frame in the head frame into ``head`` (K, 3) unless
        it is None, in one compiled call (:func:`_head_frame`); returns whether the pose was fitted."""
        prev_r, prev_t = (_IDENTITY, _ORIGIN) if previous is None else previous
        return _head_frame(positions, self.stable, self.reference, prev_r, prev_t, r, t,
                           _NO_HEAD if head is None else head, head is not None)

    def clean_pose_into(self, positions: np.ndarray, previous, clean: np.ndarray, r: np.ndarray, t: np.ndarray,
                        head: np.ndarray) -> bool:
        """The live path's first step in one compiled call: ``clean`` <- ``positions`` with every marker that has a
        non-finite coordinate set wholly NaN, then :meth:`pose_into` on it. Returns whether any marker was."""
        prev_r, prev_t = (_IDENTITY, _ORIGIN) if previous is None else previous
        return _clean_head_frame(positions, clean, self.stable, self.reference, prev_r, prev_t, r, t, head)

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
    frames = np.asarray(frames, dtype=np.float64)
    out = np.empty_like(frames)
    poses = np.tile(np.eye(4), (frames.shape[0], 1, 1))
    previous = None
    for i, positions in enumerate(frames):
        r, t = np.empty((3, 3)), np.empty(3)
        stabiliser.pose_into(positions, previous, r, t, out[i])
        previous = (r, t)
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
