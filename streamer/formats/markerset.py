"""A marker-set file: which region each named marker belongs to (for per-region rates) — the same entries as a
rig's ``marker_sets`` (rigs/README.md), on their own, for marker sets no rig describes::

    {"format": "streamer-marker-set", "name": "my-studio-52",
     "markers": [{"name": "BrowInner_L", "region": "brows"}, {"name": "LipUpper", "region": "upper_lip"}, ...]}

``format`` and ``name`` are optional; each marker needs ``name`` and ``region``. Regions are free names; the lip
guard recognises ``upper_lip`` / ``lower_lip`` (or names containing lip/mouth and up/down).
"""

from __future__ import annotations

import json
from pathlib import Path

from streamer.errors import MarkerSetError



def read_marker_set(path) -> dict[str, str]:
    """marker name -> region, from a marker-set JSON file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise MarkerSetError(path, "no such file") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MarkerSetError(path, f"not a marker-set file (not readable JSON: {exc})") from exc
    except RecursionError:
        raise MarkerSetError(path, "not a marker-set file (JSON nested too deeply)") from None
    markers = data.get("markers") if isinstance(data, dict) else None
    if not isinstance(markers, list) or not markers:
        raise MarkerSetError(path, "a marker-set file needs a non-empty 'markers' list")
    regions: dict[str, str] = {}
    for i, entry in enumerate(markers):
        if not (isinstance(entry, dict) and isinstance(entry.get("name"), str) and isinstance(entry.get("region"), str)):
            raise MarkerSetError(path, f"marker {i + 1} needs a 'name' and a 'region' (strings)")
        if entry["name"] in regions:
            raise MarkerSetError(path, f"marker {entry['name']!r} is listed twice")
        regions[entry["name"]] = entry["region"]
    return regions
