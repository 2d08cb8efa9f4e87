"""Atomic file writes: a temporary file beside the target, then a rename over it.

A crash leaves at most a hidden ``.<name>.*.tmp`` file, never a partial target that looks
finished (the convention of every output SharpSplat writes).
"""

from __future__ import annotations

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
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, dst)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(dst: Path | str, data: bytes) -> None:
    """Write ``data`` to ``dst`` atomically."""
    atomic_save(dst, lambda f: f.write(data))


def atomic_write_text(dst: Path | str, text: str) -> None:
    """Write UTF-8 ``text`` to ``dst`` atomically."""
    atomic_write_bytes(dst, text.encode("utf-8"))
