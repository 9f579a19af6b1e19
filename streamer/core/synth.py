"""Synthetic performances on a rig: known contractions in, marker motion out. Pure and seeded.

A performance starts on a neutral face (so a calibration finds its neutral pose there), then plays the six
universal expressions (surprise, fear, disgust, anger, happiness, sadness; the rig's presets) in a shuffled
order, each with an attack, a sustain and a relaxation, at a random intensity. Between expressions there is
other activity: short bumps of single channels and of left/right pairs, visiting every channel in turn, plus
speech-like jaw motion, so that every contraction channel is exercised on its own as well as inside expressions.
Markers are the rig's marker set on the deformed face (the summed Waters model with the collapse guard, the jaw's
rotation: the same forward model the mesh uses); the head then moves rigidly (smooth rotation and translation),
Gaussian noise is added and markers drop out in occlusion gaps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from streamer.core.muscles import Rig
from streamer.core.stabilise import head_to_capture, pose_parts
from streamer.core.take import UNIT_TO_MM, Take
from streamer.errors import UsageError

#: The six universal expressions, in the order the issue lists them.
EXPRESSIONS = ("surprise", "fear", "disgust", "anger", "happiness", "sadness")


@dataclass(frozen=True)
class SynthConfig:
    """What to generate.

    Attributes:
        seconds: length of the take.
        fps: frame rate.
        seed: random seed (same seed, same take).
        neutral_seconds: neutral face at the start.
        noise_mm: standard deviation of the marker noise per coordinate, mm.
        head_rotation_deg: peak rigid rotation of the head about each axis.
        head_translation_mm: peak rigid translation of the head along each axis.
        head_origin_mm: where the head frame's origin sits in the capture space.
        gaps_per_marker_minute: mean number of occlusion gaps per marker and minute.
        gap_seconds: (shortest, longest) gap.
        intensity: (low, high) range of expression intensities (fractions of the rig's preset).
    """

    seconds: float = 40.0
    fps: float = 60.0
    seed: int = 0
    neutral_seconds: float = 1.5
    noise_mm: float = 0.1
    head_rotation_deg: float = 4.0
    head_translation_mm: float = 8.0
    head_origin_mm: tuple = (0.0, 1600.0, 0.0)
    gaps_per_marker_minute: float = 1.5
    gap_seconds: tuple = (0.05, 0.4)
    intensity: tuple = (0.7, 1.0)

    def __post_init__(self):
        if not (self.seconds > 0 and self.fps > 0 and math.isfinite(self.seconds * self.fps)):
            raise UsageError(f"seconds and fps must be positive, got {self.seconds} and {self.fps}")
        if self.seconds * self.fps < 2:
            raise UsageError("a synthetic take needs at least two frames")
        if self.seconds * self.fps > MAX_FRAMES:
            raise UsageError(f"a synthetic take holds at most {MAX_FRAMES:,} frames (an hour at 240 Hz), "
                             f"got {self.seconds * self.fps:,.0f}")
        # (not x >= 0 is True for NaN too: a NaN noise or head motion made every marker NaN)
        for name in ("noise_mm", "gaps_per_marker_minute", "head_rotation_deg", "head_translation_mm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise UsageError(f"{name} must be a finite number, not negative, got {value}")


#: The longest synthetic take, in frames (an hour at 240 Hz): a longer one would not fit in memory.
MAX_FRAMES = 864_000


@dataclass(frozen=True, eq=False)
class SynthTake:
    """A synthetic performance and its truth.

    Attributes:
        markers: K marker names.
        frames: (T, K, 3) capture-space positions, mm; NaN rows are occluded markers.
        rate: frames per second.
        contractions: (T, C) the truth, in the rig's channel order.
        channels: C channel names; ranges: (C, 2) their declared ranges.
        head_pose: (T, 4, 4) head frame -> capture space.
        segments: (name, first frame, end frame) of each expression and of the neutral start.
        clean: (T, K, 3) the markers in the head frame, before head motion, noise and gaps.
    """

    markers: tuple
    frames: np.ndarray
    rate: float
    contractions: np.ndarray
    channels: tuple
    ranges: np.ndarray
    head_pose: np.ndarray
    segments: tuple = ()
    clean: np.ndarray | None = field(default=None, repr=False)

    def take(self, units: str, source: str) -> Take:
        """The performance as a marker take, in ``units`` (a rig's own unit that is not a length unit, such as
        Waters' face units, is taken as mm), its provenance ``source``."""
        return Take(markers=self.markers, frames=self.frames, rate=self.rate,
                    units=units if units in UNIT_TO_MM else "mm", meta={"source": source})


def _envelope(n: int, attack: int, sustain: int, release: int) -> np.ndarray:
    """(n,) 0 -> 1 over ``attack`` frames (raised cosine), 1 for ``sustain``, back to 0 over ``release``."""
    env = np.zeros(n)
    a = 0.5 - 0.5 * np.cos(np.pi * (np.arange(attack) + 1) / (attack + 1))
    r = 0.5 + 0.5 * np.cos(np.pi * (np.arange(release) + 1) / (release + 1))
    parts = np.concatenate([a, np.ones(sustain), r])[:n]
    env[: len(parts)] = parts
    return env


def _pairs(channels) -> tuple[list[list[int]], list[list[int]]]:
    """Channel groups for the between-expression activity: ``(cover, groups)``. ``groups``: each channel alone,
    then each Left/Right pair; ``cover``: the fewest of them that hold every channel (the pairs and the channels
    in none), visited first so that even a short take moves every channel."""
    groups = [[i] for i in range(len(channels))]
    index = {c: i for i, c in enumerate(channels)}
    for i, c in enumerate(channels):
        if c.startswith("Left_") and f"Right_{c[5:]}" in index:
            groups.append([i, index[f"Right_{c[5:]}"]])
    paired = {i for g in groups if len(g) == 2 for i in g}
    cover = [g for g in groups if len(g) == 2 or g[0] not in paired]
    return cover, groups


def contraction_schedule(rig: Rig, config: SynthConfig, rng: np.random.Generator):
    """``(contractions (T, C), segments)``: the performance's truth."""
    n = int(round(config.seconds * config.fps))
    fps = config.fps
    lo, hi = rig.ranges[:, 0], rig.ranges[:, 1]
    rest = np.clip(0.0, lo, hi)           # a relaxed channel: no contraction (or the nearest the range allows)
    reach = hi - rest
    q = np.zeros((n, len(lo)))            # contraction above rest
    t = int(round(config.neutral_seconds * fps))
    segments = [("neutral", 0, min(t, n))]
    missing = [e for e in EXPRESSIONS if e not in rig.expressions]
    if missing:
        raise UsageError(f"rig {rig.name} lacks expression presets: {', '.join(missing)}")
    order = list(rng.permutation(len(EXPRESSIONS)))
    cover, groups = _pairs(rig.channels)
    group_order = [cover[i] for i in rng.permutation(len(cover))]
    jaw = rig.channels.index("jaw") if "jaw" in rig.channels else None
    left = np.array([c.startswith("Left_") for c in rig.channels])
    right = np.array([c.startswith("Right_") for c in rig.channels])
    turn = 0
    while t < n:
        name = EXPRESSIONS[order[turn % len(order)]]
        if turn % len(order) == len(order) - 1:
            order = list(rng.permutation(len(EXPRESSIONS)))
        turn += 1
        attack = int(fps * rng.uniform(0.3, 0.6))
        sustain = int(fps * rng.uniform(0.7, 1.4))
        release = int(fps * rng.uniform(0.4, 0.7))
        length = attack + sustain + release
        env = _envelope(min(length, n - t), attack, sustain, release)
        # A held expression is not frozen: it drifts by a few percent.
        env = env * (1.0 + 0.04 * _smooth_noise(rng, len(env), fps, 1.0, slowest=1.5, fastest=0.4))
        target = (rig.contraction_vector(rig.expressions[name]) - rest) * rng.uniform(*config.intensity)
        # Faces are not symmetric: each side gets its own share of the expression.
        target = target * np.where(left, rng.uniform(0.8, 1.0), 1.0) * np.where(right, rng.uniform(0.8, 1.0), 1.0)
        q[t:t + len(env)] += env[:, None] * target
        segments.append((name, t, t + len(env)))
        t += len(env)
        # Other activity: bumps of two channel groups (single channels, left/right pairs) at a time, taken in a
        # shuffled order that first covers every channel, then visits every group, so each channel moves outside
        # the expressions too.
        for _ in range(int(rng.integers(4, 7))):
            if t >= n:
                break
            a, s, r = (int(fps * rng.uniform(*b)) for b in ((0.15, 0.3), (0.1, 0.4), (0.15, 0.3)))
            env = _envelope(min(a + s + r, n - t), a, s, r)
            for _ in range(2):
                if not group_order:
                    group_order = [groups[i] for i in rng.permutation(len(groups))]
                amount = rng.uniform(0.25, 0.9)
                group = group_order.pop()
                # A channel whose range reaches below rest (a jaw slide) moves either way.
                below = rest[group[0]] - lo[group[0]]
                side = -below if below > 0 and rng.uniform() < 0.5 else reach[group[0]]
                for c in group:
                    q[t:t + len(env), c] += env * amount * (side if c == group[0] else reach[c])
            t += int(len(env) * rng.uniform(0.6, 1.0))       # bumps overlap a little
        if jaw is not None and t < n:
            length = min(int(fps * rng.uniform(0.8, 1.5)), n - t)
            phase = np.arange(length) / fps
            syllables = rng.uniform(3.0, 5.0)
            chatter = 0.5 - 0.5 * np.cos(2 * np.pi * syllables * phase)
            q[t:t + length, jaw] += chatter * _envelope(length, length // 4, length // 2, length - length // 4
                                                        - length // 2) * rng.uniform(0.2, 0.5) * reach[jaw]
            t += length
        t += int(fps * rng.uniform(0.1, 0.4))               # a short rest
    return np.clip(q + rest, lo, hi), tuple(segments)


def _smooth_noise(rng, n, fps, amplitude, slowest=8.0, fastest=1.5, terms=4):
    """(n,) a smooth random signal of peak about ``amplitude``: a few sinusoids with periods in
    [fastest, slowest] seconds and random phases."""
    t = np.arange(n) / fps
    out = np.zeros(n)
    for _ in range(terms):
        period = rng.uniform(fastest, slowest)
        out += rng.uniform(0.5, 1.0) * np.sin(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi))
    peak = np.abs(out).max()
    return out * (amplitude / peak) if peak > 0 else out


def _rotation(rx, ry, rz):
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    one, zero = np.ones_like(rx), np.zeros_like(rx)
    mx = np.stack([np.stack([one, zero, zero], -1), np.stack([zero, cx, -sx], -1), np.stack([zero, sx, cx], -1)], -2)
    my = np.stack([np.stack([cy, zero, sy], -1), np.stack([zero, one, zero], -1), np.stack([-sy, zero, cy], -1)], -2)
    mz = np.stack([np.stack([cz, -sz, zero], -1), np.stack([sz, cz, zero], -1), np.stack([zero, zero, one], -1)], -2)
    return mz @ my @ mx


def head_motion(config: SynthConfig, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 4, 4) smooth rigid head poses; the head holds still through the neutral start, then starts moving."""
    deg = math.radians(config.head_rotation_deg)
    angles = [_smooth_noise(rng, n, config.fps, deg) for _ in range(3)]
    shift = np.stack([_smooth_noise(rng, n, config.fps, config.head_translation_mm) for _ in range(3)], -1)
    # Fade the motion in after the neutral start, so the take opens still, as a performer does; the neutral start
    # is then the stillest stretch of the take, where a calibration looks for the neutral pose.
    still = int(config.neutral_seconds * config.fps)
    angles = [a - a[min(still, n - 1)] for a in angles]
    shift = shift - shift[min(still, n - 1)]
    fade = np.clip((np.arange(n) - still) / max(config.fps, 1.0), 0.0, 1.0)
    fade = fade * fade * (3 - 2 * fade)
    pose = np.zeros((n, 4, 4))
    pose[:, :3, :3] = _rotation(*(a * fade for a in angles))
    pose[:, :3, 3] = np.asarray(config.head_origin_mm, dtype=float) + shift * fade[:, None]
    pose[:, 3, 3] = 1.0
    return pose


def occlusion_mask(config: SynthConfig, n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """(n, k) bool, True where a marker is occluded; none during the neutral start."""
    mask = np.zeros((n, k), bool)
    start = int(config.neutral_seconds * config.fps)
    if n <= start or config.gaps_per_marker_minute == 0:
        return mask
    minutes = (n - start) / config.fps / 60.0
    for marker in range(k):
        for _ in range(int(rng.poisson(config.gaps_per_marker_minute * minutes))):
            length = max(1, int(round(rng.uniform(*config.gap_seconds) * config.fps)))
            first = int(rng.integers(start, max(start + 1, n - length)))
            mask[first:first + length, marker] = True
    return mask


def synthesize(rig: Rig, config: SynthConfig = SynthConfig(), marker_set: str = "animface") -> SynthTake:
    """A synthetic take of ``rig``'s ``marker_set`` (see the module docstring)."""
    rng = np.random.default_rng(config.seed)
    points = rig.marker_set(marker_set)
    q, segments = contraction_schedule(rig, config, rng)
    n = len(q)
    support, inverse = np.unique(points.vertices, return_inverse=True)
    field = rig.field_on(support)
    blend = inverse.reshape(-1, 3)
    clean = np.empty((n, len(points.names), 3))
    for i in range(n):
        clean[i] = np.einsum("kj,kjd->kd", points.weights, field.deform(q[i])[blend])
    pose = head_motion(config, n, rng)
    frames = head_to_capture(clean, *pose_parts(pose))
    if config.noise_mm > 0:
        frames = frames + rng.normal(scale=config.noise_mm, size=frames.shape)
    frames[occlusion_mask(config, n, len(points.names), rng)] = np.nan
    return SynthTake(markers=points.names, frames=frames, rate=float(config.fps), contractions=q,
                     channels=rig.channels, ranges=rig.ranges, head_pose=pose, segments=segments, clean=clean)
