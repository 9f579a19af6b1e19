"""The calibration file (NPZ, allow_pickle=False): every documented key, round trips for every method, and
clear errors for files that are not calibrations, are damaged, are newer, or were made for other markers.

(Named test_calibration_file.py: tests/core/test_calibration.py has the basename test_calibration, and pytest's
default import mode needs unique basenames.)
"""

from __future__ import annotations

import json
import re
import zipfile

import numpy as np
import pytest

import streamer.formats.calibration as calibration_format
from conftest import make_synthetic_take
from streamer.core.calibration import calibrate
from streamer.core.methods import METHODS
from streamer.core.pipeline import exaggerate_take
from streamer.errors import CalibrationFileError, MarkerMismatchError
from streamer.formats.calibration import load_calibration, save_calibration

METHOD_NAMES = sorted(METHODS)


def documented_keys():
    """(key, methods or None) for each key in the module's documented table; ``a``/``b``: restricts a key."""
    keys = []
    for line in calibration_format.__doc__.splitlines():
        match = re.match(r"^``(\w+)``\s+(.*)$", line)
        if not match:
            continue
        key, text = match.groups()
        only = re.match(r"^((?:``[\w-]+``/?)+):", text)
        methods = tuple(re.findall(r"``([\w-]+)``", only.group(1))) if only else None
        if text.startswith("optional"):
            methods = ("optional",)          # present only with what it describes (test_a_rig_adaptation_...)
        keys.append((key, methods))
        keys += [(extra, methods) for extra in re.findall(r"; ``(\w+)`` \(", text)]
    return keys


@pytest.fixture(scope="module")
def take():
    return make_synthetic_take(200, noise=0.02, gaps=True, seed=41)


@pytest.fixture(scope="module")
def calibrations(take):
    regions = {take.take.markers[i]: "mouth" for i in range(8, 12)}
    return {m: calibrate(take.take, method=m, components=5, max_iter=60, regions=regions) for m in METHOD_NAMES}


def test_the_documented_table_parses():
    keys = dict(documented_keys())
    assert {"format", "version", "markers", "method", "units", "basis", "weights", "weight_mean", "weight_std",
            "neutral", "stable", "stable_markers", "neutral_window", "offset"} <= set(keys)
    assert "paper" in keys["offset"] and keys["basis"] is None


@pytest.mark.parametrize("method", METHOD_NAMES)
def test_every_documented_key_is_in_the_file_and_it_loads_without_pickle(method, calibrations, tmp_path):
    path = tmp_path / "cal.npz"
    save_calibration(calibrations[method], path)
    with np.load(path, allow_pickle=False) as npz:
        files = set(npz.files)
        data = {k: npz[k] for k in npz.files}
    for key, methods in documented_keys():
        if methods is None or method in methods:
            assert key in files, f"{key} missing from a {method} calibration"
    assert str(data["format"]) == "streamer-calibration"
    assert int(data["version"]) == calibration_format.VERSION
    assert str(data["method"]) == method
    for key in ("params", "nmf", "info"):
        json.loads(str(data[key]))
    assert all(arr.dtype != object for arr in data.values())


@pytest.mark.parametrize("method", METHOD_NAMES)
def test_round_trip_keeps_everything(method, calibrations, take, tmp_path):
    cal = calibrations[method]
    path = tmp_path / "cal.npz"
    save_calibration(cal, path)
    back = load_calibration(path)
    assert back.markers == cal.markers and back.method == cal.method and back.units == cal.units
    for name in ("basis", "weights", "weight_mean", "weight_std", "divergence"):
        np.testing.assert_array_equal(getattr(back.model, name), getattr(cal.model, name))
    assert set(back.model.extra) == set(cal.model.extra)
    for key, value in cal.model.extra.items():
        np.testing.assert_array_equal(back.model.extra[key], value)
    np.testing.assert_array_equal(back.neutral, cal.neutral)
    np.testing.assert_array_equal(back.stable, cal.stable)
    assert back.stable_names == cal.stable_names
    assert back.neutral_window == cal.neutral_window
    assert back.params == cal.params and back.regions == cal.regions and back.rate == cal.rate
    assert back.nmf == cal.nmf
    # The loaded calibration exaggerates exactly as the one in memory.
    a = exaggerate_take(take.take, cal, 1.5)
    b = exaggerate_take(take.take, back, 1.5)
    np.testing.assert_array_equal(a.frames, b.frames)


def test_paper_file_offset_and_basis_rows_are_as_documented(calibrations, tmp_path):
    path = tmp_path / "cal.npz"
    cal = calibrations["paper"]
    save_calibration(cal, path)
    with np.load(path, allow_pickle=False) as npz:
        k = len(npz["markers"])
        assert npz["basis"].shape == (3 * k, 5) and npz["offset"].shape == (3 * k,)
        assert npz["weights"].shape == (5, 200) and npz["neutral"].shape == (k, 3)
        assert list(npz["stable_markers"]) == [npz["markers"][i] for i in npz["stable"]]


def test_units_other_than_mm_round_trip(tmp_path):
    s = make_synthetic_take(120, seed=42, units="cm")
    cal = calibrate(s.take, method="paper", components=4, max_iter=30)
    save_calibration(cal, tmp_path / "cal.npz")
    assert load_calibration(tmp_path / "cal.npz").units == "cm"


# ------------------------------------------------------------------------------------------------- errors
def saved_arrays(cal, tmp_path):
    path = tmp_path / "good.npz"
    save_calibration(cal, path)
    with np.load(path, allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


def expect_error(path, *fragments):
    with pytest.raises(CalibrationFileError) as info:
        load_calibration(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, message
    assert "\n" not in message
    return info.value


def test_missing_file(tmp_path):
    expect_error(tmp_path / "absent.npz", "no such file")


def test_a_folder(tmp_path):
    expect_error(tmp_path, "folder")


@pytest.mark.parametrize("content", [b"", b"hello, I am a text file\n", b"PK\x03\x04" + b"\0" * 20],
                         ids=["empty", "text", "zip-header-only"])
def test_not_an_npz(content, tmp_path):
    path = tmp_path / "bad.npz"
    path.write_bytes(content)
    expect_error(path, "not a calibration file")


def test_an_npz_that_is_not_a_calibration(tmp_path, take):
    path = tmp_path / "take.npz"
    np.savez(path, frames=take.take.frames, markers=np.array(take.take.markers))
    expect_error(path, "not a calibration file")


def test_a_plain_zip_of_other_files(tmp_path):
    path = tmp_path / "other.npz"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("readme.txt", "not arrays")
    expect_error(path, "not a calibration file")


@pytest.mark.parametrize("fraction", [0.1, 0.5, 0.9, 0.99])
def test_a_truncated_file(fraction, calibrations, tmp_path):
    good = tmp_path / "good.npz"
    save_calibration(calibrations["paper"], good)
    data = good.read_bytes()
    path = tmp_path / "cut.npz"
    path.write_bytes(data[: int(len(data) * fraction)])
    expect_error(path)


def test_corrupt_bytes_anywhere_give_a_calibration_file_error(calibrations, tmp_path):
    # Damage in compressed data, CRCs, local and central headers (which can claim encryption, another
    # compression method or an unknown zip version): always a CalibrationFileError naming the file.
    good = tmp_path / "good.npz"
    save_calibration(calibrations["paper"], good)
    data = good.read_bytes()
    path = tmp_path / "corrupt.npz"
    rng = np.random.default_rng(0)
    refused = 0
    for _ in range(400):
        damaged = bytearray(data)
        start = int(rng.integers(0, len(data) - 1))
        for i in range(start, min(len(data), start + int(rng.choice([1, 4, 16])))):
            damaged[i] = int(rng.integers(0, 256))
        path.write_bytes(bytes(damaged))
        try:
            load_calibration(path)  # damage where nothing is read (a timestamp, say) may still load
        except CalibrationFileError as exc:
            assert str(path) in str(exc) and "\n" not in str(exc)
            refused += 1
    assert refused > 300


def test_a_newer_version(calibrations, tmp_path):
    arrays = saved_arrays(calibrations["paper"], tmp_path)
    arrays["version"] = np.array(calibration_format.VERSION + 1)
    path = tmp_path / "newer.npz"
    np.savez(path, **arrays)
    expect_error(path, f"version {calibration_format.VERSION + 1}", "newer")


@pytest.mark.parametrize("key", ["basis", "neutral", "markers", "version"])
def test_a_missing_key_is_named(key, calibrations, tmp_path):
    arrays = saved_arrays(calibrations["paper"], tmp_path)
    del arrays[key]
    path = tmp_path / "lacking.npz"
    np.savez(path, **arrays)
    expect_error(path, key)


@pytest.mark.parametrize("change, fragment", [
    ("basis_rows", "basis"), ("negative_basis", "basis"), ("weights_rank", "weights"),
    ("neutral_shape", "neutral"), ("offset_shape", "offset"), ("method", "fancy"), ("stable_range", "stable"),
    ("regions", "regions"), ("params_json", "inconsistent"),
])
def test_an_inconsistent_file_is_named_as_such(change, fragment, calibrations, tmp_path):
    arrays = saved_arrays(calibrations["paper"], tmp_path)
    if change == "basis_rows":
        arrays["basis"] = arrays["basis"][:-3]
    elif change == "negative_basis":
        arrays["basis"] = -arrays["basis"]
    elif change == "weights_rank":
        arrays["weights"] = arrays["weights"][:-1]
    elif change == "neutral_shape":
        arrays["neutral"] = arrays["neutral"][:-1]
    elif change == "offset_shape":
        arrays["offset"] = arrays["offset"][:5]
    elif change == "method":
        arrays["method"] = np.array("fancy")
    elif change == "stable_range":
        arrays["stable"] = np.array([0, 1, 500])
    elif change == "regions":
        arrays["regions"] = arrays["regions"][:-1]
    elif change == "params_json":
        arrays["params"] = np.array("{not json")
    path = tmp_path / "inconsistent.npz"
    np.savez(path, **arrays)
    expect_error(path, fragment)


def test_pickled_objects_are_refused(calibrations, tmp_path):
    arrays = saved_arrays(calibrations["paper"], tmp_path)
    arrays["info"] = np.array([{"evil": 1}], dtype=object)
    path = tmp_path / "pickled.npz"
    np.savez(path, **arrays)
    expect_error(path)


def test_calibration_for_other_markers_than_the_take(calibrations, tmp_path):
    save_calibration(calibrations["paper"], tmp_path / "cal.npz")
    cal = load_calibration(tmp_path / "cal.npz")
    other = make_synthetic_take(50, seed=43, names_prefix="Face")
    with pytest.raises(MarkerMismatchError) as info:
        exaggerate_take(other.take, cal, 1.5)
    assert "M00" in str(info.value) and "lacks" in str(info.value)


def test_writing_where_no_folder_exists(calibrations, tmp_path):
    with pytest.raises(CalibrationFileError, match="cannot write"):
        save_calibration(calibrations["paper"], tmp_path / "no" / "such" / "cal.npz")


@pytest.fixture(scope="module")
def adapted(calibrations):
    """The paper calibration holding a hand-made adaptation of the built-in rig (the file does not care that its
    markers are not the rig's: the rig's markers are named in the adaptation itself)."""
    import dataclasses

    from streamer.core.adaptation import RigAdaptation, rig_fingerprint
    from streamer.rigs import load_rig

    rig = load_rig("streamer-face")
    points = rig.marker_set("animface")
    m = len(rig.muscles)
    corrections = np.random.default_rng(4).normal(scale=0.2, size=(m, len(points.names), 3))
    fit = RigAdaptation(rig=rig.name, fingerprint=rig_fingerprint(rig, "animface"), marker_set="animface",
                        markers=points.names, channels=rig.channels[:m], corrections=corrections, strength=0.3,
                        info={"frames": 200, "rounds": 8})
    return dataclasses.replace(calibrations["paper"], rig_adaptation=fit), rig


def test_a_rig_adaptation_round_trips_with_its_documented_keys(adapted, tmp_path):
    from streamer.core.adaptation import performer_rig

    cal, rig = adapted
    path = tmp_path / "adapted.npz"
    save_calibration(cal, path)
    with np.load(path, allow_pickle=False) as npz:
        files = set(npz.files)
    optional = {key for key, methods in documented_keys() if methods == ("optional",)}
    assert optional == {"rig_fit"} and {"rig_fit", "rig_fit_markers", "rig_fit_channels",
                                        "rig_fit_corrections"} <= files
    back = load_calibration(path).rig_adaptation
    fit = cal.rig_adaptation
    assert (back.rig, back.fingerprint, back.marker_set, back.markers, back.channels, back.strength, back.info) == (
        fit.rig, fit.fingerprint, fit.marker_set, fit.markers, fit.channels, fit.strength, fit.info)
    np.testing.assert_array_equal(back.corrections, fit.corrections)
    assert performer_rig(rig, back)[1] == "adapted"


def test_a_calibration_without_a_rig_adaptation_loads_as_none(calibrations, tmp_path):
    path = tmp_path / "plain.npz"
    save_calibration(calibrations["paper"], path)
    assert load_calibration(path).rig_adaptation is None


@pytest.mark.parametrize("change, fragment", [
    ("meta_list", "inconsistent"), ("no_strength", "strength"), ("zero_strength", "strength"),
    ("no_markers", "rig_fit_markers"), ("shape", "corrections"), ("nan", "finite"), ("duplicate", "duplicate"),
])
def test_a_damaged_rig_adaptation_is_a_calibration_file_error(change, fragment, adapted, tmp_path):
    arrays = saved_arrays(adapted[0], tmp_path)
    meta = json.loads(str(arrays["rig_fit"]))
    if change == "meta_list":
        arrays["rig_fit"] = np.array("[1, 2]")
    elif change == "no_strength":
        del meta["strength"]
        arrays["rig_fit"] = np.array(json.dumps(meta))
    elif change == "zero_strength":
        arrays["rig_fit"] = np.array(json.dumps({**meta, "strength": 0.0}))
    elif change == "no_markers":
        del arrays["rig_fit_markers"]
    elif change == "shape":
        arrays["rig_fit_corrections"] = arrays["rig_fit_corrections"][:, :-1]
    elif change == "nan":
        arrays["rig_fit_corrections"][0, 0, 0] = np.nan
    elif change == "duplicate":
        arrays["rig_fit_markers"][1] = arrays["rig_fit_markers"][0]
    path = tmp_path / "damaged.npz"
    np.savez(path, **arrays)
    expect_error(path, fragment)


def test_an_adaptation_naming_markers_the_rig_lacks_falls_back_to_the_rig_as_built(adapted, tmp_path):
    """A readable file whose adaptation names a marker the rig has not (edited, or from another rig's version):
    solve, render and serve get the rig as built and a sentence saying why, not a crash."""
    from streamer.core.adaptation import performer_rig

    arrays = saved_arrays(adapted[0], tmp_path)
    arrays["rig_fit_markers"][0] = "Bogus"
    path = tmp_path / "bogus.npz"
    np.savez(path, **arrays)
    rig = adapted[1]
    same, status = performer_rig(rig, load_calibration(path).rig_adaptation)
    assert same is rig and "Bogus" in status



# ------------------------------------------------------------------------------------------------- crafted keys
# Issue 11 item 7: each file below is built key by key; each must give a one-line error naming the key, before
# anything uses the value.


def crafted(cal, tmp_path, **changes):
    arrays = saved_arrays(cal, tmp_path)
    for key, value in changes.items():
        if value is None:
            del arrays[key]
        else:
            arrays[key] = value
    path = tmp_path / "crafted.npz"
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("method, key, value, fragment", [
    ("paper", "neutral", "nan", "must be finite"),
    ("paper", "neutral", "inf", "must be finite"),
    ("paper", "neutral_window", np.array([3]), "expected 2"),
    ("paper", "neutral_window", np.array([9, 3]), "START < END"),
    ("paper", "neutral_window", np.array([0.0, 30.0]), "whole-number"),
    ("selective", "params", np.array("[1, 2]"), "JSON object"),
    ("selective", "params", np.array('{"full_at": NaN}'), "params.full_at"),
    ("selective", "params", np.array('{"full_at": "0.4"}'), "params.full_at"),
    ("selective", "params", np.array('{"full_at": -1}'), "params.full_at"),
    ("selective", "params", np.array('{"gain": 2}'), "unknown parameter 'gain'"),
    ("paper", "info", np.array("[" * 5000 + "]" * 5000), "nests deeper"),
    ("paper", "info", np.array('{"a": ' * 100 + "1" + "}" * 100), "nests deeper"),
    ("selective", "noise", "nan", "must be finite"),
    ("selective", "marker_scale", "negative", "must not be negative"),
    ("paper", "stable", np.array([0.0, 1.0, 2.9]), "whole-number"),
    ("paper", "stable", np.array([0, 1]), "at least 3"),
    ("paper", "stable", np.array([0, 0, 1]), "twice"),
    ("paper", "weight_mean", "nan", "must be finite"),
    ("paper", "weight_std", "negative", "must not be negative"),
    ("paper", "weights", "inf", "must be finite"),
    ("paper", "offset", "nan", "must be finite"),
    ("paper", "markers", np.array([1, 2, 3]), "text array"),
    ("paper", "markers", "duplicate", "duplicate"),
    ("paper", "units", np.array("furlong"), "furlong"),
    ("paper", "method", np.array(["paper"]), "text scalar"),
    ("paper", "rate", np.array(np.nan), "finite"),
    ("paper", "rate", np.array(0.0), "positive"),
    ("paper", "nmf", np.array('{"rank": 1.5}'), "nmf.rank"),
    ("paper", "nmf", np.array('{"rank": 2, "evil": 1}'), "evil"),
    ("paper", "version", np.array(1.0), "version"),
    ("cartoon", "sigma", np.array([0.0]), "sigma"),
])
def test_every_key_is_checked_before_use(method, key, value, fragment, calibrations, tmp_path):
    cal = calibrations[method]
    if isinstance(value, str) and value in ("nan", "inf", "negative", "duplicate"):
        array = saved_arrays(cal, tmp_path)[key].copy()
        if value == "duplicate":
            array[1] = array[0]
        else:
            array.flat[0] = {"nan": np.nan, "inf": np.inf, "negative": -1.0}[value]
        value = array
    path = crafted(cal, tmp_path, **{key: value})
    error = expect_error(path, key, fragment)
    assert error.__traceback__ is not None


def test_a_float_stable_is_refused_not_truncated(calibrations, tmp_path):
    stable = saved_arrays(calibrations["paper"], tmp_path)["stable"]
    path = crafted(calibrations["paper"], tmp_path, stable=stable.astype(np.float64) + 0.5)
    expect_error(path, "'stable'", "whole-number")


def deflate_bomb(path, arrays: dict, key: str, shape: tuple[int, int]):
    """``arrays`` as an NPZ plus member ``key``: a float64 array of ``shape`` of zeros, deflated. The deflate
    stream repeats one fully flushed block of 16 MiB of zeros (a full flush makes each copy stand alone), so the
    file is small and quick to build while its member truly inflates to the whole array. The CRC is not that of
    the data (computing it would read gigabytes): the file must be refused before any of it is read."""
    import io
    import struct
    import zlib

    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": shape})
    chunk = 1 << 24
    body = shape[0] * shape[1] * 8
    compressor = zlib.compressobj(9, zlib.DEFLATED, -15)
    block = compressor.compress(bytes(chunk)) + compressor.flush(zlib.Z_FULL_FLUSH)
    stream = zlib.compressobj(9, zlib.DEFLATED, -15)
    head = stream.compress(header.getvalue()) + stream.flush(zlib.Z_FULL_FLUSH)
    deflated = head + block * (body // chunk) + zlib.compressobj(9, zlib.DEFLATED, -15).flush()
    size = len(header.getvalue()) + chunk * (body // chunk)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    with zipfile.ZipFile(buffer) as good:
        members = [(info.filename, good.read(info.filename)) for info in good.infolist()]
    out = io.BytesIO()
    central = []
    entries = [(name, data, zlib.crc32(data), 0, data, len(data)) for name, data in members]
    entries.append((f"{key}.npy", None, 0, 8, deflated, size))
    for name, _data, crc, method, stored, full in entries:
        offset = out.tell()
        encoded = name.encode()
        out.write(struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, method, 0, 0, crc, len(stored), full,
                              len(encoded), 0) + encoded + stored)
        central.append(struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, method, 0, 0, crc, len(stored),
                                   full, len(encoded), 0, 0, 0, 0, 0, offset) + encoded)
    start = out.tell()
    out.write(b"".join(central))
    out.write(struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(central), len(central), out.tell() - start, start, 0))
    path.write_bytes(out.getvalue())


def test_weights_that_would_inflate_to_2_gb_are_refused_before_inflating(calibrations, tmp_path):
    import resource

    arrays = saved_arrays(calibrations["paper"], tmp_path)
    del arrays["weights"]
    path = tmp_path / "bomb.npz"
    deflate_bomb(path, arrays, "weights", (8, 2**28 // 8))      # 2 GiB of float64
    assert path.stat().st_size < 3 * 2**20
    with zipfile.ZipFile(path) as archive:
        assert archive.getinfo("weights.npy").file_size > 2 * 10**9
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    expect_error(path, "'weights'", "declares", "uncompressed")
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200_000   # kB: nothing was inflated


def test_a_failed_write_leaves_the_old_calibration_readable(calibrations, tmp_path, monkeypatch):
    """Issue 11 item 8: the new bytes go to a temporary file beside the old one; a failure (here the file-size
    limit, as a full disk would) leaves the old file intact and no temporary behind."""
    import resource

    path = tmp_path / "cal.npz"
    save_calibration(calibrations["paper"], path)
    old = path.read_bytes()
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    import signal

    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # a write past the limit then fails with EFBIG
    resource.setrlimit(resource.RLIMIT_FSIZE, (1024, hard))
    try:
        with pytest.raises(CalibrationFileError, match="cannot write"):
            save_calibration(calibrations["selective"], path)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, previous)
    assert path.read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.npz"]
    assert load_calibration(path).method == "paper"


def test_an_absurd_but_finite_neutral_is_refused(calibrations, tmp_path):
    neutral = saved_arrays(calibrations["paper"], tmp_path)["neutral"].copy()
    neutral[3, 1] = 1e308        # finite, and the pipeline's squares overflow to Inf on it
    expect_error(crafted(calibrations["paper"], tmp_path, neutral=neutral), "'neutral'", "plausible")
