"""The per-frame pipeline: stabilise, project, exaggerate, solve muscles. The same object runs live in the daemon
and offline in ``streamer exaggerate``, so the two agree frame for frame.

Push in, take the result out::

    pipeline = Pipeline(calibration, rate=1.5)
    result = pipeline.push(MarkerFrame(number, time, positions))   # -> FrameResult

Controls (``set_rate``, ``set_region_rate``, ``capture_neutral``, ``set_param``) apply from the next frame.
Nothing here reads a clock or touches a socket.
"""

from __future__ import annotations

import numpy as np

from streamer.core.calibration import Calibration
from streamer.core.frames import FrameResult, MarkerFrame
from streamer.core.lips import LipGuard
from streamer.core.methods import get_method
from streamer.core.stabilise import (HeadStabiliser, capture_into, head_to_capture, neutral_pose, pose_parts,
                                     stabilise_frames)
from streamer.core.take import Take, unit_scale
from streamer.errors import InputError, OfflineOnlyError, UsageError


#: Rates outside this range are refused: beyond it faces tear, below it the motion inverts.
RATE_RANGE = (0.0, 4.0)
#: The longest neutral capture, in frames (ten minutes at 240 Hz): a capture request beyond it is refused.
MAX_NEUTRAL_FRAMES = 144_000
#: Default time constant of running weight statistics, seconds.
STATS_TIME_CONSTANT = 30.0
#: A coordinate farther than this from the capture's origin (metres) is no marker's: its marker is missing in that
#: frame, as one with an infinite coordinate is. Finite but absurd values (a corrupt packet's 1e20) would otherwise
#: enter the slew limit's memory and the neutral capture and bend the output for tens of seconds after.
MAX_COORDINATE_M = 1000.0
#: Frames between two calls of :func:`exaggerate_take`'s ``progress``.
PROGRESS_EVERY = 1000


def check_rate(theta, what: str = "rate") -> float:
    try:
        value = float(theta)
    except (TypeError, ValueError):
        raise UsageError(f"{what} must be a number, got {theta!r}") from None
    if not (np.isfinite(value) and RATE_RANGE[0] <= value <= RATE_RANGE[1]):
        raise UsageError(f"{what} must be between {RATE_RANGE[0]} and {RATE_RANGE[1]}, got {theta!r}")
    return value


def check_param(name: str, value) -> float:
    """A method parameter's value: a positive finite number (a boolean is not one, though Python takes True as 1)."""
    if isinstance(value, bool):
        raise UsageError(f"parameter {name} must be a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise UsageError(f"parameter {name} must be a number, got {value!r}") from None
    if not (np.isfinite(number) and number > 0):
        raise UsageError(f"parameter {name} must be a positive number, got {value!r}")
    return number


def check_region(calibration: Calibration, region: str) -> str:
    """``region``, refused (:class:`UsageError`, naming the calibration's regions) unless the calibration has it."""
    known = calibration.region_names()
    if region not in known:
        raise UsageError(f"unknown region {region!r}; this calibration's regions: {', '.join(known) or 'none'}")
    return region


def marker_rates(calibration: Calibration, rate: float, region_rates: dict) -> np.ndarray:
    """(K,) the rate of each marker: the global ``rate``, or its region's from ``region_rates``."""
    regions = np.array(calibration.regions or ("",) * len(calibration.markers))
    rates = np.full(len(calibration.markers), float(rate))
    for region, theta in region_rates.items():
        rates[regions == check_region(calibration, region)] = check_rate(theta, f"rate of region {region!r}")
    return rates


class Pipeline:
    """Per-frame processing of one performer.

    Args:
        calibration: the performer's calibration.
        rate: global exaggeration rate Θ.
        region_rates: region name -> Θ for that region's markers (overrides ``rate`` there).
        stats: "frozen" keeps the calibration's weight statistics (output equals ``streamer exaggerate``),
            "running" follows the performer with time constant ``stats_time_constant`` seconds.
        solver: optional contraction solver (``.channels``, ``.solve(head_positions) -> (C,)``).
        neutral: (K, 3) head-frame neutral pose to use instead of the calibration's.
        fill_gaps: fill missing markers from the basis instead of leaving them missing.
        params: overrides of the method's parameters.
        live: refuse methods that need future frames.
        lip_guard: keep upper-lip markers above their lower-lip partners where the input has them so
            (:class:`~streamer.core.lips.LipGuard`; only where the marker set names lip markers).
    """

    def __init__(
        self,
        calibration: Calibration,
        *,
        rate: float = 1.5,
        region_rates: dict[str, float] | None = None,
        stats: str = "frozen",
        stats_time_constant: float = STATS_TIME_CONSTANT,
        solver=None,
        neutral: np.ndarray | None = None,
        fill_gaps: bool = False,
        params: dict | None = None,
        live: bool = True,
        lip_guard: bool = True,
    ):
        method = get_method(calibration.method)
        if live and not method.causal:
            raise OfflineOnlyError(f"method {calibration.method!r} needs future frames and cannot run live")
        if stats not in ("frozen", "running"):
            raise UsageError(f"stats must be 'frozen' or 'running', got {stats!r}")
        self.calibration = calibration
        self.markers = calibration.markers
        self.solver = solver
        self.channels = tuple(solver.channels) if solver is not None else ()
        self.stats_mode = stats
        self.fill_gaps = bool(fill_gaps)
        unknown = sorted(set(params or {}) - set(calibration.params))
        if unknown:
            raise UsageError(f"unknown parameter {', '.join(unknown)} for {calibration.method};"
                             f" known: {', '.join(calibration.params) or 'none'}")
        self.params = {**calibration.params, **{k: check_param(k, v) for k, v in (params or {}).items()}}
        self._rate = check_rate(rate)
        self._region_rates: dict[str, float] = {}
        neutral = calibration.neutral if neutral is None else np.asarray(neutral, dtype=np.float64)
        self._neutral = neutral
        self._stabiliser: HeadStabiliser = calibration.stabiliser(neutral)
        self._exaggerator = method.exaggerator(
            calibration.model, neutral, self.params, stats_time_constant if stats == "running" else None,
            stable=calibration.stable,
        )
        if solver is not None and hasattr(solver, "set_neutral"):
            solver.set_neutral(neutral)
        self._solver_neutral: np.ndarray | None = None
        self._use_lip_guard = bool(lip_guard)
        self._lip_guard = self._make_lip_guard(neutral)
        #: Frames in which the lip guard moved markers (a figure for /status and the report).
        self.lip_guard_frames = 0
        self._pose = None
        self._capture_left = 0
        self._capture_sum = self._capture_count = None
        #: Completed neutral captures (the daemon logs each; FrameResult.neutral_captured marks the frame).
        self.neutral_captures = 0
        self._marker_rates = marker_rates(calibration, self._rate, region_rates or {})
        self._region_rates = {k: float(v) for k, v in (region_rates or {}).items()}
        self._max_coordinate = MAX_COORDINATE_M * unit_scale("m", calibration.units)

    # ------------------------------------------------------------------------------------------------- controls
    @property
    def rate(self) -> float:
        return self._rate

    @property
    def max_coordinate(self) -> float:
        """The largest coordinate magnitude taken as a marker's, in the calibration's units (:data:`MAX_COORDINATE_M`)."""
        return self._max_coordinate

    @property
    def neutral(self) -> np.ndarray:
        return self._neutral

    @property
    def marker_rates(self) -> np.ndarray:
        """(K,) the rate each marker gets (global rate, or its region's)."""
        return self._marker_rates.copy()

    def set_rate(self, theta) -> None:
        self._rate = check_rate(theta)
        self._update_marker_rates()

    def set_region_rate(self, region: str, theta) -> None:
        rates = {**self._region_rates, region: theta}
        self._marker_rates = marker_rates(self.calibration, self._rate, rates)
        self._region_rates = {k: float(v) for k, v in rates.items()}

    def clear_region_rate(self, region: str) -> None:
        """The region follows the global rate again (a region without a rate of its own: nothing changes)."""
        self._region_rates.pop(check_region(self.calibration, region), None)
        self._update_marker_rates()

    def _update_marker_rates(self) -> None:
        self._marker_rates = marker_rates(self.calibration, self._rate, self._region_rates)

    def set_param(self, name: str, value) -> None:
        if name not in self.params:
            raise UsageError(f"unknown parameter {name!r} for {self.calibration.method}; known: {', '.join(self.params) or 'none'}")
        value = check_param(name, value)
        self.params[name] = value
        setattr(self._exaggerator, name, value)

    def capture_neutral(self, n_frames: int) -> None:
        """Average the next ``n_frames`` (head frame) into a new neutral pose, as a performer does at rest."""
        try:
            n = int(n_frames)
        except (TypeError, ValueError, OverflowError):
            raise UsageError(f"neutral capture needs a whole number of frames, got {n_frames!r}") from None
        if not 1 <= n <= MAX_NEUTRAL_FRAMES:
            raise UsageError(f"neutral capture takes 1 to {MAX_NEUTRAL_FRAMES} frames, got {n_frames!r}")
        self._capture_left = n
        self._capture_sum = np.zeros((len(self.markers), 3))
        self._capture_count = np.zeros(len(self.markers))

    def _make_lip_guard(self, neutral):
        if not self._use_lip_guard:
            return None
        return LipGuard.for_markers(self.markers, self.calibration.regions, neutral, self.calibration.stable)

    def set_neutral(self, neutral: np.ndarray) -> None:
        neutral = np.asarray(neutral, dtype=np.float64)
        if neutral.shape != (len(self.markers), 3) or not np.isfinite(neutral).all():
            raise UsageError("neutral must be a finite (K, 3) array")
        # Build what can fail first, then switch everything at once: never half a new neutral.
        stabiliser = self.calibration.stabiliser(neutral)
        lip_guard = self._make_lip_guard(neutral)
        self._neutral = neutral
        self._stabiliser = stabiliser
        self._lip_guard = lip_guard
        self._exaggerator.set_neutral(neutral)
        # The solver takes the new neutral at the start of the next push: a frame already pushed but not yet
        # solved (push(solve=False), then solve) is solved against the neutral it was exaggerated with.
        self._solver_neutral = neutral

    def state(self) -> dict:
        return {
            "method": self.calibration.method,
            "rate": self._rate,
            "region_rates": dict(self._region_rates),
            "regions": list(self.calibration.region_names()),
            "params": dict(self.params),
            "stats": self.stats_mode,
            "capturing_neutral": self._capture_left,
            "lip_guard": self._lip_guard is not None,
        }

    # ---------------------------------------------------------------------------------------------------- frames
    def push(self, frame: MarkerFrame, *, solve: bool = True) -> FrameResult:
        """Process one frame. Raises :class:`InputError` (and changes no state) for a frame of the wrong shape.

        With ``solve=False`` the result's contractions are None and :meth:`solve` fills them in later, so a live
        caller can send the markers before paying for the muscle solve; the two calls give exactly what one
        ``push`` gives, as long as every frame's :meth:`solve` comes before the next ``push``.
        """
        # C-contiguous float64: the compiled steps take that one layout (another would compile a variant of its own).
        positions = np.ascontiguousarray(frame.positions, dtype=np.float64)
        if positions.shape != (len(self.markers), 3):
            raise InputError(f"frame {frame.number}: {positions.shape[0] if positions.ndim else 0} markers,"
                             f" expected {len(self.markers)} x 3")
        try:
            time = float(frame.time)
        except (TypeError, ValueError):
            raise InputError(f"frame {frame.number}: time {frame.time!r} is not a number") from None
        # NaN (a missing marker) compares False; an Inf is missing below anyway.
        absurd = np.abs(positions) > self._max_coordinate
        if absurd.any():
            positions = np.where(absurd.any(axis=1)[:, None], np.nan, positions)
        if self._solver_neutral is not None and self.solver is not None and hasattr(self.solver, "set_neutral"):
            self.solver.set_neutral(self._solver_neutral)
        self._solver_neutral = None
        # Compiled steps (stabilise.py, methods.py, lips.py): a live frame costs a few numpy-sized calls, not
        # hundreds of small ones (docs/performance.md).
        clean = np.empty_like(positions)
        r, t = np.empty((3, 3)), np.empty(3)
        head = np.empty_like(positions)
        any_bad = self._stabiliser.clean_pose_into(positions, self._pose, clean, r, t, head)
        self._pose = (r, t)
        positions = clean
        bad = ~np.isfinite(positions[:, 0]) if any_bad else None
        source = self._exaggerator.fill(head) if (self.fill_gaps and any_bad) else head
        out_head = self._exaggerator.step(source, self._marker_rates, time)
        if any_bad and not self.fill_gaps:
            out_head[bad] = np.nan
        if self._lip_guard is not None and self._lip_guard.apply(head, out_head):
            self.lip_guard_frames += 1
        exaggerated = np.empty_like(out_head)
        pose = np.empty((4, 4))
        capture_into(out_head, r, t, exaggerated, pose)
        contractions = self.solver.solve(out_head) if (solve and self.solver is not None) else None
        # After this frame's output: a neutral captured over n frames applies from the frame after the n-th.
        captured = self._collect_neutral(head) if self._capture_left else False
        return FrameResult(
            number=int(frame.number), time=time, original=positions, exaggerated=exaggerated,
            weights=np.array(self._exaggerator.weights), contractions=contractions, head_pose=pose,
            exaggerated_head=out_head, neutral_captured=captured,
        )

    def solve(self, result: FrameResult) -> FrameResult:
        """``result`` (from ``push(frame, solve=False)``) with its muscle contractions."""
        if self.solver is None or result.exaggerated_head is None:
            return result
        # Built field by field rather than with dataclasses.replace (which looks the fields up on every call): a
        # live worker does this thousands of times a second. Keywords, so a field added later is not dropped
        # silently (tests/core/test_pipeline.py compares every field with the one-call push).
        r = result
        return FrameResult(number=r.number, time=r.time, original=r.original, exaggerated=r.exaggerated,
                           weights=r.weights, contractions=self.solver.solve(r.exaggerated_head),
                           head_pose=r.head_pose, exaggerated_head=r.exaggerated_head,
                           neutral_captured=r.neutral_captured)

    def _collect_neutral(self, head: np.ndarray) -> bool:
        """Add one frame to the neutral capture (a running sum: constant memory); True when the capture is done."""
        seen = np.isfinite(head[:, 0])
        self._capture_sum[seen] += head[seen]
        self._capture_count[seen] += 1
        self._capture_left -= 1
        if self._capture_left:
            return False
        count = self._capture_count[:, None]
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = self._capture_sum / count
        # A marker hidden throughout the capture keeps its previous neutral position.
        mean = np.where(count > 0, mean, self._neutral)
        self.set_neutral(mean)
        self.neutral_captures += 1
        return True


def exaggerate_take(
    take: Take,
    calibration: Calibration,
    rate: float = 1.5,
    *,
    region_rates: dict[str, float] | None = None,
    neutral: tuple[int, int] | None = None,
    stats: str = "frozen",
    fill_gaps: bool = False,
    params: dict | None = None,
    solver=None,
    results: list | None = None,
    lip_guard: bool = True,
    counters: dict | None = None,
    progress=None,
) -> Take:
    """Exaggerate a recorded take frame by frame, in order, with the live pipeline.

    The output keeps the input's marker order, frame count, rate, units and times; markers the calibration does
    not know pass through unchanged; a missing marker stays missing (unless ``fill_gaps``).

    Args:
        neutral: (start, end) frames of this take to re-capture the neutral pose from; the calibration's when None.
        results: if given, each frame's :class:`FrameResult` is appended (for contractions, weights, poses).
        lip_guard: keep the lips from crossing where the input does not (see :class:`Pipeline`).
        counters: if given, filled with ``lip_guard_frames`` (frames the guard corrected).
        progress: if given, called as ``progress(frames_done)`` every :data:`PROGRESS_EVERY` frames and at the end.
    """
    work = working_take(take, calibration)
    neutral_positions = recaptured_neutral(work, calibration, neutral)
    counters = {} if counters is None else counters
    if not get_method(calibration.method).causal:
        # (``results`` stay empty and ``solver`` unused: callers solve the finished take themselves.)
        refuse_offline_options(calibration, stats=stats, fill_gaps=fill_gaps, params=params)
        out = _exaggerate_whole_take(work, calibration, rate, region_rates, neutral_positions, lip_guard, counters)
    else:
        pipeline = Pipeline(
            calibration, rate=rate, region_rates=region_rates, stats=stats, solver=solver,
            neutral=neutral_positions, fill_gaps=fill_gaps, params=params, live=False, lip_guard=lip_guard,
        )
        out = _exaggerate_frame_by_frame(work, pipeline, results, counters, progress)
    return _back_into(take, calibration, out)


def working_take(take: Take, calibration: Calibration) -> Take:
    """``take`` in the calibration's marker order and units (a :class:`MarkerMismatchError` if it lacks one)."""
    calibration.check_markers(take.markers)
    return take.reorder(calibration.markers).in_units(calibration.units)


def recaptured_neutral(work: Take, calibration: Calibration, window: tuple[int, int] | None) -> np.ndarray | None:
    """(K, 3) the neutral pose re-captured from frames ``window`` (start, end) of ``work`` (a
    :func:`working_take`), or None without a window."""
    if window is None:
        return None
    start, end = int(window[0]), int(window[1])
    if not (0 <= start < end <= work.n_frames):
        raise UsageError(f"neutral range {start}:{end} is outside the take's {work.n_frames} frames")
    positions, _ = neutral_pose(work.frames, calibration.stable, (start, end), work.markers)
    return positions


def refuse_offline_options(calibration: Calibration, *, stats: str, fill_gaps: bool, params) -> None:
    """A method that works on the whole take at once has no running statistics, gap filling or parameters."""
    ignored = [name for name, used in (("running statistics", stats != "frozen"), ("gap filling", fill_gaps),
                                       ("parameters", bool(params))) if used]
    if ignored:
        raise UsageError(f"method {calibration.method!r} works on the whole take offline and takes no"
                         f" {', '.join(ignored)}")


def _exaggerate_whole_take(work: Take, calibration: Calibration, rate, region_rates, neutral_positions,
                           lip_guard: bool, counters: dict) -> np.ndarray:
    """(T, K, 3) an offline-only method's output: the whole take in the head frame at once, head motion put
    back after, the lip guard applied frame by frame as the pipeline does."""
    method = get_method(calibration.method)
    neutral_used = calibration.neutral if neutral_positions is None else neutral_positions
    head, poses = stabilise_frames(work.frames, calibration.stabiliser(neutral_used))
    rates = marker_rates(calibration, check_rate(rate), region_rates or {})
    out_head = method.exaggerate_offline(head, neutral_used, calibration.model, rates)
    guard = (LipGuard.for_markers(work.markers, calibration.regions, neutral_used, calibration.stable)
             if lip_guard else None)
    counters["lip_guard_frames"] = sum(bool(guard.apply(h, o)) for h, o in zip(head, out_head)) if guard else 0
    out = head_to_capture(out_head, *pose_parts(poses))
    out[~np.isfinite(work.frames[..., 0])] = np.nan
    return out


def _exaggerate_frame_by_frame(work: Take, pipeline: Pipeline, results: list | None, counters: dict,
                               progress=None) -> np.ndarray:
    """(T, K, 3) the pipeline's output for each frame of ``work`` in order (each result kept in ``results``)."""
    out = np.empty_like(work.frames)
    numbers = work.frame_numbers
    times = work.times
    for i in range(work.n_frames):
        res = pipeline.push(MarkerFrame(int(numbers[i]), float(times[i]), work.frames[i]))
        out[i] = res.exaggerated
        if results is not None:
            results.append(res)
        if progress is not None and i % PROGRESS_EVERY == 0:
            progress(i)
    if progress is not None:
        progress(work.n_frames)
    counters["lip_guard_frames"] = pipeline.lip_guard_frames
    return out


def _back_into(take: Take, calibration: Calibration, out: np.ndarray) -> Take:
    """``take`` with the calibration's markers replaced by ``out`` (calibration order and units), back in the
    input's units and marker order; markers the calibration lacks pass through."""
    frames = take.frames.copy()
    frames[:, take.marker_indices(calibration.markers)] = out * unit_scale(calibration.units, take.units)
    return take.replace(frames=frames)
