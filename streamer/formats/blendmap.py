"""Contraction channels to blend shape values: the mapping files VMC and Live Link share. Pure (the loader reads one
file or the package's data; nothing else).

A mapping is TOML::

    clamp = [0.0, 1.0]          # optional: bounds of every value sent
    [blend]
    jawOpen = "jaw"             # one channel, weight 1: value = jaw
    browInnerUp = { Left_Frontalis_Inner = 0.5, Right_Frontalis_Inner = 0.5 }   # weighted sum
    jawLeft = { "jaw_left+" = 0.1 }      # a channel's positive part only: 0.1 * max(jaw_left, 0)
    jawRight = { "jaw_left-" = 0.1 }     # its negative part only: 0.1 * max(-jaw_left, 0)
    eyeLookInLeft = 0           # a shape the channels cannot reach: always 0 (listed in BlendMap.unreached)

``value = clip(sum of weight * term, low, high)``, where a term is a channel's signed value (``NAME``), its
positive part (``NAME+``) or its negative part (``NAME-``). Parts split a two-way channel (a slide left or right,
a lip pushed out or rolled in) into the two one-way shapes a receiver has for it; with a plain name the negative
half of a channel would subtract from the others in a sum. Blend shapes are sent in the file's order. Every
channel named must be one of the rig's.

:data:`ARKIT_52` is Apple's ``ARFaceAnchor.BlendShapeLocation`` list in the order Apple documents it (left eye,
right eye, mouth and jaw, brows, cheeks, nose, tongue), which is also the order of Unreal's ARKit blend shape enum
and of the Live Link Face packet; :data:`ARKIT_MAP` is the shipped map of the ``streamer-face`` rig's channels onto
all 52.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
from numba import njit

from streamer.errors import UsageError

#: The complete ARKit 52 map for "perfect sync" avatars and Live Link.
ARKIT_MAP = "arkit52.toml"

#: Apple's 52 ARKit blend shape names (``ARFaceAnchor.BlendShapeLocation``), in Apple's (and Live Link's) order.
ARKIT_52 = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft", "eyeSquintLeft",
    "eyeWideLeft",
    "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight", "eyeSquintRight",
    "eyeWideRight",
    "jawForward", "jawLeft", "jawRight", "jawOpen",
    "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight", "mouthSmileLeft", "mouthSmileRight",
    "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft",
    "mouthStretchRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
    "mouthUpperUpRight",
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight",
    "noseSneerLeft", "noseSneerRight",
    "tongueOut",
)

#: Shipped maps by name. ``example`` is the name the partial 21-shape map went by; configs that name it now get
#: the complete one.
_MAP_FILES = {"arkit52": ARKIT_MAP, "example": ARKIT_MAP}


@dataclass(frozen=True, eq=False)
class BlendMap:
    """Contractions to blend shape values (see the module docstring).

    ``values = clip(matrix @ c + positive @ max(c, 0) + negative @ max(-c, 0), low, high)``.

    Attributes:
        names: B blend shape names.
        matrix: (B, C) weights of the signed channel values.
        low, high: clamp bounds (None: no clamp).
        source: where it came from (for messages).
        positive, negative: (B, C) weights of the channels' positive and negative parts (None: none).
        unreached: the names the file declares the channels cannot reach (always 0).
    """

    names: tuple[str, ...]
    matrix: np.ndarray
    low: float | None = None
    high: float | None = None
    source: str = "<channels>"
    positive: np.ndarray | None = None
    negative: np.ndarray | None = None
    unreached: tuple[str, ...] = ()

    def __post_init__(self):
        # One pass per frame: c = max(c, 0) - max(-c, 0), so the signed weights fold into the two parts'.
        if self.positive is None and self.negative is None:
            weights, signed = np.ascontiguousarray(self.matrix, dtype=np.float64), True
        else:
            pos = self.matrix + (0.0 if self.positive is None else self.positive)
            neg = (0.0 if self.negative is None else self.negative) - self.matrix
            weights, signed = np.ascontiguousarray(np.hstack([pos, neg]), dtype=np.float64), False
        object.__setattr__(self, "_weights", weights)
        object.__setattr__(self, "_signed", signed)
        object.__setattr__(self, "_bounds", (-math.inf if self.low is None else float(self.low),
                                             math.inf if self.high is None else float(self.high)))

    def apply(self, contractions) -> np.ndarray:
        """(B,) values for (C,) contractions (a missing, NaN, contraction makes the values it feeds NaN)."""
        c = np.ascontiguousarray(contractions, dtype=np.float64).reshape(-1)
        columns = self._weights.shape[1] // (1 if self._signed else 2)
        if c.size != columns:
            raise UsageError(f"{self.source}: expected {columns} contractions, got {c.size}")
        out = np.empty(len(self.names))
        _blend_values(self._weights, self._signed, c, *self._bounds, out)
        return out

    def select(self, names) -> "BlendMap":
        """This map with its shapes in the order ``names`` (for a protocol with a fixed list, like Live Link's
        :data:`ARKIT_52`); a name the map lacks is sent as 0 and counted in ``unreached``."""
        names = tuple(names)
        index = {n: i for i, n in enumerate(self.names)}
        pick = [index.get(n) for n in names]

        def rows(m):
            if m is None:
                return None
            out = np.zeros((len(names), m.shape[1]))
            for row, i in enumerate(pick):
                if i is not None:
                    out[row] = m[i]
            return out

        unreached = tuple(n for n, i in zip(names, pick) if i is None or self.names[i] in self.unreached)
        return BlendMap(names, rows(self.matrix), self.low, self.high, self.source, rows(self.positive),
                        rows(self.negative), unreached)

    @classmethod
    def identity(cls, channels) -> "BlendMap":
        channels = tuple(channels)
        return cls(channels, np.eye(len(channels)))


def _term(channel: str, index: dict) -> tuple[str, str]:
    """(channel, part) of a term: part "" (signed), "+" or "-"."""
    if channel in index:
        return channel, ""
    if channel[-1:] in "+-" and channel[:-1] in index:
        return channel[:-1], channel[-1]
    return channel, "?"


def parse_vmc_map(text: str, channels, source: str = "<text>") -> BlendMap:
    """Read a mapping (TOML, the module docstring's layout); :class:`UsageError` naming ``source`` if it is wrong."""
    channels = tuple(channels)
    index = {c: i for i, c in enumerate(channels)}
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{source}: not valid TOML: {exc}") from exc
    except RecursionError:  # arrays nested thousands deep: the parser's own limit
        raise UsageError(f"{source}: not valid TOML: nested too deeply") from None
    blend = doc.get("blend")
    if not isinstance(blend, dict) or not blend:
        raise UsageError(f"{source}: needs a non-empty [blend] table")
    unknown_keys = set(doc) - {"blend", "clamp"}
    if unknown_keys:
        raise UsageError(f"{source}: unknown keys {', '.join(sorted(unknown_keys))}; known: blend, clamp")
    n, c = len(blend), len(channels)
    matrix, positive, negative = np.zeros((n, c)), np.zeros((n, c)), np.zeros((n, c))
    parts = {"": matrix, "+": positive, "-": negative}
    names, unreached = [], []
    for row, (name, spec) in enumerate(blend.items()):
        if not str(name).isprintable():
            raise UsageError(f"{source}: blend shape name {name!r} holds a control character (a receiver would"
                             f" read a wrong name or value)")
        names.append(str(name))
        if isinstance(spec, (int, float)) and not isinstance(spec, bool) and spec == 0:
            unreached.append(str(name))
            continue
        weights = {spec: 1.0} if isinstance(spec, str) else spec
        if not isinstance(weights, dict) or not weights:
            raise UsageError(f"{source}: blend {name!r} must be a channel name, a table of channel = weight, or 0 "
                             f"(a shape the channels cannot reach)")
        for term, weight in weights.items():
            channel, part = _term(term, index)
            if part == "?":
                raise UsageError(f"{source}: blend {name!r} uses channel {term!r}, which the rig does not have "
                                 f"(it has {', '.join(channels)}; NAME+ and NAME- take a channel's positive or "
                                 f"negative part)")
            if isinstance(weight, bool) or not isinstance(weight, (int, float)):
                raise UsageError(f"{source}: blend {name!r}: weight of {term!r} must be a number")
            parts[part][row, index[channel]] += float(weight)
    low = high = None
    if "clamp" in doc:
        clamp = doc["clamp"]
        if (not isinstance(clamp, list) or len(clamp) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in clamp)
                or clamp[0] > clamp[1]):
            raise UsageError(f"{source}: clamp must be [low, high] with low <= high")
        low, high = float(clamp[0]), float(clamp[1])
    return BlendMap(tuple(names), matrix, low, high, source, positive if positive.any() else None,
                    negative if negative.any() else None, tuple(unreached))


def is_shipped_map(path) -> bool:
    """Is ``path`` the name of a shipped map (``"arkit52"``, ``"example"``) rather than a file of the user's?"""
    return str(path) in _MAP_FILES


#: How a VMC output spells its blend shape names (its ``names`` option). ``vrm``: the first letter upper case, the
#: names of the expressions (blend shape clips) of a "perfect sync" VRM avatar (``EyeBlinkLeft``, ``JawOpen``)
#: for the ARKit names of the shipped map, which are the spelling of the mesh's shape keys (``eyeBlinkLeft``);
#: ``map``: as the map writes them.
VMC_NAME_STYLES = ("vrm", "map")


def vmc_names(names, style: str) -> tuple[str, ...]:
    """``names`` spelt as the VMC ``names`` option ``style`` says (:data:`VMC_NAME_STYLES`)."""
    if style == "map":
        return tuple(names)
    if style == "vrm":
        spelt = tuple(n[:1].upper() + n[1:] for n in names)
        if len(set(spelt)) < len(spelt):
            raise UsageError("VMC names=vrm would send two blend shapes under one name (the map has names that"
                             " differ only in the case of their first letter); use names=map")
        return spelt
    raise UsageError(f"VMC names must be one of {', '.join(VMC_NAME_STYLES)}, got {style!r}")


def load_vmc_map(path, channels) -> BlendMap:
    """A mapping file, or the shipped one by name: ``"arkit52"`` (all 52 ARKit shapes; ``"example"`` too)."""
    if str(path) in _MAP_FILES:
        name = _MAP_FILES[str(path)]
        text = resources.files("streamer.data").joinpath(name).read_text(encoding="utf-8")
        return parse_vmc_map(text, channels, f"<package>/{name}")
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"{path}: cannot read the blend shape mapping: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise UsageError(f"{path}: the blend shape mapping is not UTF-8 text") from exc
    return parse_vmc_map(text, channels, str(path))


@njit(cache=True)
def _blend_values(weights, signed, c, low, high, out):
    """``out = clip(weights @ c, low, high)`` for signed weights, else ``clip(weights @ [max(c, 0), max(-c, 0)])``,
    in one pass (a frame's map costs a microsecond, not a dozen numpy calls); NaN propagates as numpy's would."""
    n = c.shape[0]
    for b in range(out.shape[0]):
        total = 0.0
        if signed:
            for j in range(n):
                total += weights[b, j] * c[j]
        else:
            for j in range(n):
                x = c[j]
                if x > 0.0:
                    total += weights[b, j] * x
                elif x < 0.0:
                    total -= weights[b, n + j] * x
                elif x != x:
                    total += x
        if total < low:
            total = low
        elif total > high:
            total = high
        out[b] = total
