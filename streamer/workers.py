"""``serve --workers N``: the performers split among N frame-path processes that the daemon starts itself.

One process carries every performer otherwise: at about a quarter of a millisecond a frame (decode, pipeline with
the muscle solve, encode, send), sixteen performers at 240 Hz are a whole core, and the last performer of a
capture tick waits for the fifteen before it. With workers, the work of a tick runs on every core at once.

* The **front** (:class:`FrontDaemon`, this process) binds what the user named: the OSC input and the page's
  HTTP port, and runs the capture source (NatNet, QTM). It is only a pump: each datagram is routed by its address
  (:class:`streamer.live.router.Router`) and forwarded, unchanged, with its sender's address and the time it was
  read (:mod:`streamer.formats.forward`), over an AF_UNIX datagram socket pair to the worker that serves its
  performer; each capture frame is cut into one frame per worker (its performers' subjects). What no worker would
  take is refused and counted here, once. The page and ``/status`` are served here: ``/status`` merges every
  worker's; ``/stream`` is relayed to the worker that serves the client's performer (:mod:`streamer.web.relay`).
* Each **worker** (:func:`worker_main`, ``python -m streamer.workers``) is an ordinary
  :class:`~streamer.daemon.Daemon` and :class:`~streamer.live.session.LiveSession` for its share: it reads the
  channel instead of a UDP socket, and sends its outputs (OSC, VMC, Live Link, its recorder) straight to their
  destinations. So the sender's identity, frame order, allow-from rules and the end-to-end latency are the real
  sender's, and the frame path's code is the single process's.
* A worker that exits is logged, shown in ``/status`` (``workers``) and started again after a pause that doubles
  from :data:`RESTART_DELAYS` [0] to [1] seconds; its performers' datagrams meanwhile are counted as
  ``worker_down``. Stopping the front stops the workers (SIGTERM, then SIGKILL after :data:`STOP_TIMEOUT_S`); a
  front that dies however it dies closes each worker's standard input, and a worker stops when its input closes.
"""

from __future__ import annotations

import asyncio
import dataclasses
import gc
import json
import logging
import os
import pickle
import signal
import socket
import sys
import time

from streamer.core.cores import usable_cores
from streamer.errors import UsageError
from streamer.formats import forward
from streamer.live import access
from streamer.live.config import DaemonConfig, format_hostport, parse_destination, parse_hostport, worker_count
from streamer.live.router import Router, merge_status, split_performers
from streamer.sources import drain, open_udp

log = logging.getLogger("streamer.daemon")

#: How long a worker may take to build its pipelines and warm its kernels before the front gives up on it.
STARTUP_TIMEOUT_S = 180.0
#: A worker that exits is started again after this pause, doubled after each restart that did not last
#: :data:`STABLE_AFTER_S`, up to the second figure.
RESTART_DELAYS = (0.5, 5.0)
STABLE_AFTER_S = 10.0
#: SIGTERM to a worker, then this long before SIGKILL.
STOP_TIMEOUT_S = 5.0
#: The front's send buffer towards each worker (bytes): what it may hold while a worker is busy (at 240 Hz and eight
#: performers, a few hundred milliseconds of frames, beyond which the worker's own backlog rule would drop them).
CHANNEL_SNDBUF = 4 << 20
READ_BATCH = 512


class Worker:
    """One worker as the front sees it."""

    def __init__(self, index: int, performers: list[str], config: DaemonConfig):
        self.index = index
        self.performers = performers
        self.config = config
        self.proc = None
        self.channel: socket.socket | None = None
        self.ws: str | None = None
        self.state = "starting"
        self.restarts = 0
        self.last_exit: int | None = None
        self.started = 0.0
        self.delay = RESTART_DELAYS[0]

    def describe(self) -> dict:
        return {"index": self.index, "performers": list(self.performers), "state": self.state,
                "pid": None if self.proc is None else self.proc.pid, "restarts": self.restarts,
                "last_exit": self.last_exit}


def worker_configs(config: DaemonConfig, workers: int) -> list[DaemonConfig]:
    """Each worker's config: its share of the performers, the outputs that serve them, no page of its own on the
    user's port (one on loopback that only the front's relay uses), no capture source (the front's)."""
    several = len(config.performers) > 1
    for kind, texts in (("vmc_out", config.vmc_out), ("livelink_out", config.livelink_out)):
        for text in texts:
            if parse_destination(text, kind).performer is None and several:
                raise UsageError(f"{kind} {text}: with several performers, say whose face it drives "
                                 f"(?performer=NAME; one of {', '.join(config.performer_names)})")
    out = []
    for share in split_performers(list(config.performer_names), workers):
        def keep(texts, kind):
            return tuple(t for t in texts if parse_destination(t, kind).performer in (None, *share))

        out.append(dataclasses.replace(
            config, performers=tuple(p for p in config.performers if p.name in share),
            osc_out=keep(config.osc_out, "osc_out"), vmc_out=keep(config.vmc_out, "vmc_out"),
            livelink_out=keep(config.livelink_out, "livelink_out"), input=None, input_units=None, input_axes=None,
            label_separator=None, ws="127.0.0.1:0", allowed_hosts=(), allowed_origins=(), workers=1,
            osc_in="127.0.0.1:0"))
    return out


class FrontDaemon:
    """The front of ``serve --workers N`` (see the module docstring); the same life cycle as
    :class:`~streamer.daemon.Daemon`: :meth:`start`, :meth:`request_stop`, :meth:`wait_stopped`, :meth:`stop`."""

    def __init__(self, config: DaemonConfig, cores: int | None = None):
        self.config = config
        count = worker_count(config, cores or usable_cores())
        configs = worker_configs(config, count)
        self.workers = [Worker(k, [p.name for p in c.performers], c) for k, c in enumerate(configs)]
        owners = {name: w.index for w in self.workers for name in w.performers}
        owners = {name: owners[name] for name in config.performer_names}  # the daemon's order of performers
        subjects = {(p.subject or p.name): p.name for p in config.performers}
        self.router = Router(owners, subjects, [() for _ in self.workers], allow_from=config.allow_from,
                             log_interval=config.log_interval)
        self.max_clients = config.max_clients
        self.listening: dict[str, str] = {}
        self.control_token: str | None = None
        self.web_token = access.new_token()  # the workers' pages give control only to the front's relay
        self.source = None
        self._conversion = None
        self._sock = None
        self._web = None
        self._switch_interval = None
        self._tasks: list[asyncio.Task] = []
        self._stopped = asyncio.Event()
        self._stopping = False
        self._started_ns = time.perf_counter_ns()

    # The counters the page server reports into (as it does into a session).
    def reject(self, reason: str, text: str) -> None:
        self.router.reject(reason, text)

    def kind_log(self, kind: str, text: str, level: int = logging.WARNING, exc_info=None) -> None:
        self.router.kind_log(kind, text, level, exc_info)

    # ---------------------------------------------------------------------------------------- life cycle

    async def start(self) -> dict:
        from streamer.daemon import REALTIME_PRIORITY, control_token_for

        from streamer.formats.calibration import load_calibration

        config = self.config
        # Every calibration read here first: a bad file is the same one-line error, before any worker is started.
        self._units = {load_calibration(p.calibration).units for p in config.performers}
        host, port = parse_hostport(config.osc_in, "osc_in")
        self._sock = open_udp(host, port)
        self.listening["osc_in"] = format_hostport(host, self._sock.getsockname()[1])
        hosts = [host] + ([parse_hostport(config.ws, "ws")[0]] if config.ws is not None else [])
        self.control_token = control_token_for(config, hosts)
        self.router.control_token = self.control_token
        if config.input is not None:
            self._conversion = self._source_conversion()
        try:
            await asyncio.gather(*(self._spawn(w) for w in self.workers))
        except BaseException:
            await self._stop_workers()
            self._sock.close()
            self._sock = None
            raise
        for worker in self.workers:
            self._tasks.append(asyncio.create_task(self._watch(worker)))
        if config.ws is not None:
            await self._start_ws()
        if config.realtime:
            # One step above the workers' frame paths: the front's work per datagram is a few microseconds, and a
            # worker busy with its batch must not hold back the datagrams of every other worker (at equal SCHED_RR
            # priority a waking process waits for the running one to block).
            self._raise_priority(REALTIME_PRIORITY + 1)
        loop = asyncio.get_running_loop()
        loop.add_reader(self._sock.fileno(), self._on_readable)
        if config.input is not None:
            self._start_source()
        self._tasks.append(asyncio.create_task(self._every(config.status_interval, self.log_status)))
        for name in ("osc_in", "ws"):
            if name in self.listening:
                log.info("listening %s on %s", name, self.listening[name])
        for worker in self.workers:
            log.info("worker %d (pid %d): %s", worker.index, worker.proc.pid, ", ".join(worker.performers))
        if self.control_token is not None:
            self.listening["control"] = "token required"
        gc.collect()
        gc.freeze()
        return {**self.listening, **({"control_token": self.control_token} if self.control_token else {})}

    def _raise_priority(self, priority: int) -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(priority))
        except (OSError, AttributeError) as exc:
            log.warning("realtime: the front stays at normal priority (%s)", exc)

    def _source_conversion(self):
        from streamer.capture.convert import default_conversion
        from streamer.capture.spec import parse_input

        spec = parse_input(self.config.input)
        units = set(self._units)
        if len(units) > 1:
            raise UsageError(f"the performers' calibrations are in different units ({', '.join(sorted(units))}); "
                             f"one capture source needs them in one")
        return default_conversion(spec.kind, units.pop(), self.config.input_units, self.config.input_axes)

    def _start_source(self) -> None:
        """The capture source runs here, once (one client of the capture system, one decode of each packet); each
        worker gets its performers' subjects of every frame."""
        from streamer.capture.sources import NatNetSource, QtmSource
        from streamer.capture.spec import parse_input

        spec = parse_input(self.config.input)
        name = spec.url
        router = self.router

        def on_frame(frame, arrival_ns: int) -> None:
            try:
                for index, share in router.split_capture(frame, name):
                    self._forward(index, forward.encode_capture(share, arrival_ns))
            except Exception as exc:  # a bug: never let it end the source (it would stop reading)
                router.rejected["internal_error"] += 1
                router.kind_log("internal_error", f"{name}: frame {frame.number}: {exc!r}", logging.ERROR,
                                exc_info=True)

        if spec.kind == "natnet":
            self.source = NatNetSource(spec, on_frame)
        else:
            logging.getLogger("qtm_rt").setLevel(logging.CRITICAL)
            subjects = [p.subject or p.name for p in self.config.performers]
            self.source = QtmSource(spec, on_frame, separator=self.config.label_separator or "_", subjects=subjects)
        self.listening["input"] = name

        def crashed(exc: BaseException) -> None:
            router.rejected["internal_error"] += 1
            log.error("input %s stopped on an internal error; starting it again", name, exc_info=exc)

        self._tasks.append(asyncio.create_task(self.source.run_supervised(crashed)))
        log.info("input %s: %s, axes %s, to %s (connecting; retried until it answers)", name,
                 self._conversion.units, self._conversion.axes, self._conversion.target_units)

    async def _start_ws(self) -> None:
        from streamer.daemon import WEB_REALTIME_PRIORITY
        from streamer.web.relay import RelayWebServer
        from streamer.web.server import start_web

        config = self.config
        loop = asyncio.get_running_loop()
        self._web = RelayWebServer(self, config.ws, loop, config.allowed_hosts, config.allowed_origins,
                                   self.control_token, WEB_REALTIME_PRIORITY if config.realtime else None,
                                   config.client_timeout)
        self.listening["ws"], self._switch_interval = await start_web(self._web)

    def request_stop(self) -> None:
        self._stopped.set()

    async def wait_stopped(self) -> None:
        await self._stopped.wait()

    async def stop(self) -> None:
        if self._stopping:
            return
        self._stopping = True
        loop = asyncio.get_running_loop()
        if self._sock is not None:
            loop.remove_reader(self._sock.fileno())
            self._sock.close()
        if self.source is not None:
            self.source.stop()
        for task in self._tasks:
            task.cancel()
        if self._web is not None:
            from streamer.web.server import stop_web

            await stop_web(self._web, self._switch_interval)
        await self._stop_workers()
        self.log_status()
        self._stopped.set()

    async def _stop_workers(self) -> None:
        async def stop_one(worker):
            proc = worker.proc
            worker.state = "stopped"
            if proc is not None and proc.returncode is None:
                try:
                    proc.send_signal(signal.SIGTERM)
                    await asyncio.wait_for(proc.wait(), STOP_TIMEOUT_S)
                except ProcessLookupError:
                    pass
                except asyncio.TimeoutError:
                    log.warning("worker %d did not stop within %g s: killed", worker.index, STOP_TIMEOUT_S)
                    proc.kill()
                    await proc.wait()
            if proc is not None and proc.stdin is not None:
                proc.stdin.close()
            if worker.channel is not None:
                worker.channel.close()
                worker.channel = None

        self._stopping = True
        await asyncio.gather(*(stop_one(w) for w in self.workers))

    async def _every(self, seconds: float, action) -> None:
        while True:
            await asyncio.sleep(seconds)
            try:
                action()
            except Exception:
                log.exception("periodic task failed")

    # ---------------------------------------------------------------------------------------- workers

    async def _spawn(self, worker: Worker) -> None:
        """Start ``worker`` and wait until it is ready (its pipelines built, its kernels warm)."""
        front_end, worker_end = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            front_end.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, CHANNEL_SNDBUF)
            front_end.setblocking(False)
            spec = {"config": worker.config, "index": worker.index, "channel_fd": worker_end.fileno(),
                    "web_token": self.web_token, "control_token": self.control_token,
                    "performers": list(self.config.performer_names),
                    "source": _source_url(self.config.input) if self.config.input else None,
                    "conversion": self._conversion, "log_level": logging.getLogger().getEffectiveLevel()}
            env = dict(os.environ)
            env.setdefault("OPENBLAS_NUM_THREADS", "1")  # each worker is one frame path on one core
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "streamer.workers", stdin=asyncio.subprocess.PIPE,
                stdout=asyncio.subprocess.PIPE, pass_fds=(worker_end.fileno(),), start_new_session=True, env=env)
        except BaseException:
            front_end.close()
            worker_end.close()
            raise
        worker_end.close()
        worker.proc = proc
        worker.state = "starting"
        try:
            proc.stdin.write(pickle.dumps(spec))
            await proc.stdin.drain()
            line = await asyncio.wait_for(proc.stdout.readline(), STARTUP_TIMEOUT_S)
        except (asyncio.TimeoutError, OSError) as exc:
            proc.kill()
            await proc.wait()
            front_end.close()
            raise UsageError(f"worker {worker.index} ({', '.join(worker.performers)}) did not start: {exc!r}") \
                from None
        if not line:
            code = await proc.wait()
            front_end.close()
            raise UsageError(f"worker {worker.index} ({', '.join(worker.performers)}) exited with status {code} "
                             f"before it was ready (its error is logged above)")
        ready = json.loads(line)
        worker.channel = front_end
        worker.ws = ready["ws"]
        worker.started = time.monotonic()
        worker.state = "running"
        self.router.outputs[worker.index] = frozenset(ready["outputs"])

    async def _watch(self, worker: Worker) -> None:
        """Restart ``worker`` whenever it exits, until the daemon stops."""
        while True:
            code = await worker.proc.wait()
            if self._stopping:
                return
            worker.last_exit = code
            worker.restarts += 1
            worker.state = "restarting"
            worker.ws = None
            if worker.channel is not None:
                worker.channel.close()
                worker.channel = None
            if time.monotonic() - worker.started >= STABLE_AFTER_S:
                worker.delay = RESTART_DELAYS[0]
            log.error("worker %d (%s) exited with status %s; starting it again in %.1f s (restart %d)",
                      worker.index, ", ".join(worker.performers), code, worker.delay, worker.restarts)
            while not self._stopping:
                await asyncio.sleep(worker.delay)
                worker.delay = min(RESTART_DELAYS[1], worker.delay * 2)
                try:
                    await self._spawn(worker)
                except (UsageError, OSError) as exc:
                    log.error("%s; trying again in %.1f s", exc, worker.delay)
                    worker.state = "restarting"
                    continue
                log.info("worker %d (pid %d) running again: %s", worker.index, worker.proc.pid,
                         ", ".join(worker.performers))
                break

    def worker_ws(self, performer: str) -> str | None:
        """The page server of ``performer``'s worker (None: not running now)."""
        index = self.router.owners.get(performer)
        return None if index is None else self.workers[index].ws

    # ---------------------------------------------------------------------------------------- forwarding

    def _forward(self, index: int, message: bytes, records: int = 1) -> None:
        """Send one channel message (of ``records`` records) to worker ``index``; what cannot go is counted, a
        record each: ``worker_down`` (not running: starting again) or ``worker_busy`` (behind by more than the
        channel holds, where its own backlog rule would drop the oldest anyway)."""
        channel = self.workers[index].channel
        if channel is None:
            self.router.reject("worker_down", f"worker {index} is not running; its performers' input is dropped "
                                              f"until it is back", records)
            return
        try:
            channel.send(message)
        except BlockingIOError:
            self.router.reject("worker_busy", f"worker {index} is behind by more than its channel holds; dropped",
                               records)
        except OSError as exc:
            self.router.reject("worker_down", f"worker {index}: {exc}", records)

    def _on_readable(self) -> None:
        try:
            batch = drain(self._sock, READ_BATCH)
        except OSError as exc:
            self.router.kind_log("socket", f"reading the input socket failed: {exc}")
            return
        route, encode = self.router.route, forward.encode_osc
        # Everything of this read that is one worker's goes in one channel message (packed up to a size): one
        # wake-up of the worker, and a capture tick's performers in one of its batches.
        records: dict[int, list[bytes]] = {}
        for datagram in batch:
            try:
                for index, data in route(datagram.data, datagram.peer):
                    records.setdefault(index, []).append(encode(data, datagram.peer, datagram.arrival_ns))
            except Exception as exc:  # a bug: this datagram is lost, counted and logged; the next is routed
                self.router.rejected["internal_error"] += 1
                self.router.kind_log("internal_error", f"routing a datagram: {exc!r}", logging.ERROR, exc_info=True)
        for index, pending in records.items():
            for message, count in forward.pack(pending):
                self._forward(index, message, count)

    # ---------------------------------------------------------------------------------------- status

    def front_status(self) -> dict:
        """What the front itself knows (called on its loop): its counters, the workers, the source, the ports."""
        sources = {}
        if self.source is not None:
            sources[self.source.spec.url] = self.source.describe()
        return {"frames_in": self.router.frames_in, "rejected": dict(self.router.rejected),
                "uptime_s": round((time.perf_counter_ns() - self._started_ns) * 1e-9, 3),
                "workers": [w.describe() for w in self.workers],
                "workers_ws": [w.ws for w in self.workers], "sources": sources, "listening": dict(self.listening),
                "performers": list(self.config.performer_names)}

    def status_from(self, worker_docs) -> dict:
        return merge_status(self.front_status(), worker_docs)

    def log_status(self) -> None:
        s = self.front_status()
        states = ", ".join(f"{w['index']}: {w['state']} ({w['restarts']} restarts)" for w in s["workers"])
        log.info("front: %d frames for no performer; refused here %s; workers %s", s["frames_in"],
                 json.dumps(s["rejected"]), states)


def _source_url(text: str) -> str:
    from streamer.capture.spec import parse_input

    return parse_input(text).url


# ------------------------------------------------------------------------------------------------- a worker


def worker_main() -> int:
    """A worker process: its spec (pickled by the front) on standard input, then runs until SIGTERM or until
    standard input closes (the front is gone)."""
    spec = pickle.load(sys.stdin.buffer)
    index = spec["index"]
    logging.basicConfig(level=spec["log_level"], stream=sys.stderr,
                        format=f"%(asctime)s %(levelname)s %(name)s [worker {index}]: %(message)s")
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the front decides when its workers stop
    from streamer.commands._common import invoke
    from streamer.core.compiled import warm_up
    from streamer.live import outputs

    def run():
        warm_up()
        outputs.warm_up()
        channel = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM, fileno=spec["channel_fd"])
        asyncio.run(_run_worker(spec, channel))
        return 0

    return invoke("serve (worker)", run)


async def _run_worker(spec: dict, channel: socket.socket) -> None:
    from streamer.daemon import Daemon, build_session

    config = dataclasses.replace(spec["config"], control_token=spec["control_token"] or "off")
    session, recorders = build_session(config, several=True)
    session.performer_names = list(spec["performers"])  # the page's picker lists every performer of the daemon
    daemon = Daemon(config, session, recorders, channel=channel, web_token=spec["web_token"],
                    source_name=spec["source"], conversion=spec["conversion"])
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGTERM, daemon.request_stop)

    def front_gone() -> None:
        try:
            data = os.read(0, 4096)
        except OSError:
            data = b""
        if not data:
            loop.remove_reader(0)
            daemon.request_stop()

    try:
        listening = await daemon.start()
        loop.add_reader(0, front_gone)
        print(json.dumps({"event": "worker_ready", "ws": listening["ws"],
                          "outputs": [o.name for o in session.outputs]}), flush=True)
        await daemon.wait_stopped()
    finally:
        await daemon.stop()


if __name__ == "__main__":
    sys.exit(worker_main())
