"""A short run of tools/corrupt_files.py (the long run's figures are in docs/reliability.md): damaged copies of a
real file of each format give a clean one-line error naming the file, or load; never a traceback."""

from __future__ import annotations

import importlib.util
import io
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[2] / "tools" / "corrupt_files.py"


def load_tool():
    spec = importlib.util.spec_from_file_location("corrupt_files", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def results():
    out = io.StringIO()
    counts = load_tool().run(variants=30, seed=11, out=out)
    return counts, out.getvalue()


OWN_FORMATS = ("c3d", "trc", "csv", "npz take", "calibration", "rig json", "rig npz", "marker set")


@pytest.mark.parametrize("name", OWN_FORMATS)
def test_no_damaged_file_gives_a_traceback_or_an_unnamed_error(results, name):
    counts, printed = results
    assert counts[name]["traceback"] == 0, printed
    assert counts[name]["unnamed"] == 0, printed
    # Most damage is caught: a tool whose damage never reached a check would prove nothing.
    assert counts[name]["clean"] >= 5, counts[name]


def test_no_damaged_vmc_map_gives_a_traceback(results):
    counts, printed = results
    assert counts["vmc map"]["traceback"] == 0, printed


def test_the_table_has_a_row_per_format(results):
    counts, printed = results
    rows = [line for line in printed.splitlines() if line.startswith("| ") and "|---" not in line]
    assert len(rows) == 1 + len(counts) == 1 + 9
