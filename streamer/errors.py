"""One error tree, split by whose fault it is.

* :class:`InputError`: bad data from outside (a file, a peer on the network). The message names the source and
  the problem; the daemon counts and logs these and goes on.
* :class:`UsageError`: the API or the configuration was misused (wrong arguments, impossible options).

Causes are chained with ``raise ... from`` so a parser's own exception is kept for debugging but never shown as
the headline.
"""


class StreamerError(Exception):
    """Base of every error this package raises on purpose."""


class InputError(StreamerError):
    """Data from outside is malformed, truncated, inconsistent or does not fit."""


class TakeFormatError(InputError):
    """A take file cannot be read or written: names the file and the problem."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class CalibrationFileError(InputError):
    """A calibration file is not one, is from a newer version, or is inconsistent."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class MarkerMismatchError(InputError):
    """A take (or stream) and a calibration or rig name different markers."""


class RigError(InputError):
    """A rig file or folder is malformed."""


class UsageError(StreamerError, ValueError):
    """The API or the configuration was used wrongly."""


class OfflineOnlyError(UsageError):
    """A method that needs future frames was asked to run live."""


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
