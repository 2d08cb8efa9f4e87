"""The reference rasterizer against first principles: a per-pixel loop, analytic values,
and float64 gradcheck."""

from __future__ import annotations

import math

import pytest
import torch

from sharpsplat.render import rasterize
from sharpsplat.render.reference import ALPHA_MIN, T_MIN, project, sh_colors
from sharpsplat.render.synthetic import random_scene


def _loop_render(sc, alpha_max=0.99, bg=(0.1, 0.2, 0.3)):
    """Sequential per-pixel compositing written straight from the 3DGS rules (slow)."""
    means2d, conics, depths, radius, rect = project(
        sc.means, sc.quats, sc.scales, sc.viewmat, sc.K, sc.width, sc.height, 0.3, 0.01, 1e10
    )
    rgb = (
        sc.colors
        if sc.sh_degree is None
        else sh_colors(sc.sh_degree, sc.colors, sc.means, sc.viewmat)
    )
    order = sorted(range(len(depths)), key=lambda i: (float(depths[i]), i))
    img = torch.zeros(sc.height, sc.width, 3, dtype=torch.float64)
    for py in range(sc.height):
        for px in range(sc.width):
            tx, ty = px // 16, py // 16
            T, C = 1.0, torch.zeros(3, dtype=torch.float64)
            for i in order:
                x0, x1, y0, y1 = rect[i].tolist()
                if radius[i] <= 0 or not (x0 <= tx < x1 and y0 <= ty < y1):
                    continue
                dx = float(means2d[i, 0]) - (px + 0.5)
                dy = float(means2d[i, 1]) - (py + 0.5)
                a, b, c = conics[i].tolist()
                power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
                if power > 0:
                    continue
                alpha = min(alpha_max, float(sc.opacities[i]) * math.exp(power))
                if alpha < ALPHA_MIN:
                    continue
                if T * (1 - alpha) < T_MIN:
                    break
                C += rgb[i].double() * alpha * T
                T *= 1 - alpha
            img[py, px] = C + T * torch.tensor(bg, dtype=torch.float64)
    return img


@pytest.mark.parametrize("sh_degree", [None, 2])
def test_reference_matches_per_pixel_loop(sh_degree):
    # Image 37x21 (not tile multiples), Gaussians partly outside; dense enough to saturate.
    sc = random_scene(
        40, 37, 21, sh_degree=sh_degree, radius_px=(2, 14), opacity=(0.3, 0.99), seed=3
    )
    bg = torch.tensor([0.1, 0.2, 0.3])
    with torch.no_grad():
        out = rasterize(*sc.args(), sh_degree=sh_degree, background=bg, backend="reference")
        want = _loop_render(sc)
    assert (out.image.double() - want).abs().max() < 1e-5


def test_single_gaussian_analytic():
    # Isotropic Gaussian straight ahead: alpha at the centre pixel = o exp(-0.5 d^T Sigma^-1 d).
    f, z, s, o = 50.0, 4.0, 0.2, 0.6
    K = torch.tensor([[f, 0, 16.0], [0, f, 16.0], [0, 0, 1]])
    means = torch.tensor([[0.0, 0.0, z]])
    out = rasterize(
        means, torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), s), torch.tensor([o]),
        torch.tensor([[1.0, 0.5, 0.25]]), torch.eye(4), K, 32, 32, backend="reference",
    )  # fmt: skip
    var = (s * f / z) ** 2 + 0.3  # pixels^2, with the 0.3 dilation
    d = 0.5  # pixel (16, 16) has its centre at 16.5; the mean projects to 16.0
    alpha = o * math.exp(-0.5 * (d * d + d * d) / var)
    assert out.image[16, 16, 0].item() == pytest.approx(alpha, rel=1e-5)
    assert out.image[16, 16, 1].item() == pytest.approx(0.5 * alpha, rel=1e-5)
    assert out.alpha[16, 16, 0].item() == pytest.approx(alpha, rel=1e-5)
    assert out.depth[16, 16, 0].item() == pytest.approx(z, rel=1e-6)
    assert out.radii[0].item() == math.ceil(3 * math.sqrt(var))
    assert out.means2d[0].tolist() == pytest.approx([16.0, 16.0])


@pytest.mark.parametrize("sh_degree", [None, 3])
def test_reference_gradcheck_float64(sh_degree):
    sc = random_scene(3 if sh_degree else 6, 20, 18, sh_degree=sh_degree, radius_px=(3, 9), opacity=(0.2, 0.8),
                      seed=1, dtype=torch.float64)  # fmt: skip
    bg = torch.tensor([0.2, 0.3, 0.4], dtype=torch.float64)
    w_img = torch.rand(18, 20, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))

    def f(means, quats, scales, opac, colors):
        out = rasterize(means, quats, scales, opac, colors, sc.viewmat, sc.K, 20, 18,
                        sh_degree=sh_degree, background=bg, backend="reference")  # fmt: skip
        return (out.image * w_img).sum() + 0.3 * out.alpha.sum() + 0.1 * out.depth.sum()

    params = [p.detach().clone().requires_grad_(True) for p in sc.params()]
    assert torch.autograd.gradcheck(f, params, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_means2d_grad_matches_finite_difference():
    # A 16x16 image is one tile, so the render is composite_tile over the depth-sorted visible
    # Gaussians; finite differences in means2d there must match out.means2d.grad.
    from sharpsplat.render.reference import composite_tile

    sc = random_scene(5, 16, 16, sh_degree=None, radius_px=(4, 8), seed=2, dtype=torch.float64)
    for p in sc.params():
        p.requires_grad_(True)
    bg = torch.zeros(3, dtype=torch.float64)
    w_img = torch.rand(16, 16, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    out = rasterize(*sc.args(), background=bg, backend="reference")
    (out.image * w_img).sum().backward()
    g2 = out.means2d.grad
    m2, con, dep, rad, _ = (t.detach() for t in project(
        sc.means, sc.quats, sc.scales, sc.viewmat, sc.K, 16, 16, 0.3, 0.01, 1e10))  # fmt: skip
    ids = torch.sort(dep, stable=True).indices
    ids = ids[rad[ids] > 0]
    gy, gx = torch.meshgrid(torch.arange(16), torch.arange(16), indexing="ij")
    pix = torch.stack([gx.reshape(-1), gy.reshape(-1)], -1).double() + 0.5
    op, col = sc.opacities.detach(), sc.colors.detach()

    def loss(m):
        rgb, _, _ = composite_tile(m[ids], con[ids], col[ids], op[ids], dep[ids], pix, bg, 0.99)
        return (rgb.reshape(16, 16, 3) * w_img).sum()

    fd = torch.zeros_like(m2)
    for i in range(m2.shape[0]):
        for k in range(2):
            e = torch.zeros_like(m2)
            e[i, k] = 1e-6
            fd[i, k] = (loss(m2 + e) - loss(m2 - e)) / 2e-6
    assert fd.abs().max() > 1e-3
    torch.testing.assert_close(g2, fd, rtol=1e-5, atol=1e-7)
