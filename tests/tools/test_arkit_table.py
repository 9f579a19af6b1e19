"""tools/arkit_table.py prints the channel -> ARKit shape table; docs/engines/arkit.md holds that same table."""

from __future__ import annotations

import contextlib
import importlib.util
import io
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_the_docs_table_is_the_maps_own():
    spec = importlib.util.spec_from_file_location("arkit_table", REPO / "tools" / "arkit_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        module.main([])
    table = out.getvalue()
    rows = [line for line in table.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert len(rows) == 52
    assert "| 17 | `jawOpen` | 1.85 x `jaw` (> 0 part) |" in rows
    assert "Channels that feed no shape: none." in table
    assert table.strip() in (REPO / "docs" / "engines" / "arkit.md").read_text(encoding="utf-8")
