"""The calibration file: an NPZ that loads with ``allow_pickle=False``.

Keys (shapes with K markers, n basis rows, r components, m calibration frames):

==================  =========================================================================================
``format``          the string ``streamer-calibration``
``version``         int; this code reads versions up to :data:`VERSION`
``markers``         (K,) marker names, the order frames are processed in
``method``          exaggeration method (``selective``, ``paper``, ``caricature``, ``uniform``, ``cartoon``,
                    ``cartoon-causal``)
``units``           length unit of every position (``mm``, ``cm``, ``m``)
``basis``           (n, r) NMF basis; ``paper``: n = 3K, rows x1, y1, z1, x2, ...; ``selective``: n = 6K, the
                    positive parts of the displacement rows then the negative parts
``weights``         (r, m) the calibration frames' converged weights on the final basis
``weight_mean``     (r,) mean of each weight row over the calibration (m_i of Eq. 5)
``weight_std``      (r,) standard deviation of each row (s_i; the 2σ switch is at 2 s_i)
``neutral``         (K, 3) neutral pose, head frame
``stable``          (S,) indices of the skull-rigid markers; ``stable_markers`` (S,) their names
``neutral_window``  (2,) first and end-exclusive frame of the first take the neutral came from
``offset``          ``paper``/``caricature``: (n,) per-row offset; calibration matrix + offset >= 0
``marker_scale``    ``selective``: (K,) each marker's reference displacement P_k
``stats_scale_ratio``  ``selective``: (K,) P_k over its 2σ figure (used with running statistics)
``noise``           ``selective``: (K,) each marker's jitter (the expander's knee stays above 3x it)
``sigma``           ``cartoon``/``cartoon-causal``: (1,) the LoG kernel's width in frames
``divergence``      (sweeps + 1,) D(M || BE) before and after each NMF sweep
``regions``         (K,) region of each marker ("" for none)
``rate``            calibration frame rate (Hz)
``params``          JSON object: the method's parameters
``nmf``             JSON object: rank, max_iter, tol
``info``            JSON object: provenance
``rig_fit``         optional, the performer's rig adaptation (:mod:`streamer.core.adaptation`): JSON object
                    with ``rig``, ``fingerprint``, ``marker_set``, ``strength``, ``info``; with
                    ``rig_fit_markers`` (K',) and ``rig_fit_channels`` (M,) names and ``rig_fit_corrections``
                    (M, K', 3) displacement per unit contraction at the rig's marker points (rig units)
==================  =========================================================================================
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from streamer.core.adaptation import RigAdaptation
from streamer.core.calibration import Calibration
from streamer.core.methods import METHODS, FittedModel, NMFOptions
from streamer.errors import CalibrationFileError

FORMAT = "streamer-calibration"
VERSION = 1
EXTRA_KEYS = ("offset", "marker_scale", "stats_scale_ratio", "noise", "sigma")
REQUIRED = ("format", "version", "markers", "method", "units", "basis", "weights", "weight_mean", "weight_std",
            "neutral", "stable", "neutral_window")


def calibration_arrays(cal: Calibration) -> dict[str, np.ndarray]:
    """The calibration as the NPZ's arrays."""
    arrays = {
        "format": np.array(FORMAT),
        "version": np.array(VERSION),
        "markers": np.array(cal.markers, dtype=str),
        "method": np.array(cal.method),
        "units": np.array(cal.units),
        "basis": cal.model.basis,
        "weights": cal.model.weights,
        "weight_mean": cal.model.weight_mean,
        "weight_std": cal.model.weight_std,
        "neutral": cal.neutral,
        "stable": np.asarray(cal.stable, dtype=np.int64),
        "stable_markers": np.array(cal.stable_names, dtype=str),
        "neutral_window": np.array(cal.neutral_window, dtype=np.int64),
        "divergence": cal.model.divergence,
        "regions": np.array(cal.regions if cal.regions else ("",) * len(cal.markers), dtype=str),
        "rate": np.array(cal.rate),
        "params": np.array(json.dumps(cal.params)),
        "nmf": np.array(json.dumps({"rank": cal.nmf.rank, "max_iter": cal.nmf.max_iter, "tol": cal.nmf.tol})),
        "info": np.array(json.dumps(cal.info, default=str)),
    }
    for key, value in cal.model.extra.items():
        arrays[key] = np.asarray(value)
    fit = cal.rig_adaptation
    if fit is not None:
        arrays["rig_fit"] = np.array(json.dumps({"rig": fit.rig, "fingerprint": fit.fingerprint,
                                                 "marker_set": fit.marker_set, "strength": fit.strength,
                                                 "info": fit.info}, default=str))
        arrays["rig_fit_markers"] = np.array(fit.markers, dtype=str)
        arrays["rig_fit_channels"] = np.array(fit.channels, dtype=str)
        arrays["rig_fit_corrections"] = fit.corrections
    return arrays


def _rig_adaptation(data: dict) -> RigAdaptation | None:
    if "rig_fit" not in data:
        return None
    meta = json.loads(str(data["rig_fit"]))
    return RigAdaptation(
        rig=str(meta["rig"]), fingerprint=str(meta["fingerprint"]), marker_set=str(meta["marker_set"]),
        markers=tuple(str(m) for m in data["rig_fit_markers"].tolist()),
        channels=tuple(str(c) for c in data["rig_fit_channels"].tolist()),
        corrections=np.asarray(data["rig_fit_corrections"], dtype=np.float64),
        strength=float(meta["strength"]), info=dict(meta.get("info", {})))


def save_calibration(cal: Calibration, path) -> None:
    path = Path(path)
    try:
        with open(path, "wb") as fh:
            np.savez_compressed(fh, **calibration_arrays(cal))
    except OSError as exc:
        raise CalibrationFileError(path, f"cannot write: {exc.strerror or exc}") from exc


def load_calibration(path) -> Calibration:
    """Read a calibration file; a file that is not one, a newer version or an inconsistent one gets a clear
    :class:`CalibrationFileError`."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    except FileNotFoundError as exc:
        raise CalibrationFileError(path, "no such file") from exc
    except IsADirectoryError as exc:
        raise CalibrationFileError(path, "is a folder, not a calibration file") from exc
    # Damage shows as almost anything from inside zipfile, zlib and numpy's header parser (zlib.error,
    # NotImplementedError for a header claiming encryption or an unknown zip version, SyntaxError for a damaged
    # .npy header, ...): every one of them means the file is not a readable calibration.
    except Exception as exc:  # noqa: BLE001 - a decoder's failure, reported with the file's name
        raise CalibrationFileError(path, f"not a calibration file (not a readable NPZ: {exc})") from exc
    if str(data.get("format", "")) != FORMAT:
        raise CalibrationFileError(path, "not a calibration file (no 'format' = streamer-calibration entry)")
    try:
        version = int(data["version"])
    except (KeyError, ValueError, TypeError) as exc:
        raise CalibrationFileError(path, "calibration file has no valid 'version'") from exc
    if version > VERSION:
        raise CalibrationFileError(
            path, f"calibration file version {version} is newer than this streamer reads ({VERSION}); upgrade streamer"
        )
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise CalibrationFileError(path, f"calibration file lacks {', '.join(missing)}")
    try:
        return _from_arrays(data)
    except (ValueError, TypeError, KeyError, json.JSONDecodeError) as exc:
        raise CalibrationFileError(path, f"inconsistent calibration file: {exc}") from exc


def _from_arrays(data: dict) -> Calibration:
    markers = tuple(str(m) for m in data["markers"].tolist())
    k = len(markers)
    method = str(data["method"])
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}")
    basis = np.asarray(data["basis"], dtype=np.float64)
    weights = np.asarray(data["weights"], dtype=np.float64)
    mean = np.asarray(data["weight_mean"], dtype=np.float64)
    std = np.asarray(data["weight_std"], dtype=np.float64)
    neutral = np.asarray(data["neutral"], dtype=np.float64)
    if neutral.shape != (k, 3):
        raise ValueError(f"neutral has shape {neutral.shape}, expected ({k}, 3)")
    r = basis.shape[1] if basis.ndim == 2 else -1
    expected_rows = {"selective": 6 * k}.get(method, 3 * k)
    if METHODS[method].uses_nmf:
        if basis.ndim != 2 or basis.shape[0] != expected_rows:
            raise ValueError(f"basis has shape {basis.shape}, expected ({expected_rows}, r) for {method}")
        if weights.ndim != 2 or weights.shape[0] != r or mean.shape != (r,) or std.shape != (r,):
            raise ValueError("weights / weight_mean / weight_std do not match the basis's rank")
        if (basis < 0).any() or not np.isfinite(basis).all():
            raise ValueError("basis must be finite and non-negative")
    extra = {key: np.asarray(data[key], dtype=np.float64) for key in EXTRA_KEYS if key in data}
    if method in ("paper", "caricature") and extra.get("offset", np.zeros(0)).shape != (3 * k,):
        raise ValueError(f"{method} calibration needs 'offset' of shape ({3 * k},)")
    if method == "selective":
        for key in ("marker_scale", "stats_scale_ratio", "noise"):
            if extra.get(key, np.zeros(0)).shape != (k,):
                raise ValueError(f"selective calibration needs {key!r} of shape ({k},)")
    if method in ("cartoon", "cartoon-causal") and extra.get("sigma", np.zeros(0)).shape != (1,):
        raise ValueError(f"{method} calibration needs 'sigma' of shape (1,)")
    stable = np.asarray(data["stable"], dtype=int).reshape(-1)
    if stable.size and (stable.min() < 0 or stable.max() >= k):
        raise ValueError("stable marker index out of range")
    regions = tuple(str(x) for x in data["regions"].tolist()) if "regions" in data else ("",) * k
    if len(regions) != k:
        raise ValueError("regions does not have one entry per marker")
    nmf = json.loads(str(data["nmf"])) if "nmf" in data else {}
    model = FittedModel(basis=basis, weights=weights, weight_mean=mean, weight_std=std, extra=extra,
                        divergence=np.asarray(data.get("divergence", np.zeros(0)), dtype=np.float64))
    window = np.asarray(data["neutral_window"], dtype=int).reshape(-1)
    return Calibration(
        markers=markers, units=str(data["units"]), method=method, model=model, neutral=neutral, stable=stable,
        neutral_window=(int(window[0]), int(window[1])),
        params=json.loads(str(data["params"])) if "params" in data else {},
        regions=regions, rate=float(data["rate"]) if "rate" in data else 60.0,
        nmf=NMFOptions(**nmf) if nmf else NMFOptions(rank=max(r, 1)),
        info=json.loads(str(data["info"])) if "info" in data else {},
        rig_adaptation=_rig_adaptation(data),
    )
