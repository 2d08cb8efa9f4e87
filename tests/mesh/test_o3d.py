"""The Open3D import: a one-line error naming the missing system library."""

from __future__ import annotations

import sys

import pytest

from sharpsplat.mesh.o3d import open3d


def test_open3d_imports_here():
    assert open3d().__name__ == "open3d"


def test_a_wheel_that_cannot_load_gives_one_line_naming_the_library(monkeypatch):
    class Broken:
        def find_spec(self, name, path=None, target=None):
            if name == "open3d":
                raise ImportError("libusb-1.0.so.0: cannot open shared object file: No such file")
            return None

    monkeypatch.delitem(sys.modules, "open3d", raising=False)
    monkeypatch.setattr(sys, "meta_path", [Broken(), *sys.meta_path])
    with pytest.raises(RuntimeError) as err:
        open3d()
    msg = str(err.value)
    assert "\n" not in msg and "libusb-1.0.so.0" in msg and "apt-get install libusb-1.0-0" in msg
    # another missing library: named, without the libusb hint
    monkeypatch.setattr(sys, "meta_path", [m for m in sys.meta_path if not isinstance(m, Broken)])
    monkeypatch.setitem(sys.modules, "open3d", None)  # Python's "import of open3d halted"
    with pytest.raises(RuntimeError, match=r"^open3d \(meshes\) cannot load: ") as err:
        open3d()
    assert "apt-get" not in str(err.value)
