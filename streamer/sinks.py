"""The daemon's output ends that touch the system: UDP transports and the recorder's spool.

What goes out is decided and encoded by the live session (:mod:`streamer.live.outputs`); these only carry it.
UDP sends are non-blocking (a full buffer or a vanished receiver raises, and the daemon counts it), and the
recorder appends to a spool file that becomes a take when it is closed.
"""

from __future__ import annotations

import errno
import logging
import os
import socket
import tempfile
from pathlib import Path

import numpy as np

from streamer.core.take import Take
from streamer.errors import UsageError

log = logging.getLogger("streamer.sinks")

#: How often a destination that cannot be reached as given is tried again (seconds): resolved and connected anew.
RETRY_S = 2.0

#: Send errors after which the socket itself is fine and is kept: the receiver is gone for now (an ICMP port
#: unreachable surfaces as ECONNREFUSED on a later send, and sends reach it again once it is back), or the
#: buffer is full. Any other (the network unreachable, the local address gone after the machine was given a new
#: one) opens a fresh socket, resolved again, at most every RETRY_S: a socket connected from an address the
#: machine no longer has never sends again.
_SOCKET_FINE = frozenset({errno.ECONNREFUSED, errno.EAGAIN, errno.EWOULDBLOCK, errno.ENOBUFS,
                          errno.EHOSTUNREACH,   # the engine's machine off (no answer to ARP): it may come back
                          errno.EMSGSIZE})      # that payload too large: the next one is not


def _resolve(host: str, port: int) -> list:
    """[(family, address)] of ``host``, IPv4 first: a name with both (``localhost`` is 127.0.0.1 and ::1 on many
    systems) is sent to over IPv4, where engines listen by default (an engine on 0.0.0.0 never hears ::1)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise OSError(f"cannot resolve {host!r}: {exc.strerror}") from exc
    infos.sort(key=lambda info: info[0] != socket.AF_INET)   # stable: the resolver's order within a family
    return [(info[0], info[4]) for info in infos]


class UdpTransport:
    """One UDP destination: a non-blocking socket connected to it, so the kernel binds it to the interface whose
    route reaches the destination (loopback for 127.0.0.1) instead of every interface.

    ``send(payload)`` is the socket's own while it is connected (nothing between the daemon and the system call)
    and raises :class:`OSError` (buffer full, receiver gone: an ICMP error surfaces on a later send); the caller
    counts it and tells :meth:`failed`. A destination that cannot be resolved or connected (the engine's machine
    not up yet, no route) does not stop the daemon: :attr:`problem` says why and every send raises at once.
    :attr:`wants_reopen` says when a fresh socket is due (none yet, or the old one cannot recover); the pump opens
    it with :meth:`connect_new` (resolving a name blocks: run it off the frame path) and hands it to :meth:`adopt`.
    """

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self.sock: socket.socket | None = None
        self.address = None
        #: Why it cannot send now (None: connected).
        self.problem: str | None = None
        #: Fresh sockets adopted after the first (a new address, a route back).
        self.reopened = 0
        self.closed = False
        self._stale = False
        self.send = self._unconnected
        try:
            self.adopt(self.connect_new())
        except OSError as exc:
            self.cannot(exc)

    @property
    def name(self) -> str:
        return _format((self.host, self.port))

    def connect_new(self) -> socket.socket:
        """A fresh socket connected to the destination, resolved again, to the first of its addresses that has a
        route (blocking; touches no state, so it may run in another thread). Raises :class:`OSError`."""
        problem = None
        for family, address in _resolve(self.host, self.port):
            sock = socket.socket(family, socket.SOCK_DGRAM)
            try:
                sock.setblocking(False)
                sock.connect(address)
            except OSError as exc:
                sock.close()
                problem = problem or exc
                continue
            return sock
        raise problem

    def adopt(self, sock: socket.socket) -> None:
        """Send through ``sock`` from now on (the old socket closed); a closed transport closes ``sock``."""
        if self.closed:
            sock.close()
            return
        old, self.sock, self.address = self.sock, sock, sock.getpeername()
        if old is not None:
            old.close()
            self.reopened += 1
        if self.problem is not None:
            log.info("sending to %s again, at %s", self.name, _format(self.address))
        self.problem = None
        self._stale = False
        self.send = sock.send

    def cannot(self, exc: OSError) -> None:
        """Opening a socket failed with ``exc``: no socket until the next try."""
        problem = f"cannot send to {self.name}: {exc.strerror or exc}"
        if problem != self.problem:
            log.warning("%s; trying again every %g s", problem, RETRY_S)
        self.problem = problem
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        self.send = self._unconnected

    def _unconnected(self, payload) -> int:
        raise OSError(errno.ENOTCONN, self.problem or "not connected")

    def failed(self, exc: OSError) -> None:
        """A send raised ``exc``: a socket that cannot recover from it wants a fresh one."""
        if exc.errno not in _SOCKET_FINE:
            self._stale = True

    @property
    def wants_reopen(self) -> bool:
        return not self.closed and (self.sock is None or self._stale)

    @property
    def local_address(self):
        return None if self.sock is None else self.sock.getsockname()

    def close(self) -> None:
        self.closed = True
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        self.send = self._unconnected


def _format(address) -> str:
    return f"[{address[0]}]:{address[1]}" if ":" in address[0] else f"{address[0]}:{address[1]}"


class Recorder:
    """Records the exaggerated frames the daemon streams and writes them as a take when closed.

    Frames go to a spool file as they come (bounded memory for long sessions). On :meth:`close` the frames are laid
    out by frame number: frames that never arrived become missing markers; the rate is the median of
    (time step / number step). A stream whose numbers did not always increase (a new run) is kept in arrival order.
    If the take cannot be written on close (disk full, folder gone), the spool file is kept and its path logged:
    :func:`read_spool` turns it into the take later.

    Args:
        path: the take file to write (format from its extension, checked here so a typo fails at start).
        markers: K names (may be replaced before :meth:`close`, e.g. once a stream has announced them);
        units: the calibration's units.
        rate: fallback rate for a take of fewer than two frames.
        writer: ``writer(take, path)``; default :func:`streamer.formats.takes.write_take`.
    """

    def __init__(self, path, markers, units: str, rate: float = 60.0, writer=None):
        self.path = Path(path)
        self.markers = tuple(markers)
        self.units = units
        self.rate = rate
        self.writer = writer
        self.name = f"recorder {path}"
        self._dtype = spool_dtype(len(self.markers))
        parent = check_record_path(self.path, check_format=writer is None)
        fd, self._spool_path = tempfile.mkstemp(prefix=".streamer-record-", suffix=".spool", dir=parent)
        self._spool = os.fdopen(fd, "wb", buffering=1 << 16)
        self._record = np.zeros(1, dtype=self._dtype)
        self.frames = 0
        self.closed = False
        self.failed: str | None = None  # why spooling stopped (then the recorder is disabled for good)

    def write(self, number: int, time: float, exaggerated) -> None:
        """Spool one frame. A write that fails (disk full) disables the recorder and raises: the frames spooled so
        far are kept and written as the take on :meth:`close`."""
        if self.failed is not None:
            return
        record = self._record
        record["number"] = number
        record["time"] = time
        record["xyz"] = exaggerated
        try:
            self._spool.write(record.tobytes())
        except OSError as exc:
            self.failed = f"spooling frame {number}: {exc.strerror or exc}"
            raise
        self.frames += 1

    @property
    def spool_path(self) -> str:
        return self._spool_path

    def close(self) -> Take | None:
        """Write the take (nothing if no frame came) and remove the spool; returns the take written.

        If writing fails, the spool is kept (its path logged) and the error raised: the session is not lost.
        """
        if self.closed:
            return None
        self.closed = True
        try:
            self._spool.close()
        except OSError as exc:  # the last buffered frames could not be spooled; the ones on disk are still good
            log.error("%s: the last frames could not be spooled: %s", self.name, exc.strerror or exc)
        try:
            take = read_spool(self._spool_path, self.markers, self.units, self.rate)
            if take is not None:
                writer = self.writer
                if writer is None:
                    from streamer.formats.takes import write_take as writer
                writer(take, self.path)
        except Exception:
            log.error("%s: writing the take failed; the recording is kept in %s (streamer.sinks.read_spool(path, "
                      "markers) reads it: %d markers %s)", self.name, self._spool_path, len(self.markers),
                      ", ".join(self.markers[:3]) + (", ..." if len(self.markers) > 3 else ""))
            raise
        os.unlink(self._spool_path)
        return take


def check_take_pattern(pattern: str, subjects=()) -> bool:
    """Whether ``-o pattern`` holds a take per subject (a ``{subject}`` pattern, or a folder: ending in a separator,
    or one that exists), after refusing (:class:`UsageError`) a path no take could be written to, or one file for
    several ``subjects`` asked for. Called at start, as the recorders themselves start at a subject's first
    frame."""
    several = "{subject}" in pattern or pattern.endswith(("/", "\\")) or Path(pattern).is_dir()
    if not several and len(set(subjects)) > 1:
        raise UsageError(f"-o {pattern} names one file, for {len(set(subjects))} subjects: use a folder (DIR/) or a "
                         f"{{subject}} pattern")
    check_record_path(output_path(pattern, "subject", True) if several else pattern)
    return several


def output_path(pattern: str, subject: str, several: bool) -> Path:
    """The take file for ``subject``: ``pattern`` with ``{subject}`` filled in, a folder (ending in ``/``) holding
    ``SUBJECT.c3d``, or the file itself for a single subject."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in subject) or "subject"
    if "{subject}" in pattern:
        return Path(pattern.replace("{subject}", safe))
    if pattern.endswith(("/", "\\")) or Path(pattern).is_dir():
        return Path(pattern) / f"{safe}.c3d"
    if several:
        raise UsageError(f"-o {pattern}: several subjects need a folder (DIR/) or a {{subject}} pattern")
    return Path(pattern)


class SubjectRecorders:
    """A take per capture subject (``streamer record --from natnet://...``): a :class:`Recorder` for each subject
    of the :class:`~streamer.core.frames.CaptureFrame` s added, by ``pattern`` (a file, a folder ``DIR/`` or a
    ``{subject}`` pattern; one file takes one subject). ``wanted``: only these subjects (empty: all);
    ``convert``: ``(N, 3) -> (N, 3)``, the source's units and axes to the take's. Frames a subject sends after its
    marker list changed are not recorded (a take keeps one list); they are counted in ``refused``."""

    def __init__(self, pattern: str, units: str, wanted=(), convert=None):
        self.pattern, self.units = str(pattern), units
        self.several = check_take_pattern(self.pattern, wanted or ())
        self.wanted = set(wanted or ())
        self.convert = convert or (lambda positions: positions)
        self.recorders: dict[str, Recorder] = {}
        self.refused: dict[str, int] = {}

    def add(self, frame) -> None:
        for name, subject in frame.subjects.items():
            if self.wanted and name not in self.wanted:
                continue
            recorder = self.recorders.get(name)
            if recorder is None:
                if self.recorders and not self.several:
                    if name not in self.refused:
                        log.warning("subject %r not recorded: -o names one file (use DIR/ or {subject})", name)
                    self.refused[name] = self.refused.get(name, 0) + 1
                    continue
                recorder = self.recorders[name] = Recorder(output_path(self.pattern, name, self.several),
                                                           subject.names, self.units)
                log.info("recording %s (%d markers) to %s", name, len(subject.names), recorder.path)
            if subject.names != recorder.markers:
                self.refused[name] = self.refused.get(name, 0) + 1
                continue
            recorder.write(frame.number, frame.time, self.convert(subject.positions))

    def close(self) -> None:
        for name, recorder in self.recorders.items():
            take = recorder.close()
            log.info("wrote %s: %d frames to %s", name, take.n_frames if take else 0, recorder.path)


def check_record_path(path, check_format: bool = True) -> Path:
    """Refuse (:class:`UsageError`) a take path whose format is unknown or whose folder does not exist; returns the
    folder. Called at start, so a typo does not surface only when the recording is written."""
    path = Path(path)
    if check_format:
        from streamer.formats.takes import TAKE_EXTENSIONS

        if path.suffix.lower() not in TAKE_EXTENSIONS:
            raise UsageError(f"{path}: cannot record to a {path.suffix or 'file without extension'}: "
                             f"a take file ends in {', '.join(TAKE_EXTENSIONS)}")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise UsageError(f"{path}: folder {parent} does not exist")
    return parent


def spool_dtype(n_markers: int) -> np.dtype:
    """One spooled frame: frame number, time, (K, 3) float32 positions, little-endian."""
    return np.dtype([("number", "<i8"), ("time", "<f8"), ("xyz", "<f4", (n_markers, 3))])


def read_spool(path, markers, units: str = "mm", rate: float = 60.0) -> Take | None:
    """The take in a :class:`Recorder`'s spool file (None if it holds no whole frame); a frame cut short at the end
    (the disk filled up mid-write) is left out. ``markers``: the K names the recorder had."""
    records = np.fromfile(path, dtype=spool_dtype(len(markers)))
    if len(records) == 0:
        return None
    return assemble_take(records["number"], records["time"], records["xyz"], tuple(markers), units, rate)


def assemble_take(numbers, times, positions, markers, units: str, fallback_rate: float) -> Take:
    """A take from received frames: (T,) numbers, (T,) times, (T, K, 3) positions (see :class:`Recorder`)."""
    numbers = np.asarray(numbers, dtype=np.int64)
    times = np.asarray(times, dtype=np.float64)
    positions = np.asarray(positions, dtype=np.float64)
    steps = np.diff(numbers)
    if len(numbers) >= 2 and (steps > 0).all():
        rates = steps / np.diff(times)
        rates = rates[np.isfinite(rates) & (rates > 0)]
        rate = float(np.median(rates)) if len(rates) else fallback_rate
        span = int(numbers[-1] - numbers[0]) + 1
        if span <= 10 * len(numbers):  # gaps become missing frames; a huge jump in numbers is not filled
            frames = np.full((span, len(markers), 3), np.nan)
            frames[numbers - numbers[0]] = positions
            return Take(markers, frames, rate, units, float(times[0]), int(numbers[0]))
    elif len(numbers) >= 2:
        dt = np.diff(times)
        dt = dt[dt > 0]
        rate = float(1.0 / np.median(dt)) if len(dt) else fallback_rate
    else:
        rate = fallback_rate
    return Take(markers, positions, rate, units, float(times[0]), int(numbers[0]))


