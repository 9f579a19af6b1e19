"""No torn geometry: the mesh of every frame of both shared AnimFace takes (calibrated with defaults), at Θ = 1 and
2, by both drives, as every picture draws it (``TakeFaces.vertices``), checked by streamer/core/meshcheck.py (lids
in the eyeballs, triangles folded over, edges torn or crushed beyond 4 times). Before the mouth's sphincter had its
core and the pictures held torn skin back, 228 to 1556 frames of the 1590 (Jaw) and 1499 (Cheeks) tore, by case
(docs/preview.md)."""

from __future__ import annotations

from pathlib import Path

import pytest

from streamer import cli, faces
from streamer.core.adaptation import performer_rig
from streamer.core.meshcheck import MeshChecker
from streamer.formats.calibration import load_calibration
from streamer.formats.takes import read_take
from streamer.rigs import load_rig

DATA = Path(__file__).resolve().parent / "data" / "animface"


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    """Each take calibrated as `streamer calibrate TAKE -o CAL` does by default, then exaggerated at Θ = 1 and 2
    and solved, by each drive."""
    out = {}
    for name in ("JawMoCap", "CheeksMoCap"):
        calibration_path = tmp_path_factory.mktemp(name) / "cal.npz"
        assert cli.main(["calibrate", str(DATA / f"{name}.c3d"), "-o", str(calibration_path)]) == 0
        calibration = load_calibration(calibration_path)
        rig, status = performer_rig(load_rig(), calibration.rig_adaptation)
        assert status == "adapted"
        take = read_take(DATA / f"{name}.c3d")
        for drive in faces.DRIVES:
            out[name, drive] = (take, rig, faces.solve_faces(take, calibration, [rig], [1.0, 2.0], drive=drive))
    return out


CASES = [pytest.param(take, drive, rate, id=f"{take}-{drive}-{rate:g}")
         for take in ("JawMoCap", "CheeksMoCap") for drive in faces.DRIVES for rate in (1.0, 2.0)]


@pytest.mark.parametrize("take_name, drive, rate", CASES)
def test_every_frame_of_the_shared_takes_is_intact(solved, take_name, drive, rate):
    take, rig, take_faces = solved[take_name, drive]
    check = MeshChecker(rig.vertices, rig.triangles, rig.deformable)
    torn = {}
    for frame in range(take.n_frames):
        faults = check.check(take_faces.vertices(rate, 0, frame))
        if faults.torn:
            torn[frame] = faults
    assert not torn, f"{len(torn)} of {take.n_frames} frames torn, e.g. {next(iter(torn.items()))}"
