"""Image metrics for held-out views: PSNR, SSIM, LPIPS, and metrics that look at building edges.

All functions take batches ``[B, 3, H, W]`` float32 in [0, 1] (``pred`` = render, ``gt`` = photo)
and masks ``[B, 1, H, W]`` (bool, or float where nonzero = inside), and return ``[B]`` tensors.
Definitions are written out in docs/evaluation.md; the short form is in each docstring.

Edge metrics (beyond the paper, since "sharper edges" is its claim):
- ``edge_band``: pixels within ``radius`` px of an edge of the ground truth (Canny edges of the
  photo inside the building mask); ``psnr``/``ssim`` restricted to it are the band metrics.
- ``edge_fscore``: Canny edges of the render vs of the photo, inside the building mask, matched
  with a ``tolerance`` in pixels: precision, recall, F1.
- ``gmsd``: gradient magnitude similarity deviation (Xue et al. 2014) inside the building mask.
"""

from __future__ import annotations

import math

import kornia
import torch
import torch.nn.functional as F

# The standard SSIM of Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, K1 0.01, K2 0.03.
SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
# Canny thresholds on kornia's gradient magnitude (a unit step scores ~2.6 after its 5x5 blur),
# i.e. steps of contrast ~0.04 (weak) and ~0.08 (strong): kornia's defaults.
CANNY_LOW = 0.1
CANNY_HIGH = 0.2
# GMSD constant for intensities in [0, 1] (170 on the 0-255 scale of the paper: 170 / 255^2).
GMSD_C = 170.0 / 255.0**2

# Which way is better for every metric this module reports (used by tables and reports).
HIGHER_IS_BETTER: dict[str, bool] = {
    "psnr": True,
    "ssim": True,
    "lpips": False,
    "edge_psnr": True,
    "edge_ssim": True,
    "edge_f1": True,
    "edge_precision": True,
    "edge_recall": True,
    "gmsd": False,
}


def _check_pair(pred: torch.Tensor, gt: torch.Tensor) -> None:
    if pred.shape != gt.shape or pred.ndim != 4 or pred.shape[1] != 3:
        raise ValueError(f"metrics expect two [B, 3, H, W] images, got {pred.shape}, {gt.shape}")


def _as_mask(mask: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    """[B, 1, H, W] bool; ``None`` = every pixel."""
    b, _, h, w = like.shape
    if mask is None:
        return torch.ones(b, 1, h, w, dtype=torch.bool, device=like.device)
    if mask.ndim == 3:
        mask = mask[:, None]
    if mask.shape != (b, 1, h, w):
        raise ValueError(f"mask of shape {tuple(mask.shape)} does not match images {like.shape}")
    return mask.bool() if mask.dtype == torch.bool else mask > 0


def _gray(img: torch.Tensor) -> torch.Tensor:
    """[B, 3, H, W] -> [B, 1, H, W] luma (ITU-R BT.601 weights, as kornia and GMSD use)."""
    w = img.new_tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    return (img * w).sum(1, keepdim=True)


def dilate(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """Dilates ``mask`` [B, 1, H, W] (bool) by a disk of ``radius`` px (Euclidean). -> bool."""
    if radius <= 0:
        return mask.bool()
    r = torch.arange(-radius, radius + 1, device=mask.device, dtype=torch.float32)
    disk = ((r[:, None] ** 2 + r[None, :] ** 2) <= radius**2 + 1e-6).float()[None, None]
    return F.conv2d(mask.float(), disk, padding=radius) > 0.5


def psnr(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """PSNR in dB, peak 1: ``10 log10(1 / MSE)``, MSE over the RGB values of the masked pixels.

    Args:
        pred, gt: [B, 3, H, W] in [0, 1]. mask: optional [B, 1, H, W].
    Returns: [B] dB; ``inf`` for identical images, ``nan`` for an empty mask.
    """
    _check_pair(pred, gt)
    m = _as_mask(mask, pred).float()
    se = ((pred.clamp(0, 1) - gt) ** 2 * m).sum(dim=(1, 2, 3))
    n = m.sum(dim=(1, 2, 3)) * 3
    mse = se / n  # nan when the mask is empty: there is nothing to score
    return 10 * torch.log10(1.0 / mse)


def ssim_map(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """SSIM map [B, 1, H-10, W-10]: the standard SSIM (11x11 Gaussian, sigma 1.5), channel mean.

    Computed only where the window fits inside the image ("valid"), as in Wang et al.'s
    reference code, so no padding values enter the score.
    """

    _check_pair(pred, gt)
    m = kornia.metrics.ssim(
        pred.clamp(0, 1), gt, SSIM_WINDOW, max_val=1.0, padding="valid"
    )  # [B, 3, H-10, W-10]
    return m.mean(1, keepdim=True)


def ssim(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean SSIM [B] (1 = identical); with ``mask``, the mean of the map over masked pixels.

    Masks are cropped like the valid SSIM map: a pixel counts when its 11x11 window fits.
    """
    smap = ssim_map(pred, gt)
    if mask is None:
        return smap.mean(dim=(1, 2, 3))
    c = SSIM_WINDOW // 2
    m = _as_mask(mask, pred)[:, :, c:-c, c:-c].float()
    return (smap * m).sum(dim=(1, 2, 3)) / m.sum(dim=(1, 2, 3))


def detect_edges(
    img: torch.Tensor, low: float = CANNY_LOW, high: float = CANNY_HIGH
) -> torch.Tensor:
    """Canny edges of ``img`` [B, 3, H, W] (luma, 5x5 Gaussian sigma 1, hysteresis). -> bool."""

    _, edges = kornia.filters.canny(_gray(img.clamp(0, 1)), low, high)
    return edges > 0.5


def edge_band(
    gt: torch.Tensor, mask: torch.Tensor | None = None, radius: int = 3, mask_margin: int = 2
) -> torch.Tensor:
    """Band around the building edges of the ground truth: [B, 1, H, W] bool.

    Canny edges of ``gt`` kept inside the building mask dilated by ``mask_margin`` px (so the
    silhouette, whose edge pixels may sit just outside the mask, counts), then dilated by a disk
    of ``radius`` px.
    """
    edges = detect_edges(gt) & dilate(_as_mask(mask, gt), mask_margin)
    return dilate(edges, radius)


def edge_fscore(
    pred: torch.Tensor,
    gt: torch.Tensor,
    mask: torch.Tensor | None = None,
    tolerance: int = 2,
    mask_margin: int = 2,
) -> dict[str, torch.Tensor]:
    """Edge precision, recall and F1 [B] between Canny edges of render and ground truth.

    Both edge sets are kept inside the building mask dilated by ``mask_margin`` px. A render
    edge pixel is correct when a ground-truth edge pixel lies within ``tolerance`` px
    (Euclidean) of it (precision); a ground-truth edge pixel is found when a render edge pixel
    lies within ``tolerance`` px (recall). F1 = 2PR / (P + R). Conventions for empty sets: no
    edges in either image = 1 (nothing to find, nothing wrong); edges in only one = 0.
    """
    _check_pair(pred, gt)
    region = dilate(_as_mask(mask, gt), mask_margin)
    e_pred = detect_edges(pred) & region
    e_gt = detect_edges(gt) & region
    n_pred = e_pred.sum(dim=(1, 2, 3)).float()
    n_gt = e_gt.sum(dim=(1, 2, 3)).float()
    hit_pred = (e_pred & dilate(e_gt, tolerance)).sum(dim=(1, 2, 3)).float()
    hit_gt = (e_gt & dilate(e_pred, tolerance)).sum(dim=(1, 2, 3)).float()
    both_empty = (n_pred == 0) & (n_gt == 0)
    precision = torch.where(n_pred > 0, hit_pred / n_pred.clamp(min=1), both_empty.float())
    recall = torch.where(n_gt > 0, hit_gt / n_gt.clamp(min=1), both_empty.float())
    f1 = torch.where(
        precision + recall > 0,
        2 * precision * recall / (precision + recall).clamp(min=1e-12),
        torch.zeros_like(precision),
    )
    return {"precision": precision, "recall": recall, "f1": f1}


def gmsd(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Gradient magnitude similarity deviation (Xue et al., TIP 2014) [B]; 0 = identical.

    As in the paper: luma, 2x2 average and downsample by 2, Prewitt gradient magnitude ``m``
    (kernels / 3), GMS = (2 m_r m_d + c) / (m_r^2 + m_d^2 + c) with c = 170/255^2, and GMSD =
    the standard deviation of GMS, here over the pixels inside the (downsampled) mask.
    """
    _check_pair(pred, gt)
    m = _as_mask(mask, gt).float()
    # The mask is halved with the image; a half-res pixel is inside when most of it is.
    m = F.avg_pool2d(m, 2) > 0.5

    def grad_mag(img: torch.Tensor) -> torch.Tensor:
        y = F.avg_pool2d(_gray(img.clamp(0, 1)), 2)
        px = img.new_tensor([[1.0, 0.0, -1.0]] * 3).div(3).view(1, 1, 3, 3)
        yp = F.pad(y, (1, 1, 1, 1), mode="replicate")
        gx = F.conv2d(yp, px)
        gy = F.conv2d(yp, px.transpose(2, 3))
        return torch.sqrt(gx**2 + gy**2)

    mr, md = grad_mag(gt), grad_mag(pred)
    gms = (2 * mr * md + GMSD_C) / (mr**2 + md**2 + GMSD_C)
    mf = m.float()
    n = mf.sum(dim=(1, 2, 3))
    mean = (gms * mf).sum(dim=(1, 2, 3)) / n
    var = (((gms - mean.view(-1, 1, 1, 1)) ** 2) * mf).sum(dim=(1, 2, 3)) / n
    return var.sqrt()


def image_metrics(
    pred: torch.Tensor,
    gt: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    lpips: torch.nn.Module | None = None,
    band_radius: int = 3,
    tolerance: int = 2,
) -> dict[str, float]:
    """Every metric for one image pair: ``pred``, ``gt`` [H, W, 3] in [0, 1], ``mask`` [H, W].

    ``mask`` is the building mask (None = whole image is building). ``lpips`` is an
    :class:`sharpsplat.evaluate.lpips.LPIPS` (None = skip LPIPS, reported as nan).
    Returns a dict with the keys of :data:`HIGHER_IS_BETTER`, as Python floats.
    """
    if pred.ndim != 3 or pred.shape[-1] != 3 or pred.shape != gt.shape:
        raise ValueError(
            f"image_metrics expects two [H, W, 3] images, got {pred.shape}, {gt.shape}"
        )
    p = pred.permute(2, 0, 1)[None].float().clamp(0, 1)
    g = gt.permute(2, 0, 1)[None].float()
    m = None if mask is None else mask.reshape(1, 1, *mask.shape[-2:])
    with torch.no_grad():
        band = edge_band(g, m, radius=band_radius)
        fs = edge_fscore(p, g, m, tolerance=tolerance)
        out = {
            "psnr": psnr(p, g),
            "ssim": ssim(p, g),
            "lpips": lpips(p, g) if lpips is not None else torch.tensor([math.nan]),
            "edge_psnr": psnr(p, g, band),
            "edge_ssim": ssim(p, g, band),
            "edge_f1": fs["f1"],
            "edge_precision": fs["precision"],
            "edge_recall": fs["recall"],
            "gmsd": gmsd(p, g, m),
        }
    return {k: float(v.reshape(-1)[0]) for k, v in out.items()}
