"""Parity checks of a backend against the reference (used by the tests and scripts/check_cuda.py)."""

from __future__ import annotations

import torch

from sharpsplat.render import rasterize

NAMES = ("means", "quats", "scales", "opacities", "colors", "means2d")


def render_with_grads(backend, means, quats, scales, opacities, colors, viewmat, K, w, h, **kw):
    """Render, back-propagate a random weighting of image, alpha and depth.

    Returns (RenderOutput, dict name -> gradient) for the five inputs and means2d.
    """
    params = [
        t.detach().clone().requires_grad_(True) for t in (means, quats, scales, opacities, colors)
    ]
    out = rasterize(*params, viewmat, K, w, h, backend=backend, **kw)
    g = torch.Generator().manual_seed(123)
    loss = (out.image * torch.rand(out.image.shape, generator=g)).sum()
    loss = loss + (out.alpha * torch.rand(out.alpha.shape, generator=g)).sum()
    loss = loss + 0.1 * (out.depth * torch.rand(out.depth.shape, generator=g)).sum()
    if loss.requires_grad:
        loss.backward()
    grads = [p.grad for p in params] + [out.means2d.grad if out.means2d.requires_grad else None]
    return out, dict(zip(NAMES, grads, strict=True))


def rel_err(a: torch.Tensor | None, b: torch.Tensor | None) -> float:
    """max |a - b| / max |b| (0 when both are zero); None is treated as zeros."""
    if a is None and b is None:
        return 0.0
    a = torch.zeros_like(b) if a is None else a
    b = torch.zeros_like(a) if b is None else b
    scale = b.abs().max().item() if b.numel() else 0.0
    diff = (a - b).abs().max().item() if b.numel() else 0.0
    if scale == 0.0:
        return diff
    return diff / scale


def compare(scene_args, kw, *, img_tol=1e-5, grad_tol=1e-4, backend="cpu"):
    """Assert forward and gradient parity of ``backend`` against the reference."""
    a, ga = render_with_grads(backend, *scene_args, **kw)
    b, gb = render_with_grads("reference", *scene_args, **kw)
    assert (a.image - b.image).abs().max().item() <= img_tol
    assert (a.alpha - b.alpha).abs().max().item() <= img_tol
    # Depth is in scene units (~2-6 here): compare relative to the depth scale.
    dscale = max(1.0, b.depth.abs().max().item())
    assert (a.depth - b.depth).abs().max().item() <= img_tol * dscale
    assert torch.equal(a.radii, b.radii)
    assert a.n_intersections == b.n_intersections
    for name in NAMES:
        err = rel_err(ga[name], gb[name])
        assert err <= grad_tol, f"{name}: relative gradient error {err:.2e}"
    return a, b, ga, gb
