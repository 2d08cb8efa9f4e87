"""Edge maps as the paper defines them, for photos (targets) and for renders (the loss side).

    E_SAM    = normalise(Sobel(bilateral(img)) * dilate5x5(M))      -> building_edges()
    E_render = normalise(Sobel(gray(render)))                       -> image_edges()

Both sides share `edge_magnitude` (grayscale + Sobel magnitude) and `normalize_edges`, so the
target and the rendered side cannot drift apart. Every choice the paper leaves open is a field
of `EdgeParams` and is explained in docs/edges.md.

Images are float32 [B, 3, H, W] in [0, 1]; edge maps are float32 [B, 1, H, W] in [0, 1].
"""

from __future__ import annotations

import kornia
import torch
import torch.nn.functional as F

from sharpsplat.config import EdgeParams

# Added under the square root so its gradient stays finite where Gx = Gy = 0 (flat regions of a
# render); subtracted again (as its root) so a flat image has an edge magnitude of exactly 0.
_MAG_EPS = 1e-12


def _check_images(images: torch.Tensor, name: str = "images") -> None:
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"{name} must be [B, 3, H, W], got {tuple(images.shape)}")
    if not images.is_floating_point():
        raise ValueError(f"{name} must be floating point in [0, 1], got {images.dtype}")


def to_gray(images: torch.Tensor) -> torch.Tensor:
    """Luma with the ITU-R BT.601 weights (0.299, 0.587, 0.114), the common "grayscale".

    Args:
        images: [B, 3, H, W] RGB in [0, 1].
    Returns:
        [B, 1, H, W] in [0, 1].
    """
    return kornia.color.rgb_to_grayscale(images)


def _kornia_sobel(gray: torch.Tensor) -> torch.Tensor:
    """kornia's normalised Sobel pair: [B, 1, H, W] -> [B, 1, 2, H, W] (d/dx, d/dy)."""
    return kornia.filters.spatial_gradient(gray, mode="sobel", order=1, normalized=True)


def _sliced_sobel(gray: torch.Tensor) -> torch.Tensor:
    """The same normalised Sobel pair as `_kornia_sobel`, from shifted slices of the padded image.

    Mathematically identical (separable form: [1, 2, 1] smoothing across, central difference
    along, / 8; replicated border) and used where a gradient is needed: on the CPU the backward
    of kornia's one-channel convolution made the edge term a sizeable part of a training step,
    and autograd through these slices takes a fraction of that (measured in docs/edges.md). tests/edges checks values and gradients against kornia.
    """
    p = F.pad(gray, (1, 1, 1, 1), mode="replicate")  # [B, 1, H + 2, W + 2]
    smooth_y = p[..., :-2, :] + 2.0 * p[..., 1:-1, :] + p[..., 2:, :]  # [B, 1, H, W + 2]
    smooth_x = p[..., :-2] + 2.0 * p[..., 1:-1] + p[..., 2:]  # [B, 1, H + 2, W]
    gx = (smooth_y[..., 2:] - smooth_y[..., :-2]) * 0.125
    gy = (smooth_x[..., 2:, :] - smooth_x[..., :-2, :]) * 0.125
    return torch.stack([gx, gy], dim=2)


def edge_magnitude(gray: torch.Tensor) -> torch.Tensor:
    """Sobel magnitude sqrt(Gx^2 + Gy^2) of a grayscale image, differentiable everywhere.

    Uses kornia's normalised 3x3 Sobel kernel (sum of |weights| = 1 per axis, so a unit step
    gives 0.5) with a replicated border: the image border itself makes no edge. When `gray`
    needs a gradient (the training loss) the identical sliced form computes it (`_sliced_sobel`).

    Args:
        gray: [B, 1, H, W].
    Returns:
        [B, 1, H, W] >= 0, intensity per pixel.
    """
    grad = _sliced_sobel(gray) if gray.requires_grad else _kornia_sobel(gray)
    gx, gy = grad[:, :, 0], grad[:, :, 1]  # [B, 1, H, W] each
    # Never negative: x + eps >= eps and sqrt are monotone in floating point, so no clamp (whose
    # backward was a measurable share of the edge term's cost).
    return torch.sqrt(gx * gx + gy * gy + _MAG_EPS) - _MAG_EPS**0.5


def normalize_edges(
    mag: torch.Tensor, params: EdgeParams, region: torch.Tensor | None = None
) -> torch.Tensor:
    """Scale each map of a batch to [0, 1] by its maximum or a percentile over `region`.

    Args:
        mag: [B, 1, H, W] >= 0.
        params: normalisation mode, percentile and the normaliser floor `min_scale`.
        region: optional [B, 1, H, W] bool/float, nonzero = pixels the statistic is taken over
            (the dilated mask for targets, so a percentile is not dragged to 0 by the masked-out
            zeros). None = the whole image. An empty region gives the floor.
    Returns:
        [B, 1, H, W] in [0, 1]; all zero where `mag` is all zero (never NaN).
    """
    b = mag.shape[0]
    flat = mag.reshape(b, -1)
    if params.normalize == "max":
        # Masked-out pixels of a masked map are 0 already, so the max over the region equals the
        # max over the image; no need to index.
        scale = flat.amax(dim=1)
    else:
        q = params.percentile / 100.0
        scales = []
        for i in range(b):
            values = flat[i] if region is None else flat[i][region[i].reshape(-1) > 0]
            if values.numel() == 0:
                scales.append(flat.new_zeros(()))
                continue
            # kthvalue is several times faster than torch.quantile and differentiable.
            k = max(1, min(values.numel(), int(round(q * values.numel()))))
            scales.append(values.kthvalue(k).values)
        scale = torch.stack(scales)
    scale = scale.clamp_min(params.min_scale).reshape(b, 1, 1, 1)
    if params.normalize == "max":
        return mag / scale  # scale >= max(mag) >= 0: already in [0, 1]
    return (mag / scale).clamp(0.0, 1.0)


def image_edges(images: torch.Tensor, params: EdgeParams | None = None) -> torch.Tensor:
    """Edge map of rendered images: normalise(Sobel(gray(images))). No bilateral, no mask.

    This is the function the training loss applies to renders; it is differentiable.

    Args:
        images: [B, 3, H, W] RGB in [0, 1].
        params: only `normalize`, `percentile` and `min_scale` are used; pass the cache's
            params (`EdgeCache.params`) so both sides normalise alike. Default `EdgeParams()`.
    Returns:
        [B, 1, H, W] in [0, 1].

    Example:
        >>> img = torch.zeros(1, 3, 8, 8); img[..., 4:] = 1.0
        >>> image_edges(img).amax().item()
        1.0
    """
    params = params or EdgeParams()
    _check_images(images)
    return normalize_edges(edge_magnitude(to_gray(images)), params)


def dilate_mask(masks: torch.Tensor, kernel_size: int = 5) -> torch.Tensor:
    """Binary dilation with a square structuring element (kornia.morphology).

    Args:
        masks: [B, 1, H, W] bool or float (nonzero = building).
        kernel_size: odd side of the square, pixels.
    Returns:
        [B, 1, H, W] float32 in {0, 1}.
    """
    m = (masks > 0).to(torch.float32)
    if kernel_size == 1:
        return m
    kernel = torch.ones(kernel_size, kernel_size, device=m.device, dtype=m.dtype)
    # border_value 0: outside the image is "not building", so a mask never grows in from there.
    return kornia.morphology.dilation(m, kernel, border_type="constant", border_value=0.0)


def building_edges(
    images: torch.Tensor, masks: torch.Tensor, params: EdgeParams | None = None
) -> torch.Tensor:
    """Target edge map: normalise(Sobel(bilateral(images)) * dilate(masks)).

    The mask is applied before normalising (as in the paper's formula), so the strongest
    building edge maps to 1 whatever happens outside the buildings.

    Args:
        images: [B, 3, H, W] RGB photos in [0, 1].
        masks: [B, 1, H, W] bool or float building masks (nonzero = building).
        params: filter and normalisation parameters, default `EdgeParams()`.
    Returns:
        [B, 1, H, W] float32 in [0, 1]; all zero where a mask is empty.
    """
    params = params or EdgeParams()
    _check_images(images)
    if masks.ndim != 4 or masks.shape[1] != 1 or masks.shape[0] != images.shape[0]:
        raise ValueError(f"masks must be [B, 1, H, W] matching images, got {tuple(masks.shape)}")
    if masks.shape[-2:] != images.shape[-2:]:
        raise ValueError(
            f"mask size {tuple(masks.shape[-2:])} differs from image size {tuple(images.shape[-2:])}"
        )
    region = dilate_mask(masks, params.dilate_kernel)
    h, w = images.shape[-2:]
    mag = torch.zeros_like(region)
    # Only pixels inside the dilated mask survive the product, so filter only the bounding box
    # of the region (over the batch) plus a margin of the filters' reach (bilateral radius + 1
    # for Sobel): values inside the box are exactly those of the whole-image computation,
    # because the margin holds real pixels and at the image border the padding is the same.
    rows = torch.nonzero(region.amax(dim=(0, 1, 3)) > 0).flatten()
    cols = torch.nonzero(region.amax(dim=(0, 1, 2)) > 0).flatten()
    if rows.numel():
        margin = params.bilateral_kernel // 2 + 1
        y0, y1 = max(0, int(rows[0]) - margin), min(h, int(rows[-1]) + 1 + margin)
        x0, x1 = max(0, int(cols[0]) - margin), min(w, int(cols[-1]) + 1 + margin)
        crop = images[:, :, y0:y1, x0:x1]
        k = params.bilateral_kernel
        sigma_space = (params.sigma_space, params.sigma_space)
        if params.bilateral_on == "rgb":
            smooth = kornia.filters.bilateral_blur(crop, k, params.sigma_color, sigma_space)
            gray = to_gray(smooth)
        else:
            gray = kornia.filters.bilateral_blur(to_gray(crop), k, params.sigma_color, sigma_space)
        mag[:, :, y0:y1, x0:x1] = edge_magnitude(gray) * region[:, :, y0:y1, x0:x1]
    return normalize_edges(mag, params, region=region)


def edge_alignment(
    render: torch.Tensor,
    target_edges: torch.Tensor,
    params: EdgeParams | None = None,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """The paper's L_edge, its definition: mean |image_edges(render) - E_SAM| over the (masked)
    pixels. Training (`sharpsplat.train.edge_term`, which also has a fused CPU kernel of it)
    and the held-out score (`sharpsplat.evaluate.edge_loss`) both use it.

    Args:
        render: [B, 3, H, W] RGB in [0, 1]. target_edges: [B, 1, H, W] E_SAM in [0, 1].
        params: the cache's EdgeParams, so both sides normalise alike (default EdgeParams()).
        mask: optional [B, 1, H, W] weights (a loss mask, the building region).
    """
    diff = (image_edges(render, params) - target_edges).abs()
    if mask is None:
        return diff.mean()
    m = mask.expand_as(diff)
    return (diff * m).sum() / m.sum().clamp_min(1.0)
