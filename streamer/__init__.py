"""Live exaggeration of facial motion capture.

Layers (each imports only those below it)::

    cli            argparse -> commands, no logic
    daemon         asyncio wiring: sources -> pipeline -> sinks
    sources/sinks  OSC in, replay; OSC out, VMC, WebSocket + preview, recorder
    report/render  figures (matplotlib), offscreen faces (pyrender)
    formats/, rigs pure codecs: takes, calibration file, marker sets, wire layouts; rig files
    core/          pure: take, stabilise, nmf, stats, methods, calibration, muscles, pipeline
"""

__version__ = "0.1.0"

# Before any kernel is compiled or loaded: numba's cache, keyed by this package's sources (streamer/core/compiled.py).
from streamer.core.compiled import use_source_keyed_cache as _use_source_keyed_cache  # noqa: E402

_use_source_keyed_cache()
