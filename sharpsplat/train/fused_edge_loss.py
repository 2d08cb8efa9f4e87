"""The edge-alignment loss fused into two C++ passes (forward, backward) for CPU training.

Same definition as `edge_term.edge_loss` with the default normalisation (``normalize="max"``):
L_edge = masked mean |image_edges(render) - E_SAM|. On the CPU the tensor version is ~40 small
ops whose per-op overhead, not arithmetic, dominates its cost (measured in docs/training.md);
fused, the loss reads the render once forward and once backward. The tensor
version stays the definition (and the path for CUDA, the percentile mode and float64), and
tests/train/test_fused_edge_loss.py checks values and gradients against it.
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
            "sharpsplat_edge_loss", _CSRC, ("edge_loss.cpp",), "the fused edge loss"
        )
    except RuntimeError as exc:  # training still runs, on the slower tensor version
        warnings.warn(f"{exc}; the edge loss falls back to tensor operations", stacklevel=2)
        return None


def supported(render: torch.Tensor, params: Any, mask: torch.Tensor | None) -> bool:
    """True when the fused kernel computes exactly what `edge_term.edge_loss` would."""
    return (
        render.device.type == "cpu"
        and render.dtype == torch.float32
        and getattr(params, "normalize", "max") == "max"
        and (mask is None or mask.shape[1] == 1)
        and _ext() is not None
    )


class _FusedEdgeLoss(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, render, target, weight, min_scale: float):
        loss, gray, mags, scale, peak = _ext().edge_loss_forward(render, target, weight, min_scale)
        ctx.save_for_backward(gray, mags, target, weight, scale, peak)
        ctx.min_scale = min_scale
        return loss

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad):
        gray, mags, target, weight, scale, peak = ctx.saved_tensors
        g = _ext().edge_loss_backward(
            grad.contiguous(), gray, mags, target, weight, scale, peak, ctx.min_scale
        )
        return g, None, None, None


def fused_edge_loss(
    render: torch.Tensor,
    target_edges: torch.Tensor,
    min_scale: float,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """L_edge of `edge_term.edge_loss` for ``normalize="max"``; check `supported` first.

    Args:
        render: [B, 3, H, W] float32 RGB in [0, 1] (any strides).
        target_edges: [B, 1, H, W] E_SAM in [0, 1].
        min_scale: the normaliser's floor (`EdgeParams.min_scale`).
        mask: optional [B, 1, H, W] loss mask (weights).
    Returns:
        0-dim tensor, differentiable with respect to `render`.
    """
    target = target_edges.to(torch.float32).contiguous()
    weight = (
        render.new_empty(0)
        if mask is None
        else mask.to(torch.float32).expand_as(target).contiguous()
    )
    return _FusedEdgeLoss.apply(render.contiguous(), target, weight, float(min_scale))
