"""Mip-Splatting's 3D smoothing filter (Yu et al., CVPR 2024, Sec. 4.1), and the settings of its
2D Mip filter.

A Gaussian seen by the training cameras at most at sampling rate nu (pixels per world unit:
focal / depth, the highest over the cameras that see its centre) cannot hold detail finer than
that rate resolves. The 3D filter convolves it with an isotropic Gaussian of variance
``s^2 = filter_variance / nu^2`` (``filter_variance`` 0.2 as Mip-Splatting's code, which adds
``(sqrt(0.2) depth / focal)^2`` to each squared scale), keeping its integral:

    scales'    = sqrt(scales^2 + s^2)
    opacity'   = opacity * sqrt(det(Sigma) / det(Sigma + s^2 I))
               = opacity * prod_i sqrt(scales_i^2 / (scales_i^2 + s^2))

``s^2`` per Gaussian is a constant buffer (no gradient), recomputed from the cameras when the
Gaussians change (the training loop: at the start, after each densification and every
``UPDATE_EVERY`` steps, as Mip-Splatting; it is checkpointed so a resumed run is bitwise the
same). The two formulas above are differentiable in the parameters.

Exported PLYs of a run with the filter hold the filtered Gaussians (:func:`baked_model`, as
Mip-Splatting's fused export): a standard 3DGS PLY that renders as trained in any viewer.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from sharpsplat.gaussians.model import GaussianModel
from sharpsplat.scene.types import View

FILTER_VARIANCE = 0.2  # Mip-Splatting: s^2 = 0.2 (depth / focal)^2
MIP_EPS2D = 0.1  # Mip-Splatting's 2D Mip filter: variance 0.1 px^2, with opacity compensation
UPDATE_EVERY = 100  # Mip-Splatting recomputes the filter every 100 steps (and on densification)
NEAR = 0.2  # Mip-Splatting: a camera counts for a centre only beyond this depth (world units)
MARGIN = 0.15  # ... and only when it projects within the image grown by 15 % on each side


def render_settings(antialias: str) -> dict[str, object]:
    """Keyword arguments of `render_view` / `rasterize` for a config's ``antialias`` mode.

    "none": {} (classic 3DGS dilation, eps2d 0.3); "mip": the 2D Mip filter (antialiased
    opacity compensation with eps2d 0.1). The 3D filter is passed separately (``filter3d``).
    """
    if antialias == "none":
        return {}
    if antialias == "mip":
        return {"antialiased": True, "eps2d": MIP_EPS2D}
    raise ValueError(f"unknown antialias mode {antialias!r}; choose none or mip")


@torch.no_grad()
def max_sampling_rate(
    means: torch.Tensor,
    views: Sequence[View],
    *,
    near: float = NEAR,
    margin: float = MARGIN,
) -> torch.Tensor:
    """Highest sampling rate of each centre over the views, pixels per world unit.

    Args:
        means: [N, 3] world positions.
        views: cameras (viewmat world-to-camera, K at the working resolution, width, height).
        near: a view counts only where the centre's depth z > near.
        margin: ... and only where it projects inside the image grown by this fraction of its
            size on every side.
    Returns:
        [N] max over the counting views of max(fx, fy) / z; 0 where no view counts.
    """
    means = means.detach()
    rate = torch.zeros(means.shape[0], dtype=means.dtype, device=means.device)
    for v in views:
        vm = torch.as_tensor(v.viewmat, dtype=means.dtype, device=means.device)
        K = v.K
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        p = means @ vm[:3, :3].T + vm[:3, 3]
        z = p[:, 2]
        zs = torch.where(z > near, z, torch.ones_like(z))  # no division by ~0 for culled ones
        u = fx * p[:, 0] / zs + cx
        w = fy * p[:, 1] / zs + cy
        mw, mh = margin * v.width, margin * v.height
        seen = (z > near) & (u >= -mw) & (u <= v.width + mw) & (w >= -mh) & (w <= v.height + mh)
        rate = torch.where(seen, torch.maximum(rate, max(fx, fy) / zs), rate)
    return rate


@torch.no_grad()
def compute_filter3d(
    means: torch.Tensor,
    views: Sequence[View],
    *,
    filter_variance: float = FILTER_VARIANCE,
    near: float = NEAR,
    margin: float = MARGIN,
) -> torch.Tensor:
    """The 3D filter's variance s^2 [N] (world units^2) of Gaussians centred at ``means`` [N, 3].

    s^2 = filter_variance / rate^2 with rate from :func:`max_sampling_rate`. A centre no view
    sees gets the lowest rate of those seen (the widest filter, as Mip-Splatting); if none is
    seen at all the filter is 0.
    """
    rate = max_sampling_rate(means, views, near=near, margin=margin)
    seen = rate > 0
    if not bool(seen.any()):
        return torch.zeros_like(rate)
    rate = torch.where(seen, rate, rate[seen].min())
    return filter_variance / rate.square()


def update_filter3d(model: GaussianModel, views: Sequence[View], **kwargs: float) -> torch.Tensor:
    """:func:`compute_filter3d` for the model's current Gaussians: [N] on the model's device.

    Call it again whenever the Gaussians' count or positions change (densification, MCMC
    relocation, resume without a saved filter). ``kwargs``: those of :func:`compute_filter3d`.
    """
    return compute_filter3d(model.means, views, **kwargs)


def filtered_scales(scales: torch.Tensor, filter3d: torch.Tensor) -> torch.Tensor:
    """[N, 3] linear scales, [N] filter variance -> [N, 3] sqrt(scales^2 + s^2)."""
    return torch.sqrt(scales.square() + filter3d[:, None])


def filtered_opacities(
    opacities: torch.Tensor, scales: torch.Tensor, filter3d: torch.Tensor
) -> torch.Tensor:
    """[N] opacity * sqrt(det(Sigma) / det(Sigma + s^2 I)), from [N, 3] linear scales.

    The determinant ratio is taken per axis (a product of ratios in (0, 1]) so it neither
    underflows for tiny Gaussians nor needs the rotation (det is rotation invariant).
    """
    s2 = scales.square()
    return opacities * torch.sqrt((s2 / (s2 + filter3d[:, None])).prod(dim=-1))


def check_filter3d(filter3d: torch.Tensor, n: int, *, values: bool = True) -> None:
    """ValueError unless ``filter3d`` is an [n] tensor (of finite values >= 0 if ``values``)."""
    if not isinstance(filter3d, torch.Tensor) or tuple(filter3d.shape) != (n,):
        shape = list(filter3d.shape) if isinstance(filter3d, torch.Tensor) else type(filter3d)
        raise ValueError(
            f"filter3d must have shape [{n}] (one variance per Gaussian), got {shape}; "
            "recompute it with update_filter3d after the Gaussians change"
        )
    if values and (not bool(torch.isfinite(filter3d).all()) or bool((filter3d < 0).any())):
        raise ValueError("filter3d must hold finite variances >= 0")


@torch.no_grad()
def baked_model(model: GaussianModel, filter3d: torch.Tensor) -> GaussianModel:
    """A copy of ``model`` with the 3D filter folded into its scales and opacities (no
    optimizers): what a standard 3DGS renderer needs to show the filtered model."""
    check_filter3d(filter3d, model.num_gaussians)
    scales = model.scales
    params = {k: v.detach().clone() for k, v in model.params.items()}
    params["log_scales"] = torch.log(filtered_scales(scales, filter3d))
    op = filtered_opacities(model.opacities, scales, filter3d)
    params["opacity_logits"] = torch.logit(op.clamp(1e-12, 1.0 - 1e-7))
    return GaussianModel(params, model.sh_degree, primitive=model.primitive)
