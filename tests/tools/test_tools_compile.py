"""Every script under tools/ is valid Python: a benchmark that no test runs (most take minutes) still cannot land
with a syntax error."""

from __future__ import annotations

from pathlib import Path

import pytest

TOOLS = sorted((Path(__file__).resolve().parents[2] / "tools").glob("*.py"))


def test_there_are_tools_to_check():
    assert len(TOOLS) > 20


@pytest.mark.parametrize("path", TOOLS, ids=[p.name for p in TOOLS])
def test_the_tool_compiles(path):
    compile(path.read_text(encoding="utf-8"), str(path), "exec")
