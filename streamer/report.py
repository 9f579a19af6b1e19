"""The paper's validation on a user's take, and methods side by side: PNG plots and a Markdown page.

Two layers:

* :func:`evaluate` runs a calibration's method on a take at several rates (through the same
  :func:`~streamer.core.pipeline.exaggerate_take` the ``exaggerate`` command uses, timed) and measures it:
  head-frame curves, the change rate (Fig. 2), each marker's largest distance from neutral (Table 1), the quality
  figures of docs/design.md section 2, the Θ = 1 identity and lip crossings. An :class:`Evaluation` holds the numbers.
* :func:`write_report` (one take, one calibration: ``streamer report``) and :func:`write_comparison` (methods x
  takes: ``streamer compare``) draw the plots with matplotlib's Agg canvas (no pyplot, no display, no global
  backend switch) and write ``DIR/report.md``.

Measurements are in the head frame: the input is stabilised with the calibration's skull markers, and the output is
brought into the head frame with the *input's* head pose of the same frame, which is the pose the pipeline put
back, so only the exaggeration shows.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from streamer.core import metrics
from streamer.core.lips import (  # noqa: F401 - the report's lip helpers, re-exported for the commands
    LipMarkers, face_vertical, guess_lip_markers, lips_from_regions, pair_lip_markers, parse_lips)
from streamer.core.stabilise import capture_to_head, neutral_pose, pose_parts, stabilise_frames
from streamer.core.take import Take
from streamer.errors import UsageError

#: The rates of the paper's Fig. 1 and Table 1.
PAPER_RATES = (1.0, 1.2, 1.5)
#: Markers whose curves are drawn when none are named: the one that moves most and the 8th (the paper shows a
#: big and a small mover: its 35th and 8th markers).
DEFAULT_CURVE_MOVERS = (0, 7)


# Lip markers are found by the core (the pipeline's lip guard uses them too); re-exported here for the report.


# ------------------------------------------------------------------------------------------------------- evaluation
@dataclass(frozen=True, eq=False)
class RateRun:
    """One exaggeration of a take.

    Attributes:
        rate: Θ.
        output: the exaggerated take (capture space, the input's markers and units).
        head: (T, K, 3) the output in the head frame.
        seconds: wall time of the exaggeration (stabilisation, method and putting the head back).
    """

    rate: float
    output: Take
    head: np.ndarray
    seconds: float


@dataclass(frozen=True, eq=False)
class Evaluation:
    """A method on a take at several rates, measured.

    Attributes:
        label: how tables name it (the method, or the method and its calibration takes).
        method: the method's name.
        take_name, calibrated_on: names for the page.
        take: the input (in the calibration's marker order and units).
        neutral: (K, 3) the neutral pose the exaggeration used (the calibration's or re-captured).
        neutral_note: where the neutral came from.
        stable: (S,) skull-rigid marker indices.
        head: (T, K, 3) the input in the head frame.
        runs: rate -> :class:`RateRun`, rates ascending (Θ = 1 always among them).
        figures: rate -> :class:`~streamer.core.metrics.QualityFigures` (rates other than 1).
        identity: the Θ = 1 output against the input, in capture space.
        lip_pairs: (P, 2) upper/lower lip pairs; lip_crossings: rate -> frames crossed where the input is not.
        lip_guard_frames: rate -> frames in which the pipeline's lip guard moved lip markers apart.
        calibration_seconds: time the calibration took, when :func:`evaluate` was told.
    """

    label: str
    method: str
    take_name: str
    calibrated_on: str
    take: Take
    neutral: np.ndarray
    neutral_note: str
    stable: np.ndarray
    head: np.ndarray
    runs: dict
    figures: dict
    identity: metrics.IdentityCheck
    lip_pairs: np.ndarray
    lip_crossings: dict
    lips: LipMarkers | None = None
    calibration_seconds: float | None = None
    vertical: np.ndarray | None = field(default=None, repr=False)
    lip_guard_frames: dict = field(default_factory=dict)

    @property
    def rates(self) -> list[float]:
        return sorted(self.runs)

    @property
    def top_rate(self) -> float:
        return max(self.runs)

    def ms_per_frame(self, rate: float) -> float:
        return 1000.0 * self.runs[rate].seconds / max(1, self.take.n_frames)

    def max_distances(self, rate: float) -> np.ndarray:
        return metrics.max_distances(self.runs[rate].head, self.neutral)


def evaluate(take: Take, calibration, rates=PAPER_RATES, *, label: str | None = None, take_name: str = "take",
             calibrated_on: str = "", neutral_window: tuple[int, int] | None = None, lips: LipMarkers | None = None,
             calibration_seconds: float | None = None, n_movers: int = 8, lip_guard: bool = True) -> Evaluation:
    """Exaggerate ``take`` with ``calibration`` at each rate (and at Θ = 1) and measure it.

    Args:
        take: the take to exaggerate (any marker order and units the calibration can take).
        calibration: a :class:`~streamer.core.calibration.Calibration`.
        rates: Θ values; 1.0 is added when missing (the identity check and the reference).
        neutral_window: (start, end) frames of ``take`` to re-capture the neutral pose from, as a performer
            does before a live session; None uses the calibration's.
        lips: lip marker names for the crossing count (None: not counted).
        lip_guard: run the pipeline's lip guard (what a user gets); the frames it corrected are counted in
            ``lip_guard_frames`` (with the guard off they would be crossings).
    """
    from streamer.core.pipeline import exaggerate_take

    bad = [r for r in rates if not (math.isfinite(r) and r > 0)]
    if bad:
        raise UsageError(f"rates must be positive, got {', '.join(map(str, bad))}")
    calibration.check_markers(take.markers, take_name)
    take = take.reorder(calibration.markers).in_units(calibration.units)
    stable = np.asarray(calibration.stable, dtype=int)
    if neutral_window is None:
        neutral = np.asarray(calibration.neutral, dtype=np.float64)
        stabiliser = calibration.stabiliser()
        start, end = calibration.neutral_window
        note = f"the calibration's (frames {start}:{end} of its first take)"
    else:
        start, end = neutral_window
        if end > take.n_frames:
            raise UsageError(f"neutral range {start}:{end} is outside {take_name}'s {take.n_frames} frames")
        neutral, stabiliser = neutral_pose(take.frames, stable, (start, end))
        note = f"re-captured from frames {start}:{end} of {take_name}"
    head, poses = stabilise_frames(take.frames, stabiliser)

    all_rates = sorted({1.0, *(float(r) for r in rates)})
    runs = {}
    guard_frames: dict = {}
    for rate in all_rates:
        began = time.perf_counter()
        counters: dict = {}
        output = exaggerate_take(take, calibration, rate, neutral=neutral_window, lip_guard=lip_guard,
                                 counters=counters)
        seconds = time.perf_counter() - began
        guard_frames[rate] = counters.get("lip_guard_frames", 0)
        output = output.reorder(calibration.markers).in_units(calibration.units)
        runs[rate] = RateRun(rate=rate, output=output, head=capture_to_head(output.frames, *pose_parts(poses)), seconds=seconds)

    figures = {
        rate: metrics.quality_figures(head, run.head, neutral, rate, stable, n_movers=n_movers, units=take.units)
        for rate, run in runs.items() if rate != 1.0
    }
    identity = metrics.identity_error(take.frames, runs[1.0].output.frames)

    pairs = np.zeros((0, 2), dtype=int)
    crossings: dict = {}
    vertical = None
    if lips is not None:
        upper = take.marker_indices(lips.upper)
        lower = take.marker_indices(lips.lower)
        top = stable if stable.size else upper
        vertical = face_vertical(neutral, top, lower)
        pairs = pair_lip_markers(neutral, upper, lower, vertical)
        crossings = {rate: metrics.lip_crossings(head, run.head, pairs, vertical) for rate, run in runs.items()}

    return Evaluation(
        label=label or calibration.method, method=calibration.method, take_name=take_name,
        calibrated_on=calibrated_on, take=take, neutral=neutral, neutral_note=note, stable=stable, head=head,
        runs=runs, figures=figures, identity=identity, lip_pairs=pairs, lip_crossings=crossings, lips=lips,
        calibration_seconds=calibration_seconds, vertical=vertical, lip_guard_frames=guard_frames,
    )


# ------------------------------------------------------------------------------------------------------------ plots
def _figure(width: float, height: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=100, layout="constrained")


def _save(fig, path: Path) -> None:
    fig.savefig(path, format="png")


def _main_axis(head: np.ndarray, neutral: np.ndarray, k: int) -> int:
    """The coordinate along which marker k moves most (largest spread of its displacement)."""
    d = head[:, k] - neutral[k]
    spread = np.nanmax(d, axis=0) - np.nanmin(d, axis=0) if np.isfinite(d).any() else np.zeros(3)
    return int(np.argmax(np.nan_to_num(spread)))


def curve_markers(ev: Evaluation, names=None) -> list[int]:
    """Indices of the markers to draw: ``names``, or the movers at :data:`DEFAULT_CURVE_MOVERS`."""
    if names:
        return list(ev.take.marker_indices(names))
    movers = metrics.pick_movers(ev.head, ev.neutral, ev.stable, 8)
    picked = [int(movers[i]) for i in DEFAULT_CURVE_MOVERS if i < len(movers)]
    return list(dict.fromkeys(picked))


def _curve_label(ev: Evaluation, rate: float, several: bool) -> str:
    return f"{ev.label}, Θ = {rate:g}" if several else f"Θ = {rate:g}"


def plot_marker_curves(evaluations, markers, path: Path, *, rates=None, title: str = "") -> None:
    """Fig. 1: each marker's displacement from neutral along its main axis over time; the input is the black
    Θ = 1 line. One evaluation: one panel per marker, a line per rate. Several (methods): a row of panels per
    evaluation, one column per marker, y axes shared down each column so the methods compare at a glance."""
    ev0 = evaluations[0]
    several = len(evaluations) > 1
    rows = len(evaluations) if several else 1
    fig = _figure(5.2 * len(markers) if several else 10, (1.9 if several else 2.6 * len(markers)) * rows + 0.8)
    grid = fig.subplots(rows if several else len(markers), len(markers) if several else 1, squeeze=False,
                        sharex=True, sharey="col" if several else False)
    times = ev0.take.times - ev0.take.start_time
    axis_names = "xyz"
    for col, k in enumerate(markers):
        c = _main_axis(ev0.head, ev0.neutral, k)
        for row, ev in enumerate(evaluations if several else [ev0]):
            ax = grid[row, col] if several else grid[col, 0]
            ax.plot(times, ev0.head[:, k, c] - ev0.neutral[k, c], color="black", lw=1.1, label="input (Θ = 1)")
            for rate in (rates or ev.rates):
                if rate != 1.0:
                    ax.plot(times, ev.runs[rate].head[:, k, c] - ev.neutral[k, c], lw=0.9,
                            label=_curve_label(ev, rate, several))
            heading = f"{ev0.take.markers[k]}: {axis_names[c]} displacement from neutral (head frame)"
            if several:
                heading = f"{ev.label} — {ev0.take.markers[k]} {axis_names[c]}"
            ax.set_title(heading, fontsize=9 if several else 10)
            ax.set_ylabel(ev0.take.units)
            ax.grid(alpha=0.3)
            if several or col == 0:
                ax.legend(fontsize=7, loc="best")
    for ax in grid[-1]:
        ax.set_xlabel("time (s)")
    if title:
        fig.suptitle(title, fontsize=11)
    _save(fig, path)


def plot_change_rate(evaluations, path: Path, *, rates=None, title: str = "", peaks=None) -> None:
    """Fig. 2: each frame's distance from the neutral frame over time, with the input's peaks marked. Several
    evaluations: one panel each (shared axes), the input in black in every one."""
    ev0 = evaluations[0]
    several = len(evaluations) > 1
    fig = _figure(10, (1.8 * len(evaluations) + 0.8) if several else 4)
    axes = fig.subplots(len(evaluations), 1, squeeze=False, sharex=True, sharey=True)[:, 0]
    times = ev0.take.times - ev0.take.start_time
    base = metrics.change_rate(ev0.head, ev0.neutral)
    for ax, ev in zip(axes, evaluations):
        ax.plot(times, base, color="black", lw=1.1, label="input (Θ = 1)")
        for rate in (rates or ev.rates):
            if rate != 1.0:
                ax.plot(times, metrics.change_rate(ev.runs[rate].head, ev.neutral), lw=0.9,
                        label=_curve_label(ev, rate, several))
        if peaks is not None and len(peaks):
            ax.plot(times[peaks], base[peaks], "v", color="black", ms=5, label="input's peaks")
        ax.set_ylabel(ev0.take.units)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=4, loc="upper right")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title or f"distance of each frame from the neutral frame ({ev0.take.units})", fontsize=11)
    _save(fig, path)


# --------------------------------------------------------------------------------------------------------- markdown
def _f(value, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{value:.{digits}f}"


def _table(header, rows) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines + [""]


def change_rate_peaks(ev: Evaluation) -> np.ndarray:
    """Frames of the input's change-rate peaks (at least a second apart)."""
    return metrics.curve_peaks(metrics.change_rate(ev.head, ev.neutral), min_separation=int(ev.take.rate))


def peak_table(ev: Evaluation, peaks) -> list[str]:
    """The change-rate value at each of the input's peaks, per rate (Fig. 2's peak numbers)."""
    curves = {rate: metrics.change_rate(run.head, ev.neutral) for rate, run in ev.runs.items()}
    top = ev.top_rate
    header = ["frame", "time (s)"] + [f"Θ = {r:g}" for r in ev.rates] + [f"ratio Θ = {top:g} / 1"]
    rows = []
    for p in peaks:
        values = [curves[r][p] for r in ev.rates]
        ratio = curves[top][p] / curves[1.0][p] if curves[1.0][p] > 0 else float("nan")
        rows.append([int(p + ev.take.first_frame), _f(p / ev.take.rate), *(_f(v) for v in values), _f(ratio, 3)])
    return _table(header, rows)


def table1(ev: Evaluation, only=None) -> list[str]:
    """Table 1: each marker's largest distance from neutral per rate, and the top rate's ratio to Θ = 1."""
    dist = {rate: ev.max_distances(rate) for rate in ev.rates}
    movers = set(ev.figures[ev.top_rate].movers) if ev.figures else set()
    stable = set(int(i) for i in ev.stable)
    top = ev.top_rate
    header = ["marker"] + [f"Θ = {r:g}" for r in ev.rates] + [f"ratio {top:g} / 1"]
    rows = []
    for k, name in enumerate(ev.take.markers):
        if only is not None and k not in only:
            continue
        tag = " (mover)" if k in movers else (" (skull)" if k in stable else "")
        base = dist[1.0][k]
        ratio = dist[top][k] / base if base > 0 else float("nan")
        rows.append([f"{k + 1} {name}{tag}", *(_f(dist[r][k]) for r in ev.rates), _f(ratio, 3)])
    return _table(header, rows)


def write_table1_csv(evaluations, path: Path) -> None:
    """Every marker's largest distance from neutral, per evaluation and rate, as CSV."""
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        ev0 = evaluations[0]
        columns = [(ev, rate) for ev in evaluations for rate in ev.rates]
        writer.writerow(["marker"] + [f"{ev.label} theta={rate:g}" for ev, rate in columns])
        values = [ev.max_distances(rate) for ev, rate in columns]
        for k, name in enumerate(ev0.take.markers):
            writer.writerow([name] + [f"{v[k]:.4f}" for v in values])


def figures_rows(evaluations, rate: float, with_take: bool) -> tuple[list[str], list[list]]:
    """The quality-figure table at ``rate``: one row per evaluation."""
    units = evaluations[0].take.units
    from streamer.core.methods import get_method

    header = (["take"] if with_take else []) + [
        "method", "live", "peak gain (min–max)", "pop ratio", "subtle gain (movers)", f"stable drift {units} (Θ = 1)",
        f"Θ = 1 identity error {units}", "lip crossings", "lip guard fixes", "ms / frame",
    ]
    rows = []
    for ev in evaluations:
        q = ev.figures.get(rate)
        if q is None:
            continue
        identity = _f(ev.identity.max_error, 4) + ("" if ev.identity.missing_kept else
                                                   f" ({ev.identity.appeared} appeared, {ev.identity.vanished} lost)")
        crossings = str(ev.lip_crossings.get(rate, "–")) if ev.lips is not None else "–"
        row = ([ev.take_name] if with_take else []) + [
            ev.label,
            "yes" if get_method(ev.method).causal else "offline only",
            f"{_f(q.peak_gain_min, 3)}–{_f(q.peak_gain_max, 3)}",
            _f(q.pop_ratio, 3),
            f"{_f(q.subtle_gain)} ({q.subtle_movers})",
            f"{_f(q.stable_drift)} ({_f(q.stable_drift_input)})",
            identity,
            crossings,
            str(ev.lip_guard_frames.get(rate, 0)),
            _f(ev.ms_per_frame(rate), 3),
        ]
        rows.append(row)
    return header, rows


#: Table 1 and the change-rate peaks follow the paper: the method's output at each Θ against its own output at Θ = 1.
PAPER_TABLE_NOTE = ("Θ = 1 is the method's own output at Θ = 1, as in the paper (the input itself for every method "
                    "but `caricature`); the quality figures compare with the input.")

FIGURE_NOTES = [
    "Figures as defined in the project's docs/design.md (section 2), in the head frame: *movers* are the 8 markers that move most "
    "(skull-rigid ones left out); *peak gain* is each mover's largest distance from neutral at Θ over the same at "
    "Θ = 1; *pop ratio* is the larger of the largest frame-to-frame step of any marker at Θ over Θ × the input's, "
    "and the same per mover (above 1 the output jumps harder than plain scaling); *subtle gain* is the median over "
    "movers (with more than 10 such frames: their count in brackets) of each mover's median gain |out − n| / |in − n| "
    "on frames between 1 mm and 30% of its peak; *stable drift* is the largest distance of a skull-rigid marker from "
    "its neutral position at Θ (at Θ = 1 in brackets); the *Θ = 1 identity error* is the largest difference of any "
    "present coordinate between input and the Θ = 1 output in capture space (missing markers must stay missing); "
    "*lip crossings* count frames where an upper-lip marker goes below its paired lower-lip marker where the input "
    "does not, after the pipeline's lip guard; *lip guard fixes* the frames where the guard had to move lip markers "
    "apart (the crossings the method itself would have made); *ms / frame* is the wall time of the whole frame-by-frame exaggeration (stabilisation, method, head "
    "motion put back) over the take's frames, on this machine, at that Θ; *live* says whether the method is causal "
    "(runs frame by frame on the live path) or needs the whole take.",
]


def _lips_line(ev: Evaluation) -> str:
    if ev.lips is None:
        return "Lip crossings: no upper/lower lip markers named or recognised (pass --lips UPPER,...:LOWER,...)."
    names = ", ".join(f"{ev.take.markers[u]} / {ev.take.markers[l]}" for u, l in ev.lip_pairs)
    how = "recognised from their names" if ev.lips.source == "guessed" else "as named"
    return f"Lip pairs ({how}; upper / lower, paired across the face on the neutral pose): {names}."


def write_report(ev: Evaluation, out_dir, *, curve_names=None) -> Path:
    """``streamer report``: the paper's validation of one calibration on one take. Returns DIR/report.md."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    markers = curve_markers(ev, curve_names)
    plot_marker_curves([ev], markers, out / "fig1-marker-curves.png",
                       title=f"{ev.take_name}: {ev.label}, markers over time")
    peaks = change_rate_peaks(ev)
    plot_change_rate([ev], out / "fig2-change-rate.png", peaks=peaks,
                     title=f"{ev.take_name}: change rate (distance of each frame from the neutral frame)")
    write_table1_csv([ev], out / "table1.csv")

    lines = [f"# Report: {ev.take_name}, method `{ev.method}`", ""]
    lines += [
        f"- Take: {ev.take_name}, {ev.take.n_frames} frames at {ev.take.rate:g} Hz, {ev.take.n_markers} markers, "
        f"{ev.take.units}.",
        f"- Calibration: method `{ev.method}`" + (f", calibrated on {ev.calibrated_on}" if ev.calibrated_on else "")
        + ".",
        f"- Neutral pose: {ev.neutral_note}.",
        "- Skull-rigid markers (head stabilisation): "
        + (", ".join(ev.take.markers[i] for i in ev.stable) if ev.stable.size else "none") + ".",
        f"- Rates: {', '.join(f'{r:g}' for r in ev.rates)}.",
        "",
    ]
    if ev.method in ("paper", "caricature"):
        lines += [
            "> The `paper` method reproduces Eq. 6 as printed, not the paper's reported numbers: those grow exactly "
            "by Θ (164.02 / 109.37 = 1.4997), which uniform scaling gives and Eq. 6 as printed does not "
            "(the project's docs/design.md, sections 1 and 2).", "",
        ]
    lines += ["## Fig. 1: markers over time", "", "![marker curves](fig1-marker-curves.png)", ""]
    lines += ["## Fig. 2: change rate", "",
              "Distance of each frame from the neutral frame (the norm of the whole frame's displacement), with the "
              "input's peaks.", "", "![change rate](fig2-change-rate.png)", ""]
    lines += peak_table(ev, peaks)
    lines += ["## Table 1: largest distance of each marker from neutral", "",
              f"In {ev.take.units}, head frame. Also as [table1.csv](table1.csv). {PAPER_TABLE_NOTE}", ""]
    lines += table1(ev)
    lines += ["## Quality figures", ""]
    for rate in ev.rates:
        if rate == 1.0:
            continue
        header, rows = figures_rows([ev], rate, with_take=False)
        lines += [f"At Θ = {rate:g}:", ""] + _table(header, rows)
    q = ev.figures.get(ev.top_rate)
    if q is not None:
        lines += [
            f"Movers at Θ = {ev.top_rate:g}, with their peak gain: "
            + ", ".join(f"{ev.take.markers[k]} {g:.3f}" for k, g in zip(q.movers, q.peak_gain)) + ".", "",
        ]
    lines += [_lips_line(ev), ""] + FIGURE_NOTES + [""]
    path = out / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def write_comparison(evaluations, out_dir, *, curve_names=None, setup_lines=()) -> Path:
    """``streamer compare``: every method on every take, one page. ``evaluations`` in (take, method) order.
    Returns DIR/report.md."""
    if not evaluations:
        raise UsageError("nothing to compare")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    takes = list(dict.fromkeys(ev.take_name for ev in evaluations))
    top = max(ev.top_rate for ev in evaluations)
    rates = sorted({r for ev in evaluations for r in ev.rates if r != 1.0})

    lines = ["# Exaggeration methods compared", ""]
    lines += [f"- {line}" for line in setup_lines]
    lines += [f"- Rates: {', '.join(f'{r:g}' for r in sorted({1.0, *rates}))}; plots at Θ = {top:g}.", ""]
    lines += [
        "> `paper` reproduces Eq. 6 as printed, not the paper's reported numbers (which grow exactly by Θ, as "
        "uniform scaling does; the project's docs/design.md, section 1). `caricature` gives f − 0.5 r at Θ = 1 by its definition, so "
        "its identity error is not a fault.", "",
    ]
    lines += ["## Quality figures", ""] + FIGURE_NOTES + [""]
    for rate in sorted(rates, reverse=True):
        header, rows = figures_rows(evaluations, rate, with_take=True)
        lines += [f"### Θ = {rate:g}", ""] + _table(header, rows)
    calibration_rows = [[ev.take_name, ev.label, ev.calibrated_on or ev.take_name, ev.neutral_note,
                         _f(ev.calibration_seconds, 2)] for ev in evaluations]
    lines += ["Calibrations:", ""]
    lines += _table(["take", "method", "calibrated on", "neutral pose", "calibration s"], calibration_rows)

    for take_index, take_name in enumerate(takes):
        group = [ev for ev in evaluations if ev.take_name == take_name]
        slug = f"take{take_index + 1}"
        ev0 = group[0]
        markers = curve_markers(ev0, curve_names)
        plot_marker_curves(group, markers, out / f"{slug}-marker-curves.png", rates=[top],
                           title=f"{take_name}: the same markers under every method, Θ = {top:g}")
        peaks = change_rate_peaks(ev0)
        plot_change_rate(group, out / f"{slug}-change-rate.png", rates=[top], peaks=peaks,
                         title=f"{take_name}: change rate under every method, Θ = {top:g}")
        write_table1_csv(group, out / f"{slug}-table1.csv")
        lines += [f"## {take_name}", "", f"{ev0.take.n_frames} frames at {ev0.take.rate:g} Hz. {_lips_line(ev0)}", ""]
        lines += ["### Markers over time (Fig. 1)", "", f"![marker curves]({slug}-marker-curves.png)", ""]
        lines += ["### Change rate (Fig. 2)", "", f"![change rate]({slug}-change-rate.png)", ""]
        lines += ["Each method's change rate at the input's peaks, Θ = "
                  f"{top:g} over its own Θ = 1 (Fig. 2's peak ratios).", ""]
        header = ["method"] + [f"peak at {p / ev0.take.rate:.1f} s: Θ = {top:g} / 1" for p in peaks]
        rows = []
        for ev in group:
            base = metrics.change_rate(ev.runs[1.0].head, ev.neutral)
            curve = metrics.change_rate(ev.runs[ev.top_rate].head, ev.neutral)
            rows.append([ev.label, *(_f(curve[p] / base[p], 3) if base[p] > 0 else "–" for p in peaks)])
        lines += _table(header, rows)
        movers = list(ev0.figures[ev0.top_rate].movers) if ev0.figures else []
        shown = set(movers) | set(int(i) for i in ev0.stable)
        lines += ["### Table 1 per method", "",
                  f"Largest distance from neutral ({ev0.take.units}, head frame) of the movers and skull markers; "
                  f"every marker in [{slug}-table1.csv]({slug}-table1.csv). {PAPER_TABLE_NOTE}", ""]
        for ev in group:
            lines += [f"**{ev.label}**", ""] + table1(ev, only=shown)
    path = out / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path
