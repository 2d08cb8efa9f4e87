"""Photometric training losses: L1, D-SSIM, PSNR (the edge term is train/edge_term.py).

All images here are float32 [B, C, H, W] in [0, 1]; an optional ``mask`` is [B, 1, H, W] with
1 = pixel counts (a loss mask), broadcast over channels. Each function returns a scalar.
"""

from __future__ import annotations

import functools

import kornia
import torch
from kornia.filters import get_gaussian_kernel1d

from sharpsplat.train import fused_ssim as fused

# Above this side length the dense banded blur matrices below cost more than a convolution.
_MATMUL_MAX_SIDE = 1024


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean of ``x`` over the pixels where ``mask`` ([B, 1, H, W], broadcast) is set."""
    if mask is None:
        return x.mean()
    m = mask.expand_as(x)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def l1_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None):
    """Mean absolute error over (masked) pixels and channels."""
    return masked_mean((pred - target).abs(), mask)


@functools.lru_cache(maxsize=16)
def _blur_matrix(n: int, window: int, device: str, dtype: torch.dtype) -> torch.Tensor:
    """[n, n] matrix applying the 1D Gaussian (sigma 1.5) with reflect padding, as kornia."""
    g = get_gaussian_kernel1d(window, 1.5)[0].to(torch.float64)
    r = window // 2
    rows = torch.arange(n).repeat_interleave(window)
    cols = torch.arange(n)[:, None] + torch.arange(-r, r + 1)[None, :]
    cols = cols.abs()  # reflect at 0 ...
    cols = torch.where(cols > n - 1, 2 * (n - 1) - cols, cols).reshape(-1)  # ... and at n-1
    m = torch.zeros(n, n, dtype=torch.float64)
    m.index_put_((rows, cols), g.repeat(n), accumulate=True)
    return m.to(dtype).to(device)


def ssim(pred: torch.Tensor, target: torch.Tensor, window: int = 11) -> torch.Tensor:
    """SSIM map, [B, C, H, W]: Gaussian window (sigma 1.5), reflect padding, C1 = 0.01^2,
    C2 = 0.03^2 -- the same numbers as ``kornia.metrics.ssim(pred, target, window, eps=0)``.

    For images up to 1024 px a side the separable blur runs as two dense banded matmuls
    (G_y X G_x^T), several times faster than kornia's depthwise convolutions on the CPU with
    autograd; larger images fall back to kornia itself.
    """
    b, c, h, w = pred.shape
    if max(h, w) > _MATMUL_MAX_SIDE or min(h, w) <= window // 2:
        return kornia.metrics.ssim(pred, target, window, eps=0.0)
    gy = _blur_matrix(h, window, str(pred.device), pred.dtype)
    gx = _blur_matrix(w, window, str(pred.device), pred.dtype)
    # Blur the five moment images in one batched product.
    stack = torch.cat([pred, target, pred * pred, target * target, pred * target], dim=1)
    blurred = gy @ stack @ gx.T
    mu1, mu2, e11, e22, e12 = blurred.split(c, dim=1)
    mu1_mu2 = mu1 * mu2
    mu1_sq, mu2_sq = mu1 * mu1, mu2 * mu2
    c1, c2 = 0.01**2, 0.03**2
    num = (2 * mu1_mu2 + c1) * (2 * (e12 - mu1_mu2) + c2)
    den = (mu1_sq + mu2_sq + c1) * ((e11 - mu1_sq) + (e22 - mu2_sq) + c2)
    return num / den


def dssim_loss(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None, window: int = 11
) -> torch.Tensor:
    """1 - mean SSIM over (masked) pixels. (Not kornia's ssim_loss, which halves it.)

    In CPU training (``pred`` needs a gradient, ``target`` does not) this is computed by the
    fused C++ kernel of `sharpsplat.train.fused_ssim` where it applies; the same value and
    gradient as ``dssim_loss_reference``, its definition.
    """
    if pred.requires_grad and not target.requires_grad and fused.supported(pred, mask, window):
        return fused.fused_dssim(pred, target, mask, window)
    return dssim_loss_reference(pred, target, mask, window)


def dssim_loss_reference(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None, window: int = 11
) -> torch.Tensor:
    """`dssim_loss` as tensor operations (autograd through both inputs); same arguments."""
    return 1.0 - masked_mean(ssim(pred, target, window), mask)


def psnr(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """PSNR in dB for images in [0, 1] (over masked pixels)."""
    mse = float(masked_mean((pred.detach() - target) ** 2, mask))
    return float("inf") if mse == 0 else -10.0 * torch.log10(torch.tensor(mse)).item()
