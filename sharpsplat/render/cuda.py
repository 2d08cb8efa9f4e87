"""The ``cuda`` backend: gsplat's CUDA kernels (gsplat 1.5.x) behind our signature.

Imported only when this backend is used, so a CPU install never needs or imports gsplat.
Differences from the ``cpu``/``reference`` semantics, all inside gsplat's kernels:

- alpha is clamped at 0.999 whatever ``alpha_max`` says (a warning is issued once when they
  differ); compare backends with ``alpha_max=0.999``.
- screen radii follow gsplat: per axis, opacity-aware (up to 3.33 sigma), reported here as the
  larger of the two; Gaussians with opacity < 1/255 are culled. Pixels that get alpha >= 1/255
  are the same in both definitions for opacities <= 0.35, so images agree exactly there.
- ``means2d`` is a leaf copy of gsplat's projected means: after ``backward()`` its ``.grad``
  holds dL/d(means2d) (filled by a hook), but using it in a loss does not reach the model.
- ``antialiased`` is gsplat's ``rasterize_mode="antialiased"`` (the same compensation, computed
  by gsplat), ``absgrad`` its ``absgrad=True`` (copied into ``means2d.absgrad`` by the hook).
"""

from __future__ import annotations

import warnings

import torch

from sharpsplat.render.types import RenderOutput

GSPLAT_ALPHA_MAX = 0.999


def rasterize_cuda(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    viewmat: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    *,
    sh_degree: int | None,
    background: torch.Tensor,
    alpha_max: float,
    near_plane: float,
    far_plane: float,
    eps2d: float,
    antialiased: bool = False,
    absgrad: bool = False,
) -> RenderOutput:
    """Validated float32 CUDA inputs -> RenderOutput (contract: `sharpsplat.render.rasterize`)."""
    try:
        from gsplat import rasterization
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise RuntimeError(
            "the 'cuda' backend needs gsplat 1.5.x: pip install .[cuda] (or use backend='cpu')"
        ) from exc
    if abs(alpha_max - GSPLAT_ALPHA_MAX) > 1e-9:
        warnings.warn(
            f"gsplat clamps alpha at {GSPLAT_ALPHA_MAX}; alpha_max={alpha_max} is not honoured "
            "by the cuda backend",
            stacklevel=3,
        )
    n = means.shape[0]
    if n == 0:  # gsplat does not accept empty inputs; the answer is the background
        z = means.new_zeros
        return RenderOutput(
            image=background.expand(height, width, 3).clone(), alpha=z(height, width, 1),
            depth=z(height, width, 1), radii=torch.zeros(0, dtype=torch.int32, device=means.device),
            visible=torch.zeros(0, dtype=torch.bool, device=means.device), means2d=z(0, 2),
            depths=z(0), n_intersections=0, backend="cuda",
        )  # fmt: skip
    render, alphas, meta = rasterization(
        means, quats, scales, opacities, colors, viewmat[None], K[None], width, height,
        near_plane=near_plane, far_plane=far_plane, eps2d=eps2d, sh_degree=sh_degree,
        packed=False, tile_size=16, backgrounds=background[None], render_mode="RGB+ED",
        rasterize_mode="antialiased" if antialiased else "classic", radius_clip=0.0,
        absgrad=absgrad,
    )  # fmt: skip
    m2_gsplat = meta["means2d"]  # [1, N, 2]
    means2d = m2_gsplat[0].detach().clone()
    if m2_gsplat.requires_grad:
        means2d.requires_grad_(True)
        if absgrad:
            means2d.absgrad = None

        def _copy_grad(g: torch.Tensor) -> None:
            means2d.grad = g[0].clone() if means2d.grad is None else means2d.grad + g[0]
            # gsplat's rasterizer backward set m2_gsplat.absgrad [1, N, 2] before this hook ran
            abs_g = getattr(m2_gsplat, "absgrad", None) if absgrad else None
            if abs_g is not None:
                prev = means2d.absgrad
                means2d.absgrad = abs_g[0].clone() if prev is None else prev + abs_g[0]

        m2_gsplat.register_hook(_copy_grad)
    radii = meta["radii"][0]
    if radii.dim() == 2:  # gsplat >= 1.5: per-axis radii
        radii = radii.max(dim=-1).values
    radii = radii.to(torch.int32)
    isect = meta.get("isect_ids")
    return RenderOutput(
        image=render[0, ..., :3],
        alpha=alphas[0],
        depth=render[0, ..., 3:4],
        radii=radii,
        visible=radii > 0,
        means2d=means2d,
        depths=meta["depths"][0].detach(),
        n_intersections=int(isect.numel()) if isect is not None else -1,
        backend="cuda",
    )
