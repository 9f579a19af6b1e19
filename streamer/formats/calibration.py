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

Every key is checked for type, shape, finiteness and size before anything uses it; a file that fails gets a
one-line :class:`~streamer.errors.CalibrationFileError` naming the file and the key. Members are checked for
their declared uncompressed size before they are inflated (:data:`MAX_MEMBER_BYTES`, :data:`MAX_FILE_BYTES`).
Writes are atomic: a failed write leaves the old file as it was.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from streamer.core.adaptation import RigAdaptation
from streamer.core.calibration import Calibration
from streamer.core.methods import METHODS, FittedModel, NMFOptions
from streamer.core.take import UNIT_TO_MM
from streamer.errors import CalibrationFileError, StreamerError
from streamer.formats._files import load_bounded_npz, write_atomically

FORMAT = "streamer-calibration"
VERSION = 1
EXTRA_KEYS = ("offset", "marker_scale", "stats_scale_ratio", "noise", "sigma")
REQUIRED = ("format", "version", "markers", "method", "units", "basis", "weights", "weight_mean", "weight_std",
            "neutral", "stable", "neutral_window")
#: The largest array a calibration may hold, uncompressed. The largest real one is ``weights`` (r x m): rank 32
#: over an hour of calibration at 240 Hz is 221 MB; anything beyond is a damaged or hostile file.
MAX_MEMBER_BYTES = 256 * 2**20
#: All arrays together, uncompressed.
MAX_FILE_BYTES = 512 * 2**20
#: The JSON entries (params, nmf, info, rig_fit): longest text and deepest nesting accepted.
MAX_JSON_CHARS = 1_000_000
MAX_JSON_DEPTH = 32
#: The largest magnitude a stored number may have: a kilometre in micrometres, far beyond any face in any unit,
#: and small enough that the per-frame arithmetic (squares, products of two) cannot overflow.
MAX_MAGNITUDE = 1e9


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


def encode_calibration(cal: Calibration) -> bytes:
    """The calibration file's bytes (a compressed NPZ)."""
    import io

    buffer = io.BytesIO()
    np.savez_compressed(buffer, **calibration_arrays(cal))
    return buffer.getvalue()


def save_calibration(cal: Calibration, path) -> None:
    """Write ``cal`` to ``path`` atomically: on any failure the file that was there stays as it was."""
    path = Path(path)
    try:
        write_atomically(path, encode_calibration(cal))
    except OSError as exc:
        raise CalibrationFileError(path, f"cannot write: {exc.strerror or exc}") from exc


def load_calibration(path) -> Calibration:
    """Read a calibration file; a file that is not one, a newer version or an inconsistent one gets a clear
    :class:`CalibrationFileError`."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError as exc:
        raise CalibrationFileError(path, "no such file") from exc
    except IsADirectoryError as exc:
        raise CalibrationFileError(path, "is a folder, not a calibration file") from exc
    except OSError as exc:
        raise CalibrationFileError(path, f"cannot read: {exc.strerror or exc}") from exc
    return decode_calibration(data, path)


def decode_calibration(data: bytes, source="<bytes>") -> Calibration:
    """The calibration in the NPZ ``data``; every problem is a :class:`CalibrationFileError` naming ``source``."""
    arrays = load_bounded_npz(data, "calibration file", lambda problem: CalibrationFileError(source, problem),
                              MAX_MEMBER_BYTES, MAX_FILE_BYTES)
    keys = _Keys(arrays)
    try:
        if "format" not in arrays or keys.text("format") != FORMAT:
            raise CalibrationFileError(source, "not a calibration file (no 'format' = streamer-calibration entry)")
        if "version" not in arrays:
            raise CalibrationFileError(source, "calibration file has no valid 'version'")
        version = keys.integer("version")
        if version > VERSION:
            raise CalibrationFileError(source, f"calibration file version {version} is newer than this streamer "
                                               f"reads ({VERSION}); upgrade streamer")
        missing = [k for k in REQUIRED if k not in arrays]
        if missing:
            raise CalibrationFileError(source, f"calibration file lacks {', '.join(missing)}")
        return _from_arrays(keys)
    except _BadKey as exc:
        raise CalibrationFileError(source, f"inconsistent calibration file: {exc}") from None
    except StreamerError as exc:
        if isinstance(exc, CalibrationFileError):
            raise
        # A record's own check refused what the key checks let through (it names the problem).
        raise CalibrationFileError(source, f"inconsistent calibration file: {exc}") from exc


# ------------------------------------------------------------------------------------------------ key checks


class _BadKey(Exception):
    """Internal: one key's problem; the message names the key."""

    def __init__(self, key: str, problem: str):
        super().__init__(f"key {key!r}: {problem}")


class _Keys:
    """Typed, checked access to the file's arrays: each getter refuses a wrong type, shape or value with a
    :class:`_BadKey` naming the key."""

    def __init__(self, arrays: dict[str, np.ndarray]):
        self.arrays = arrays

    def __contains__(self, key: str) -> bool:
        return key in self.arrays

    def _get(self, key: str) -> np.ndarray:
        try:
            return self.arrays[key]
        except KeyError:
            raise _BadKey(key, "missing") from None

    def text(self, key: str) -> str:
        value = self._get(key)
        if value.shape != () or value.dtype.kind != "U":
            raise _BadKey(key, f"must be a text scalar, got {_describe(value)}")
        return str(value)

    def integer(self, key: str) -> int:
        value = self._get(key)
        if value.shape != () or value.dtype.kind not in "iu":
            raise _BadKey(key, f"must be a whole-number scalar, got {_describe(value)}")
        return int(value)

    def number(self, key: str, *, positive: bool = False) -> float:
        value = self._get(key)
        if value.shape != () or value.dtype.kind not in "fiu":
            raise _BadKey(key, f"must be a number scalar, got {_describe(value)}")
        return _finite(key, float(value), positive)

    def names(self, key: str, length: int | None = None, *, unique: bool = False, empty_ok: bool = True
              ) -> tuple[str, ...]:
        value = self._get(key)
        if value.ndim != 1 or (value.dtype.kind != "U" and value.size):
            raise _BadKey(key, f"must be a 1-D text array, got {_describe(value)}")
        if length is not None and value.shape != (length,):
            raise _BadKey(key, f"has {value.shape[0]} entries, expected {length}")
        names = tuple(str(v) for v in value.tolist())
        if not empty_ok and not all(names):
            raise _BadKey(key, "holds an empty name")
        if unique and len(set(names)) != len(names):
            raise _BadKey(key, "holds duplicate names")
        return names

    def floats(self, key: str, shape=None, *, ndim: int | None = None, finite: bool = True,
               non_negative: bool = False) -> np.ndarray:
        """A float64 array; ``shape`` a tuple with None for any length, or ``ndim`` alone."""
        value = self._get(key)
        if value.dtype.kind not in "fiu":
            raise _BadKey(key, f"must be a number array, got {_describe(value)}")
        expected = len(shape) if shape is not None else ndim
        if expected is not None and value.ndim != expected:
            raise _BadKey(key, f"has shape {value.shape}, expected {_shape_text(shape, ndim)}")
        if shape is not None and any(want is not None and have != want for have, want in zip(value.shape, shape)):
            raise _BadKey(key, f"has shape {value.shape}, expected {_shape_text(shape, ndim)}")
        out = value.astype(np.float64)
        if finite and not np.isfinite(out).all():
            raise _BadKey(key, "must be finite (holds NaN or Inf)")
        if finite and out.size and np.abs(out).max() > MAX_MAGNITUDE:
            raise _BadKey(key, f"holds {np.abs(out).max():.3g}, beyond any plausible value ({MAX_MAGNITUDE:g})")
        if non_negative and (out < 0).any():
            raise _BadKey(key, "must not be negative")
        return out

    def integers(self, key: str, length: int | None = None) -> np.ndarray:
        value = self._get(key)
        if value.ndim != 1 or (value.dtype.kind not in "iu" and value.size):
            raise _BadKey(key, f"must be a 1-D whole-number array, got {_describe(value)}")
        if length is not None and value.shape != (length,):
            raise _BadKey(key, f"has {value.shape[0]} entries, expected {length}")
        return value.astype(np.int64)

    def json_object(self, key: str) -> dict:
        text = self.text(key)
        if len(text) > MAX_JSON_CHARS:
            raise _BadKey(key, f"is {len(text):,} characters of JSON (at most {MAX_JSON_CHARS:,})")
        if _json_depth(text) > MAX_JSON_DEPTH:
            raise _BadKey(key, f"nests deeper than {MAX_JSON_DEPTH} levels")
        try:
            value = json.loads(text)
        except ValueError as exc:
            raise _BadKey(key, f"is not valid JSON ({exc})") from None
        if not isinstance(value, dict):
            raise _BadKey(key, f"must be a JSON object, got {type(value).__name__}")
        return value


def _describe(value: np.ndarray) -> str:
    return f"{value.dtype} of shape {value.shape}"


def _shape_text(shape, ndim) -> str:
    if shape is None:
        return f"{ndim} dimensions"
    return "(" + ", ".join("any" if n is None else str(n) for n in shape) + ("," if len(shape) == 1 else "") + ")"


def _finite(key: str, value, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _BadKey(key, f"must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or (positive and value <= 0):
        raise _BadKey(key, f"must be a {'positive ' if positive else ''}finite number, got {value!r}")
    if abs(value) > MAX_MAGNITUDE:
        raise _BadKey(key, f"is {value:.3g}, beyond any plausible value ({MAX_MAGNITUDE:g})")
    return value


_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')


def _json_depth(text: str) -> int:
    """How deeply ``text``'s arrays and objects nest (brackets inside strings aside), without parsing it: the
    parser would recurse once per level."""
    depth = deepest = 0
    for ch in _JSON_STRING.sub("", text):
        if ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


# ------------------------------------------------------------------------------------------------ the record


def _from_arrays(keys: _Keys) -> Calibration:
    markers = keys.names("markers", unique=True, empty_ok=False)
    k = len(markers)
    if not k:
        raise _BadKey("markers", "names no marker")
    method = keys.text("method")
    if method not in METHODS:
        raise _BadKey("method", f"unknown method {method!r}; known: {', '.join(METHODS)}")
    method_cls = METHODS[method]
    units = keys.text("units")
    if units not in UNIT_TO_MM:
        raise _BadKey("units", f"unknown unit {units!r}; known: {', '.join(UNIT_TO_MM)}")
    model = _model(keys, method_cls, k)
    neutral = keys.floats("neutral", (k, 3))
    stable = _stable(keys, markers)
    regions = keys.names("regions", k) if "regions" in keys else ("",) * k
    window = keys.integers("neutral_window", 2)
    if not 0 <= window[0] < window[1]:
        raise _BadKey("neutral_window", f"must be START < END frames from 0, got {window.tolist()}")
    params = keys.json_object("params") if "params" in keys else {}
    for name, value in params.items():
        if name not in method_cls.default_params:
            raise _BadKey("params", f"unknown parameter {name!r} for {method}; known: "
                                    f"{', '.join(method_cls.default_params) or 'none'}")
        params[name] = _finite(f"params.{name}", value, positive=True)
    return Calibration(
        markers=markers, units=units, method=method, model=model, neutral=neutral, stable=stable,
        neutral_window=(int(window[0]), int(window[1])), params=params, regions=regions,
        rate=keys.number("rate", positive=True) if "rate" in keys else 60.0,
        nmf=_nmf_options(keys, model.basis.shape[1]),
        info=keys.json_object("info") if "info" in keys else {},
        rig_adaptation=_rig_adaptation(keys),
    )


def _model(keys: _Keys, method_cls, k: int) -> FittedModel:
    basis = keys.floats("basis", ndim=2, non_negative=True)
    r = basis.shape[1]
    if method_cls.uses_nmf and (basis.shape[0] != method_cls.basis_rows(k) or r < 1):
        raise _BadKey("basis", f"has shape {basis.shape}, expected ({method_cls.basis_rows(k)}, r) "
                               f"for {method_cls.name}")
    weights = keys.floats("weights", (r, None))
    mean = keys.floats("weight_mean", (r,))
    std = keys.floats("weight_std", (r,), non_negative=True)
    extra = {}
    for key, shape in method_cls.extra_shapes(k).items():
        if key not in keys:
            raise _BadKey(key, f"missing; a {method_cls.name} calibration needs it, shape {shape}")
        extra[key] = keys.floats(key, shape, non_negative=key != "offset")
    if "sigma" in extra and not extra["sigma"][0] > 0:
        raise _BadKey("sigma", f"must be positive, got {extra['sigma'][0]}")
    # The divergence is a record of the fit, not used to exaggerate: it may hold an infinite first value.
    divergence = (keys.floats("divergence", ndim=1, finite=False) if "divergence" in keys else np.zeros(0))
    return FittedModel(basis=basis, weights=weights, weight_mean=mean, weight_std=std, extra=extra,
                       divergence=divergence)


def _stable(keys: _Keys, markers: tuple[str, ...]) -> np.ndarray:
    stable = keys.integers("stable")
    if stable.size and (stable.min() < 0 or stable.max() >= len(markers)):
        raise _BadKey("stable", f"marker index out of range 0..{len(markers) - 1}")
    if len(np.unique(stable)) != stable.size:
        raise _BadKey("stable", "names a marker twice")
    if 0 < stable.size < 3:
        raise _BadKey("stable", f"head stabilisation needs at least 3 markers, got {stable.size}")
    if "stable_markers" in keys:
        names = keys.names("stable_markers", stable.size)
        if names != tuple(markers[i] for i in stable):
            raise _BadKey("stable_markers", "does not name the markers 'stable' points at")
    return stable


def _nmf_options(keys: _Keys, rank: int) -> NMFOptions:
    if "nmf" not in keys:
        return NMFOptions(rank=max(rank, 1))
    nmf = keys.json_object("nmf")
    unknown = sorted(set(nmf) - {"rank", "max_iter", "tol"})
    if unknown:
        raise _BadKey("nmf", f"unknown entries {', '.join(unknown)}")
    for name in ("rank", "max_iter"):
        if name in nmf and not (isinstance(nmf[name], int) and not isinstance(nmf[name], bool) and nmf[name] >= 0):
            raise _BadKey(f"nmf.{name}", f"must be a whole number >= 0, got {nmf[name]!r}")
    if "tol" in nmf:
        nmf["tol"] = _finite("nmf.tol", nmf["tol"])
    return NMFOptions(**nmf) if nmf else NMFOptions(rank=max(rank, 1))


def _rig_adaptation(keys: _Keys) -> RigAdaptation | None:
    if "rig_fit" not in keys:
        return None
    meta = keys.json_object("rig_fit")
    for name in ("rig", "fingerprint", "marker_set"):
        if not isinstance(meta.get(name), str):
            raise _BadKey(f"rig_fit.{name}", f"must be text, got {meta.get(name)!r}")
    if "strength" not in meta:
        raise _BadKey("rig_fit.strength", "missing")
    strength = _finite("rig_fit.strength", meta["strength"], positive=True)
    info = meta.get("info", {})
    if not isinstance(info, dict):
        raise _BadKey("rig_fit.info", f"must be a JSON object, got {type(info).__name__}")
    fit_markers = keys.names("rig_fit_markers", unique=True)
    channels = keys.names("rig_fit_channels", unique=True)
    corrections = keys.floats("rig_fit_corrections", (len(channels), len(fit_markers), 3))
    return RigAdaptation(rig=meta["rig"], fingerprint=meta["fingerprint"], marker_set=meta["marker_set"],
                         markers=fit_markers, channels=channels, corrections=corrections, strength=strength,
                         info=info)
