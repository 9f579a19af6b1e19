#!/usr/bin/env python3
"""Regenerate the README's face images under docs/images/ (small PNGs), with `streamer render`.

    .venv/bin/python tools/make_readme_images.py            # all images
    .venv/bin/python tools/make_readme_images.py --only synth

Images (each is one `streamer render` command; the tool prints it before running it):

* ``grid-synth.png``: the seed paper's Fig. 3 on the built-in synthetic performance: rows = the six expressions at
  their peaks in the synth schedule, columns = Θ 1.0, 1.2, 1.5; the project's rig (solved, drawn by the muscles)
  beside Waters' book face (driven by the same contractions, by channel name). Needs tests/data/waters-simpleface
  for the second face; without it the grid has the project's rig only.
* ``grid-cheeks.png`` and ``grid-jaw.png``: the two real AnimFace takes (tests/data/animface), each calibrated
  on itself (the paper's setting), three-quarter view with markers (blue: captured, orange: exaggerated). Rows are
  frames chosen by a stated rule on the captured markers, not by eye: Cheeks' widest mouth (the smile: largest
  Mouth_Lend-Mouth_Rend distance) and narrowest (the pucker); Jaw's widest opening (largest Mouth_Up-Mouth_Down
  distance). Skipped, with a message, when the takes are not there.

Rendering runs offscreen (EGL, else OSMesa); set PYOPENGL_PLATFORM to choose.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data"
WATERS = DATA / "waters-simpleface"
ANIMFACE = DATA / "animface"
OUT = REPO / "docs" / "images"
#: Pixels per face: the synth grid has 36 faces, the AnimFace grids 6 and 3 with markers, which need more room.
SYNTH_CELL = "104x124"
CELL = "144x172"
#: Colours kept in the written PNGs (an adaptive palette, no dithering): a third of the bytes, no visible change.
PALETTE = 128


def run(argv: list[str]) -> None:
    from streamer import cli

    print("streamer " + " ".join(shlex.quote(a) for a in argv), flush=True)
    status = cli.main(argv)
    if status != 0:
        raise SystemExit(f"streamer render failed with status {status}")


def shrink(path: Path) -> None:
    """Rewrite a PNG with an adaptive palette of :data:`PALETTE` colours."""
    from PIL import Image

    with Image.open(path) as image:
        small = image.convert("RGB").quantize(colors=PALETTE, method=Image.Quantize.MEDIANCUT,
                                              dither=Image.Dither.NONE)
    small.save(path, optimize=True)
    print(f"  {path.relative_to(REPO) if path.is_relative_to(REPO) else path}: {path.stat().st_size // 1024} KiB")


def mouth_frames(take, a: str, b: str) -> tuple[int, int]:
    """Frames where markers ``a`` and ``b`` are furthest apart and nearest (missing frames never chosen)."""
    i, j = take.markers.index(a), take.markers.index(b)
    distance = np.linalg.norm(take.frames[:, i] - take.frames[:, j], axis=1)
    return int(np.nanargmax(distance)), int(np.nanargmin(distance))


def synth_grid(out: Path) -> None:
    # Drawn by the muscles: the synthetic performance's markers are made by this rig's muscles, so the solve
    # recovers the faces that made them (the marker warp interpolates 41 of its points), and Waters' face beside it
    # is driven by the same contractions.
    argv = ["render", "--synth", "--grid", "--drive", "muscles", "--rig", "streamer-face"]
    if WATERS.is_dir():
        argv += ["--rig", str(WATERS)]
    else:
        print(f"note: {WATERS} not found; the synth grid shows the project's rig only", file=sys.stderr)
    run(argv + ["--size", SYNTH_CELL, "-o", str(out / "grid-synth.png")])
    shrink(out / "grid-synth.png")


def animface_grids(out: Path) -> None:
    from streamer.formats.takes import read_take

    if not ANIMFACE.is_dir():
        print(f"skipped: AnimFace takes not found at {ANIMFACE}", file=sys.stderr)
        return
    cheeks = ANIMFACE / "CheeksMoCap.c3d"
    smile, pucker = mouth_frames(read_take(cheeks), "Mouth_Lend", "Mouth_Rend")
    run(["render", str(cheeks), "--grid", "--expression-frames", f"smile={smile},pucker={pucker}",
         "--view", "three-quarter", "--markers", "--marker-size", "0.02", "--size", CELL,
         "-o", str(out / "grid-cheeks.png")])
    shrink(out / "grid-cheeks.png")
    jaw = ANIMFACE / "JawMoCap.c3d"
    wide, _ = mouth_frames(read_take(jaw), "Mouth_Up", "Mouth_Down")
    run(["render", str(jaw), "--grid", "--expression-frames", f"jaw-open={wide}",
         "--view", "three-quarter", "--markers", "--marker-size", "0.02", "--size", CELL,
         "-o", str(out / "grid-jaw.png")])
    shrink(out / "grid-jaw.png")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", choices=("synth", "animface"), help="make only these images")
    parser.add_argument("-o", "--out", type=Path, default=OUT, help=f"folder (default {OUT.relative_to(REPO)})")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.only in (None, "synth"):
        synth_grid(args.out)
    if args.only in (None, "animface"):
        animface_grids(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
