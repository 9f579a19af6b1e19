"""The live daemon: the asyncio pump between the sockets and the sans-I/O :class:`~streamer.live.session.LiveSession`.

Everything the daemon decides (decoding, burst and frame-order policy, controls, the pipeline, what goes where,
the counters) is the session's. This module only moves bytes: it reads the OSC input socket when it is readable
(a batch of waiting datagrams at a time) and sends what the session yields for it at once, so a frame waits for
nothing but its own processing; it spools the recorder; and it runs the periodic chores (names on OSC, status to
the log and to the page). The preview page, ``/status`` and ``/stream`` are served from a thread of their own
(:mod:`streamer.web.server`), which hands everything it asks of the session to this loop.

Configuration: :mod:`streamer.live.config`. Building the session from it: :func:`build_session`.
"""

from __future__ import annotations

import asyncio
import gc
import ipaddress
import logging
import os
import signal
import threading
import uuid
from pathlib import Path

import numpy as np

from streamer.errors import UsageError
from streamer.live import access
from streamer.live.config import DaemonConfig, format_hostport, parse_destination, parse_hostport
from streamer.live.outputs import LiveLinkOutput, OscOutput, OutputKind, RecorderOutput, VmcOutput
from streamer.live.session import LiveSession, PerformerSetup
from streamer.formats import livelink, osc
from streamer.formats.blendmap import ARKIT_52, BlendMap, is_shipped_map, load_vmc_map
from streamer.sinks import RETRY_S, Recorder, UdpTransport
from streamer.sources import drain, open_udp
from streamer.web.server import WebServer, start_web, stop_web

log = logging.getLogger("streamer.daemon")

#: How many datagrams one read of the input socket takes at most before the loop serves others.
READ_BATCH = 512

#: The cyclic garbage collector's thresholds while serving: a crowd of WebSocket connections makes many objects, and
#: with the default (700, 10, 10) its collections came every few hundred frames and took tens of milliseconds
#: each; per-frame objects are freed by reference counting, so collecting rarely loses nothing.
GC_THRESHOLDS = (50_000, 50, 100)

#: The frame path's scheduling priority with ``realtime`` (SCHED_RR, 1 to 99): above every ordinary process, below
#: the kernel's interrupt threads (50) and the audio servers' (70 and up). Linux by default keeps 5% of each second
#: for ordinary processes whatever the priority (kernel.sched_rt_runtime_us 950000 of sched_rt_period_us
#: 1000000), so a flood cannot freeze the machine; where that is set to the whole period (as on the team's test
#: VM) or -1 there is no such guard.
REALTIME_PRIORITY = 20
#: The web thread's with ``realtime``: below the frame path's, so it never delays a frame, and above ordinary
#: processes, so it is never preempted by them while it holds the interpreter lock the frame path waits for.
WEB_REALTIME_PRIORITY = 10


class Daemon:
    """The pump. ``session`` and ``recorders`` ({RecorderOutput: Recorder}) are built from the config by
    :func:`build_session` when not given."""

    def __init__(self, config: DaemonConfig, session: LiveSession | None = None, recorders: dict | None = None,
                 *, channel=None, web_token: str | None = None, source_name: str | None = None, conversion=None):
        """``channel``, ``web_token``, ``source_name``, ``conversion``: a worker of ``serve --workers``
        (:mod:`streamer.workers`): it reads what the front forwards on ``channel`` (an AF_UNIX datagram socket,
        :mod:`streamer.formats.forward`) instead of binding ``osc_in``, its capture frames come from the front's
        source ``source_name`` in that source's units and axes (``conversion`` to the calibrations'), and its page
        server (which only the front's relay talks to) takes control from whoever has ``web_token``."""
        self.config = config
        if session is None:
            session, recorders = build_session(config)
        self.session = session
        self.recorders = dict(recorders or {})
        self.listening: dict[str, str] = {}
        self.control_token: str | None = None
        self._transports: dict = {}
        self._tasks: list[asyncio.Task] = []
        self._sock = None
        self._web: WebServer | None = None
        self._switch_interval: float | None = None
        self.source = None          # a capture-system source (NatNet, QTM), if the input is one
        self._stopped = asyncio.Event()
        self._stopping = False
        self._channel = channel
        self._web_token = web_token
        self._source_name = source_name
        self._conversion = conversion

    # ---------------------------------------------------------------------------------------- life cycle

    async def start(self) -> dict:
        """Bind every socket and start the periodic tasks; returns {"osc_in": "HOST:PORT", "ws": ...}."""
        config = self.config
        loop = asyncio.get_running_loop()
        for output in self.session.outputs:
            if output.kind is not OutputKind.RECORDER:
                self._transports[output] = UdpTransport(*output.destination)
        host, port = parse_hostport(config.osc_in, "osc_in")
        if self._channel is None:
            self._sock = open_udp(host, port)
            self.listening["osc_in"] = format_hostport(host, self._sock.getsockname()[1])
        hosts = [host]
        if config.ws is not None:
            hosts.append(parse_hostport(config.ws, "ws")[0])
        self.control_token = self._token(hosts)
        self.session.control_token = self.control_token
        if config.ws is not None:
            await self._start_ws()
        if config.realtime:
            self._raise_priority()  # this thread only (the web thread set its own, lower)
        if self._channel is None:
            loop.add_reader(self._sock.fileno(), self._on_readable)
        else:
            self._channel.setblocking(False)
            loop.add_reader(self._channel.fileno(), self._on_channel)
        if config.input is not None:
            self._start_source()
        self._send_all(self.session.names())
        self._tasks.append(asyncio.create_task(self._every(config.names_interval, self._send_names)))
        self._tasks.append(asyncio.create_task(self._every(config.status_interval, self.session.log_status)))
        self._tasks.append(asyncio.create_task(self._every(1.0, self._push_status)))
        self._tasks.append(asyncio.create_task(self._reopen_transports()))
        for name in ("osc_in", "ws"):
            if name in self.listening:
                log.info("listening %s on %s", name, self.listening[name])
        if not all(access.is_loopback(h) for h in hosts) and tuple(config.allow_from) == access.LOOPBACK_NETWORKS:
            log.warning("listening beyond loopback, but only this machine may send frames and control (allow_from); "
                        "add --allow-from for the capture machines")
        for output in self.session.outputs:
            log.info("output %s", output.name)
        if self.control_token is not None:
            self.listening["control"] = "token required"
        # Everything built so far (calibration, rig, solver factors, modules) lives as long as the daemon: move it
        # out of the cyclic garbage collector's sight, so a full collection in the middle of a frame scans only
        # what the stream itself allocates (per-frame objects are freed by reference counting anyway).
        gc.collect()
        gc.freeze()
        gc.set_threshold(*GC_THRESHOLDS)
        # The token goes to whoever started the daemon (the first line on standard output), never into /status.
        return {**self.listening, **({"control_token": self.control_token} if self.control_token else {})}

    def _start_source(self) -> None:
        """The capture-system source: its frames go through the session as the OSC datagrams do."""
        from streamer.capture.convert import convert, default_conversion
        from streamer.capture.sources import NatNetSource, QtmSource
        from streamer.capture.spec import parse_input

        spec = parse_input(self.config.input)
        units = {p.units for p in self.session.performers.values()}
        if len(units) > 1:
            raise UsageError(f"the performers' calibrations are in different units ({', '.join(sorted(units))}); "
                             f"one capture source needs them in one")
        conversion = default_conversion(spec.kind, units.pop(), self.config.input_units, self.config.input_axes)
        name = spec.url
        session, send = self.session, self._send

        def on_frame(frame, arrival_ns: int) -> None:
            try:
                for item in session.receive_capture(frame, arrival_ns, name, lambda p: convert(p, conversion)):
                    send(item)
            except Exception as exc:  # a bug: never let it end the source (it would stop reading)
                session.rejected["internal_error"] += 1
                session.kind_log("internal_error", f"{name}: frame {frame.number}: {exc!r}", logging.ERROR,
                                 exc_info=True)

        if spec.kind == "natnet":
            self.source = NatNetSource(spec, on_frame)
        elif spec.kind != "qtm":
            raise UsageError(f"input {spec.url}: OSC input is osc_in, not a capture source")
        else:
            logging.getLogger("qtm_rt").setLevel(logging.CRITICAL)  # it logs every refused connection while we retry
            subjects = [p.subject for p in self.session.performers.values() if p.subject]
            separator = self.config.label_separator or ("_" if len(self.session.performers) > 1 else None)
            self.source = QtmSource(spec, on_frame, separator=separator, subjects=subjects or None)
        self.listening["input"] = name
        def crashed(exc: BaseException) -> None:
            self.session.rejected["internal_error"] += 1
            log.error("input %s stopped on an internal error; starting it again", name, exc_info=exc)

        self._tasks.append(asyncio.create_task(self.source.run_supervised(crashed)))
        log.info("input %s: %s, axes %s, to %s (connecting; retried until it answers)", name, conversion.units,
                 conversion.axes, conversion.target_units)

    def _raise_priority(self) -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(REALTIME_PRIORITY))
        except (OSError, AttributeError) as exc:  # no permission, or not Linux
            log.warning("realtime: the frame path stays at normal priority (%s); allow real-time priority with "
                        "CAP_SYS_NICE (sudo setcap cap_sys_nice+ep on the Python binary) or an rtprio limit of at "
                        "least %d (ulimit -r, /etc/security/limits.conf)", exc, REALTIME_PRIORITY)
            return
        log.info("realtime: the frame path runs at SCHED_RR priority %d", REALTIME_PRIORITY)

    def _token(self, hosts) -> str | None:
        return control_token_for(self.config, hosts)

    async def _start_ws(self):
        """The page and the WebSocket stream, served from a thread of their own (streamer.web.server)."""
        config = self.config
        web_token = self.control_token if self._web_token is None else self._web_token
        # A worker's clients are the front's relays: the front closes a stalled page after client_timeout, and the
        # worker waits twice as long, so that one stalled page is closed (and counted) once, by the front.
        timeout = config.client_timeout * (2 if self._channel is not None else 1)
        self._web = WebServer(self.session, config.ws, asyncio.get_running_loop(), self.status,
                              config.allowed_hosts, config.allowed_origins, web_token,
                              WEB_REALTIME_PRIORITY if config.realtime else None, timeout)
        self.listening["ws"], self._switch_interval = await start_web(self._web)

    def request_stop(self) -> None:
        self._stopped.set()

    async def wait_stopped(self) -> None:
        await self._stopped.wait()

    async def stop(self) -> None:
        """Close sockets, end client connections, flush the recorders. Quick: well under a second."""
        if self._stopping:
            return
        self._stopping = True
        loop = asyncio.get_running_loop()
        if self._sock is not None:
            loop.remove_reader(self._sock.fileno())
            self._sock.close()
        if self._channel is not None:
            loop.remove_reader(self._channel.fileno())
            self._channel.close()
        if self.source is not None:
            self.source.stop()
        for task in self._tasks:
            task.cancel()
        for client in list(self.session.clients):
            client.close()
        if self._web is not None:
            await stop_web(self._web, self._switch_interval)
        for transport in self._transports.values():
            transport.close()
        for output, recorder in self.recorders.items():
            try:
                take = recorder.close()
                if take is not None:
                    log.info("recorded %d frames to %s", take.n_frames, recorder.path)
            except Exception as exc:  # one output failing to close must not keep the others open
                log.error("closing %s failed: %s", output.name, exc)
        self.session.log_status()
        self._stopped.set()

    async def _reopen_transports(self) -> None:
        """Every RETRY_S, a fresh socket for each destination that wants one (unresolved or unreachable so far,
        or its socket cannot recover: the machine's address changed). Resolving a name blocks, so it runs in a
        thread; the frame path only ever sees the new socket's ``send``."""
        while True:
            await asyncio.sleep(RETRY_S)
            for transport in list(self._transports.values()):
                if not transport.wants_reopen:
                    continue
                try:
                    sock = await _in_a_daemon_thread(transport.connect_new)
                except OSError as exc:
                    transport.cannot(exc)
                except Exception:  # a chore must never end the daemon
                    log.exception("reopening %s failed", transport.name)
                else:
                    transport.adopt(sock)     # (closed meanwhile, the daemon stopping: it closes the socket)

    async def _every(self, seconds: float, action) -> None:
        while True:
            await asyncio.sleep(seconds)
            try:
                action()
            except Exception:  # a periodic chore must never end the daemon
                log.exception("periodic task failed")

    def _refresh_sources(self) -> None:
        if self.source is not None:
            self.session.sources[self.source.spec.url] = self.source.describe()
        for output, transport in self._transports.items():
            output.problem = transport.problem

    def _push_status(self) -> None:
        self._refresh_sources()
        self.session.push_status(self.listening)

    def status(self) -> dict:
        self._refresh_sources()
        return self.session.status(self.listening)

    # ---------------------------------------------------------------------------------------- sending

    def _send(self, send) -> None:
        output = send.output
        if output.kind is OutputKind.RECORDER:
            try:
                self.recorders[output].write(*send.payload)
            except OSError as exc:  # a full disk: the recorder keeps what it has, the stream goes on
                self.session.output_failed(output, "spooling a frame", exc, disable=True)
            return
        transport = self._transports[output]
        try:
            transport.send(send.payload)
        except OSError as exc:  # buffer full, receiver gone (ICMP), network down: count, go on
            transport.failed(exc)
            self.session.output_failed(output, "send", exc)

    def _send_all(self, sends) -> None:
        for send in sends:
            self._send(send)

    def _send_names(self) -> None:
        self._send_all(self.session.names())

    def _on_readable(self) -> None:
        try:
            batch = drain(self._sock, READ_BATCH)
        except OSError as exc:
            self.session.kind_log("socket", f"reading the input socket failed: {exc}")
            return
        send = self._send
        try:
            for item in self.session.receive_datagrams(batch):
                send(item)
        except Exception as exc:  # a bug: the rest of this batch is lost, counted and logged; the next is read
            self.session.rejected["internal_error"] += 1
            self.session.kind_log("internal_error", f"a read batch: {exc!r}", logging.ERROR, exc_info=True)

    def _on_channel(self) -> None:
        """A worker's input: what the front forwarded (OSC datagrams with their sender and arrival time, and this
        worker's share of each capture frame), handled in the order it was read."""
        from streamer.formats import forward
        from streamer.errors import ChannelError
        from streamer.sources import Datagram

        session, send = self.session, self._send
        batch = []
        try:
            for _ in range(READ_BATCH):
                try:
                    message = self._channel.recv(forward.MAX_MESSAGE)
                except (BlockingIOError, InterruptedError):
                    break
                try:
                    records = forward.decode(message)
                except ChannelError as exc:  # the front's bug, never the sender's: loud, counted, not fatal
                    session.rejected["internal_error"] += 1
                    session.kind_log("internal_error", f"the front's channel: {exc}", logging.ERROR)
                    continue
                for kind, payload, peer, arrival_ns in records:
                    if kind == "osc":
                        batch.append(Datagram(payload, peer, arrival_ns))
                        continue
                    if batch:
                        for item in session.receive_datagrams(batch):
                            send(item)
                        batch = []
                    for item in session.receive_capture(payload, arrival_ns, self._source_name, self._convert,
                                                        counted=False):
                        send(item)
            if batch:
                for item in session.receive_datagrams(batch):
                    send(item)
        except OSError as exc:
            session.kind_log("socket", f"reading the front's channel failed: {exc}")
        except Exception as exc:  # a bug: the rest of this batch is lost, counted and logged; the next is read
            session.rejected["internal_error"] += 1
            session.kind_log("internal_error", f"a read batch: {exc!r}", logging.ERROR, exc_info=True)

    def _convert(self, positions):
        if self._conversion is None:
            return positions
        from streamer.capture.convert import convert

        return convert(positions, self._conversion)


def control_token_for(config: DaemonConfig, hosts) -> str | None:
    """The token control requests need: the configured one, none on loopback only (or ``"off"``), else a new one
    (logged, and printed at start)."""
    token = config.control_token
    if token == "off":
        return None
    if token is None and all(access.is_loopback(h) for h in hosts):
        return None
    if token is None:
        token = access.new_token()
        log.warning("listening beyond loopback: control requests need the token %s (the page: add ?token=%s to "
                    "its address)", token, token)
    return token


# ------------------------------------------------------------------------------------------------- building


def _is_ipv4(host: str) -> bool:
    try:
        return isinstance(ipaddress.ip_address(host), ipaddress.IPv4Address)
    except ValueError:
        return False


async def _in_a_daemon_thread(fn):
    """``fn()`` in a daemon thread of its own, awaited. Not the loop's executor: a name lookup that hangs must not
    hold the process at exit (``asyncio.run`` joins the executor's threads), and a result that comes after the
    waiter is gone (the daemon stopped) is closed, never adopted."""
    loop = asyncio.get_running_loop()
    future = loop.create_future()

    def settle(outcome, value):
        if future.cancelled():
            if outcome == "result":
                value.close()
            return
        (future.set_result if outcome == "result" else future.set_exception)(value)

    def work():
        try:
            outcome, value = "result", fn()
        except BaseException as exc:  # handed to the waiter
            outcome, value = "error", exc
        try:
            loop.call_soon_threadsafe(settle, outcome, value)
        except RuntimeError:  # the loop is closed: the daemon is gone
            if outcome == "result":
                value.close()

    threading.Thread(target=work, name="streamer-resolve", daemon=True).start()
    return await future


def build_session(config: DaemonConfig, several: bool | None = None) -> tuple[LiveSession, dict]:
    """The session for a config: each performer's pipeline (with its rig's solver), the outputs, and the recorders
    ({RecorderOutput: Recorder}) the pump writes. ``several``: the performers are some of several (a worker's share,
    ``serve --workers``); default: more than one."""
    setups = [build_performer(config, p) for p in config.performer_configs()]
    several = len(setups) > 1 if several is None else several
    outputs = []
    for text in config.osc_out:
        destination = parse_destination(text, "osc_out")
        performers = None if destination.performer is None else (destination.performer,)
        # IPv6's datagrams carry 20 bytes less in one Ethernet frame. Only an IPv4 address is sure to go out over
        # IPv4 (a name goes wherever it resolves, IPv6 where it has no IPv4 address: sinks.UdpTransport).
        largest = osc.MAX_DATAGRAM if _is_ipv4(destination.host) else osc.MAX_DATAGRAM_IPV6
        outputs.append(OscOutput(f"osc {destination.address}", (destination.host, destination.port), setups,
                                 several, performers, destination.max_rate, destination.layout, destination.prefix,
                                 largest))
    for kind, texts in (("vmc_out", config.vmc_out), ("livelink_out", config.livelink_out)):
        for text in texts:
            destination = parse_destination(text, kind)
            setup = _one_performer(destination, setups, text, kind)
            if kind == "vmc_out":
                blend_map = (load_vmc_map(config.vmc_map, setup.channels) if config.vmc_map
                             else BlendMap.identity(setup.channels))
                style = destination.names or ("vrm" if config.vmc_map and is_shipped_map(config.vmc_map) else "map")
                outputs.append(VmcOutput(f"vmc {destination.address}", (destination.host, destination.port),
                                         blend_map, setup.name, setup.units, setup.pipeline.neutral,
                                         destination.max_rate, destination.max_bundle, style))
            else:
                arkit = load_vmc_map(config.vmc_map or "arkit52", setup.channels).select(ARKIT_52)
                device = str(uuid.uuid5(uuid.NAMESPACE_URL, f"streamer:{setup.name}"))  # stable across restarts
                # The subject Unreal lists: "streamer" for the only performer (a name to look for that does not
                # change with the calibration file's), the performer's name among several.
                subject = destination.subject or (setup.name if several else livelink.DEFAULT_SUBJECT)
                outputs.append(LiveLinkOutput(f"livelink {destination.address}", (destination.host, destination.port),
                                              arkit, setup.name, subject, device, destination.fps,
                                              destination.max_rate))
    recorders = {}
    if config.record is not None:
        for setup in setups:
            path = Path(str(config.record).replace("{performer}", setup.name))
            output = RecorderOutput(f"recorder {path}", path, setup.name)
            recorders[output] = Recorder(path, setup.markers, setup.units)
            outputs.append(output)
    session = LiveSession(setups, outputs, input_backlog=config.input_backlog, allow_from=config.allow_from,
                          client_queue=config.client_queue, max_clients=config.max_clients,
                          log_interval=config.log_interval, several=several)
    return session, recorders


def _one_performer(destination, setups, text: str, kind: str) -> PerformerSetup:
    """The performer a one-face output (VMC, Live Link) drives; it needs the rig's channels."""
    by_name = {s.name: s for s in setups}
    if destination.performer is None and len(setups) > 1:
        raise UsageError(f"{kind} {text}: with several performers, say whose face it drives "
                         f"(?performer=NAME; one of {', '.join(by_name)})")
    setup = by_name[destination.performer] if destination.performer else setups[0]
    if not setup.channels:
        raise UsageError(f"{kind} {text}: {kind.split('_')[0].upper()} needs muscle channels, and {setup.name} "
                         f"has no rig (give --rig)")
    return setup


def build_performer(config: DaemonConfig, performer) -> PerformerSetup:
    """One performer's pipeline (with the rig's solver when it has a rig), preview mesh, regions and units."""
    from streamer.core.pipeline import Pipeline, check_region
    from streamer.errors import UsageError
    from streamer.formats.calibration import load_calibration

    calibration = load_calibration(performer.calibration)
    region_rates = {**config.region_rates, **performer.region_rates}
    for region in region_rates:       # checked before the rig loads: a typo is said at once, with where it was set
        try:
            check_region(calibration, region)
        except UsageError as exc:
            raise UsageError(f"{performer.name}: region_rates (--region-rate or the config's region_rates): "
                             f"{exc}") from None
    rig_name = performer.rig or config.rig
    if rig_name is None and calibration.rig_adaptation is not None:
        rig_name = calibration.rig_adaptation.rig  # the rig the calibration was adapted for
        log.info("%s: rig %s (the one its calibration was adapted for)", performer.name, rig_name)
    if rig_name == "none":
        rig_name = None
    solver = mesh = None
    if rig_name is not None:
        solver, mesh = build_solver(rig_name, calibration, intact=config.intact)
    rate = config.rate if performer.rate is None else performer.rate
    pipeline = Pipeline(calibration, rate=rate, region_rates=region_rates or None, stats=config.stats,
                        stats_time_constant=config.stats_time_constant, solver=solver)
    for name, value in {**config.params, **performer.params}.items():
        pipeline.set_param(name, value)
    regions: dict[str, list[str]] = {}
    for marker, region in zip(calibration.markers, calibration.regions or ()):
        if region:
            regions.setdefault(region, []).append(marker)
    subject = performer.subject or (performer.name if config.performers else None)
    return PerformerSetup(performer.name, pipeline, subject, mesh, regions, calibration.units)


def build_pipeline(config: DaemonConfig):
    """The only performer's pipeline, preview mesh, regions and units (for tools and tests)."""
    setup = build_performer(config, config.performer_configs()[0])
    return setup.pipeline, setup.mesh, setup.regions, setup.units


def build_solver(rig_name: str, calibration, intact: bool = False):
    """The rig's contraction solver for this calibration (the rig adapted to the performer when the calibration
    holds an adaptation for it; with ``intact``, its results scaled back where they would tear the face), and the
    preview mesh (see :mod:`formats.wire`)."""
    from streamer.core.adaptation import performer_rig
    from streamer.core.solve import ContractionSolver
    from streamer.rigs import load_rig

    rig, status = performer_rig(load_rig(rig_name), calibration.rig_adaptation)
    log.info("rig %s: %s", rig.name, status)
    scaled = rig.meta.get("adapted", {}).get("intact_scaled")
    if scaled:
        log.info("rig %s: the adaptation's corrections of %s scaled back so that each alone keeps the face intact",
                 rig.name, ", ".join(f"{name} (to {share:.0%})" for name, share in scaled.items()))
    solver = ContractionSolver(rig, calibration.markers, calibration.neutral)
    mesh = preview_mesh(rig, calibration, solver)
    if intact:
        from streamer.core.intact import IntactSolver
        from streamer.faces import intact_limiter

        limiter = intact_limiter(rig)
        # Once at rest (intact), so that what the first check builds (the whole face's sums) is built before the
        # first frame rather than on it.
        limiter.limit(limiter.rest)
        solver = IntactSolver(solver, limiter)
    return solver, mesh


def preview_mesh(rig, calibration, solver=None) -> dict:
    """The hello's mesh: rest vertices, triangles, each muscle's displacement per unit contraction on the rest face
    (the rig's summed model), the jaw's hinge, range and weights, the vertices' colours (skin, eyes), and a
    similarity transform from the calibration's head frame onto the rig, so the markers can be drawn over the face:
    the similarity part of the solver's registration, or a least-squares fit over the markers both know. With a
    solver, also the marker view's warp (``warp``, for the markers ``warp_markers`` of the calibration's) and the
    solver's registration (``registration``: its neutral and Jacobians carry those markers onto the rig)."""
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
    mesh = {"vertices": rig.vertices, "triangles": rig.triangles, "basis": field.directions, "jaw": jaw,
            "to_mesh": to_mesh}
    if jaw is not None:
        jaw["range"] = (rig.jaw.low, rig.jaw.high)
    from streamer.faces import rig_colors, skin_checker

    mesh["colors"] = rig_colors(rig)
    mesh["checker"] = skin_checker(rig)     # the page holds its faces intact as the offline pictures do
    if registration is not None:
        # The marker view (streamer.core.warp): the page warps the mesh through the markers carried into the rig by
        # the solver's registration, as the solve carries them, so the markers sit on both faces.
        from streamer.core.warp import marker_warp

        mesh["warp"] = marker_warp(rig, solver.surface.names, solver.marker_set)
        mesh["warp_markers"] = np.flatnonzero(solver.used)
        mesh["registration"] = registration
    return mesh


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


def make_daemon(config: DaemonConfig):
    """The daemon for a config: this process alone (:class:`Daemon`), or the front of several worker processes
    (:class:`streamer.workers.FrontDaemon`) when ``workers`` asks for more than one and there are performers to
    share."""
    from streamer.core.cores import usable_cores
    from streamer.live.config import worker_count

    if worker_count(config, usable_cores()) > 1:
        from streamer.workers import FrontDaemon

        return FrontDaemon(config)
    return Daemon(config)


async def serve_async(config: DaemonConfig, on_ready=None, install_signals: bool = True) -> Daemon:
    """Run the daemon until SIGINT/SIGTERM (or :meth:`Daemon.request_stop`), then stop it cleanly."""
    daemon = make_daemon(config)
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

