"""The live daemon: asyncio wiring of sources -> pipeline -> sinks, control, status.

One event loop does everything. The OSC input socket is read directly when it becomes readable: each batch of
waiting datagrams is decoded in order, control messages apply from the next frame on, and each frame goes through
``Pipeline.push`` and straight out to the UDP sinks before the next one is read, so a frame waits for nothing but its
own processing. WebSocket clients get their copy through a bounded queue each (drop oldest), written by a task of
their own. If more than ``input_backlog`` frames are already waiting when the socket is read (a burst far above the
take's rate, or the machine stalled), the oldest of them are dropped (counted as ``burst``) rather than processed
late: the output stays current.

Configuration: :func:`load_config` reads a TOML file with the keys of :class:`DaemonConfig` (see its docstring);
flags given on the command line override it (``streamer serve``).
"""

from __future__ import annotations

import asyncio
import dataclasses
import gc
import http
import json
import logging
import math
import signal
import socket
import time
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from streamer.core.frames import MarkerFrame
from streamer.core.pipeline import check_rate
from streamer.errors import InputError, UsageError
from streamer.formats import osc, wire
from streamer.sinks import BlendMap, ClientQueue, OscSink, Recorder, VmcSink, check_record_path, load_vmc_map
from streamer.sources import FrameOrder, drain, format_hostport, open_udp, parse_hostport

log = logging.getLogger("streamer.daemon")
#: websockets logs every HTTP request at INFO; the daemon logs what matters itself.
_ws_log = logging.getLogger("streamer.daemon.websockets")
_ws_log.setLevel(logging.WARNING)

#: Percentiles are computed over this many most recent frames.
LATENCY_WINDOW = 4096

#: Kernel send buffer of each WebSocket connection (bytes).
CLIENT_SNDBUF = 64 * 1024

#: How many datagrams one read of the input socket takes at most before the loop serves others.
READ_BATCH = 512

_WILDCARD_HOSTS = {"0.0.0.0", "::", ""}


@dataclass(frozen=True)
class DaemonConfig:
    """Everything ``streamer serve`` needs. TOML keys are the field names; HOST:PORT values are strings.

    Attributes:
        calibration: calibration file (.npz). Required.
        rig: rig name or folder for the muscle solve and the preview's face (None: markers only).
        rate: the global exaggeration rate Θ (0 to 4, as the pipeline takes it live: ``check_rate``).
        region_rates: {region: Θ} set at start.
        stats: "running" (weight statistics follow the performance, seeded from the calibration) or "frozen"
            (the calibration's, so the output equals ``streamer exaggerate`` of the same take).
        stats_time_constant: seconds over which running statistics forget (an exponential window).
        params: {name: value} method parameters set at start (``Pipeline.set_param``).
        osc_in: where ``/mocap/frame`` and control messages arrive.
        osc_out: destinations of ``/streamer/markers`` and ``/streamer/muscles``.
        vmc_out: destinations of the VMC stream.
        vmc_map: VMC mapping file (TOML, see :func:`streamer.sinks.parse_vmc_map`), ``"example"`` for the shipped
            ARKit-style one, or None for the channel names as they are.
        ws: where the preview page, ``/stream`` and ``/status`` are served (None: no WebSocket/HTTP).
        allowed_origins: web origins besides the daemon's own page allowed to control it over the WebSocket.
        allowed_hosts: HTTP Host names the page may be reached by (besides 127.0.0.1, localhost, ::1 and the bind
            host); guards against DNS rebinding. With a wildcard bind (0.0.0.0) and none listed, any host is served.
        record: take file the exaggerated stream is recorded to (written on stop), or None.
        client_queue: frames queued per WebSocket client before its oldest are dropped.
        input_backlog: waiting input frames beyond which the oldest are dropped as a burst (32: a stall of the
            daemon of up to 133 ms at 240 Hz loses nothing and is caught up in about 20 ms; a sender's burst far above
            its rate is cut to its newest 32 frames).
        status_interval: seconds between status log lines.
        names_interval: seconds between repeats of the marker and channel names on OSC.
        log_interval: a kind of fault is logged at most once per this many seconds (with a count of the rest).
    """

    calibration: Path
    rig: str | None = None
    rate: float = 1.5
    region_rates: dict = field(default_factory=dict)
    stats: str = "running"
    stats_time_constant: float = 30.0
    params: dict = field(default_factory=dict)
    osc_in: str = "127.0.0.1:9000"
    osc_out: tuple[str, ...] = ()
    vmc_out: tuple[str, ...] = ()
    vmc_map: str | None = None
    ws: str | None = "127.0.0.1:8765"
    allowed_origins: tuple[str, ...] = ()
    allowed_hosts: tuple[str, ...] = ()
    record: Path | None = None
    client_queue: int = 32
    input_backlog: int = 32
    status_interval: float = 10.0
    names_interval: float = 1.0
    log_interval: float = 10.0

    def __post_init__(self):
        if self.stats not in ("running", "frozen"):
            raise UsageError(f"stats must be 'running' or 'frozen', got {self.stats!r}")
        for name in ("client_queue", "input_backlog"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise UsageError(f"{name} must be a positive integer, got {value!r}")
        # The pipeline's own range check, so a rate the pipeline takes live (0 included) is taken at start too.
        if not isinstance(self.region_rates, dict):
            raise UsageError(f"region_rates must be a table of region = rate, got {self.region_rates!r}")
        for what, value in (("rate", self.rate),
                            *((f"rate of region {r}", v) for r, v in self.region_rates.items())):
            if isinstance(value, bool) or not isinstance(value, (int, float)):  # check_rate would take "1.5", True
                raise UsageError(f"{what} must be a number, got {value!r}")
            check_rate(value, what)
        for name in ("status_interval", "names_interval", "log_interval", "stats_time_constant"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or value <= 0:
                raise UsageError(f"{name} must be a positive number, got {value!r}")
        parse_hostport(self.osc_in, "osc_in")
        for text in self.osc_out:
            parse_hostport(text, "osc_out")
        for text in self.vmc_out:
            parse_hostport(text, "vmc_out")
        if self.ws is not None:
            parse_hostport(self.ws, "ws")
        if self.record is not None:
            check_record_path(self.record)  # the take is written on stop: a bad path must fail now


_LIST_KEYS = {"osc_out", "vmc_out", "allowed_origins", "allowed_hosts"}
_PATH_KEYS = {"calibration", "record"}


def load_config(path) -> dict:
    """The keys of a TOML config file, with relative paths resolved against the file's folder.

    Unknown keys are an error (a typo must not be ignored silently).
    """
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UsageError(f"{path}: cannot read the config file: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{path}: not valid TOML: {exc}") from exc
    known = {f.name for f in dataclasses.fields(DaemonConfig)}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise UsageError(f"{path}: unknown keys {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    out = {}
    for key, value in doc.items():
        if key in _LIST_KEYS:
            if isinstance(value, str):
                value = [value]
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise UsageError(f"{path}: {key} must be a string or a list of strings")
            value = tuple(value)
        elif key in _PATH_KEYS or (key in ("rig", "vmc_map") and isinstance(value, str)
                                   and ("/" in value or value.endswith((".toml", ".json")))):
            value = path.parent / value
            value = value if key in _PATH_KEYS else str(value)
        elif key in ("region_rates", "params") and not isinstance(value, dict):
            raise UsageError(f"{path}: {key} must be a table")
        out[key] = value
    return out


def make_config(file_values: dict, overrides: dict) -> DaemonConfig:
    """Config from a file's values and command-line overrides (None in ``overrides`` means "not given")."""
    values = dict(file_values)
    for key, value in overrides.items():
        if value is None:
            continue
        if key == "region_rates":
            values[key] = {**values.get(key, {}), **value}
        else:
            values[key] = value
    if "calibration" not in values:
        raise UsageError("a calibration is required (-c CALIB.npz or calibration = ... in the config file)")
    values["calibration"] = Path(values["calibration"])
    if values.get("record") is not None:
        values["record"] = Path(values["record"])
    try:
        return DaemonConfig(**values)
    except TypeError as exc:
        raise UsageError(f"bad configuration: {exc}") from exc


# ------------------------------------------------------------------------------------------------- helpers


class KindLog:
    """Logs a fault of each kind at most once per ``interval`` seconds, then how many more came meanwhile."""

    def __init__(self, logger, interval: float, clock=time.monotonic):
        self.logger, self.interval, self.clock = logger, interval, clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def __call__(self, kind: str, text: str, level: int = logging.WARNING) -> None:
        now = self.clock()
        last = self._last.get(kind)
        if last is not None and now - last < self.interval:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return
        more = self._suppressed.pop(kind, 0)
        suffix = f" (and {more} more in the last {now - last:.0f} s)" if more else ""
        self.logger.log(level, "%s: %s%s", kind, text, suffix)
        self._last[kind] = now


class LatencyWindow:
    """The last :data:`LATENCY_WINDOW` durations (ns) and their percentiles in ms."""

    def __init__(self, size: int = LATENCY_WINDOW):
        self._values = np.zeros(size, dtype=np.int64)
        self._count = 0

    def add(self, ns: int) -> None:
        self._values[self._count % len(self._values)] = ns
        self._count += 1

    def summary(self) -> dict:
        n = min(self._count, len(self._values))
        if n == 0:
            return {"count": 0, "p50": None, "p99": None, "max": None}
        values = self._values[:n] / 1e6
        p50, p99 = np.percentile(values, [50, 99])
        return {"count": int(self._count), "p50": round(float(p50), 4), "p99": round(float(p99), 4),
                "max": round(float(values.max()), 4)}


def _load_web_files() -> dict[str, tuple[bytes, str]]:
    """The preview page's files from package data: {url path: (bytes, content type)}."""
    types = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
             ".css": "text/css; charset=utf-8", ".png": "image/png", ".ico": "image/x-icon"}
    files = {}
    root = resources.files("streamer.web")
    for entry in root.iterdir():
        suffix = Path(entry.name).suffix
        if entry.is_file() and suffix in types:
            files["/" + entry.name] = (entry.read_bytes(), types[suffix])
    if "/index.html" in files:
        files["/"] = files["/index.html"]
    return files


# ------------------------------------------------------------------------------------------------- daemon


class Daemon:
    """Sources -> pipeline -> sinks on one asyncio loop.

    Args:
        config: the configuration.
        pipeline: a ready :class:`~streamer.core.pipeline.Pipeline`; when None, it (and the three below) is built
            from the config by :func:`build_pipeline`.
        mesh: the preview's face: None, or a dict as :func:`streamer.formats.wire.encode_hello` takes.
        regions: {region: [marker names]} for the hello; units: the calibration's length unit.
    """

    def __init__(self, config: DaemonConfig, pipeline=None, mesh=None, regions=None, units=None):
        self.config = config
        if pipeline is None:
            pipeline, mesh, regions, units = build_pipeline(config)
        self.pipeline = pipeline
        self.mesh = mesh
        # The mesh basis goes to each page as one message per channel after the hello (formats.wire): encoded once.
        basis = None if mesh is None else mesh.get("basis")
        self._basis_messages = [] if basis is None else [wire.encode_basis(c, b) for c, b in enumerate(basis)]
        self.regions = regions or {}
        self.units = units or "mm"
        self.markers = tuple(pipeline.markers)
        self.channels = tuple(pipeline.channels)
        self.decoder = osc.FrameDecoder(self.markers)
        self.order = FrameOrder()
        self.kind_log = KindLog(log, config.log_interval)
        self.frames_in = 0
        self.frames_out = 0
        self.rejected: dict[str, int] = {}
        self.output_errors: dict[str, int] = {}  # by output name: calls of a sink that raised
        self.processing = LatencyWindow()
        self.end_to_end = LatencyWindow()
        self.sinks: list = []
        self.clients: set[ClientQueue] = set()
        self.client_dropped: dict[str, int] = {}
        self.listening: dict[str, str] = {}
        self._client_serial = 0
        self._tasks: list[asyncio.Task] = []
        self._sock = None
        self._ws_server = None
        self._stopped = asyncio.Event()
        self._stopping = False
        self._started_at = time.monotonic()
        self._web_files: dict = {}
        self._own_hosts: set[str] = set()
        self._any_host = False

    # ---------------------------------------------------------------------------------------- life cycle

    async def start(self) -> dict:
        """Bind every socket and start the periodic tasks; returns {"osc_in": "HOST:PORT", "ws": ...}."""
        config = self.config
        loop = asyncio.get_running_loop()
        for text in config.osc_out:
            host, port = parse_hostport(text, "osc_out")
            self.sinks.append(OscSink(host, port, self.markers, self.channels, report=self.kind_log))
        if config.vmc_out:
            if not self.channels:
                raise UsageError("--vmc-out needs muscle channels: give a rig (--rig)")
            blend_map = (load_vmc_map(config.vmc_map, self.channels) if config.vmc_map
                         else BlendMap.identity(self.channels))
            for text in config.vmc_out:
                host, port = parse_hostport(text, "vmc_out")
                self.sinks.append(VmcSink(host, port, blend_map, report=self.kind_log))
        if config.record is not None:
            self.sinks.append(Recorder(config.record, self.markers, self.units))
        names = [sink.name for sink in self.sinks]
        if len(set(names)) != len(names):
            raise UsageError(f"an output is given twice: {', '.join(sorted({n for n in names if names.count(n) > 1}))}")
        host, port = parse_hostport(config.osc_in, "osc_in")
        self._sock = open_udp(host, port)
        self.listening["osc_in"] = format_hostport(host, self._sock.getsockname()[1])
        loop.add_reader(self._sock.fileno(), self._on_readable)
        if config.ws is not None:
            await self._start_ws()
        self._send_names()
        self._tasks.append(asyncio.create_task(self._every(config.names_interval, self._send_names)))
        self._tasks.append(asyncio.create_task(self._every(config.status_interval, self._log_status)))
        self._tasks.append(asyncio.create_task(self._every(1.0, self._push_status)))
        for name in ("osc_in", "ws"):
            if name in self.listening:
                log.info("listening %s on %s", name, self.listening[name])
        for sink in self.sinks:
            log.info("output %s", sink.name)
        # Everything built so far (calibration, rig, solver factors, modules) lives as long as the daemon: move it
        # out of the cyclic garbage collector's sight, so a full collection in the middle of a frame scans only
        # what the stream itself allocates (per-frame objects are freed by reference counting anyway).
        gc.collect()
        gc.freeze()
        return dict(self.listening)

    async def _start_ws(self):
        from websockets.asyncio.server import serve

        host, port = parse_hostport(self.config.ws, "ws")
        self._web_files = _load_web_files()
        try:
            self._ws_server = await serve(
                self._ws_handler, host, port, process_request=self._process_request, compression=None,
                max_size=wire.MAX_CONTROL_CHARS * 4, max_queue=8, write_limit=16 * 1024, close_timeout=0.2,
                ping_interval=20, ping_timeout=20, server_header=None, logger=_ws_log)
        except OSError as exc:
            raise UsageError(f"cannot listen on {self.config.ws}: {exc.strerror}") from exc
        bound = self._ws_server.sockets[0].getsockname()
        self.listening["ws"] = format_hostport(host, bound[1])
        self._ws_port = bound[1]
        self._any_host = host in _WILDCARD_HOSTS and not self.config.allowed_hosts
        self._own_hosts = {"127.0.0.1", "localhost", "[::1]", *self.config.allowed_hosts}
        if host not in _WILDCARD_HOSTS:
            self._own_hosts.add(f"[{host}]" if ":" in host else host)
        if self._any_host:
            log.warning("the page is served on every interface to any Host name; list allowed_hosts to restrict it")

    def request_stop(self) -> None:
        self._stopped.set()

    async def wait_stopped(self) -> None:
        await self._stopped.wait()

    async def stop(self) -> None:
        """Close sockets, end client connections, flush the recorder. Quick: well under a second."""
        if self._stopping:
            return
        self._stopping = True
        loop = asyncio.get_running_loop()
        if self._sock is not None:
            loop.remove_reader(self._sock.fileno())
            self._sock.close()
        for task in self._tasks:
            task.cancel()
        for client in list(self.clients):
            client.close()
        if self._ws_server is not None:
            self._ws_server.close()
            try:
                await asyncio.wait_for(self._ws_server.wait_closed(), timeout=0.5)
            except asyncio.TimeoutError:
                log.warning("some WebSocket clients did not close in time")
        for sink in self.sinks:
            try:
                if isinstance(sink, Recorder):
                    take = sink.close()
                    if take is not None:
                        log.info("recorded %d frames to %s", take.n_frames, sink.path)
                else:
                    sink.close()
            except Exception as exc:  # one output failing to close must not keep the others open
                log.error("closing %s failed: %s", sink.name, exc)
        self._log_status()
        self._stopped.set()

    async def _every(self, seconds: float, action) -> None:
        while True:
            await asyncio.sleep(seconds)
            try:
                action()
            except Exception:  # a periodic chore must never end the daemon
                log.exception("periodic task failed")

    # ---------------------------------------------------------------------------------------- input path

    def _reject(self, reason: str, text: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self.kind_log(reason, text)

    def _output_failed(self, sink, what: str, exc: Exception) -> None:
        """A sink raised (a full disk under the recorder, a bug): count it by output, log it once per interval, and
        go on with the other outputs and the next frames. A sink that gave up (``enabled`` now False) is said so."""
        self.output_errors[sink.name] = self.output_errors.get(sink.name, 0) + 1
        gave_up = "; it is disabled" if not sink.enabled else ""
        self.kind_log(f"output_error {sink.name}", f"{what} failed: {exc!r}{gave_up}", logging.ERROR)

    def _send_markers(self, number: int, t: float, exaggerated) -> None:
        self._send_each("send_markers", number, t, exaggerated, "markers")

    def _send_muscles(self, number: int, t: float, contractions) -> None:
        self._send_each("send_muscles", number, t, contractions, "muscles")

    def _send_each(self, method: str, number: int, t: float, payload, what: str) -> None:
        for sink in self.sinks:
            if sink.enabled:
                try:
                    getattr(sink, method)(number, t, payload)
                except Exception as exc:
                    self._output_failed(sink, f"frame {number} {what}", exc)

    def _on_readable(self) -> None:
        try:
            batch = drain(self._sock, READ_BATCH)
        except OSError as exc:
            self.kind_log("socket", f"reading the input socket failed: {exc}")
            return
        # First pass: decode everything waiting (a plain frame by the fast path), in order.
        events = []
        n_frames = 0
        decoder = self.decoder
        for datagram in batch:
            try:
                frame = decoder.decode_datagram(datagram.data)
            except osc.OscRejected as exc:
                events.append(("frame", exc, datagram))
                n_frames += 1
                continue
            if frame is not None:
                events.append(("frame", frame, datagram))
                n_frames += 1
                continue
            try:
                messages = osc.parse_datagram(datagram.data)
            except osc.OscRejected as exc:
                self._reject(exc.reason, f"from {format_hostport(*datagram.peer[:2])}: {exc}")
                continue
            for message in messages:
                if message.address == osc.FRAME_ADDRESS:
                    n_frames += 1
                    events.append(("frame", message, datagram))
                else:
                    events.append(("message", message, datagram))
        # Second pass: act on them in order; in a burst only the newest frames are processed.
        skip = n_frames - self.config.input_backlog
        for kind, item, datagram in events:
            if kind == "message":
                self._on_message(item, datagram)
                continue
            self.frames_in += 1
            if skip > 0:
                skip -= 1
                self._reject("burst", f"more than {self.config.input_backlog} frames waiting; "
                                      f"dropped the oldest to stay current")
                continue
            if isinstance(item, osc.OscMessage):
                try:
                    item = decoder.decode(item)
                except osc.OscRejected as exc:
                    item = exc
            if isinstance(item, osc.OscRejected):
                self._reject(item.reason, f"from {format_hostport(*datagram.peer[:2])}: {item}")
                continue
            self._on_frame(item, datagram)

    def _on_message(self, message: osc.OscMessage, datagram) -> None:
        peer = format_hostport(*datagram.peer[:2])
        try:
            if message.address == osc.MARKERS_ADDRESS:
                if self.decoder.sender_markers == tuple(message.args) and message.types == "s" * len(message.args):
                    return  # the periodic repeat of the same order
                absent = self.decoder.declare(message)
                log.info("sender %s declared %d markers%s", peer, len(message.args),
                         f"; not sent (missing): {', '.join(absent)}" if absent else "")
                return
            control = osc.decode_control(message)
        except osc.OscRejected as exc:
            self._reject(exc.reason, f"from {peer}: {exc}")
            return
        if control.kind == "rate":
            self._control(wire.ControlRequest("set_rate", control.value), f"osc {peer}")
        elif control.kind == "region_rate":
            self._control(wire.ControlRequest("set_region_rate", control.value, control.region), f"osc {peer}")
        else:
            self._control(wire.ControlRequest("capture_neutral", control.value), f"osc {peer}")

    def _on_frame(self, frame: osc.DecodedFrame, datagram) -> None:
        arrival_s = datagram.arrival_ns * 1e-9
        kind = self.order.classify(frame.number, arrival_s)
        if kind in ("late", "repeated"):
            self._reject(kind, f"frame {frame.number} after frame {self.order.last_number}")
            return
        clock = time.perf_counter_ns
        start = clock()
        try:
            # Markers go out before the muscle solve is paid for (push then solve is the same as one push).
            result = self.pipeline.push(MarkerFrame(frame.number, frame.time, frame.positions), solve=False)
        except InputError as exc:
            self._reject("pipeline", f"frame {frame.number}: {exc}")
            return
        except Exception as exc:  # a bug; keep streaming, but say so loudly (with the traceback, rate-limited)
            self.rejected["internal_error"] = self.rejected.get("internal_error", 0) + 1
            self.kind_log("internal_error", f"frame {frame.number}: {exc!r}", logging.ERROR)
            log.debug("internal error", exc_info=True)
            return
        processed = clock()
        if kind == "new_run":
            log.info("new run: frame %d after %d, following a pause", frame.number, self.order.last_number)
        if result.neutral_captured:
            log.info("neutral pose re-captured (frames up to %d; applies from the next frame)", frame.number)
        self.order.accept(frame.number, arrival_s, kind)
        exaggerated = result.exaggerated
        self._send_markers(result.number, result.time, exaggerated)
        sent = clock()
        solve_ns = 0
        if self.pipeline.solver is not None:
            solve_start = clock()
            try:
                result = self.pipeline.solve(result)
            except Exception as exc:  # a bug in the solve: the markers are out, keep streaming
                self.rejected["internal_error"] = self.rejected.get("internal_error", 0) + 1
                self.kind_log("internal_error", f"frame {frame.number} (solve): {exc!r}", logging.ERROR)
                log.debug("internal error", exc_info=True)
            solve_ns = clock() - solve_start
            self._send_muscles(result.number, result.time, result.contractions)
        contractions = result.contractions
        self.frames_out += 1
        # Processing: the pipeline's work on this frame (exaggeration and solve); end to end: arrival to markers out.
        self.processing.add(processed - start + solve_ns)
        self.end_to_end.add(sent - datagram.arrival_ns)
        if self.clients:
            text = wire.encode_frame(result.number, result.time, result.original, exaggerated, result.head_pose,
                                     contractions, (sent - datagram.arrival_ns) / 1e6, time.time())
            for client in self.clients:
                client.put_frame(text)

    # ---------------------------------------------------------------------------------------- control

    def _control(self, request: wire.ControlRequest, who: str) -> str | None:
        """Apply a control request from the next frame on; returns an error text or None."""
        p = self.pipeline
        # The log says from which frame a change applies: the one after the last frame processed.
        since = "the first frame" if self.order.last_number is None else f"after frame {self.order.last_number}"
        try:
            if request.kind == "set_rate":
                before = p.state().get("rate")
                p.set_rate(request.value)
                log.info("rate %s -> %s %s (from %s)", before, request.value, since, who)
            elif request.kind == "set_region_rate":
                p.set_region_rate(request.name, request.value)
                log.info("rate of region %s -> %s %s (from %s)", request.name, request.value, since, who)
            elif request.kind == "capture_neutral":
                p.capture_neutral(request.value)
                log.info("capturing the neutral pose from the next %d frames, %s (from %s)", request.value, since,
                         who)
            elif request.kind == "set_param":
                p.set_param(request.name, request.value)
                log.info("parameter %s -> %r %s (from %s)", request.name, request.value, since, who)
            elif request.kind == "set_output":
                sink = next((s for s in self.sinks if s.name == request.name), None)
                if sink is None:
                    raise UsageError(f"no output named {request.name!r}; outputs: "
                                     f"{', '.join(s.name for s in self.sinks) or 'none'}")
                if request.value and getattr(sink, "failed", None):
                    raise UsageError(f"{sink.name} failed ({sink.failed}) and cannot be turned on again")
                sink.enabled = request.value
                log.info("output %s %s (from %s)", sink.name, "on" if sink.enabled else "off", who)
        except (UsageError, InputError, KeyError, ValueError) as exc:
            text = str(exc) or repr(exc)
            self._reject("bad_control", f"{request.kind} from {who}: {text}")
            return text
        self._broadcast_state()
        return None

    def _outputs(self) -> list[dict]:
        return [sink.describe() for sink in self.sinks]

    def _broadcast_state(self) -> None:
        if self.clients:
            text = wire.encode_state(self.pipeline.state(), self._outputs())
            for client in self.clients:
                client.put_state(text)

    # ---------------------------------------------------------------------------------------- status

    def status(self) -> dict:
        dropped = dict(self.client_dropped)
        for client in self.clients:
            dropped[client.name] = client.dropped
        return {
            "frames_in": self.frames_in, "frames_out": self.frames_out,
            "rejected": dict(sorted(self.rejected.items())), "dropped": dropped,
            "output_errors": dict(self.output_errors),
            "latency_ms": {"processing": self.processing.summary(), "end_to_end": self.end_to_end.summary()},
            "clients": len(self.clients), "outputs": [sink.stats() for sink in self.sinks],
            "last_frame": self.order.last_number, "runs": self.order.runs,
            "uptime_s": round(time.monotonic() - self._started_at, 3), "listening": dict(self.listening),
            "state": self.pipeline.state(),
        }

    def _log_status(self) -> None:
        s = self.status()
        proc, e2e = s["latency_ms"]["processing"], s["latency_ms"]["end_to_end"]
        log.info("status: in %d, out %d, rejected %s, dropped %s, processing p50 %s p99 %s ms, "
                 "end-to-end p50 %s p99 %s ms, clients %d%s",
                 s["frames_in"], s["frames_out"], json.dumps(s["rejected"]), json.dumps(s["dropped"]),
                 proc["p50"], proc["p99"], e2e["p50"], e2e["p99"], s["clients"],
                 f", output errors {json.dumps(s['output_errors'])}" if s["output_errors"] else "")

    def _send_names(self) -> None:
        for sink in self.sinks:
            if sink.enabled:
                try:
                    sink.send_names()
                except Exception as exc:
                    self._output_failed(sink, "names", exc)

    def _push_status(self) -> None:
        if not self.clients:
            return
        status = self.status()
        for client in self.clients:
            client.put_control(wire.encode_status(status, client.dropped))

    # ---------------------------------------------------------------------------------------- HTTP + WebSocket

    def _host_ok(self, request) -> bool:
        if self._any_host:
            return True
        host = request.headers.get("Host", "")
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        return name in self._own_hosts

    def _origin_role(self, request) -> str:
        """"read" (no Origin: a tool), "control" (our page or an allowed origin) or "foreign"."""
        origin = request.headers.get("Origin")
        if origin is None:
            return "read"
        if origin in self.config.allowed_origins:
            return "control"
        host = request.headers.get("Host", "")
        if origin == f"http://{host}" and self._host_ok(request):
            return "control"
        return "foreign"

    def _process_request(self, connection, request):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        def respond(status: http.HTTPStatus, body: bytes, content_type: str = "text/plain; charset=utf-8"):
            headers = Headers([("Content-Type", content_type), ("Content-Length", str(len(body))),
                               ("Cache-Control", "no-store"), ("X-Content-Type-Options", "nosniff"),
                               ("Connection", "close")])
            return Response(status.value, status.phrase, headers, body)

        if not self._host_ok(request):
            self.kind_log("forbidden_host", f"refused a request for Host {request.headers.get('Host')!r}")
            return respond(http.HTTPStatus.MISDIRECTED_REQUEST, b"unknown Host\n")
        path = request.path.split("?", 1)[0]
        if path == "/stream":
            role = self._origin_role(request)
            if role == "foreign":
                self._reject("forbidden_origin", f"refused a WebSocket from origin {request.headers.get('Origin')!r}")
                return respond(http.HTTPStatus.FORBIDDEN, b"origin not allowed\n")
            connection.streamer_role = role
            return None
        if path == "/status":
            body = (json.dumps(wire._jsonable(self.status()), indent=1) + "\n").encode()
            return respond(http.HTTPStatus.OK, body, "application/json")
        if path in self._web_files:
            body, content_type = self._web_files[path]
            return respond(http.HTTPStatus.OK, body, content_type)
        return respond(http.HTTPStatus.NOT_FOUND, b"not found\n")

    def _hello(self, control: bool) -> str:
        return wire.encode_hello(markers=self.markers, channels=self.channels, units=self.units,
                                 regions=self.regions, state=self.pipeline.state(), control=control,
                                 outputs=self._outputs(), mesh=self.mesh)

    async def _ws_handler(self, connection) -> None:
        from websockets.exceptions import ConnectionClosed

        # A fixed, small kernel send buffer (instead of loopback's autotuned megabytes): a client that stops
        # reading then holds only a few frames in flight, and its queue drops the oldest instead of the kernel
        # keeping seconds of stale frames for it.
        sock = connection.transport.get_extra_info("socket")
        if sock is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, CLIENT_SNDBUF)
            except OSError:
                pass
        role = getattr(connection, "streamer_role", "read")
        self._client_serial += 1
        peer = connection.remote_address
        name = f"ws#{self._client_serial} {format_hostport(*peer[:2]) if peer else '?'}"
        # (room for the basis messages behind the hello, on top of the usual control backlog)
        client = ClientQueue(name, self.config.client_queue,
                             control_maxlen=ClientQueue.CONTROL_MAXLEN + len(self._basis_messages))
        client.put_control(self._hello(role == "control"))
        for message in self._basis_messages:
            client.put_control(message)
        self.clients.add(client)
        log.info("client %s connected (%s)", name, "control" if role == "control" else "read only")
        writer = asyncio.create_task(self._ws_writer(connection, client))
        try:
            async for text in connection:
                self._ws_control(client, role, text)
        except ConnectionClosed:
            pass
        finally:
            self.clients.discard(client)
            client.close()
            writer.cancel()
            self.client_dropped[name] = client.dropped
            if len(self.client_dropped) > 64:  # keep the status short: only the latest clients
                self.client_dropped.pop(next(iter(self.client_dropped)))
            log.info("client %s left (%d frames dropped for it)", name, client.dropped)

    async def _ws_writer(self, connection, client: ClientQueue) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            while (text := await client.get()) is not None:
                await connection.send(text)
                client.sent += 1
        except ConnectionClosed:
            pass

    def _ws_control(self, client: ClientQueue, role: str, text) -> None:
        try:
            if role != "control":
                raise wire.WireRejected("forbidden", "this connection may read the stream but not control it "
                                                     "(control needs the daemon's page or an allowed origin)")
            request = wire.decode_control(text)
        except wire.WireRejected as exc:
            self._reject(f"ws_{exc.reason}", f"{client.name}: {exc}")
            client.put_control(wire.encode_error(exc.reason, str(exc)))
            return
        problem = self._control(request, client.name)
        client.put_control(wire.encode_ack(request) if problem is None else wire.encode_error("bad_value", problem))


# ------------------------------------------------------------------------------------------------- building


def build_pipeline(config: DaemonConfig):
    """The pipeline (with the rig's solver when a rig is named), the preview mesh, the regions and the units."""
    from streamer.core.pipeline import Pipeline
    from streamer.formats.calibration import load_calibration

    calibration = load_calibration(config.calibration)
    solver = mesh = None
    if config.rig is not None:
        solver, mesh = build_solver(config.rig, calibration)
    pipeline = Pipeline(calibration, rate=config.rate, region_rates=dict(config.region_rates) or None,
                        stats=config.stats, stats_time_constant=config.stats_time_constant, solver=solver)
    for name, value in config.params.items():
        pipeline.set_param(name, value)
    regions: dict[str, list[str]] = {}
    for marker, region in zip(calibration.markers, calibration.regions or ()):
        if region:
            regions.setdefault(region, []).append(marker)
    return pipeline, mesh, regions, calibration.units


def build_solver(rig_name: str, calibration):
    """The rig's contraction solver for this calibration (the rig adapted to the performer when the calibration
    holds an adaptation for it), and the preview mesh (see :mod:`formats.wire`)."""
    from streamer.core.adaptation import performer_rig
    from streamer.core.solve import ContractionSolver
    from streamer.rigs import load_rig

    rig, status = performer_rig(load_rig(rig_name), calibration.rig_adaptation)
    log.info("rig %s: %s", rig.name, status)
    solver = ContractionSolver(rig, calibration.markers, calibration.neutral)
    return solver, preview_mesh(rig, calibration, solver)


def preview_mesh(rig, calibration, solver=None) -> dict:
    """The hello's mesh: rest vertices, triangles, each muscle's displacement per unit contraction on the rest face
    (the rig's summed model), the jaw's hinge and weights, and a similarity transform from the calibration's head
    frame onto the rig, so the markers can be drawn over the face: the similarity part of the solver's
    registration, or a least-squares fit over the markers both know."""
    field = rig.mesh_field
    jaw = None
    if rig.jaw is not None:
        jaw = {"channel": len(rig.muscles), "pivot": rig.jaw.pivot, "axis": rig.jaw.axis, "weights": rig.jaw_weights}
    registration = getattr(solver, "registration", None)
    if registration is not None:
        to_mesh = np.eye(4)
        to_mesh[:3, :3] = registration.scale * np.asarray(registration.rotation)
        to_mesh[:3, 3] = registration.translation
    else:
        to_mesh = head_to_rig(rig, calibration)
    return {"vertices": rig.vertices, "triangles": rig.triangles, "basis": field.directions, "jaw": jaw,
            "to_mesh": to_mesh}


def head_to_rig(rig, calibration) -> np.ndarray | None:
    """(4, 4) row-major similarity (scale, rotation, translation) taking the calibration's neutral markers onto the
    rig's rest marker points, fitted over the marker set that shares the most names; None if none shares three."""
    from streamer.core.stabilise import kabsch

    best, shared = None, []
    for points in rig.marker_sets.values():
        names = [m for m in calibration.markers if m in points.names]
        if len(names) > len(shared):
            best, shared = points, names
    if best is None or len(shared) < 3:
        return None
    source = calibration.neutral[[calibration.markers.index(m) for m in shared]]
    target = best.subset(shared).positions(rig.vertices)
    keep = np.isfinite(source).all(axis=1)
    source, target = source[keep], target[keep]
    if len(source) < 3:
        return None
    rotation, _ = kabsch(source, target)
    cs, ct = source.mean(axis=0), target.mean(axis=0)
    centred = source - cs
    scale = float(np.sum((target - ct) * (centred @ rotation.T)) / np.sum(centred * centred))
    transform = np.eye(4)
    transform[:3, :3] = scale * rotation
    transform[:3, 3] = ct - scale * rotation @ cs
    return transform


# ------------------------------------------------------------------------------------------------- running


async def serve_async(config: DaemonConfig, on_ready=None, install_signals: bool = True) -> Daemon:
    """Run the daemon until SIGINT/SIGTERM (or :meth:`Daemon.request_stop`), then stop it cleanly."""
    daemon = Daemon(config)
    loop = asyncio.get_running_loop()
    if install_signals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, daemon.request_stop)
    try:
        listening = await daemon.start()
        if on_ready is not None:
            on_ready(listening)
        await daemon.wait_stopped()
    finally:
        await daemon.stop()
        if install_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
    return daemon


def serve(config: DaemonConfig, on_ready=None) -> Daemon:
    return asyncio.run(serve_async(config, on_ready))
