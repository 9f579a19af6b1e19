"""Calibration: from calibration takes to everything the per-frame path needs (basis, statistics, neutral pose,
skull markers, the method's parameters). Pure: takes in, a :class:`Calibration` out."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from streamer.core.adaptation import DEFAULT_STRENGTH, RigAdaptation, check_strength, fit_adaptation
from streamer.core.methods import DEFAULT_METHOD, FittedModel, NMFOptions, get_method, nmf_sweeps
from streamer.core.stabilise import (
    HeadStabiliser,
    choose_stable_markers,
    find_neutral_window,
    neutral_pose,
    stabilise_frames,
)
from streamer.core.take import Take
from streamer.errors import MarkerMismatchError, UsageError

#: Length of an automatically found neutral range, in seconds (the AnimFace takes open with 0.5 s at rest).
NEUTRAL_SECONDS = 0.5


@dataclass(frozen=True, eq=False)
class Calibration:
    """Everything learnt offline.

    Attributes:
        markers: K names, the order every frame is processed in.
        units: length unit of ``neutral`` and of every frame the calibration processes.
        method: the exaggeration method's name.
        model: the method's fitted arrays (basis n x r, weights r x m, weight_mean, weight_std, extra).
        neutral: (K, 3) neutral pose in the head frame.
        stable: (S,) indices of the skull-rigid markers (empty: no stabilisation).
        neutral_window: (start, end) frames of the first calibration take the neutral came from.
        params: the method's tunable parameters (e.g. ``full_at``), changeable live.
        regions: (K,) region name of each marker ("" where none), for per-region rates.
        rate: frame rate of the calibration takes (Hz).
        nmf: the NMF options used.
        info: free-form provenance (take names, iterations, converged).
        rig_adaptation: the performer's corrections to a rig's muscle fields (:mod:`streamer.core.adaptation`),
            or None.
    """

    markers: tuple[str, ...]
    units: str
    method: str
    model: FittedModel
    neutral: np.ndarray
    stable: np.ndarray
    neutral_window: tuple[int, int]
    params: dict = field(default_factory=dict)
    regions: tuple[str, ...] = ()
    rate: float = 60.0
    nmf: NMFOptions = NMFOptions()
    info: dict = field(default_factory=dict)
    rig_adaptation: RigAdaptation | None = None

    @property
    def stable_names(self) -> tuple[str, ...]:
        return tuple(self.markers[i] for i in self.stable)

    @property
    def causal(self) -> bool:
        return get_method(self.method).causal

    def stabiliser(self, neutral: np.ndarray | None = None) -> HeadStabiliser:
        ref = self.neutral if neutral is None else neutral
        return HeadStabiliser(stable=self.stable, reference=ref[self.stable].copy())

    def region_names(self) -> tuple[str, ...]:
        return tuple(sorted({r for r in self.regions if r}))

    def check_markers(self, names, source: str = "the take") -> None:
        """Raise :class:`MarkerMismatchError` unless ``names`` holds every calibration marker."""
        missing = [m for m in self.markers if m not in set(names)]
        if missing:
            shown = ", ".join(missing[:8]) + (" ..." if len(missing) > 8 else "")
            raise MarkerMismatchError(
                f"{source} lacks {len(missing)} of the calibration's {len(self.markers)} markers: {shown}"
            )


def resolve_stable(spec, markers: tuple[str, ...], frames: np.ndarray) -> np.ndarray:
    """``spec``: "auto", "none", a comma-separated string or a sequence of names -> indices."""
    if spec is None or (isinstance(spec, str) and spec.strip().lower() == "none"):
        return np.zeros(0, dtype=int)
    if isinstance(spec, str) and spec.strip().lower() == "auto":
        return choose_stable_markers(frames)
    names = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else list(spec)
    names = [n for n in names if n]
    index = {m: i for i, m in enumerate(markers)}
    unknown = [n for n in names if n not in index]
    if unknown:
        raise UsageError(f"stable markers not in the take: {', '.join(unknown)}")
    if len(names) < 3:
        raise UsageError(f"head stabilisation needs at least 3 stable markers, got {len(names)}")
    return np.array(sorted(index[n] for n in names), dtype=int)


def align_takes(takes: list[Take]) -> list[Take]:
    """The takes in the first one's marker order and units; one marker set for all."""
    if not takes:
        raise UsageError("calibration needs at least one take")
    first = takes[0]
    out = [first]
    for i, take in enumerate(takes[1:], start=1):
        if set(take.markers) != set(first.markers):
            only_a = sorted(set(first.markers) - set(take.markers))
            only_b = sorted(set(take.markers) - set(first.markers))
            raise MarkerMismatchError(
                f"calibration take {i + 1} has another marker set than take 1"
                f" (only in take 1: {', '.join(only_a) or '-'}; only in take {i + 1}: {', '.join(only_b) or '-'})"
            )
        out.append(take.reorder(first.markers).in_units(first.units))
    return out


def auto_neutral_window(take: Take, stable: np.ndarray) -> tuple[int, int]:
    """Find a neutral range: stabilise roughly on the first frame's skull markers, then look for a still stretch
    near the take's typical pose (:func:`find_neutral_window`)."""
    length = max(1, int(round(NEUTRAL_SECONDS * take.rate)))
    frames = take.frames
    if stable.size:
        # Reference: the first frame where every skull marker is seen.
        seen = np.isfinite(frames[:, stable, 0]).all(axis=1)
        if not seen.any():
            raise UsageError("the skull markers are never all seen together; name them with --stable or use none")
        ref = frames[int(np.argmax(seen)), stable]
        head, _ = stabilise_frames(frames, HeadStabiliser(stable=stable, reference=ref))
    else:
        head = frames
    return find_neutral_window(head, length)


def calibrate(
    takes,
    *,
    method: str = DEFAULT_METHOD,
    components: int = 8,
    stable="auto",
    neutral: tuple[int, int] | None = None,
    regions: dict[str, str] | None = None,
    max_iter: int = 400,
    tol: float = 1e-6,
    params: dict | None = None,
    progress=None,
    rig=None,
    rig_strength: float = DEFAULT_STRENGTH,
    rig_progress=None,
) -> Calibration:
    """Learn a calibration from one or more takes of one marker set (a range-of-motion set).

    Args:
        takes: Take or list of Takes.
        method: a name from :data:`streamer.core.methods.METHODS`.
        components: NMF rank r.
        stable: "auto", "none", or marker names (list or comma-separated).
        neutral: (start, end) frames of the first take; found automatically when None.
        regions: marker name -> region name, for per-region rates.
        progress: called as progress(sweep, divergence) during the NMF.
        rig: a :class:`~streamer.core.muscles.Rig` to adapt to the performer from the same frames (None: no rig
            adaptation); skipped, with the reason in ``info["rig_adaptation"]``, if the rig's marker sets hold too
            few of the takes' markers.
        rig_strength: the adaptation's ridge weight (:data:`streamer.core.adaptation.DEFAULT_STRENGTH`).
        rig_progress: called as rig_progress(refits, rounds, fit_ratio) during the rig adaptation.
    """
    takes = align_takes([takes] if isinstance(takes, Take) else list(takes))
    if rig is not None:
        check_strength(rig_strength)                 # before the NMF's work, not after it
    method_cls = get_method(method)
    first = takes[0]
    # (One take is used as it is: a copy of a half-hour take is 200 MB.)
    all_frames = first.frames if len(takes) == 1 else np.concatenate([t.frames for t in takes], axis=0)
    stable_idx = resolve_stable(stable, first.markers, all_frames)
    if neutral is None:
        neutral = auto_neutral_window(first, stable_idx)  # the calibrate command reports it
    start, end = int(neutral[0]), int(neutral[1])
    if not (0 <= start < end <= first.n_frames):
        raise UsageError(f"neutral range {start}:{end} is outside the first take's {first.n_frames} frames")
    neutral_positions, stabiliser = neutral_pose(first.frames, stable_idx, (start, end), first.markers)
    head = stabilise_frames(first.frames, stabiliser)[0] if len(takes) == 1 else \
        np.concatenate([stabilise_frames(t.frames, stabiliser)[0] for t in takes], axis=0)
    del all_frames
    n_rows = method_cls.basis_rows(first.n_markers)
    rank = int(components)
    if method_cls.uses_nmf and not 1 <= rank <= min(n_rows, head.shape[0]):
        raise UsageError(f"--components must be between 1 and {min(n_rows, head.shape[0])}, got {rank}")
    options = NMFOptions(rank=rank, max_iter=int(max_iter), tol=float(tol))
    model = method_cls.fit(head, neutral_positions, options, progress)
    merged_params = {**method_cls.default_params, **(params or {})}
    region_list = tuple((regions or {}).get(m, "") for m in first.markers)
    info = {
        "takes": [t.meta.get("source", f"take {i + 1}") for i, t in enumerate(takes)],
        "frames": int(head.shape[0]),
        "nmf_sweeps": nmf_sweeps(model),
    }
    if model.basis_frames is not None and model.basis_frames < head.shape[0]:
        info["nmf_basis_frames"] = int(model.basis_frames)
    adaptation = None
    if rig is not None and not rig.marker_sets:
        info["rig_adaptation"] = f"skipped: rig {rig.name} has no marker set to solve from"
    elif rig is not None:
        try:
            adaptation = fit_adaptation(rig, first.markers, neutral_positions, head, strength=rig_strength,
                                        progress=rig_progress)
            info["rig_adaptation"] = {"rig": rig.name, **adaptation.info}
        except MarkerMismatchError as exc:
            info["rig_adaptation"] = f"skipped: {exc}"
    return Calibration(
        markers=first.markers, units=first.units, method=method, model=model, neutral=neutral_positions,
        stable=stable_idx, neutral_window=(start, end), params=merged_params, regions=region_list,
        rate=float(first.rate), nmf=options, info=info, rig_adaptation=adaptation,
    )
