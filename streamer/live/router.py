"""Which worker a datagram or a capture frame belongs to (``serve --workers N``). Sans-I/O.

With workers, the daemon's front process reads the input socket and the capture source, and each worker process
runs a :class:`~streamer.live.session.LiveSession` for its share of the performers. The :class:`Router` decides,
per datagram, which worker(s) get it, and refuses (and counts, with the session's reasons and texts) what no
worker would take, so that a datagram for no performer is counted once, in the front, exactly as a single
process counts it:

* a sender outside ``allow_from``: ``forbidden_sender`` (the workers never see it);
* ``/mocap/NAME/frame`` and ``/mocap/NAME/markers``: NAME's worker, the datagram unchanged (the fast path: only
  the address is read); any other ``/mocap/...``: ``unknown_address``;
* a control request naming a performer (``/streamer/NAME/...``): that performer's worker; a rate for everyone:
  every worker (after the front checks the value, so a bad one is refused once, not once per worker);
  ``/streamer/output``: every worker that has that output; a request that names no performer and is not a rate:
  ``bad_control``, as the session refuses it among several performers; a missing or wrong control token:
  ``bad_token``;
* a datagram that is not OSC: its codec reason (``malformed``, ...); a bundle is split into one datagram per
  message, each routed on its own (a worker gets exactly the messages that are its performers').

Whatever the router forwards, the worker's session checks again (the same allow-from rules, the token, the frame
order of that sender): the router only has to be right about where things go.
"""

from __future__ import annotations

import collections
import logging
import struct

from streamer.core.frames import CaptureFrame
from streamer.core.pipeline import check_rate
from streamer.errors import OscRejected, UsageError
from streamer.formats import osc
from streamer.live import controls
from streamer.live.access import SenderFilter, parse_networks, token_matches
from streamer.live.config import format_hostport
from streamer.live.telemetry import KindLog, fault_key

log = logging.getLogger("streamer.daemon")


class Router:
    """Routes by performer.

    Args:
        owners: {performer name: worker index}, in the daemon's order of performers.
        subjects: {capture subject: performer name}.
        outputs: per worker, the names of the outputs it runs.
        allow_from, control_token, log_interval: as the session's.
    """

    def __init__(self, owners: dict, subjects: dict, outputs, *, allow_from=("127.0.0.0/8", "::1/128"),
                 control_token: str | None = None, log_interval: float = 10.0, clock=None):
        self.owners = dict(owners)
        self.workers = max(self.owners.values()) + 1
        self.outputs = [frozenset(names) for names in outputs]
        self.subjects = {subject: self.owners[name] for subject, name in subjects.items()}
        self._subject_performer = dict(subjects)
        self._by_address = {}
        for name, worker in self.owners.items():
            self._by_address[f"/mocap/{name}/frame"] = worker
            self._by_address[f"/mocap/{name}/markers"] = worker
        networks = allow_from if allow_from and not isinstance(allow_from[0], str) else parse_networks(allow_from)
        self.sender_filter = SenderFilter(networks)
        self.control_token = control_token
        self.kind_log = KindLog(log, log_interval, **({} if clock is None else {"clock": clock}))
        self.frames_in = 0
        self.rejected: collections.Counter = collections.Counter()

    def reject(self, reason: str, text: str, count: int = 1, key: str | None = None) -> None:
        self.rejected[reason] += count
        self.kind_log(reason, text, key=key)

    # -------------------------------------------------------------------------------------------- OSC

    def route(self, data: bytes, peer) -> list[tuple[int, bytes]]:
        """``[(worker, datagram), ...]`` to forward for a datagram ``data`` from ``peer`` (empty: refused and
        counted here)."""
        if not self.sender_filter.allows(peer[0]):
            self.reject("forbidden_sender", f"from {_who(peer)}: not in allow_from")
            return []
        if data[:7] == b"/mocap/":
            end = data.find(b"\0", 7)
            worker = self._by_address.get(data[:end].decode("latin-1")) if end > 0 else None
            if worker is not None:
                return [(worker, data)]
        try:
            messages = osc.parse_datagram(data)
        except OscRejected as exc:
            self.reject(exc.reason, f"from {_who(peer)}: {exc}")
            return []
        if len(messages) == 1:
            return [(worker, data) for worker in self._message_workers(messages[0], peer)]
        out = []
        for message in messages:  # a bundle: each message on its own, in order
            workers = self._message_workers(message, peer)
            if workers:
                try:
                    encoded = osc.encode_message(message.address, message.types, message.args)
                except (ValueError, struct.error, OverflowError) as exc:
                    # Not re-encodable as parsed: this message refused, its neighbours in the bundle still go.
                    self.reject("bad_types", f"from {_who(peer)}: {message.address}: {exc}")
                    continue
                out.extend((worker, encoded) for worker in workers)
        return out

    def _message_workers(self, message, peer) -> list[int]:
        address = message.address
        worker = self._by_address.get(address)
        if worker is not None:
            return [worker]
        try:
            if address.startswith("/mocap/"):
                self.frames_in += address.endswith("/frame")
                raise OscRejected("unknown_address", "no performer sends here; performers send to /mocap/NAME/frame "
                                                     f"with NAME one of {', '.join(self.owners)}", address)
            bare, token = controls.split_token(message, self.control_token is not None)
            request = controls.from_osc(bare)
        except OscRejected as exc:
            self.reject(exc.reason, f"from {_who(peer)}: {exc}")
            return []
        if not token_matches(token, self.control_token):
            self.reject("bad_token", f"{request.type} from {_who(peer)}: the control token is missing or wrong")
            return []
        try:
            return self.request_workers(request)
        except UsageError as exc:
            self.reject("bad_control", f"{request.type} from osc {_who(peer)}: {exc}", key=fault_key("bad_control", str(exc)))
            return []

    def request_workers(self, request) -> list[int]:
        """The workers a control request goes to (raises UsageError for one no worker can take). The relay asks it
        too, for a page's ``set_output``."""
        if request.performer is not None:
            if request.performer not in self.owners:
                raise UsageError(f"no performer named {request.performer!r}; performers: {', '.join(self.owners)}")
            return [self.owners[request.performer]]
        if isinstance(request, controls.SetOutput):
            workers = [w for w, names in enumerate(self.outputs) if request.name in names]
            if not workers:
                every = sorted(set().union(*self.outputs))
                raise UsageError(f"no output named {request.name!r}; outputs: {', '.join(every) or 'none'}")
            return workers
        if isinstance(request, controls.SetRate):
            check_rate(request.value)  # refused once here rather than once by every worker
            return list(range(self.workers))
        raise UsageError(f"{request.type}: name the performer (one of {', '.join(self.owners)})")

    # -------------------------------------------------------------------------------------------- capture

    def split_capture(self, frame: CaptureFrame, source: str) -> list[tuple[int, CaptureFrame]]:
        """The frame cut into one frame per worker (its performers' subjects only); a subject no performer is bound
        to is counted once a frame, as the session counts it."""
        self.frames_in += 1
        shares: dict[int, dict] = {}
        unbound = []
        for subject, markers in frame.subjects.items():
            worker = self.subjects.get(subject)
            if worker is None:
                unbound.append(subject)
            else:
                shares.setdefault(worker, {})[subject] = markers
        if unbound:
            bound = ", ".join(f"{p}={s}" for s, p in self._subject_performer.items())
            self.reject("unknown_subject", f"{source}: no performer is bound to subject(s) {', '.join(unbound)} "
                                           f"(performers: {bound})")
        return [(worker, CaptureFrame(frame.number, frame.time, subjects)) for worker, subjects in
                sorted(shares.items())]


def _who(peer) -> str:
    return format_hostport(*peer[:2]) if peer else "?"


def split_performers(names, workers: int) -> list[list[str]]:
    """Performers dealt to ``workers`` workers in turn (alice, bob, carol, dave over 2: [alice, carol], [bob,
    dave]): every worker gets as many as the others, give or take one."""
    shares = [[] for _ in range(min(workers, len(names)))]
    for k, name in enumerate(names):
        shares[k % len(shares)].append(name)
    return shares


# ------------------------------------------------------------------------------------------------- /status


def merge_status(front: dict, workers) -> dict:
    """One /status for the daemon from the front's own (:meth:`streamer.workers.FrontDaemon.front_status`) and each
    worker's (None: that worker did not answer): every performer, every counter summed (what the front refused
    included), the outputs merged by name, and ``workers`` (each one's state, restarts and whether it answered)."""
    rejected = collections.Counter(front["rejected"])
    output_errors: collections.Counter = collections.Counter()
    dropped: dict = {}
    outputs: dict = {}
    performers: dict = {}
    frames_in, frames_out, clients = front["frames_in"], 0, 0
    described = [dict(w) for w in front["workers"]]
    for info, doc in zip(described, workers):
        info["answered"] = doc is not None
        if doc is None:
            continue
        frames_in += doc["frames_in"]
        frames_out += doc["frames_out"]
        clients += doc["clients"]
        rejected.update(doc["rejected"])
        output_errors.update(doc["output_errors"])
        dropped.update(doc["dropped"])
        performers.update(doc["performers"])
        for output in doc["outputs"]:
            merged = outputs.get(output["name"])
            if merged is None:
                outputs[output["name"]] = dict(output)
                continue
            for key in ("sent", "errors", "encode_errors"):
                merged[key] += output[key]
            merged["enabled"] = merged["enabled"] and output["enabled"]
            merged["failed"] = merged["failed"] or output["failed"]
            if "problem" in output:
                merged["problem"] = merged.get("problem") or output["problem"]
    ordered = {name: performers[name] for name in front["performers"] if name in performers}
    return {"frames_in": frames_in, "frames_out": frames_out, "rejected": dict(sorted(rejected.items())),
            "dropped": dropped, "output_errors": dict(output_errors), "clients": clients,
            "outputs": list(outputs.values()), "uptime_s": front["uptime_s"], "performers": ordered,
            "sources": front["sources"], "listening": front["listening"], "workers": described}
