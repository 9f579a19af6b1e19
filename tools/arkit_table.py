#!/usr/bin/env python
"""Print the table of which rig channel feeds which ARKit shape, from a blend shape map (default: the shipped
``arkit52`` map on the ``streamer-face`` rig), as Markdown for docs/engines/arkit.md.

    .venv/bin/python tools/arkit_table.py [--map arkit52] [--rig streamer-face]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from streamer.formats.blendmap import ARKIT_52, load_vmc_map  # noqa: E402
from streamer.rigs import load_rig  # noqa: E402


def terms(blend, row, channels):
    out = []
    for matrix, part in ((blend.matrix, ""), (blend.positive, " (> 0 part)"), (blend.negative, " (< 0 part, negated)")):
        if matrix is None:
            continue
        for c, weight in enumerate(matrix[row]):
            if weight:
                out.append(f"{weight:g} x `{channels[c]}`{part}")
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--map", default="arkit52")
    parser.add_argument("--rig", default="streamer-face")
    args = parser.parse_args(argv)
    rig = load_rig(args.rig)
    blend = load_vmc_map(args.map, rig.channels)
    print("| # | ARKit shape | value (clipped to 0..1) |")
    print("|---|---|---|")
    for row, name in enumerate(blend.names):
        index = ARKIT_52.index(name) if name in ARKIT_52 else "-"
        formula = " + ".join(terms(blend, row, rig.channels)) or "0 (not reached: see below)"
        print(f"| {index} | `{name}` | {formula} |")
    used = set()
    for matrix in (blend.matrix, blend.positive, blend.negative):
        if matrix is not None:
            used |= {rig.channels[c] for c in range(len(rig.channels)) if matrix[:, c].any()}
    unused = [c for c in rig.channels if c not in used]
    print(f"\nNot reached (always 0): {', '.join(f'`{n}`' for n in blend.unreached) or 'none'}.")
    print(f"Channels that feed no shape: {', '.join(f'`{c}`' for c in unused) or 'none'}.")


if __name__ == "__main__":
    main()
