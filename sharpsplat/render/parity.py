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


SURFEL_NAMES = ("means", "quats", "scales", "opacities", "feats", "means2d")


def random_surfels(n: int, w: int, h: int, seed: int) -> tuple:
    """A random surfel scene in front of a slightly turned camera, disks a few pixels wide or
    more (so gsplat's footprints and ours cover the same pixels): (means, quats, scales [N, 2],
    opacities, feats [N, 3], viewmat, K, w, h), float64 on the CPU."""
    g = torch.Generator().manual_seed(seed)
    d = torch.float64
    means = (torch.rand(n, 3, generator=g, dtype=d) - 0.5) * torch.tensor([1.6, 1.2, 1.0], dtype=d)
    means[:, 2] += 2.5
    quats = torch.randn(n, 4, generator=g, dtype=d)
    scales = 0.05 + 0.15 * torch.rand(n, 2, generator=g, dtype=d)
    opac = 0.2 + 0.7 * torch.rand(n, generator=g, dtype=d)
    feats = torch.rand(n, 3, generator=g, dtype=d)
    f = 1.25 * w
    K = torch.tensor([[f, 0, w / 2 + 0.3], [0, 1.04 * f, h / 2 - 0.4], [0, 0, 1]], dtype=d)
    view = torch.eye(4, dtype=d)
    skew = torch.tensor([[0, -0.1, 0.05], [0.1, 0, -0.08], [-0.05, 0.08, 0]], dtype=d)
    view[:3, :3] = torch.linalg.matrix_exp(skew)
    view[:3, 3] = torch.tensor([0.05, -0.02, 0.1], dtype=d)
    return means, quats, scales, opac, feats, view, K, w, h


def measure_surfels(scene: tuple, *, backend: str, device: str, background=None) -> dict:
    """``backend`` (float32 on ``device``) against the reference (float64, CPU) on a surfel
    scene (`random_surfels`), the same random weighting of features, alpha and normals
    back-propagated. Depth is left out: gsplat composites centre depths (render/surfel_cuda.py).
    Returns errors: "feats", "alpha", "normals" (max abs difference) and "grad <name>"
    (`rel_err`) for the five inputs and means2d."""
    from sharpsplat.render.surfel import rasterize_surfels

    *params, view, K, w, h = scene
    bg = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64) if background is None else background
    runs = []
    for b, dev, dt in ((backend, device, torch.float32), ("reference", "cpu", torch.float64)):
        ps = [p.detach().to(dev, dt).requires_grad_(True) for p in params]
        out = rasterize_surfels(*ps, view.to(dev, dt), K.to(dev, dt), w, h, backend=b,
                                background=bg.to(dev, dt), alpha_max=0.999)  # fmt: skip
        g = torch.Generator().manual_seed(321)
        loss = sum((out[k] * torch.rand(out[k].shape, generator=g).to(dev, dt)).sum()
                   for k in ("feats", "alpha", "normals"))  # fmt: skip
        loss.backward()
        grads = [p.grad for p in ps] + [out["means2d"].grad]
        runs.append(({k: out[k].detach().cpu().double() for k in ("feats", "alpha", "normals")},
                     [None if x is None else x.cpu().double() for x in grads]))  # fmt: skip
    (a, ga), (r, gr) = runs
    flat = [n for n, y in zip(SURFEL_NAMES, gr, strict=True) if y is None or not y.abs().max() > 0]
    if flat:  # a check that such a gradient agrees would pass on anything
        raise ValueError(f"the scene leaves the reference's gradient of {', '.join(flat)} at zero")
    err = {k: (a[k] - r[k]).abs().max().item() for k in a}
    for name, x, y in zip(SURFEL_NAMES, ga, gr, strict=True):
        err[f"grad {name}"] = rel_err(x, y)
    return err
