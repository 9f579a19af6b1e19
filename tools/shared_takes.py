"""What the face benchmarks share: each shared AnimFace take calibrated with defaults (as ``streamer calibrate``
does, the rig adaptation included) and the project's rig adapted to it.

Not a tool itself; ``tools/bench_hold.py``, ``tools/bench_intact.py`` and ``tools/bench_deform.py`` import it.
"""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TAKES = ("JawMoCap", "CheeksMoCap")


def calibrated_takes(names=TAKES):
    """Yields ``(name, take, calibration, rig)`` for each take of ``tests/data/animface``, the rig adapted."""
    from streamer.core.adaptation import performer_rig
    from streamer.core.calibration import calibrate
    from streamer.formats.takes import read_take
    from streamer.rigs import load_rig

    for name in names:
        take = read_take(REPO / "tests" / "data" / "animface" / f"{name}.c3d")
        calibration = calibrate(take, rig=load_rig())
        rig, _ = performer_rig(load_rig(), calibration.rig_adaptation)
        yield name, take, calibration, rig
