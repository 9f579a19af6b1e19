"""``streamer serve``'s configuration: the frozen :class:`DaemonConfig`, read from TOML and merged with flags.

TOML keys are :class:`DaemonConfig`'s field names; ``HOST:PORT`` values are strings; paths are relative to the
file's folder. Several performers are a ``[performers.NAME]`` table each (keys of :class:`PerformerConfig`);
without one, ``calibration`` (and ``rig``) describe the only performer.

An output destination is ``HOST:PORT`` with options after a ``?``: ``127.0.0.1:9001?max_rate=60&performer=alice``
(see :data:`OUTPUT_OPTIONS` for which output takes which).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import parse_qsl

from streamer.core.pipeline import check_rate
from streamer.errors import UsageError
from streamer.live.access import LOOPBACK_NETWORKS, parse_networks

#: Options each kind of output destination takes after ``?``.
OUTPUT_OPTIONS = {
    "osc_out": ("layout", "prefix", "max_rate", "performer"),
    "vmc_out": ("max_rate", "max_bundle", "names", "performer"),
    "livelink_out": ("subject", "fps", "max_rate", "performer"),
}

#: Performer names are OSC address segments and page labels: keep them plain.
_NAME_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


def parse_hostport(text: str, what: str = "address") -> tuple[str, int]:
    """``"HOST:PORT"`` (or ``"[v6]:PORT"``) to ``(host, port)``; port 0 means "any free port"."""
    text = str(text).strip()
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise UsageError(f"{what} {text!r}: expected HOST:PORT, e.g. 127.0.0.1:9000")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        number = int(port)
    except ValueError:
        raise UsageError(f"{what} {text!r}: port {port!r} is not a number") from None
    if not 0 <= number <= 65535:
        raise UsageError(f"{what} {text!r}: port must be 0 to 65535")
    return host, number


def _host_address(host: str):
    """``host`` as an :mod:`ipaddress` address (every spelling the socket calls take: ``127.1``, ``::ffff:127.0.0.1``
    as IPv4; ``localhost`` as the outputs resolve it, IPv4 first; an empty host as 0.0.0.0), or the name itself in
    lower case."""
    import ipaddress
    import socket

    host = host.lower()
    if host in ("", "localhost"):
        return ipaddress.IPv4Address("0.0.0.0" if not host else "127.0.0.1")
    try:
        return ipaddress.IPv4Address(socket.inet_aton(host))
    except OSError:
        pass
    try:
        address = ipaddress.IPv6Address(host.split("%")[0])
    except ValueError:
        return host
    return address.ipv4_mapped or address


def _same_socket(destination: tuple[str, int], bound: tuple[str, int]) -> bool:
    """Whether datagrams sent to ``destination`` reach the socket bound at ``bound`` on this machine: the same port,
    and the same address (in any spelling), or a loopback address where the socket listens on every interface (an
    IPv4 socket on 0.0.0.0 hears IPv4 only; one on :: both). A destination of 0.0.0.0 or :: is this machine: Linux
    sends it over loopback. Other names of this machine (its LAN address) are not looked up."""
    import ipaddress

    (host, port), (bound_host, bound_port) = destination, bound
    if port != bound_port:
        return False
    to, at = _host_address(host), _host_address(bound_host)
    if isinstance(to, str) or isinstance(at, str):
        return to == at
    if to.is_unspecified:
        to = ipaddress.ip_address("127.0.0.1" if to.version == 4 else "::1")
    if at.is_unspecified:
        return to.is_loopback and (to.version == 4 or at.version == 6)
    return to == at


def format_hostport(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


@dataclass(frozen=True)
class Destination:
    """An output destination: host, port and its options (see :data:`OUTPUT_OPTIONS`).

    Attributes:
        max_rate: frames a second at most (the newest frame is sent, never a stale one); None: every frame.
        performer: the only performer it gets (default: every performer for OSC, the only one for the others).
        layout, prefix: OSC only: ``typed`` (default), ``flat`` or ``channels``; the address prefix.
        max_bundle: VMC only: the largest bundle in bytes (the reference sender keeps to 1200).
        names: VMC only: how the blend shape names are spelt (:data:`~streamer.formats.blendmap.VMC_NAME_STYLES`);
            None: ``vrm`` with a shipped map, ``map`` with a map file or none.
        subject, fps: Live Link only: the subject name Unreal shows (default: the performer's), the frame rate.
    """

    host: str
    port: int
    max_rate: float | None = None
    performer: str | None = None
    layout: str = "typed"
    prefix: str = "/streamer"
    max_bundle: int = 1200
    names: str | None = None
    subject: str | None = None
    fps: float = 60.0

    @property
    def address(self) -> str:
        return format_hostport(self.host, self.port)


def _option_number(options, key, text, what, low, high, integer=False):
    if key not in options:
        return None
    try:
        value = float(options[key])
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and low < value <= high) or (integer and not value.is_integer()):
        raise UsageError(f"{what} {text!r}: {key} must be a{'' if integer else ' number'} "
                         f"{'whole number ' if integer else ''}above {low:g} and at most {high:g}")
    return int(value) if integer else value


def parse_destination(text: str, what: str) -> Destination:
    """``HOST:PORT[?key=value&...]`` for the output ``what`` (a config key: ``osc_out``, ``vmc_out``,
    ``livelink_out``)."""
    address, _, query = str(text).partition("?")
    host, port = parse_hostport(address, what)
    if port == 0:
        # For a listening socket 0 is "any free port"; a datagram cannot be sent to port 0 at all.
        raise UsageError(f"{what} {text!r}: port 0 is no destination; give the receiver's port")
    options = {}
    allowed = OUTPUT_OPTIONS.get(what, ())
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=True) if query else []
    except ValueError:
        raise UsageError(f"{what} {text!r}: options are key=value pairs joined by '&'") from None
    for key, value in pairs:
        if key not in allowed:
            raise UsageError(f"{what} {text!r}: unknown option {key!r}; known: {', '.join(allowed) or 'none'}")
        options[key] = value
    performer = options.get("performer")
    if performer is not None:
        check_performer_name(performer, f"{what} {text!r}: performer")
    values = {"max_rate": _option_number(options, "max_rate", text, what, 0, 10_000), "performer": performer}
    if "layout" in options:
        from streamer.formats.osc_layouts import LAYOUTS

        if options["layout"] not in LAYOUTS:
            raise UsageError(f"{what} {text!r}: layout must be one of {', '.join(LAYOUTS)}")
        values["layout"] = options["layout"]
    if "prefix" in options:
        from streamer.formats.osc_layouts import check_prefix

        values["prefix"] = check_prefix(options["prefix"])
    if "max_bundle" in options:
        values["max_bundle"] = _option_number(options, "max_bundle", text, what, 63, 65000, integer=True)
    if "names" in options:
        from streamer.formats.blendmap import VMC_NAME_STYLES

        if options["names"] not in VMC_NAME_STYLES:
            raise UsageError(f"{what} {text!r}: names must be one of {', '.join(VMC_NAME_STYLES)}")
        values["names"] = options["names"]
    if "fps" in options:
        values["fps"] = _option_number(options, "fps", text, what, 0, 1000)
    if "subject" in options:
        if not options["subject"]:
            raise UsageError(f"{what} {text!r}: subject must not be empty")
        values["subject"] = options["subject"]
    return Destination(host, port, **values)


def check_performer_name(name, what: str = "performer name") -> str:
    if not isinstance(name, str) or not name or not set(name) <= _NAME_CHARS:
        raise UsageError(f"{what} {name!r}: use letters, digits, '_', '-' and '.'")
    from streamer.live.controls import COMMANDS

    if name in COMMANDS:
        raise UsageError(f"{what} {name!r} is a control command's name; choose another")
    return name


def _check_number(value, what: str, positive: bool = True):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or (positive and value <= 0):
        raise UsageError(f"{what} must be a {'positive ' if positive else ''}number, got {value!r}")


@dataclass(frozen=True)
class PerformerConfig:
    """One performer of several.

    Attributes:
        name: the performer's name (OSC address prefix, page label, /status key).
        calibration: the performer's calibration file.
        subject: the capture system's subject streaming this performer (NatNet marker set, QTM label prefix);
            default the name.
        rig: rig for the muscle solve and the preview (default: the daemon's ``rig``).
        rate, region_rates, params: as the daemon's, for this performer only (None: the daemon's).
    """

    name: str
    calibration: Path
    subject: str | None = None
    rig: str | None = None
    rate: float | None = None
    region_rates: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        check_performer_name(self.name)
        if self.rate is not None:
            _check_rate_value(self.rate, f"performer {self.name}: rate")
        _check_rates_table(self.region_rates, f"performer {self.name}: region_rates")


def _check_rate_value(value, what):
    if isinstance(value, bool) or not isinstance(value, (int, float)):  # check_rate would take "1.5", True
        raise UsageError(f"{what} must be a number, got {value!r}")
    check_rate(value, what)


def _check_rates_table(table, what):
    if not isinstance(table, dict):
        raise UsageError(f"{what} must be a table of region = rate, got {table!r}")
    for region, value in table.items():
        _check_rate_value(value, f"{what}: rate of region {region}")


@dataclass(frozen=True)
class DaemonConfig:
    """Everything ``streamer serve`` needs.

    Attributes:
        calibration: the only performer's calibration file (or None with ``performers``).
        rig: rig name or folder for the muscle solve and the preview's face (None: the rig the calibration was
            adapted for, if any; ``"none"``: markers only).
        rate: the global exaggeration rate Θ (0 to 4, as the pipeline takes it live: ``check_rate``).
        region_rates: {region: Θ} set at start.
        performers: several performers, each a :class:`PerformerConfig` (empty: one, from ``calibration``).
        stats: "running" (weight statistics follow the performance, seeded from the calibration) or "frozen"
            (the calibration's, so the output equals ``streamer exaggerate`` of the same take).
        stats_time_constant: seconds over which running statistics forget (an exponential window).
        params: {name: value} method parameters set at start (``Pipeline.set_param``).
        input: where frames come from: ``osc://HOST:PORT`` (the OSC input, ``osc_in``), ``natnet://HOST[:PORT]``
            (OptiTrack Motive; options ``multicast=GROUP``, ``interface=ADDR``) or ``qtm://HOST[:PORT]`` (Qualisys
            QTM). None: ``osc://`` on ``osc_in``. OSC control is read on ``osc_in`` whatever the input.
        input_units, input_axes: what the source sends, converted to the calibration's units and axes (default:
            the source's own conventions; see docs/capture-systems.md).
        label_separator: QTM: the characters between a performer's prefix and a marker's name in QTM's labels
            (default: ``_`` with several performers; with one, labels are taken whole).
        osc_in: where ``/mocap/frame`` and control messages arrive.
        allow_from: networks (``ADDRESS[/BITS]``) that may send frames and control over OSC (default loopback).
        control_token: the token control requests must carry; None: one is generated when the daemon listens
            beyond loopback (and none is needed on loopback only); ``"off"``: never needed.
        osc_out: destinations of ``/streamer/markers`` and ``/streamer/muscles`` (options: layout, prefix,
            max_rate, performer).
        vmc_out: destinations of the VMC stream (options: max_rate, max_bundle, names, performer).
        livelink_out: destinations of the Live Link Face stream for Unreal (options: subject, fps, max_rate,
            performer).
        vmc_map: channel -> blend shape map (TOML, see :func:`streamer.formats.blendmap.parse_vmc_map`):
            ``"arkit52"`` for the shipped map of all 52 ARKit shapes (``"example"`` names it too), or None (VMC: the
            channel names as they are; Live Link: ``arkit52``).
        ws: where the preview page, ``/stream`` and ``/status`` are served (None: no WebSocket/HTTP).
        allowed_origins: web origins besides the daemon's own page allowed to control it over the WebSocket.
        allowed_hosts: HTTP Host names the page may be reached by (besides 127.0.0.1, localhost, ::1 and the bind
            host); guards against DNS rebinding. With a wildcard bind (0.0.0.0) and none listed, any host is served.
        max_clients: WebSocket connections served at once; more are refused (HTTP 503).
        record: take file the exaggerated stream is recorded to (written on stop), or None; with several
            performers it must contain ``{performer}``.
        client_queue: frames queued per WebSocket client before its oldest are dropped.
        client_timeout: seconds a WebSocket client may go without taking a byte of what is sent to it before it is
            closed (counted as ``stalled_client``): a page stalled while loading, asleep, or a peer that never
            reads; a slow but steady reader is never cut off.
        input_backlog: waiting input frames (per sender) beyond which the oldest are dropped as a burst (32: a
            stall of the daemon of up to 133 ms at 240 Hz loses nothing and is caught up in about 20 ms; a
            sender's burst far above its rate is cut to its newest 32 frames).
        status_interval: seconds between status log lines.
        names_interval: seconds between repeats of the marker and channel names on OSC.
        log_interval: a kind of fault is logged at most once per this many seconds (with a count of the rest).
        realtime: run the frame path (input, pipeline, outputs) at a real-time scheduling priority (Linux
            SCHED_RR), so that no other process on the machine delays a frame; the web side runs at a lower
            real-time priority. Needs CAP_SYS_NICE or an rtprio limit; without either the daemon says so and runs
            as usual.
        intact: every frame's contractions scaled back where they would tear the rig's face
            (:class:`~streamer.core.intact.IntactLimiter`), so what the engines receive describes an intact face.
            Off by default: about half a millisecond a frame, a few on the frames it cuts; live, a worker
            keeps up with one performer at 120 Hz and not two (docs/preview.md).
        workers: frame-path processes the performers are split among (1: this process alone, as always; 0: one
            per core). Each worker runs a session of its own for its share of the performers and sends their outputs
            itself; this process stays the front (the input socket, the capture source, the page and /status).
            More workers than performers are never started.
    """

    calibration: Path | None = None
    rig: str | None = None
    rate: float = 1.5
    region_rates: dict = field(default_factory=dict)
    performers: tuple = ()
    stats: str = "running"
    stats_time_constant: float = 30.0
    params: dict = field(default_factory=dict)
    input: str | None = None
    input_units: str | None = None
    input_axes: str | None = None
    label_separator: str | None = None
    osc_in: str = "127.0.0.1:9000"
    allow_from: tuple[str, ...] = LOOPBACK_NETWORKS
    control_token: str | None = None
    osc_out: tuple[str, ...] = ()
    vmc_out: tuple[str, ...] = ()
    livelink_out: tuple[str, ...] = ()
    vmc_map: str | None = None
    ws: str | None = "127.0.0.1:8765"
    allowed_origins: tuple[str, ...] = ()
    allowed_hosts: tuple[str, ...] = ()
    max_clients: int = 64
    record: Path | None = None
    client_queue: int = 32
    client_timeout: float = 5.0
    input_backlog: int = 32
    status_interval: float = 10.0
    names_interval: float = 1.0
    log_interval: float = 10.0
    realtime: bool = False
    workers: int = 1
    intact: bool = False

    def __post_init__(self):
        if self.stats not in ("running", "frozen"):
            raise UsageError(f"stats must be 'running' or 'frozen', got {self.stats!r}")
        for name in ("realtime", "intact"):
            if not isinstance(getattr(self, name), bool):
                raise UsageError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or not 0 <= self.workers <= 256:
            raise UsageError(f"workers must be a whole number from 0 (one per core) to 256, got {self.workers!r}")
        for name in ("client_queue", "input_backlog", "max_clients"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise UsageError(f"{name} must be a positive integer, got {value!r}")
        # The pipeline's own range check, so a rate the pipeline takes live (0 included) is taken at start too.
        _check_rate_value(self.rate, "rate")
        _check_rates_table(self.region_rates, "region_rates")
        for name in ("status_interval", "names_interval", "log_interval", "stats_time_constant", "client_timeout"):
            _check_number(getattr(self, name), name)
        if self.calibration is None and not self.performers:
            raise UsageError("a calibration is required (-c CALIB.npz, --performer NAME=CALIB.npz, or calibration = "
                             "... / [performers.NAME] in the config file)")
        if self.calibration is not None and self.performers:
            raise UsageError("give either one calibration or several performers, not both")
        names = [p.name for p in self.performers]
        if len(set(names)) != len(names):
            raise UsageError(f"a performer is named twice: {', '.join(sorted({n for n in names if names.count(n) > 1}))}")
        subjects = [p.subject or p.name for p in self.performers]
        if len(set(subjects)) != len(subjects):
            raise UsageError("two performers are bound to the same subject")
        parse_hostport(self.osc_in, "osc_in")
        if self.input is not None:
            from streamer.capture.convert import make_conversion
            from streamer.capture.spec import parse_input

            spec = parse_input(self.input)
            make_conversion(self.input_units or "mm", self.input_axes or "x,y,z", "mm")  # checks both, at start
            if spec.kind == "osc" and (self.input_units or self.input_axes):
                raise UsageError("input_units and input_axes apply to natnet:// and qtm:// inputs")
            if spec.kind != "qtm" and self.label_separator is not None:
                raise UsageError("label_separator applies to a qtm:// input")
        elif self.input_units or self.input_axes or self.label_separator is not None:
            raise UsageError("input_units, input_axes and label_separator need a natnet:// or qtm:// input")
        parse_networks(self.allow_from)
        if self.control_token is not None and (not isinstance(self.control_token, str) or not self.control_token):
            raise UsageError("control_token must be a non-empty string ('off' for none)")
        own_input = parse_hostport(self.osc_in, "osc_in")
        for key in ("osc_out", "vmc_out", "livelink_out"):
            for text in getattr(self, key):
                destination = parse_destination(text, key)
                self._check_performer(destination)
                if _same_socket((destination.host, destination.port), own_input):
                    raise UsageError(f"{key} {text!r} is this daemon's own OSC input (osc_in {self.osc_in}): it "
                                     f"would read what it sends; send to the receiver's port")
        if self.ws is not None:
            parse_hostport(self.ws, "ws")
        if self.record is not None:
            if len(self.performers) > 1 and "{performer}" not in str(self.record):
                raise UsageError(f"record {self.record}: with several performers the path needs '{{performer}}'")
            from streamer.sinks import check_record_path

            check_record_path(self.record)  # the take is written on stop: a bad path must fail now

    def _check_performer(self, destination: Destination) -> None:
        if destination.performer is not None and destination.performer not in self.performer_names:
            raise UsageError(f"no performer named {destination.performer!r}; performers: "
                             f"{', '.join(self.performer_names)}")

    @property
    def performer_names(self) -> tuple[str, ...]:
        if self.performers:
            return tuple(p.name for p in self.performers)
        return (single_performer_name(self.calibration),)

    def performer_configs(self) -> tuple[PerformerConfig, ...]:
        """Every performer, the single-calibration form included (its subject: any)."""
        if self.performers:
            return self.performers
        return (PerformerConfig(single_performer_name(self.calibration), Path(self.calibration), subject=None),)


def worker_count(config: DaemonConfig, cores: int) -> int:
    """How many frame-path processes serve ``config`` on a machine of ``cores`` cores: ``workers`` (0: one per
    core), never more than the performers (the single-calibration form is always one)."""
    wanted = config.workers or cores
    return max(1, min(wanted, len(config.performers)))


def single_performer_name(calibration) -> str:
    """The name of the only performer: the calibration file's stem, made a plain name."""
    stem = Path(calibration).stem or "performer"
    name = "".join(c if c in _NAME_CHARS else "_" for c in stem)
    from streamer.live.controls import COMMANDS

    return name if name not in COMMANDS else f"{name}_"


_LIST_KEYS = {"osc_out", "vmc_out", "livelink_out", "allowed_origins", "allowed_hosts", "allow_from"}
_PATH_KEYS = {"calibration", "record"}


def _resolve_rig(value, folder: Path):
    if isinstance(value, str) and ("/" in value or value.endswith((".toml", ".json"))):
        return str(folder / value)
    return value


def _performer_from_table(name: str, table, folder: Path, source) -> PerformerConfig:
    if not isinstance(table, dict):
        raise UsageError(f"{source}: [performers.{name}] must be a table")
    known = {f.name for f in dataclasses.fields(PerformerConfig)} - {"name"}
    unknown = sorted(set(table) - known)
    if unknown:
        raise UsageError(f"{source}: [performers.{name}]: unknown keys {', '.join(unknown)}; known: "
                         f"{', '.join(sorted(known))}")
    if "calibration" not in table:
        raise UsageError(f"{source}: [performers.{name}] needs a calibration")
    values = dict(table)
    values["calibration"] = folder / values["calibration"]
    if "rig" in values:
        values["rig"] = _resolve_rig(values["rig"], folder)
    for key in ("region_rates", "params"):
        if key in values and not isinstance(values[key], dict):
            raise UsageError(f"{source}: [performers.{name}] {key} must be a table")
    try:
        return PerformerConfig(name=name, **values)
    except TypeError as exc:
        raise UsageError(f"{source}: [performers.{name}]: {exc}") from exc


def load_config(path) -> dict:
    """The keys of a TOML config file, with relative paths resolved against the file's folder.

    Unknown keys are an error (a typo must not be ignored silently).
    """
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UsageError(f"{path}: cannot read the config file: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise UsageError(f"{path}: not a text file: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{path}: not valid TOML: {exc}") from exc
    except RecursionError:  # arrays nested thousands deep: the parser's own limit
        raise UsageError(f"{path}: not valid TOML: nested too deeply") from None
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
        elif key == "performers":
            if not isinstance(value, dict) or not value:
                raise UsageError(f"{path}: performers must be tables [performers.NAME]")
            value = tuple(_performer_from_table(name, table, path.parent, path) for name, table in value.items())
        elif key in _PATH_KEYS:
            if not isinstance(value, str):
                raise UsageError(f"{path}: {key} must be a path")
            value = path.parent / value
        elif key in ("rig", "vmc_map"):
            value = _resolve_rig(value, path.parent)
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
    if values.get("performers") and overrides.get("calibration") is not None:
        values.pop("performers")  # -c on the command line replaces the file's performers
    if overrides.get("performers") and overrides.get("calibration") is None:
        values.pop("calibration", None)  # and --performer the file's calibration
    if values.get("ws") == "off":  # the flag and the file say "off" for no page (TOML has no null)
        values["ws"] = None
    if isinstance(values.get("input"), str) and values["input"].strip().lower().startswith("osc://"):
        from streamer.capture.spec import parse_input

        spec = parse_input(values.pop("input"))  # osc://HOST:PORT is the OSC input: osc_in
        values["osc_in"] = format_hostport(spec.host, spec.port)
    if values.get("calibration") is not None:
        values["calibration"] = Path(values["calibration"])
    if values.get("record") is not None:
        values["record"] = Path(values["record"])
    try:
        return DaemonConfig(**values)
    except TypeError as exc:
        raise UsageError(f"bad configuration: {exc}") from exc
