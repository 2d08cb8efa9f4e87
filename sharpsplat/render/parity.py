"""Parity checks of a backend against the reference (used by the tests and scripts/check_cuda.py)."""

from __future__ import annotations

import torch

from sharpsplat.render import rasterize

NAMES = ("means", "quats", "scales", "opacities", "colors", "means2d")


def render_with_grads(
    backend, means, quats, scales, opacities, colors, viewmat, K, w, h, device="cpu", **kw
):
    """Render on ``device``, back-propagate a fixed random weighting of image, alpha and depth.

    Returns (RenderOutput, dict name -> gradient on the CPU) for the five inputs and means2d.
    """
    params = [
        t.detach().clone().to(device).requires_grad_(True)
        for t in (means, quats, scales, opacities, colors)
    ]
    kw = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in kw.items()}
    out = rasterize(*params, viewmat.to(device), K.to(device), w, h, backend=backend, **kw)
    g = torch.Generator().manual_seed(123)

    def weights(x: torch.Tensor) -> torch.Tensor:
        return torch.rand(x.shape, generator=g).to(device)

    loss = (out.image * weights(out.image)).sum() + (out.alpha * weights(out.alpha)).sum()
    loss = loss + 0.1 * (out.depth * weights(out.depth)).sum()
    if loss.requires_grad:
        loss.backward()
    grads = [p.grad for p in params] + [out.means2d.grad if out.means2d.requires_grad else None]
    grads = [None if t is None else t.cpu() for t in grads]
    return out, dict(zip(NAMES, grads, strict=True))


def cut_margin(scene_args: tuple, *, eps2d: float = 0.3, antialiased: bool = False) -> float:
    """How close a scene comes to the 1/255 alpha cut: min over (pixel centre, Gaussian) of
    |alpha - 1/255| / (1/255), from the reference's projection (its default near/far planes).

    A pair right at the cut is kept by one backend's rounding and dropped by the other's
    (another CPU's exp can tip it), which moves that pixel by up to ~1/255 of a colour: not a
    parity error. Parity scenes assert a margin so a case is not decided by such a pair."""
    from sharpsplat.render.reference import ALPHA_MIN, project_compensated

    means, quats, scales, opacities, _, viewmat, K, w, h = scene_args
    with torch.no_grad():
        m2, con, _, radius, _, comp = project_compensated(
            means, quats, scales, viewmat, K, w, h, eps2d, 0.01, 1e10, antialiased
        )
        o = opacities * comp if antialiased else opacities
        keep = radius > 0
        m2, con, o = m2[keep], con[keep], o[keep]
        ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1).to(m2) + 0.5  # [P, 2]
        best = float("inf")
        for chunk in pix.split(4096):
            d = m2[None] - chunk[:, None]  # [p, n, 2]
            dx, dy = d[..., 0], d[..., 1]
            power = -0.5 * (con[:, 0] * dx * dx + con[:, 2] * dy * dy) - con[:, 1] * dx * dy
            alpha = o * torch.exp(power)
            gap = torch.where(power <= 0, (alpha - ALPHA_MIN).abs(), torch.inf)
            best = min(best, gap.min().item() / ALPHA_MIN) if gap.numel() else best
    return best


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


def measure(scene_args, kw, *, backend="cpu", device="cpu"):
    """Render ``backend`` and the reference on ``device`` with the same loss.

    Returns (out, ref_out, grads, ref_grads, errors): errors maps "image", "alpha", "depth"
    (max abs difference; depth relative to its scale) and "grad <name>" (`rel_err`).
    """
    a, ga = render_with_grads(backend, *scene_args, device=device, **kw)
    b, gb = render_with_grads("reference", *scene_args, device=device, **kw)
    err = {
        "image": (a.image - b.image).abs().max().item(),
        "alpha": (a.alpha - b.alpha).abs().max().item(),
        # Depth is in scene units (~2-6 here): compare relative to the depth scale.
        "depth": (a.depth - b.depth).abs().max().item() / max(1.0, b.depth.abs().max().item()),
    }
    for name in NAMES:
        err[f"grad {name}"] = rel_err(ga[name], gb[name])
    return a, b, ga, gb, err


def compare(
    scene_args, kw, *, img_tol=1e-5, grad_tol=1e-4, backend="cpu", device="cpu", exact_bins=True
):
    """Assert forward and gradient parity of ``backend`` against the reference.

    ``exact_bins``: also require identical radii and no more rasterized (tile, Gaussian)
    pairs than the reference's 3-sigma rects give (not for gsplat, whose radii are defined
    differently; the cpu backend leaves out the tiles its alpha-1/255 box misses).
    Returns (out, ref_out, grads, ref_grads).
    """
    a, b, ga, gb, err = measure(scene_args, kw, backend=backend, device=device)
    for name, e in err.items():
        tol = grad_tol if name.startswith("grad") else img_tol
        assert e <= tol, f"{name}: error {e:.2e} > {tol:.0e}"
    if exact_bins:
        assert torch.equal(a.radii, b.radii)
        assert a.n_intersections <= b.n_intersections
    return a, b, ga, gb
