"""`streamer report` end to end: real take and calibration files in, report.md and PNGs out; bad inputs.

(Named ``test_report_command`` because ``tests/test_report.py`` already uses the basename.)"""

import math
from pathlib import Path

import numpy as np
import pytest

from conftest import markdown_table

from streamer import cli
from streamer.core.take import Take
from streamer.formats.takes import read_take, write_take

REPO = Path(__file__).resolve().parents[2]
ANIMFACE = REPO / "tests" / "data" / "animface"
SKULL = "Skull_A,Skull_B,Skull_C"
MARKERS = ("Skull_A", "Skull_B", "Skull_C", "Cheek", "Mouth_Up", "Mouth_Down", "Chin")


def face_take(n=120, turn=0.1):
    """A small face: a rigid skull, a jaw opening over frames 30-110 and a cheek raise, the head turning."""
    rest = np.array([[0, 80, -10], [40, 75, -25], [-40, 75, -25], [40, 10, 0], [0, 2, 20], [0, -10, 20],
                     [0, -40, 15]], dtype=float)
    t = np.arange(n)
    bump = np.where((t >= 30) & (t < 110), 0.5 - 0.5 * np.cos(2 * np.pi * (t - 30) / 80), 0.0)
    head = np.repeat(rest[None], n, axis=0).copy()
    head[:, 3] += np.outer(bump, [1.0, 5.0, 0.5])
    head[:, 5] += np.outer(bump, [0.0, -15.0, -2.0])
    head[:, 6] += np.outer(bump, [0.0, -22.0, -5.0])
    frames = np.empty_like(head)
    for i in range(n):
        a = turn * math.sin(2 * math.pi * i / n)
        r = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        frames[i] = head[i] @ r.T + [10.0 + 0.05 * i, 800.0, 30.0]
    return Take(MARKERS, frames, 60.0, "mm")


@pytest.fixture()
def files(tmp_path):
    take_path = tmp_path / "face.trc"
    write_take(face_take(), take_path)
    cal_path = tmp_path / "uniform.npz"
    assert cli.main(["-q", "calibrate", str(take_path), "-o", str(cal_path), "--method", "uniform",
                     "--stable", SKULL, "--neutral", "0:30"]) == 0
    return take_path, cal_path


def test_report_writes_the_page_and_plots(files, tmp_path, capsys):
    take_path, cal_path = files
    out = tmp_path / "report"
    assert cli.main(["-q", "report", str(take_path), "-c", str(cal_path), "-o", str(out),
                     "--markers", "Chin,Cheek"]) == 0
    assert capsys.readouterr().out.strip() == str(out / "report.md")
    text = (out / "report.md").read_text()
    assert (out / "fig1-marker-curves.png").stat().st_size > 10_000
    assert (out / "fig2-change-rate.png").stat().st_size > 10_000
    assert "calibrated on face.trc" in text
    # Uniform scaling: every mover's peak gain is Θ (float32 TRC coordinates: 3 decimals hold).
    assert [r["peak gain (min–max)"] for r in markdown_table(text, "At Θ = 1.2:")] == ["1.200–1.200"]
    assert [r["peak gain (min–max)"] for r in markdown_table(text, "At Θ = 1.5:")] == ["1.500–1.500"]
    assert "Lip pairs (recognised from their names" in text and "Mouth_Up / Mouth_Down" in text


def test_report_with_other_rates_and_a_recaptured_neutral(files, tmp_path):
    take_path, cal_path = files
    out = tmp_path / "r"
    assert cli.main(["-q", "report", str(take_path), "-c", str(cal_path), "-o", str(out), "--rates", "2",
                     "--neutral", "0:20", "--lips", "none"]) == 0
    text = (out / "report.md").read_text()
    assert "re-captured from frames 0:20" in text and "At Θ = 2:" in text
    assert [r["peak gain (min–max)"] for r in markdown_table(text, "At Θ = 2:")] == ["2.000–2.000"]
    assert "no upper/lower lip markers" in text


def test_report_errors_name_the_problem(files, tmp_path, capsys):
    take_path, cal_path = files
    out = str(tmp_path / "x")
    assert cli.main(["-q", "report", str(take_path), "-c", str(tmp_path / "nope.npz"), "-o", out]) == 1
    assert "nope.npz" in capsys.readouterr().err
    assert cli.main(["-q", "report", str(take_path), "-c", str(cal_path), "-o", out, "--markers", "Nose"]) == 1
    assert "Nose" in capsys.readouterr().err
    assert cli.main(["-q", "report", str(take_path), "-c", str(cal_path), "-o", out, "--neutral", "100:500"]) == 2
    assert "100:500" in capsys.readouterr().err
    assert cli.main(["-q", "report", str(take_path), "-c", str(cal_path), "-o", out, "--lips", "Mouth_Up"]) == 2
    other = face_take()
    other = other.replace(markers=tuple(m.replace("Chin", "Jaw") for m in other.markers))
    other_path = tmp_path / "other.npz"
    write_take(other, other_path)
    assert cli.main(["-q", "report", str(other_path), "-c", str(cal_path), "-o", out]) == 1
    assert "Chin" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["-q", "report", str(take_path), "-c", str(cal_path), "-o", out, "--rates", "a,b"])
    assert exit_info.value.code == 2


def test_report_on_a_real_take_with_the_paper_method(tmp_path):
    # The first 8 s of the jaw take (its big opening is at 5.5-8 s), calibrated with the seed's Eq. 6.
    short = read_take(ANIMFACE / "JawMoCap.c3d").slice(0, 480)
    take_path = tmp_path / "jaw-8s.c3d"
    write_take(short, take_path)
    cal_path = tmp_path / "paper.npz"
    assert cli.main(["-q", "calibrate", str(take_path), "-o", str(cal_path), "--method", "paper",
                     "--components", "6", "--neutral", "0:30"]) == 0
    out = tmp_path / "jaw"
    assert cli.main(["-q", "report", str(take_path), "-c", str(cal_path), "-o", str(out)]) == 0
    text = (out / "report.md").read_text()
    assert "reproduces Eq. 6 as printed" in text
    (row,) = markdown_table(text, "At Θ = 1.5:")
    identity = float(row["Θ = 1 identity error mm"].split()[0])
    assert identity <= 0.01                              # Θ = 1 gives the input back, float32 C3D precision
    assert "| 30 Mouth_Down (mover) |" in text
