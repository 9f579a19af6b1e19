"""The two file operations the formats share: an atomic write, and an NPZ read that refuses to inflate more than
it declares it may.

Atomic: the bytes go to a temporary file in the destination's folder (same file system, so the rename is
atomic), are flushed and fsync'ed, and only then replace the destination. A failed write (disk full, a file-size
limit, an interrupted process) leaves the old file as it was and no temporary behind.

Bounded NPZ: an NPZ is a zip archive, and a few megabytes of deflated zeros can declare gigabytes. The zip's
central directory states each member's uncompressed size, and :mod:`zipfile` never inflates a member beyond that
size, so checking the declared sizes before loading bounds the memory the load can take.
"""

from __future__ import annotations

import io
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np


class NpzTooLarge(Exception):
    """Internal: an NPZ member (or the whole archive) declares more bytes than allowed; the message says which."""


def write_atomically(path, data: bytes) -> None:
    """Replace ``path`` with ``data`` all at once; raises :class:`OSError` (the destination untouched) on failure."""
    path = Path(path)
    fd, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            # mkstemp makes the file 0600; the file written gets the mode a plain open() would give it (the
            # umask's), or the mode of the file it replaces. A file system that has no modes (vfat, some network
            # mounts) refuses the chmod: the file is written all the same.
            try:
                mode = os.stat(path).st_mode & 0o7777
            except OSError:
                mode = 0o666 & ~_umask()
            try:
                os.fchmod(fh.fileno(), mode)
            except OSError:
                pass
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    _sync_folder(path.parent)


def _umask() -> int:
    mask = os.umask(0)   # the only way to read it is to set it: set it straight back
    os.umask(mask)
    return mask


def _sync_folder(folder: Path) -> None:
    """Make the rename itself durable where the platform allows opening a folder (POSIX); elsewhere skip it."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def check_npz_sizes(data: bytes, max_member_bytes: int, max_total_bytes: int) -> None:
    """Raise :class:`NpzTooLarge` when a member of the NPZ ``data`` declares more than ``max_member_bytes``
    uncompressed, or all of them together more than ``max_total_bytes``. A damaged archive raises what
    :mod:`zipfile` raises (the caller reports it as unreadable)."""
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        total = 0
        for info in archive.infolist():
            if info.file_size > max_member_bytes:
                raise NpzTooLarge(f"key {Path(info.filename).stem!r} declares {info.file_size:,} bytes "
                                  f"uncompressed (at most {max_member_bytes:,} allowed)")
            total += info.file_size
        if total > max_total_bytes:
            raise NpzTooLarge(f"the archive declares {total:,} bytes uncompressed (at most {max_total_bytes:,})")


def load_npz(data: bytes) -> dict[str, np.ndarray]:
    """Every array of the NPZ ``data``, without pickles. Raises what :func:`numpy.load` raises on damage."""
    with np.load(io.BytesIO(data), allow_pickle=False) as archive:
        return {key: archive[key] for key in archive.files}


def load_bounded_npz(data: bytes, what: str, error, max_member_bytes: int, max_total_bytes: int
                     ) -> dict[str, np.ndarray]:
    """Every array of the NPZ ``data`` after :func:`check_npz_sizes`; a failure raises ``error(problem)`` (the
    caller's file error, naming its file): "refused: ..." when too large, "not a ``what`` ..." when unreadable."""
    try:
        check_npz_sizes(data, max_member_bytes, max_total_bytes)
        return load_npz(data)
    except NpzTooLarge as exc:
        raise error(f"refused: {exc}") from None
    # Damage shows as almost anything from inside zipfile, zlib and numpy's header parser (zlib.error,
    # NotImplementedError for a header claiming encryption or an unknown zip version, SyntaxError for a damaged
    # .npy header, ...): every one of them means the file is not readable.
    except Exception as exc:  # noqa: BLE001 - a decoder's failure, reported with the file's name
        raise error(f"not a {what} (not a readable NPZ: {exc})") from exc
