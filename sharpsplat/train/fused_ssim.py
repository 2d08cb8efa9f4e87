"""D-SSIM (1 - masked mean SSIM) fused into C++ forward and backward passes for CPU training.

Same definition as `losses.ssim` / `losses.dssim_loss` (Gaussian window, sigma 1.5, reflect
padding, C1 = 0.01^2, C2 = 0.03^2). On the CPU the tensor version, with autograd, pushes five
blurred moment images and their gradients through generic ops; fused it is several times
faster (measured in docs/training.md, benchmarks/bench_losses.py). Here each blur is a 1D pass
along rows and columns, the SSIM map and its gradient are one pass each, and rows are shared
among threads. The tensor version stays the definition (and the path on CUDA, for float64,
for images narrower than the window's radius, and without a compiler);
tests/train/test_fused_ssim.py checks values and gradients against it.
"""

from __future__ import annotations

import functools
import warnings
from pathlib import Path
from types import ModuleType
from typing import Any

import torch
from torch.autograd.function import once_differentiable

from sharpsplat import extensions

_CSRC = Path(__file__).resolve().parent / "csrc"


@functools.cache
def _ext() -> ModuleType | None:
    """The compiled extension, or None when it cannot be built (no compiler, failed build)."""
    try:
        return extensions.build_extension(
            "sharpsplat_ssim", _CSRC, ("ssim.cpp",), "the fused D-SSIM"
        )
    except RuntimeError as exc:  # training still runs, on the slower tensor version
        warnings.warn(f"{exc}; D-SSIM falls back to tensor operations", stacklevel=2)
        return None


@functools.lru_cache(maxsize=8)
def gaussian_window(window: int) -> torch.Tensor:
    """[window] float32 1D Gaussian (sigma 1.5), the taps `losses.ssim` blurs with."""
    # imported here: scripts/setup builds this module's extension before kornia is installed
    from kornia.filters import get_gaussian_kernel1d

    return get_gaussian_kernel1d(window, 1.5)[0].to(torch.float32).contiguous()


def supported(pred: torch.Tensor, mask: torch.Tensor | None, window: int) -> bool:
    """True when the fused kernel computes exactly what `losses.dssim_loss` would."""
    return (
        pred.device.type == "cpu"
        and pred.dtype == torch.float32
        and pred.dim() == 4
        and window % 2 == 1
        and min(pred.shape[-2:]) > window // 2
        and (mask is None or mask.shape[1] == 1)
        and _ext() is not None
    )


class _FusedDSSIM(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, pred, target, weight, kernel):
        loss, maps = _ext().dssim_forward(pred, target, weight, kernel)
        ctx.save_for_backward(pred, target, weight, kernel, maps)
        return loss

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad):
        pred, target, weight, kernel, maps = ctx.saved_tensors
        g = _ext().dssim_backward(grad.contiguous(), pred, target, weight, kernel, maps)
        return g, None, None, None


def fused_dssim(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor | None = None,
    window: int = 11,
) -> torch.Tensor:
    """`losses.dssim_loss` on the CPU; check `supported` first.

    Args:
        pred: [B, C, H, W] float32 render in [0, 1] (any strides), differentiable.
        target: [B, C, H, W] photo in [0, 1] (no gradient is returned for it).
        mask: optional [B, 1, H, W] loss mask (weights), broadcast over channels.
        window: odd Gaussian window size (sigma 1.5).
    Returns:
        0-dim tensor 1 - masked mean SSIM, differentiable with respect to `pred`.
    """
    tgt = target.detach().to(torch.float32).contiguous()
    weight = (
        pred.new_empty(0)
        if mask is None
        else mask.detach().to(torch.float32).expand(pred.shape[0], 1, *pred.shape[2:]).contiguous()
    )
    return _FusedDSSIM.apply(pred.contiguous(), tgt, weight, gaussian_window(window))
