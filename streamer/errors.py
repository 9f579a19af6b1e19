"""One error tree, split by whose fault it is.

* :class:`InputError`: bad data from outside (a file, a peer on the network). The message names the source and
  the problem; the daemon counts and logs these and goes on.
* :class:`UsageError`: the API or the configuration was misused (wrong arguments, impossible options).

Every public exception of the package is defined here, the live session's rejections (``OscRejected``,
``WireRejected``, ``ClientRefused``) among them. A problem with a file is a :class:`FileError`: its message always
starts with the file's path.

Causes are chained with ``raise ... from`` so a parser's own exception is kept for debugging but never shown as
the headline.
"""


class StreamerError(Exception):
    """Base of every error this package raises on purpose."""


class InputError(StreamerError):
    """Data from outside is malformed, truncated, inconsistent or does not fit."""


class FileError(InputError):
    """A file cannot be read or written, or holds something wrong: ``path: problem``, on one line."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class TakeFormatError(FileError):
    """A take file cannot be read or written: names the file and the problem."""


class CalibrationFileError(FileError):
    """A calibration file is not one, is from a newer version, or is inconsistent."""


class MarkerSetError(FileError):
    """A marker-set file (marker -> region) cannot be read or is malformed."""


class ContractionsFileError(FileError):
    """A contractions CSV (as ``streamer solve`` writes it) cannot be read or written."""


class TruthFileError(FileError):
    """A synthetic take's truth file (``streamer synth --truth``) cannot be read or written."""


class ImageWriteError(FileError):
    """An image, image folder or video cannot be written where it was asked to go."""


class MarkerMismatchError(InputError):
    """A take (or stream) and a calibration or rig name different markers."""


class RigError(InputError):
    """A rig file or folder is malformed."""


class RenderUnavailableError(StreamerError):
    """No offscreen GL platform works on this machine (or the process already fixed an unusable one)."""


class VideoError(StreamerError):
    """A video could not be written (encoder missing or failed)."""


class UsageError(StreamerError, ValueError):
    """The API or the configuration was used wrongly."""


class OfflineOnlyError(UsageError):
    """A method that needs future frames was asked to run live."""


class OscRejected(InputError):
    """An incoming OSC message was refused. ``reason`` is one of ``streamer.formats.osc.REJECT_REASONS``."""

    def __init__(self, reason: str, problem: str, address: str | None = None):
        self.reason = reason
        self.problem = problem
        self.address = address
        super().__init__(f"{address}: {problem}" if address else problem)


class WireRejected(InputError):
    """A WebSocket client's message was refused; ``reason`` is "malformed", "unknown_type", "bad_value" or
    "forbidden"."""

    def __init__(self, reason: str, problem: str):
        self.reason = reason
        self.problem = problem
        super().__init__(problem)


class ChannelError(InputError):
    """A message on the channel between the daemon's front and one of its workers (``serve --workers``) does not
    decode (:mod:`streamer.formats.forward`)."""


class ClientRefused(InputError):
    """The live session cannot serve a WebSocket client (``reason``: "too_many_clients" or "unknown_performer");
    the daemon answers with ``status`` (an HTTP status code) or closes the connection."""

    def __init__(self, reason: str, problem: str, status: int):
        self.reason, self.problem, self.status = reason, problem, status
        super().__init__(problem)


class CapturePacketError(InputError):
    """A packet from a capture system (NatNet, QTM RT) is truncated, oversized, of an unknown kind or inconsistent.

    Attributes:
        protocol: ``"natnet"`` or ``"qtm"``.
        reason: a short counter key: ``"truncated"``, ``"oversized"``, ``"unknown_id"``, ``"bad_value"``,
            ``"unsupported_version"``, or ``"label_mismatch"`` (a QTM frame whose marker count is not the labels').
        problem: what is wrong, for the log.
    """

    def __init__(self, protocol: str, reason: str, problem: str):
        self.protocol = protocol
        self.reason = reason
        self.problem = problem
        super().__init__(f"{protocol} packet: {problem}")
