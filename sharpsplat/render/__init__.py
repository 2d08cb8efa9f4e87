"""Differentiable Gaussian rasterisation: one `rasterize()` signature, three backends.

- ``cpu``: our C++ (OpenMP) with hand-written backward, compiled on first use.
- ``cuda``: gsplat's CUDA kernels (optional extra, imported only when used).
- ``reference``: plain PyTorch, slow, the ground truth of the tests.

Conventions: docs/rendering.md.
"""

import os

# OpenMP threads that spin while waiting (libgomp's default) starve their partner threads when
# the cores are shared with other processes: a 2-thread render then ran ~3x slower than with
# sleeping waits, and sleeping costs microseconds per parallel region on an idle machine.
# Only a default, and only effective if torch's OpenMP has not started yet (libgomp reads it
# once); set OMP_WAIT_POLICY yourself to override.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from sharpsplat.render.api import RenderOutput, available_backends, rasterize  # noqa: E402

__all__ = ["RenderOutput", "available_backends", "rasterize"]
