"""Spherical-harmonics helpers for colours (the 3DGS convention: colour = 0.5 + SH . basis)."""

from __future__ import annotations

import torch

from sharpsplat.render.types import num_sh_bases

__all__ = ["SH_C0", "num_sh_bases", "rgb_to_sh_dc", "sh_dc_to_rgb"]

SH_C0 = 0.28209479177387814  # the degree-0 basis, 1 / (2 sqrt(pi))


def rgb_to_sh_dc(rgb: torch.Tensor) -> torch.Tensor:
    """[..., 3] RGB in [0, 1] -> [..., 3] degree-0 SH coefficient giving that colour."""
    return (rgb - 0.5) / SH_C0


def sh_dc_to_rgb(dc: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`rgb_to_sh_dc` (view-independent colour, unclamped)."""
    return dc * SH_C0 + 0.5
