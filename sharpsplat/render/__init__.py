"""Differentiable Gaussian rasterisation: one `rasterize()` signature, three backends.

- ``cpu``: our C++ (OpenMP) with hand-written backward, compiled on first use.
- ``cuda``: gsplat's CUDA kernels (optional extra, imported only when used).
- ``reference``: plain PyTorch, slow, the ground truth of the tests.

Conventions: docs/rendering.md.
"""

# OMP_WAIT_POLICY=PASSIVE is set by the package import (sharpsplat/__init__.py).
from sharpsplat.render.api import available_backends, rasterize
from sharpsplat.render.types import RenderOutput, num_sh_bases

__all__ = ["RenderOutput", "available_backends", "num_sh_bases", "rasterize"]
