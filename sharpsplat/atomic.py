"""Atomic, durable file writes: a temporary file beside the target, flushed to disk, then a
rename over it and the folder flushed too.

A crash leaves at most a hidden ``.<name>.*.tmp`` file, never a partial target that looks
finished (the convention of every output SharpSplat writes); a power loss after the write
returns leaves the new file, not an empty one (the data and the rename are both on disk). The
temporary files of writes that were killed are removed by the next write of the same target.
"""

from __future__ import annotations

import glob
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# mkstemp creates 0600 files; finished files get the usual permissions (0666 minus umask).
_FILE_MODE = 0o666 & ~_umask()


def atomic_save(dst: Path | str, write: Callable[[BinaryIO], object]) -> None:
    """Call ``write(file)`` on a temporary binary file beside ``dst``, then rename it to ``dst``."""
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{dst.name}.", suffix=".tmp", dir=dst.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())  # the data on disk before the rename makes it visible
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, dst)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(dst.parent)  # the rename itself on disk
    _remove_stale_temporaries(dst, keep=Path(tmp))


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # e.g. a platform without directory handles: best effort
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _remove_stale_temporaries(dst: Path, keep: Path) -> None:
    """Temporary files of earlier, killed writes of ``dst`` (a finished write leaves none)."""
    for old in dst.parent.glob(f".{glob.escape(dst.name)}.*.tmp"):
        if old != keep:
            old.unlink(missing_ok=True)


def atomic_write_bytes(dst: Path | str, data: bytes) -> None:
    """Write ``data`` to ``dst`` atomically."""
    atomic_save(dst, lambda f: f.write(data))


def atomic_write_text(dst: Path | str, text: str) -> None:
    """Write UTF-8 ``text`` to ``dst`` atomically."""
    atomic_write_bytes(dst, text.encode("utf-8"))
