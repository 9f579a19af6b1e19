"""`streamer compare` end to end on real files: same-take and cross-take, one row per method and take."""

import math

import numpy as np
import pytest

from conftest import markdown_table

from streamer import cli
from streamer.core.take import Take
from streamer.formats.takes import write_take

SKULL = "Skull_A,Skull_B,Skull_C"
MARKERS = ("Skull_A", "Skull_B", "Skull_C", "Cheek", "Mouth_Up", "Mouth_Down", "Chin")


def face_take(n=120, jaw=22.0, cheek=5.0, turn=0.1):
    """A small face: rigid skull, a jaw opening over frames 30-110 (``jaw`` mm at the chin), a cheek raise."""
    rest = np.array([[0, 80, -10], [40, 75, -25], [-40, 75, -25], [40, 10, 0], [0, 2, 20], [0, -10, 20],
                     [0, -40, 15]], dtype=float)
    t = np.arange(n)
    bump = np.where((t >= 30) & (t < 110), 0.5 - 0.5 * np.cos(2 * np.pi * (t - 30) / 80), 0.0)
    head = np.repeat(rest[None], n, axis=0).copy()
    head[:, 3] += np.outer(bump ** 2, [0.2 * cheek, cheek, 0.1 * cheek])
    head[:, 5] += np.outer(bump, [0.0, -0.7 * jaw, -2.0])
    head[:, 6] += np.outer(bump, [0.0, -jaw, -5.0])
    frames = np.empty_like(head)
    for i in range(n):
        a = turn * math.sin(2 * math.pi * i / n)
        r = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        frames[i] = head[i] @ r.T + [10.0 + 0.05 * i, 800.0, 30.0]
    return Take(MARKERS, frames, 60.0, "mm")


@pytest.fixture()
def takes(tmp_path):
    paths = []
    for name, take in (("jaw.npz", face_take()), ("smile.trc", face_take(jaw=8.0, cheek=9.0, turn=-0.05)),
                       ("rom.npz", face_take(jaw=25.0, cheek=10.0))):
        write_take(take, tmp_path / name)
        paths.append(str(tmp_path / name))
    return paths


def test_compare_same_take(takes, tmp_path, capsys):
    out = tmp_path / "same"
    code = cli.main(["-q", "compare", takes[0], takes[1], "--methods", "uniform,paper", "--rates", "1.0,1.5",
                     "-o", str(out), "--components", "3", "--max-iter", "30", "--stable", SKULL,
                     "--neutral", "0:30"])
    assert code == 0
    assert capsys.readouterr().out.strip() == str(out / "report.md")
    text = (out / "report.md").read_text()
    rows = markdown_table(text, "### Θ = 1.5")
    assert [(r["take"], r["method"]) for r in rows] == [("jaw.npz", "uniform"), ("jaw.npz", "paper"),
                                                        ("smile.trc", "uniform"), ("smile.trc", "paper")]
    assert rows[0]["peak gain (min–max)"] == "1.500–1.500" and rows[0]["pop ratio"] == "1.000"
    assert rows[2]["peak gain (min–max)"] == "1.500–1.500"
    assert rows[1]["peak gain (min–max)"] != "1.500–1.500"         # paper's switch is not uniform scaling
    assert "### Θ = 1.2" not in text
    for slug in ("take1", "take2"):
        assert (out / f"{slug}-marker-curves.png").stat().st_size > 10_000
        assert (out / f"{slug}-change-rate.png").stat().st_size > 10_000
    assert "Same-take" in text and text.count("**paper**") == 2


def test_compare_cross_take_recaptures_the_neutral(takes, tmp_path):
    out = tmp_path / "cross"
    assert cli.main(["-q", "compare", takes[0], takes[1], "--calibrate-on", takes[2], "--methods", "uniform",
                     "-o", str(out), "--stable", SKULL, "--calibration-neutral", "0:30"]) == 0
    text = (out / "report.md").read_text()
    assert "Cross-take: every method calibrated on rom.npz" in text
    rows = markdown_table(text, "### Θ = 1.5")
    assert [(r["take"], r["method"]) for r in rows] == [("jaw.npz", "uniform"), ("smile.trc", "uniform")]
    assert all(r["peak gain (min–max)"] == "1.500–1.500" for r in rows)
    assert text.count("re-captured from frames") == 2


def test_compare_refuses_unknown_methods(takes, tmp_path, capsys):
    assert cli.main(["-q", "compare", takes[0], "--methods", "uniform,magic", "-o", str(tmp_path / "x")]) == 2
    assert "magic" in capsys.readouterr().err


def test_compare_refuses_unknown_markers_before_calibrating(takes, tmp_path, capsys, monkeypatch):
    # --markers naming no marker of a take failed only when the figures were drawn, after every calibration
    import streamer.commands.compare as compare_command

    def no_calibration(*args, **kwargs):
        raise AssertionError("calibrated before the markers were checked")

    monkeypatch.setattr(compare_command, "_timed_calibration", no_calibration)
    code = cli.main(["compare", str(takes[0]), "--markers", "Nope", "-o", str(tmp_path / "cmp")])
    assert code == 1 and "markers not in the take: Nope" in capsys.readouterr().err


def test_compare_marks_offline_methods_and_keeps_their_identity(takes, tmp_path):
    out = tmp_path / "cartoon"
    assert cli.main(["-q", "compare", takes[0], "--methods", "cartoon,cartoon-causal", "--rates", "1,1.5",
                     "-o", str(out), "--stable", SKULL, "--neutral", "0:30"]) == 0
    rows = markdown_table((out / "report.md").read_text(), "### Θ = 1.5")
    assert [(r["method"], r["live"]) for r in rows] == [("cartoon", "offline only"), ("cartoon-causal", "yes")]
    for row in rows:
        assert float(row["Θ = 1 identity error mm"]) <= 1e-4
        low, high = (float(v) for v in row["peak gain (min–max)"].split("–"))
        assert 1.0 < low <= high < 1.5            # a band-pass gain: Θ only at the dominant frequency
