"""Render a GaussianModel from a View: where the model meets the renderer (the one place that
maps a model's parameters onto `rasterize`), used by training and evaluation alike."""

from __future__ import annotations

import torch

from sharpsplat.gaussians.filter3d import check_filter3d, filtered_opacities, filtered_scales
from sharpsplat.gaussians.model import GaussianModel
from sharpsplat.render import RenderOutput, rasterize
from sharpsplat.render.api import ALPHA_MAX
from sharpsplat.scene.types import View


def render_view(
    model: GaussianModel,
    view: View,
    *,
    background: torch.Tensor | None = None,
    backend: str = "auto",
    sh_degree: int | None = None,
    filter3d: torch.Tensor | None = None,
    antialiased: bool = False,
    eps2d: float = 0.3,
    absgrad: bool = False,
    alpha_max: float = ALPHA_MAX,
    opacity_factor: torch.Tensor | None = None,
) -> RenderOutput:
    """Differentiable render of ``model`` from ``view`` at the view's working resolution.

    Args:
        model: the Gaussians (any device; the camera follows it).
        view: camera (viewmat world-to-camera, K in working-resolution pixels, width, height).
        background: [3] RGB in [0, 1] behind the Gaussians; None = black.
        backend: rasterizer backend ("auto", "cpu", "cuda", "reference").
        sh_degree: SH degree to evaluate (<= model.sh_degree); default the model's.
        filter3d: [N] variance of Mip-Splatting's 3D smoothing filter per Gaussian
            (gaussians/filter3d.py: ``update_filter3d``), a constant; None = no 3D filter.
            Scales and opacities are filtered differentiably before rasterizing.
        antialiased, eps2d, absgrad: as `sharpsplat.render.rasterize` (the 2D Mip filter is
            ``antialiased=True, eps2d=0.1``; ``filter3d.render_settings("mip")`` gives both).
        alpha_max: the cap on each Gaussian's alpha, as `sharpsplat.render.rasterize`; training
            passes its config's (``TrainConfig.alpha_max``), so every backend gets the same one
            (the cuda backend can only do 0.999 and says so).
        opacity_factor: [N] multipliers of the opacities, the products capped at 1
            (training's Gaussian dropout, gaussians/dropout.py: 0 leaves a Gaussian out);
            None = the opacities as they are.
    Returns:
        RenderOutput with image [H, W, 3], alpha [H, W, 1], depth [H, W, 1], radii [N],
        means2d [N, 2] (pixels; its .grad after backward feeds densification; with
        ``absgrad`` also .absgrad), ...
    """
    device = model.device
    degree = model.sh_degree if sh_degree is None else sh_degree
    opacities = model.opacities
    if opacity_factor is not None:
        opacities = (opacities * opacity_factor.to(opacities)).clamp(max=1.0)
    if model.primitive == "2dgs":
        if filter3d is not None or antialiased or absgrad:
            raise ValueError("2DGS surfels render without Mip filters or absgrad")
        return _render_surfels(model, view, background, backend, degree, alpha_max, opacities)
    viewmat = torch.as_tensor(view.viewmat, dtype=torch.float32, device=device)
    K = torch.as_tensor(view.K, dtype=torch.float32, device=device)
    if background is not None:
        background = background.to(device=device, dtype=torch.float32)
    scales = model.scales
    if filter3d is not None:
        check_filter3d(filter3d, model.num_gaussians, values=False)  # shape only: per step
        filter3d = filter3d.detach().to(device=device, dtype=torch.float32)
        opacities = filtered_opacities(opacities, scales, filter3d)
        scales = filtered_scales(scales, filter3d)
    return rasterize(
        model.means,
        model.params["quats"],  # the rasterizer normalises (and differentiates through it)
        scales,
        opacities,
        model.sh_split(degree),  # read in place by the cpu backend (no copy per render)
        viewmat,
        K,
        int(view.width),
        int(view.height),
        sh_degree=degree,
        background=background,
        eps2d=eps2d,
        antialiased=antialiased,
        absgrad=absgrad,
        alpha_max=alpha_max,
        backend=backend,
    )


def _render_surfels(
    model: GaussianModel,
    view: View,
    background: torch.Tensor | None,
    backend: str,
    degree: int,
    alpha_max: float,
    opacities: torch.Tensor,
) -> RenderOutput:
    """`render_view` for a 2DGS model (render/surfel.py): SH colours (the 3DGS kernel's on the
    cpu backend, PyTorch's elsewhere), the disk spanned by the first two scales; depth is the
    expected depth, plus normals and the median depth. ``auto``: cuda for a model on a CUDA
    device (gsplat), else cpu."""
    from sharpsplat.render.api import resolve_backend
    from sharpsplat.render.cpu import sh_colors_cpu
    from sharpsplat.render.reference import sh_colors
    from sharpsplat.render.surfel import SURFEL_BACKENDS, rasterize_surfels

    if backend not in ("auto", *SURFEL_BACKENDS):
        raise ValueError(
            f"2DGS surfels render on the {', '.join(SURFEL_BACKENDS)} backend, not {backend!r}"
        )
    device = model.device
    viewmat = torch.as_tensor(view.viewmat, dtype=torch.float32, device=device)
    K = torch.as_tensor(view.K, dtype=torch.float32, device=device)
    if background is not None:
        background = background.to(device=device, dtype=torch.float32)
    b = resolve_backend(backend, device)
    if b != "cpu":  # the reference's and gsplat's colours: PyTorch on any device
        colors = sh_colors(degree, model.sh(degree), model.means, viewmat)
    else:  # the model's two SH tensors read in place
        colors = sh_colors_cpu(degree, model.sh_split(degree), model.means, viewmat)
    out = rasterize_surfels(
        model.means, model.params["quats"], model.scales[:, :2], opacities, colors,
        viewmat, K, int(view.width), int(view.height), backend=b, background=background,
        alpha_max=alpha_max,
    )  # fmt: skip
    return RenderOutput(
        image=out["feats"],
        alpha=out["alpha"],
        depth=out["depth"],
        radii=out["radii"],
        visible=out["radii"] > 0,
        means2d=out["means2d"],
        depths=out["depths"],
        n_intersections=out["n_intersections"],
        backend=b,
        normals=out["normals"],
        median_depth=out["median_depth"],
        distortion=out["distortion"],
    )
