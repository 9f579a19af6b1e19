"""Lip markers and the lip guard: exaggeration must not make the lips cross where the input does not.

Upper and lower lip markers come from region names (``upper_lip`` / ``lower_lip``), from names the user gives, or
are recognised by their names (AnimFace's Mouth_Up* / Mouth_Down*). Each upper marker is paired with the lower one
below it on the neutral pose (:func:`pair_lip_markers`), along the face's vertical (:func:`face_vertical`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from numba import njit

from streamer.errors import UsageError

def face_vertical(neutral: np.ndarray, top_idx, bottom_idx) -> np.ndarray:
    """(3,) unit vector "up the face": from the centroid of ``bottom_idx`` to that of ``top_idx`` in the neutral
    pose (for example from the lower-lip markers to the skull-rigid forehead markers)."""
    neutral = np.asarray(neutral, dtype=np.float64)
    top = np.nanmean(neutral[np.asarray(top_idx, dtype=int)], axis=0)
    bottom = np.nanmean(neutral[np.asarray(bottom_idx, dtype=int)], axis=0)
    v = top - bottom
    norm = float(np.linalg.norm(v))
    if not np.isfinite(norm) or norm == 0:
        raise UsageError("cannot find the face's vertical: the top and bottom markers coincide or are missing")
    return v / norm


def pair_lip_markers(neutral: np.ndarray, upper_idx, lower_idx, vertical: np.ndarray) -> np.ndarray:
    """(P, 2) pairs (upper index, lower index): each upper-lip marker with the lower-lip marker below it.

    "Below it" is decided on the neutral pose, in the plane across the face's ``vertical``: the pairing that
    makes the summed across-face distance least (an optimal assignment), so Mouth_Up pairs with Mouth_Down and the
    side markers with their own side. With unequal counts, P = the smaller count and the farthest ones stay
    unpaired.
    """
    from scipy.optimize import linear_sum_assignment

    neutral = np.asarray(neutral, dtype=np.float64)
    upper = np.asarray(upper_idx, dtype=int).reshape(-1)
    lower = np.asarray(lower_idx, dtype=int).reshape(-1)
    if upper.size == 0 or lower.size == 0:
        return np.zeros((0, 2), dtype=int)
    v = np.asarray(vertical, dtype=np.float64)
    v = v / np.linalg.norm(v)
    diff = neutral[upper][:, None, :] - neutral[lower][None, :, :]
    across = diff - (diff @ v)[..., None] * v
    cost = np.linalg.norm(across, axis=2)
    if not np.isfinite(cost).all():
        raise UsageError("lip markers must be present in the neutral pose to be paired")
    rows, cols = linear_sum_assignment(cost)
    return np.stack([upper[rows], lower[cols]], axis=1)


@dataclass(frozen=True)
class LipMarkers:
    """Upper- and lower-lip marker names (the guard's and the lip-crossing count's input)."""

    upper: tuple[str, ...]
    lower: tuple[str, ...]
    source: str = "named"      # "named" (given by the user or a rig's regions) or "guessed" (from marker names)


_UPPER_WORDS = ("upper", "up", "top")
_LOWER_WORDS = ("lower", "low", "down", "bottom", "bot")


def _name_words(name: str) -> list[str]:
    """Lower-case words of a marker name, split at case changes, digits and punctuation ("Mouth_UpL1" ->
    mouth, up, l)."""
    spaced = re.sub(r"([a-z])([A-Z])", r"\1 \2", name)
    return [w for w in re.split(r"[^a-z]+", spaced.lower()) if w]


def _has_word(words: list[str], choices) -> bool:
    # A direction word, alone or with a one-letter side glued on ("upl", "downr").
    return any(w == d or (w.startswith(d) and len(w) == len(d) + 1) for w in words for d in choices)


def _split_upper_lower(pairs, source: str) -> LipMarkers | None:
    """Lip markers from (marker name, label) pairs: a label with a word "mouth" or "lip" and a word for up
    (upper, up, top) or down (lower, low, down, bottom). None when either side is empty."""
    upper, lower = [], []
    for name, label in pairs:
        words = _name_words(label or "")
        if not any(w in ("mouth", "lip", "lips") for w in words):
            continue
        if _has_word(words, _UPPER_WORDS):
            upper.append(name)
        elif _has_word(words, _LOWER_WORDS):
            lower.append(name)
    return LipMarkers(tuple(upper), tuple(lower), source) if upper and lower else None


def guess_lip_markers(markers) -> LipMarkers | None:
    """Lip markers from names alone, for marker sets no rig describes. AnimFace: Mouth_Up, Mouth_UpL1, Mouth_UpR1 /
    Mouth_Down, Mouth_DownL, Mouth_DownR (the corners Mouth_Lend, Mouth_Rend are neither)."""
    return _split_upper_lower(((name, name) for name in markers), "guessed")


def lips_from_regions(markers, regions) -> LipMarkers | None:
    """Lip markers from region names (a rig's marker set with regions such as ``upper_lip`` / ``lower_lip``)."""
    return _split_upper_lower(zip(markers, regions or ()), "named")


def parse_lips(spec: str | None, markers, regions=()) -> LipMarkers | None:
    """``UPPER,...:LOWER,...`` -> names; ``none`` -> None; None or ``auto`` -> the regions' upper/lower lip
    markers (:func:`lips_from_regions`), else :func:`guess_lip_markers` from the names."""
    if spec is None or spec.strip().lower() == "auto":
        return lips_from_regions(markers, regions) or guess_lip_markers(markers)
    if spec.strip().lower() == "none":
        return None
    if ":" not in spec:
        raise UsageError(f"--lips must be UPPER,...:LOWER,... (or auto, none), got {spec!r}")
    up, low = spec.split(":", 1)
    upper = tuple(n.strip() for n in up.split(",") if n.strip())
    lower = tuple(n.strip() for n in low.split(",") if n.strip())
    unknown = [n for n in upper + lower if n not in set(markers)]
    if unknown:
        raise UsageError(f"lip markers not in the take: {', '.join(unknown)}")
    if not upper or not lower:
        raise UsageError("--lips needs at least one upper and one lower lip marker")
    return LipMarkers(upper, lower, "named")


@dataclass(frozen=True, eq=False)
class LipGuard:
    """Keeps each upper-lip marker above its paired lower-lip marker wherever the input has it so.

    Where the exaggerated gap along the face's vertical goes below zero while the input's does not, both markers
    are moved apart along the vertical, half each, until they nearly touch (a hundredth of the input's gap). A
    clamp, so the output stays continuous: lips that close in the input may close in the output, never pass
    through each other.

    Attributes:
        pairs: (P, 2) marker indices (upper, lower).
        vertical: (3,) unit vector up the face in the head frame.
    """

    pairs: np.ndarray
    vertical: np.ndarray

    @classmethod
    def for_markers(cls, markers, regions, neutral: np.ndarray, stable=()) -> "LipGuard | None":
        """The guard for a marker set, or None when it names no upper and lower lip markers.

        "Up" runs from the lower lip to the skull markers ``stable`` (to the upper lip where there are none), as
        the report's crossing count measures it."""
        lips = lips_from_regions(markers, regions) or guess_lip_markers(markers)
        if lips is None:
            return None
        index = {m: i for i, m in enumerate(markers)}
        upper = [index[n] for n in lips.upper]
        lower = [index[n] for n in lips.lower]
        if not (np.isfinite(neutral[upper]).all() and np.isfinite(neutral[lower]).all()):
            return None
        top = np.asarray(stable, dtype=int) if len(stable) else np.asarray(upper, dtype=int)
        vertical = face_vertical(neutral, top, lower)
        return cls(pairs=pair_lip_markers(neutral, upper, lower, vertical), vertical=vertical)

    def apply(self, original: np.ndarray, exaggerated: np.ndarray) -> int:
        """Fix ``exaggerated`` (K, 3, head frame) in place against ``original``; returns the pairs moved."""
        return _guard_lips(self._upper, self._lower, self._vertical, original, exaggerated)

    def __post_init__(self):
        # Contiguous copies in the types the compiled guard takes.
        object.__setattr__(self, "_upper", np.ascontiguousarray(self.pairs[:, 0], dtype=np.int64))
        object.__setattr__(self, "_lower", np.ascontiguousarray(self.pairs[:, 1], dtype=np.int64))
        object.__setattr__(self, "_vertical", np.ascontiguousarray(self.vertical, dtype=np.float64))


@njit(cache=True)
def _guard_lips(upper, lower, v, original, exaggerated):
    """:meth:`LipGuard.apply`, compiled (it runs on every frame): where a pair's exaggerated gap along ``v`` is below
    zero and the input's is not, both markers move apart along ``v``, half each, to a hundredth of the input's gap
    (rather than exactly 0, so that rounding in the trip back to capture space cannot put them a hair past each
    other). NaN compares False: a missing marker is left alone. Every gap is measured before any marker moves, and a
    marker in two crossed pairs takes the last pair's move, as numpy's fancy-indexed ``+=`` did."""
    n = upper.size
    half = np.empty(n)
    moved = 0
    for p in range(n):
        u, l = upper[p], lower[p]
        gap_in = ((original[u, 0] - original[l, 0]) * v[0] + (original[u, 1] - original[l, 1]) * v[1]
                  + (original[u, 2] - original[l, 2]) * v[2])
        gap_out = ((exaggerated[u, 0] - exaggerated[l, 0]) * v[0] + (exaggerated[u, 1] - exaggerated[l, 1]) * v[1]
                   + (exaggerated[u, 2] - exaggerated[l, 2]) * v[2])
        if gap_out < 0 and gap_in >= 0:
            half[p] = 0.5 * (0.01 * gap_in - gap_out)
            moved += 1
        else:
            half[p] = np.nan
    if moved == 0:
        return 0
    before = exaggerated.copy()
    for p in range(n):
        if half[p] == half[p]:
            for c in range(3):
                exaggerated[upper[p], c] = before[upper[p], c] + half[p] * v[c]
    for p in range(n):
        if half[p] == half[p]:
            for c in range(3):
                exaggerated[lower[p], c] = before[lower[p], c] - half[p] * v[c]
    return moved
