"""The ``cuda`` backend: gsplat's CUDA kernels (gsplat 1.5.x) behind our signature.

Imported only when this backend is used, so a CPU install never needs or imports gsplat.
Differences from the ``cpu``/``reference`` semantics, all inside gsplat's kernels:

- alpha is clamped at 0.999 whatever ``alpha_max`` says: gsplat's kernels have the constant
  built in. Another ``alpha_max`` is warned about once per process; train with
  ``--alpha-max 0.999`` to give every backend the same cap (the default, 0.99, is Inria's).
- screen radii follow gsplat: per axis, opacity-aware (up to 3.33 sigma), reported here as the
  larger of the two; Gaussians with opacity < 1/255 are culled. Pixels that get alpha >= 1/255
  are the same in both definitions for opacities <= 0.35, so images agree exactly there.
- ``means2d`` is gsplat's own projected means (row 0 of its ``meta["means2d"]`` [1, N, 2]),
  a non-leaf tensor of the autograd graph as the contract says: what is computed from it
  reaches the model. gsplat's rasterizer consumes the [1, N, 2] tensor, not this row, so
  autograd would leave ``means2d.grad`` empty; a hook on gsplat's tensor fills it with
  dL/d(means2d) after ``backward()`` (adding up over backward passes like ``.grad``), and
  ``means2d.absgrad`` with gsplat's absgrad. Two differences from autograd's own ``.grad``, both
  the hook's: ``torch.autograd.grad`` through the render adds to it too (as to absgrad), and a
  loss that also uses ``means2d`` directly after ``retain_grad()`` counts that part twice.
- ``antialiased`` is gsplat's ``rasterize_mode="antialiased"`` (the same compensation, computed
  by gsplat), ``absgrad`` its ``absgrad=True``.
"""

from __future__ import annotations

import warnings
import weakref

import torch

from sharpsplat.render.types import RenderOutput

GSPLAT_ALPHA_MAX = 0.999
_warned_alpha: set[float] = set()  # alpha_max values already warned about (once each)


def gsplat_function(name: str):
    """gsplat's function ``name``, or one RuntimeError line saying how to install gsplat."""
    try:
        import gsplat
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise RuntimeError(
            "the 'cuda' backend needs gsplat 1.5.x: pip install .[cuda] (or use backend='cpu')"
        ) from exc
    return getattr(gsplat, name)


def warn_alpha_max(alpha_max: float, stacklevel: int) -> None:
    """Warn once per process and value when ``alpha_max`` is not the cap gsplat's kernels use."""
    if abs(alpha_max - GSPLAT_ALPHA_MAX) > 1e-9 and alpha_max not in _warned_alpha:
        _warned_alpha.add(alpha_max)
        warnings.warn(
            f"the cuda backend (gsplat) clamps alpha at {GSPLAT_ALPHA_MAX}, not at alpha_max="
            f"{alpha_max}; train with --alpha-max {GSPLAT_ALPHA_MAX} for the same cap on every "
            "backend",
            stacklevel=stacklevel,
        )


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
    rasterization = gsplat_function("rasterization")
    warn_alpha_max(alpha_max, stacklevel=4)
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
    m2_gsplat = meta["means2d"]  # [1, N, 2], the tensor gsplat's rasterizer consumed
    means2d = m2_gsplat[0]  # a view: in the graph, so a loss on it reaches the model
    if m2_gsplat.requires_grad:
        means2d.retain_grad()  # as the contract says (the hook below fills .grad)
        if absgrad:
            means2d.absgrad = None
        view = weakref.ref(means2d)  # no reference cycle through gsplat's tensor and its hook

        def _fill_grad(g: torch.Tensor) -> None:
            m2 = view()
            if m2 is None:  # the caller dropped means2d: nothing to fill
                return
            m2.grad = g[0].clone() if m2.grad is None else m2.grad + g[0]
            # gsplat's rasterizer backward set m2_gsplat.absgrad [1, N, 2] before this hook ran
            abs_g = getattr(m2_gsplat, "absgrad", None) if absgrad else None
            if abs_g is not None:
                prev = getattr(m2, "absgrad", None)
                m2.absgrad = abs_g[0].clone() if prev is None else prev + abs_g[0]

        m2_gsplat.register_hook(_fill_grad)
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
