"""Open3D, imported where a mesh is made or read, with a one-line error where its wheel
cannot load: the wheel links system libraries pip does not install (libusb-1.0 on Debian,
which a machine without a desktop may lack)."""

from __future__ import annotations

import re
from types import ModuleType


def open3d() -> ModuleType:
    """The ``open3d`` module; RuntimeError (one line, naming the missing library and the
    Debian package where known) when it does not import."""
    try:
        import open3d as o3d
    except ImportError as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        lib = re.search(r"(lib[\w.+-]+?\.so(?:\.\d+)*)", first)
        hint = ""
        if lib and lib.group(1).startswith("libusb-1.0"):
            hint = " (Debian: apt-get install libusb-1.0-0, which scripts/setup does as root)"
        raise RuntimeError(f"open3d (meshes) cannot load: {first}{hint}") from exc
    return o3d
