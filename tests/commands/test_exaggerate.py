"""streamer exaggerate on the real AnimFace takes: the Θ = 1 identity of the C3D output (same-take and cross-take,
with gaps), the paper method's output against Eq. 6 computed here from the calibration file alone (independent
rigid fit and projection), the other options, and the bad-input paths."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import kabsch_reference, lbfgsb_projection, read_c3d_points


@pytest.fixture(scope="module")
def calibrations(animface, animface_excerpts, tmp_path_factory):
    """Calibration files: Jaw (full take) paper and selective, Cheeks (full take) paper and selective."""
    from streamer.cli import main

    folder = tmp_path_factory.mktemp("exaggerate")
    paths = {}
    for take in ("Jaw", "Cheeks"):
        for method in ("paper", "selective"):
            path = folder / f"{take.lower()}-{method}.npz"
            assert main(["-q", "calibrate", str(animface / f"{take}MoCap.c3d"), "-o", str(path), "--method", method,
                         "--neutral", "0:30"]) == 0
            paths[take, method] = path
    return paths


def last_line(err):
    lines = [line for line in err.strip().splitlines() if line.strip()]
    return lines[-1] if lines else ""


def assert_identity(source, output, tolerance=0.01):
    x, labels_in, _ = read_c3d_points(source)
    y, labels_out, _ = read_c3d_points(output)
    assert labels_in == labels_out and x.shape == y.shape
    present = np.isfinite(x[..., 0])
    np.testing.assert_array_equal(np.isfinite(y[..., 0]), present)  # missing stays missing, nothing invented
    error = np.abs(y[present] - x[present]).max()
    assert error <= tolerance, f"Θ = 1 changed a coordinate by {error:.4f} mm"


# -------------------------------------------------------------------------------------------- Θ = 1
@pytest.mark.parametrize("method", ["paper", "selective"])
def test_theta_one_gives_back_the_take_same_take(method, cli, calibrations, animface_excerpts, tmp_path):
    out = tmp_path / "out.c3d"
    code, _, err = cli("exaggerate", animface_excerpts["Jaw"], "-c", calibrations["Jaw", method], "--rate", "1",
                       "-o", out)
    assert code == 0, err
    assert_identity(animface_excerpts["Jaw"], out)


@pytest.mark.parametrize("method", ["paper", "selective"])
def test_theta_one_gives_back_the_take_cross_take(method, cli, calibrations, animface_excerpts, tmp_path):
    # Calibrated on Cheeks, Jaw exaggerated with its own neutral: frames outside the calibration's range.
    out = tmp_path / "out.c3d"
    code, _, err = cli("exaggerate", animface_excerpts["Jaw"], "-c", calibrations["Cheeks", method], "--rate", "1",
                       "--neutral", "0:30", "-o", out)
    assert code == 0, err
    assert_identity(animface_excerpts["Jaw"], out)


@pytest.mark.parametrize("method", ["paper", "selective"])
def test_theta_one_with_gaps_keeps_them(method, cli, calibrations, animface_excerpts, tmp_path):
    out = tmp_path / "out.c3d"
    code, _, err = cli("exaggerate", animface_excerpts["JawGaps"], "-c", calibrations["Cheeks", method],
                       "--rate", "1", "--neutral", "0:30", "-o", out)
    assert code == 0, err
    assert_identity(animface_excerpts["JawGaps"], out)


def test_the_cross_take_frames_really_are_outside_the_calibration(calibrations, animface_excerpts):
    # What the cross-take identity test relies on: Jaw, stabilised and offset as Cheeks' paper calibration says,
    # goes negative in places (a clipped frame would break the identity there).
    with np.load(calibrations["Cheeks", "paper"], allow_pickle=False) as cal:
        offset, stable, neutral = cal["offset"], cal["stable"], cal["neutral"]
    x, _, _ = read_c3d_points(animface_excerpts["Jaw"])
    negative = 0
    for frame in x:
        r, t = kabsch_reference(neutral[stable], frame[stable])
        negative += int(((((frame - t) @ r).reshape(-1) + offset) < 0).any())
    assert negative > 0


# ----------------------------------------------------------------------------------- paper = Eq. 6
def eq6_from_the_file(calibration_path, source, theta):
    """Eq. 6 computed here from the calibration file alone: Horn's rigid fit of the file's stable markers to its
    neutral, the frame plus the file's offset projected by L-BFGS-B, f' = sum (m_i + t_i d_i) b_i + Θ r, the head
    motion put back. Returns the (T, K, 3) frames and each frame's closest weight-to-switch distance (in σ)."""
    with np.load(calibration_path, allow_pickle=False) as cal:
        basis, offset = cal["basis"], cal["offset"]
        mean, std = cal["weight_mean"], cal["weight_std"]
        stable, neutral = cal["stable"], cal["neutral"]
    x, _, _ = read_c3d_points(source)
    expected = np.empty_like(x)
    closeness = np.empty(x.shape[0])
    previous = None
    for i, frame in enumerate(x):
        r, t = kabsch_reference(neutral[stable], frame[stable])
        f = ((frame - t) @ r).reshape(-1) + offset
        e = lbfgsb_projection(basis, f, previous)
        previous = e
        d = e - mean
        closeness[i] = np.min(np.abs(np.abs(d) - 2 * std) / std)
        switch = np.where(np.abs(d) >= 2 * std, theta, 1.0)
        exaggerated = basis @ (mean + switch * d) + theta * (f - basis @ e)
        expected[i] = (exaggerated - offset).reshape(-1, 3) @ r.T + t
    return expected, closeness


@pytest.mark.parametrize("theta", [1.2, 1.5])
def test_paper_output_is_eq6_from_the_calibration_file(theta, cli, calibrations, animface_excerpts, tmp_path):
    out = tmp_path / "paper.c3d"
    code, _, err = cli("exaggerate", animface_excerpts["Jaw"], "-c", calibrations["Jaw", "paper"], "--rate", theta,
                       "-o", out)
    assert code == 0, err
    y, _, _ = read_c3d_points(out)
    expected, closeness = eq6_from_the_file(calibrations["Jaw", "paper"], animface_excerpts["Jaw"], theta)
    error = np.abs(y - expected).max(axis=(1, 2))
    away_from_switch = closeness > 1e-5  # a weight this close to 2σ may fall either side
    assert away_from_switch.sum() >= 290
    within = error[away_from_switch] <= 0.05
    assert within.mean() >= 0.99, f"{(~within).sum()} frames off by up to {error[away_from_switch].max():.3f} mm"
    # The test can tell: the exaggeration moves markers by far more than the tolerance (20 times it).
    x, _, _ = read_c3d_points(animface_excerpts["Jaw"])
    assert np.abs(y - x).max() > 20 * 0.05


# ------------------------------------------------------------------------------------------ options
def test_summary_line_and_output_formats(cli, calibrations, animface_excerpts, tmp_path):
    from streamer.formats.takes import read_take

    source = read_take(animface_excerpts["Jaw"])
    outputs = {}
    for ext in ("c3d", "trc", "csv", "npz"):
        out = tmp_path / f"out.{ext}"
        code, stdout, err = cli("exaggerate", animface_excerpts["Jaw"], "-c", calibrations["Jaw", "selective"],
                                "-o", out)
        assert code == 0, err
        summary = json.loads(stdout.strip().splitlines()[-1])
        assert summary["frames"] == 300 and summary["method"] == "selective" and summary["rate"] == 1.5
        outputs[ext] = read_take(out)
        assert outputs[ext].markers == source.markers and outputs[ext].n_frames == 300
        assert outputs[ext].rate == source.rate and outputs[ext].units == source.units
    for ext in ("trc", "csv", "npz"):
        np.testing.assert_allclose(outputs[ext].frames, outputs["c3d"].frames, atol=0.01)


def test_region_rate_keeps_a_region_unchanged(cli, calibrations, animface_excerpts, tmp_path):
    from streamer.formats.calibration import load_calibration

    cal = load_calibration(calibrations["Jaw", "selective"])
    assert "jaw" in cal.region_names()   # the built-in rig's AnimFace marker set has a jaw region
    out = tmp_path / "out.c3d"
    code, _, err = cli("exaggerate", animface_excerpts["Jaw"], "-c", calibrations["Jaw", "selective"],
                       "--rate", "1.5", "--region-rate", "jaw=1.0", "-o", out)
    assert code == 0, err
    x, labels, _ = read_c3d_points(animface_excerpts["Jaw"])
    y, _, _ = read_c3d_points(out)
    jaw = np.array([r == "jaw" for r in cal.regions])
    assert jaw.any() and (~jaw).any()
    np.testing.assert_allclose(y[:, jaw], x[:, jaw], atol=0.01)
    assert np.abs(y[:, ~jaw] - x[:, ~jaw]).max() > 1.0


def test_neutral_recapture_stats_and_fill_gaps_change_the_output(cli, calibrations, animface_excerpts, tmp_path):
    base, recaptured, running, filled = (tmp_path / f"{n}.c3d" for n in ("base", "neutral", "running", "filled"))
    cal = calibrations["Cheeks", "selective"]
    source = animface_excerpts["JawGaps"]
    assert cli("exaggerate", source, "-c", cal, "-o", base)[0] == 0
    assert cli("exaggerate", source, "-c", cal, "--neutral", "0:30", "-o", recaptured)[0] == 0
    assert cli("exaggerate", source, "-c", cal, "--stats", "running", "-o", running)[0] == 0
    assert cli("exaggerate", source, "-c", cal, "--fill-gaps", "-o", filled)[0] == 0
    b, n, r, f = (read_c3d_points(p)[0] for p in (base, recaptured, running, filled))
    assert np.nanmax(np.abs(b - n)) > 0.1
    x, _, _ = read_c3d_points(source)
    assert np.isnan(b[100:120, 30]).all() and np.isfinite(f[100:120, 30]).all()
    assert np.isfinite(r[np.isfinite(x)]).all()


# ---------------------------------------------------------------------------------------- bad input
def write_bytes(path, data):
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("case", ["missing_take", "missing_calibration", "corrupt_take", "corrupt_calibration",
                                  "not_a_calibration", "other_markers", "rate_negative", "rate_huge",
                                  "rate_text", "neutral_bad", "neutral_outside", "unknown_region",
                                  "bad_region_spec", "unknown_extension"])
def test_bad_input_gives_one_line_error_and_exit_code(case, cli, calibrations, animface_excerpts, tmp_path):
    jaw = animface_excerpts["Jaw"]
    cal = calibrations["Jaw", "paper"]
    out = tmp_path / "out.c3d"
    base = [jaw, "-c", cal, "-o", out]
    if case == "missing_take":
        args, code_expected, fragment = [tmp_path / "absent.c3d", "-c", cal, "-o", out], 2, "absent.c3d"
    elif case == "missing_calibration":
        args, code_expected, fragment = [jaw, "-c", tmp_path / "absent.npz", "-o", out], 2, "absent.npz"
    elif case == "corrupt_take":
        bad = write_bytes(tmp_path / "bad.c3d", jaw.read_bytes()[:3000] + b"\xff" * 3000)
        args, code_expected, fragment = [bad, "-c", cal, "-o", out], 1, "bad.c3d"
    elif case == "corrupt_calibration":
        bad = write_bytes(tmp_path / "bad.npz", cal.read_bytes()[:2000])
        args, code_expected, fragment = [jaw, "-c", bad, "-o", out], 1, "bad.npz"
    elif case == "not_a_calibration":
        bad = tmp_path / "take.npz"
        from streamer.formats.takes import read_take, write_take

        write_take(read_take(jaw), bad)
        args, code_expected, fragment = [jaw, "-c", bad, "-o", out], 1, "not a calibration"
    elif case == "other_markers":
        from streamer.core.take import Take
        from streamer.formats.takes import write_take

        other = tmp_path / "other.npz"
        rng = np.random.default_rng(0)
        write_take(Take(markers=tuple(f"P{i}" for i in range(41)), frames=rng.normal(0, 30, (60, 41, 3)), rate=60.0),
                   other)
        args, code_expected, fragment = [other, "-c", cal, "-o", out], 1, "ForeHead_M"
    elif case == "rate_negative":
        args, code_expected, fragment = base + ["--rate", "-1"], 2, "rate"
    elif case == "rate_huge":
        args, code_expected, fragment = base + ["--rate", "50"], 2, "rate"
    elif case == "rate_text":
        args, code_expected, fragment = base + ["--rate", "lots"], 2, "lots"
    elif case == "neutral_bad":
        args, code_expected, fragment = base + ["--neutral", "10-20"], 2, "10-20"
    elif case == "neutral_outside":
        args, code_expected, fragment = base + ["--neutral", "290:400"], 2, "290:400"
    elif case == "unknown_region":
        args, code_expected, fragment = base + ["--region-rate", "antennae=2"], 2, "antennae"
    elif case == "bad_region_spec":
        args, code_expected, fragment = base + ["--region-rate", "jaw"], 2, "REGION=THETA"
    elif case == "unknown_extension":
        args, code_expected, fragment = [jaw, "-c", cal, "-o", tmp_path / "out.xyz"], 2, ".xyz"
    code, _, err = cli("exaggerate", *args)
    assert code == code_expected, err
    assert "Traceback" not in err
    line = last_line(err)
    assert line.startswith("streamer exaggerate: error:"), err
    assert fragment in line, line
    assert not out.exists()


def test_unknown_parameter_is_an_error(cli, calibrations, animface_excerpts, tmp_path):
    code, _, err = cli("exaggerate", animface_excerpts["Jaw"], "-c", calibrations["Jaw", "selective"],
                       "--param", "full-at=0.5", "-o", tmp_path / "out.c3d")
    assert code == 2 and "full-at" in last_line(err)


def test_bad_input_through_the_installed_command(streamer_process, calibrations, animface_excerpts, tmp_path):
    bad = write_bytes(tmp_path / "bad.npz", b"PK\x03\x04 not really")
    result = streamer_process("exaggerate", animface_excerpts["Jaw"], "-c", bad, "-o", tmp_path / "out.c3d")
    assert result.returncode == 1
    assert "Traceback" not in result.stderr and "bad.npz" in last_line(result.stderr)
    result = streamer_process("exaggerate", animface_excerpts["Jaw"], "-c", calibrations["Jaw", "paper"],
                              "--rate", "1", "-o", tmp_path / "out.c3d")
    assert result.returncode == 0, result.stderr
    assert_identity(animface_excerpts["Jaw"], tmp_path / "out.c3d")


# ---------------------------------------------------------------------------------------- several takes, --jobs
def test_several_takes_in_parallel_equal_one_at_a_time(cli, calibrations, animface_excerpts, tmp_path):
    from streamer.formats.takes import read_take

    cal = calibrations["Jaw", "selective"]
    takes = [animface_excerpts["Jaw"], animface_excerpts["Cheeks"]]
    code, stdout, err = cli("exaggerate", *takes, "-c", cal, "-o", tmp_path / "out", "--jobs", "2")
    assert code == 0, err
    summaries = [json.loads(line) for line in stdout.strip().splitlines()]
    assert [s["frames"] for s in summaries] == [300, 300]
    for take in takes:
        single = tmp_path / f"single-{take.name}"
        assert cli("exaggerate", take, "-c", cal, "-o", single)[0] == 0
        np.testing.assert_array_equal(read_take(tmp_path / "out" / take.name).frames, read_take(single).frames)


def test_several_takes_one_bad_the_others_written(cli, calibrations, animface_excerpts, tmp_path):
    bad = write_bytes(tmp_path / "bad.c3d", b"not a c3d file at all")
    code, _, err = cli("exaggerate", animface_excerpts["Jaw"], bad, "-c", calibrations["Jaw", "selective"],
                       "-o", tmp_path / "out", "--jobs", "2")
    assert code == 1
    assert "bad.c3d" in last_line(err)
    assert (tmp_path / "out" / animface_excerpts["Jaw"].name).exists()
