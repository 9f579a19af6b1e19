#!/usr/bin/env python
"""Reliability: damaged copies of a real file of every format streamer reads, each loaded as the commands load it.

For each format (C3D, TRC, CSV and NPZ takes, the calibration NPZ, the rig's JSON and mesh NPZ, a marker-set JSON,
a VMC map TOML) this makes ``--variants`` damaged copies of one real file: truncations, bit flips, overwritten
byte runs, and edits of the format's own fields (a number replaced by NaN, Inf, a huge, negative or non-number
value; a line dropped or repeated; a JSON or TOML value replaced by another type or a deep nest; an NPZ array
replaced, reshaped, retyped, filled with NaN or removed). Each copy is loaded; a calibration that loads is also
run through the live pipeline for a few frames (what ``streamer serve`` would do with it). The table counts:

* clean error: an error of streamer's own tree (:class:`streamer.errors.StreamerError`), one line, naming the file;
* unnamed: such an error that does not name the file or spans lines (must be 0);
* traceback: any other exception, a bug (must be 0; the first few are printed);
* accepted: the copy loaded (damage where nothing is read, or a still-valid edit).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tools/corrupt_files.py [--variants 300] [--seed 0] [--only c3d,trc]

Exit status 1 when any traceback or unnamed error was found.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import random
import re
import shutil
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from streamer.errors import StreamerError  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data" / "animface"
RIG_FOLDER = REPO / "rigs" / "streamer-face"
VMC_MAP = REPO / "streamer" / "data" / "arkit52.toml"
SKULL = "ForeHead_M,ForeHead_L,ForeHead_R,NoseTop"

#: Values a field edit puts in place of a number.
HOSTILE_TEXT = ["nan", "inf", "-inf", "1e309", "-1", "0", "999999999999999999999", "abc", "", "1e-320", "3.5"]
HOSTILE_JSON = [None, [], {}, "x", 1e308, -1, 0, 1.5, True, 2**70, [[[[[[[[[[[]]]]]]]]]]], "nan"]


# ------------------------------------------------------------------------------------------------ real files


def real_files(folder: Path) -> dict[str, Path]:
    """One real file of each format, in ``folder`` (the AnimFace take converted where it has no such file)."""
    from streamer.core.calibration import calibrate
    from streamer.formats.calibration import save_calibration
    from streamer.formats.takes import read_take, write_take
    from streamer.rigs import load_rig

    take = read_take(DATA / "JawMoCap.c3d")
    short = take.replace(frames=take.frames[:240])
    files = {"c3d": DATA / "JawMoCap.c3d", "trc": DATA / "JawMoCap.trc"}
    files["csv"] = folder / "JawMoCap.csv"
    write_take(short, files["csv"])
    files["npz take"] = folder / "JawMoCap.npz"
    write_take(short, files["npz take"])
    files["calibration"] = folder / "calibration.npz"
    save_calibration(calibrate(short, stable=SKULL, neutral=(0, 30), components=4, max_iter=40),
                     files["calibration"])
    files["rig json"] = RIG_FOLDER / "rig.json"
    files["rig npz"] = RIG_FOLDER / "mesh.npz"
    rig = load_rig(RIG_FOLDER)
    points = rig.marker_set("animface")
    files["marker set"] = folder / "markers.json"
    files["marker set"].write_text(json.dumps({
        "format": "streamer-marker-set", "name": "animface",
        "markers": [{"name": n, "region": r} for n, r in zip(points.names, points.regions)]}, indent=1))
    files["vmc map"] = VMC_MAP
    return files


# ------------------------------------------------------------------------------------------------ loaders


def loaders(files: dict[str, Path], folder: Path):
    """format -> load(path of a damaged copy) as the commands load that format."""
    from streamer.core.frames import MarkerFrame
    from streamer.core.pipeline import Pipeline
    from streamer.formats.calibration import load_calibration
    from streamer.formats.markerset import read_marker_set
    from streamer.formats.takes import read_take
    from streamer.rigs import load_rig
    from streamer.formats.blendmap import load_vmc_map

    take = read_take(files["csv"])
    channels = load_rig(RIG_FOLDER).channels

    def calibration(path):
        cal = load_calibration(path)
        pipeline = Pipeline(cal, rate=1.5, stats="running")
        work = take.reorder(cal.markers).in_units(cal.units)
        for i in range(5):
            result = pipeline.push(MarkerFrame(i, i / take.rate, work.frames[i]))
            if not np.isfinite(result.exaggerated).all():
                raise AssertionError("a calibration that loads made non-finite output from finite input")

    def rig_with(name):
        def load(path):
            rig_folder = folder / "rig"
            if rig_folder.exists():
                shutil.rmtree(rig_folder)
            shutil.copytree(RIG_FOLDER, rig_folder)
            shutil.copyfile(path, rig_folder / name)
            load_rig(rig_folder)
        return load

    return {
        "c3d": read_take, "trc": read_take, "csv": read_take, "npz take": read_take,
        "calibration": calibration,
        "rig json": rig_with("rig.json"), "rig npz": rig_with("mesh.npz"),
        "marker set": read_marker_set,
        "vmc map": lambda path: load_vmc_map(path, channels),
    }


# ------------------------------------------------------------------------------------------------ damage


def truncate(data: bytes, rng: random.Random) -> bytes:
    return data[: rng.randrange(0, len(data))]


def flip_bits(data: bytes, rng: random.Random) -> bytes:
    out = bytearray(data)
    for _ in range(rng.choice([1, 1, 2, 4, 8])):
        i = rng.randrange(len(out))
        out[i] ^= 1 << rng.randrange(8)
    return bytes(out)


def overwrite(data: bytes, rng: random.Random) -> bytes:
    out = bytearray(data)
    start = rng.randrange(len(out))
    for i in range(start, min(len(out), start + rng.choice([2, 4, 16, 64]))):
        out[i] = rng.choice([0, 0xFF, 0x7F, 0x80, rng.randrange(256)])
    return bytes(out)


NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def edit_text(data: bytes, rng: random.Random) -> bytes:
    """A number replaced by a hostile value, or a line dropped, repeated or cut."""
    lines = data.split(b"\n")
    i = rng.randrange(len(lines))
    kind = rng.randrange(4)
    if kind == 0:
        numbers = list(NUMBER.finditer(lines[i]))
        if numbers:
            m = rng.choice(numbers)
            lines[i] = lines[i][: m.start()] + rng.choice(HOSTILE_TEXT).encode() + lines[i][m.end():]
    elif kind == 1:
        del lines[i]
    elif kind == 2:
        lines.insert(i, lines[i])
    else:
        lines[i] = lines[i][: rng.randrange(len(lines[i]) + 1)]
    return b"\n".join(lines)


def _nodes(value, path=()):
    yield path
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _nodes(item, path + (key,))
    elif isinstance(value, list):
        for index, item in enumerate(value[:50]):
            yield from _nodes(item, path + (index,))


def edit_json(data: bytes, rng: random.Random) -> bytes:
    """One value of the document replaced by another type, a huge number or a deep nest; or a key removed."""
    doc = json.loads(data)
    paths = [p for p in _nodes(doc) if p]
    path = rng.choice(paths)
    parent = doc
    for step in path[:-1]:
        parent = parent[step]
    kind = rng.randrange(4)
    if kind == 0 and isinstance(parent, dict):
        del parent[path[-1]]
    elif kind == 1:
        parent[path[-1]] = "__nest__"      # written as text below: json.dumps itself recurses per level
    else:
        parent[path[-1]] = rng.choice(HOSTILE_JSON)
    depth = rng.choice([50, 2000])
    return json.dumps(doc, allow_nan=True).replace('"__nest__"', "[" * depth + "1" + "]" * depth).encode()


def edit_toml(data: bytes, rng: random.Random) -> bytes:
    """A value or key of the TOML replaced textually (no TOML writer needed)."""
    lines = data.split(b"\n")
    candidates = [i for i, line in enumerate(lines) if b"=" in line and not line.lstrip().startswith(b"#")]
    i = rng.choice(candidates)
    key, _, value = lines[i].partition(b"=")
    replacement = rng.choice([b"nan", b"inf", b'"x"', b"[]", b"{}", b"-1e400", b"true", b"{ a = { b = 1 } }",
                              b"[" * 600 + b"]" * 600, b'"' + b"y" * 5000 + b'"', b""])
    lines[i] = (key + b"= " + replacement) if rng.random() < 0.8 else (b"[[x]]\n" + value)
    return b"\n".join(lines)


def edit_npz(data: bytes, rng: random.Random) -> bytes:
    """One array replaced: NaN or Inf inside, reshaped, retyped, emptied, turned to text, or removed."""
    with np.load(io.BytesIO(data), allow_pickle=False) as archive:
        arrays = {k: archive[k] for k in archive.files}
    key = rng.choice(sorted(arrays))
    value = arrays[key]
    kind = rng.randrange(7)
    LAST_EDIT[0] = f"array {key!r}, edit {kind}"
    if kind == 0:
        del arrays[key]
    elif kind == 1 and value.dtype.kind == "f" and value.size:
        value = value.copy()
        value.flat[rng.randrange(value.size)] = rng.choice([np.nan, np.inf, -np.inf, 1e308, -1.0])
        arrays[key] = value
    elif kind == 2:
        arrays[key] = value.reshape(-1)[: max(0, value.size - 1)]
    elif kind == 3:
        arrays[key] = value.astype(np.float32) if value.dtype.kind in "iuf" else np.array(3.5)
    elif kind == 4:
        arrays[key] = np.array(["x"] * max(1, min(value.size, 8)))
    elif kind == 5:
        arrays[key] = np.zeros((0,) + value.shape[1:], dtype=value.dtype)
    else:
        arrays[key] = np.array(rng.choice([0, -1, 2**40, 1.5, "text"]))
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


#: What the last NPZ field edit did, for the traceback report.
LAST_EDIT = [""]


def edit_c3d(data: bytes, rng: random.Random) -> bytes:
    """A header or parameter word set to an extreme value (the counts, pointers, scale and frame range live there)."""
    out = bytearray(data)
    params_end = min(len(out), 512 * max(2, out[512 + 2] + 1) if len(out) > 514 else len(out))
    offset = rng.randrange(0, params_end - 4) & ~1
    word = rng.choice([0, 1, 0x7FFF, 0x8000, 0xFFFF, rng.randrange(0x10000)])
    out[offset:offset + 2] = word.to_bytes(2, "little")
    if rng.random() < 0.3:   # a float field (the scale, the rate) as NaN, Inf or huge
        out[offset:offset + 4] = rng.choice([np.float32(np.nan), np.float32(np.inf), np.float32(-1e30)]).tobytes()
    return bytes(out)


FIELD_EDIT = {"c3d": edit_c3d, "trc": edit_text, "csv": edit_text, "npz take": edit_npz, "calibration": edit_npz,
              "rig json": edit_json, "rig npz": edit_npz, "marker set": edit_json, "vmc map": edit_toml}


def damaged(name: str, data: bytes, rng: random.Random) -> tuple[str, bytes]:
    kind = rng.choice(["truncation", "bit flip", "overwrite", "field edit", "field edit"])
    damage = {"truncation": truncate, "bit flip": flip_bits, "overwrite": overwrite,
              "field edit": FIELD_EDIT[name]}[kind]
    return kind, damage(data, rng)


# ------------------------------------------------------------------------------------------------ run


def run(variants: int, seed: int, only=None, show: int = 3, out=sys.stdout) -> dict[str, dict[str, int]]:
    """Damage and load; returns format -> counts (clean, unnamed, traceback, accepted) and prints the table."""
    warnings.simplefilter("ignore", RuntimeWarning)     # NaN and overflow in damaged numbers are expected
    rng = random.Random(seed)
    results: dict[str, dict[str, int]] = {}
    shown = 0
    with tempfile.TemporaryDirectory(prefix="corrupt-files-") as tmp:
        folder = Path(tmp)
        files = real_files(folder)
        loader = loaders(files, folder)
        for name, real in files.items():
            if only and name not in only:
                continue
            data = real.read_bytes()
            counts = {"clean": 0, "unnamed": 0, "traceback": 0, "accepted": 0}
            target = folder / f"damaged{real.suffix}"
            # A rig's file is loaded from a rig folder under its own name: the error names that copy.
            named = folder / "rig" / real.name if name.startswith("rig ") else target
            started = time.perf_counter()
            for index in range(variants):
                LAST_EDIT[0] = ""
                kind, bad = damaged(name, data, rng)
                target.write_bytes(bad)
                try:
                    loader[name](target)
                except StreamerError as exc:
                    message = str(exc)
                    ok = "\n" not in message and str(named) in message
                    counts["clean" if ok else "unnamed"] += 1
                    if not ok and shown < show:
                        shown += 1
                        print(f"--- {name} #{index} ({kind}): unnamed error: {message[:300]}", file=out)
                except Exception:  # noqa: BLE001 - what this tool exists to find
                    counts["traceback"] += 1
                    if shown < show:
                        shown += 1
                        print(f"--- {name} #{index} ({kind} {LAST_EDIT[0]}): traceback\n{traceback.format_exc(limit=6)}", file=out)
                else:
                    counts["accepted"] += 1
            counts["seconds"] = round(time.perf_counter() - started, 1)
            results[name] = counts
    print("| format | file | variants | clean error | unnamed error | traceback | accepted | seconds |", file=out)
    print("|---|---|---|---|---|---|---|---|", file=out)
    for name, c in results.items():
        print(f"| {name} | {files[name].name} | {variants} | {c['clean']} | {c['unnamed']} | {c['traceback']} | "
              f"{c['accepted']} | {c['seconds']} |", file=out)
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--variants", type=int, default=300, help="damaged copies per format (default 300)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--show", type=int, default=3, help="print the first N tracebacks (default 3)")
    parser.add_argument("--only", help="comma-separated formats (default all): " + ", ".join(FIELD_EDIT))
    args = parser.parse_args(argv)
    only = {s.strip() for s in args.only.split(",")} if args.only else None
    results = run(args.variants, args.seed, only, args.show)
    bad = sum(c["traceback"] + c["unnamed"] for c in results.values())
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
