"""Orthographic projection (render/ortho.py): cpu and reference compositors agree, and the
footprints, positions and depths are the ones the camera model says."""

from __future__ import annotations

import math

import pytest
import torch

from sharpsplat.render import reference
from sharpsplat.render.ortho import project_ortho, rasterize_ortho, view_direction

BG = torch.tensor([0.2, 0.5, 0.9])


def _rotation(angle: float, axis=(0.3, 1.0, 0.2)) -> torch.Tensor:
    ax = torch.tensor(axis, dtype=torch.float64)
    ax = ax / ax.norm()
    Kx = torch.tensor([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
    return (
        torch.eye(3, dtype=torch.float64) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx
    )


def ortho_scene(n, w, h, *, fx=20.0, fy=None, sh=False, seed=0, radius_px=(1.0, 20.0)):
    """N Gaussians in the view box of a rotated orthographic camera (fx px per world unit)."""
    g = torch.Generator().manual_seed(seed)
    fy = fx if fy is None else fy
    cx, cy = 0.4 * w, 0.55 * h
    K = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float64)
    u = (-0.1 + 1.2 * torch.rand(n, generator=g, dtype=torch.float64)) * w
    v = (-0.1 + 1.2 * torch.rand(n, generator=g, dtype=torch.float64)) * h
    z = 2.0 + 4.0 * torch.rand(n, generator=g, dtype=torch.float64)
    cam = torch.stack([(u - cx) / fx, (v - cy) / fy, z], dim=-1)
    lo, hi = radius_px
    r = lo * (hi / lo) ** torch.rand(n, generator=g, dtype=torch.float64)
    s = (r / 3.0 / fx)[:, None] * torch.exp(0.5 * (torch.rand(n, 3, generator=g) - 0.5))
    R = _rotation(0.4)
    t = torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64)
    vm = torch.eye(4, dtype=torch.float64)
    vm[:3, :3], vm[:3, 3] = R, t
    means = (cam - t) @ R
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    op = 0.05 + 0.9 * torch.rand(n, generator=g, dtype=torch.float64)
    if sh:
        colors = 0.15 * torch.randn(n, 16, 3, generator=g, dtype=torch.float64)
        colors[:, 0] = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) / reference.SH_C0
    else:
        colors = torch.rand(n, 3, generator=g, dtype=torch.float64)
    f = torch.float32
    return [x.to(f) for x in (means, quats, s, op, colors, vm, K)] + [w, h]


@pytest.mark.parametrize(
    "n, w, h, sh_degree, antialiased, fy, seed",
    [
        (300, 75, 53, None, False, None, 0),
        (400, 64, 48, 1, False, 26.0, 1),
        (400, 50, 66, 3, True, None, 2),
        (500, 81, 47, None, True, 17.0, 3),
    ],
)
def test_cpu_and_reference_compositors_agree(n, w, h, sh_degree, antialiased, fy, seed):
    args = ortho_scene(n, w, h, fy=fy, sh=sh_degree is not None, seed=seed)
    kw = dict(sh_degree=sh_degree, background=BG, antialiased=antialiased)
    a = rasterize_ortho(*args, backend="cpu", **kw)
    b = rasterize_ortho(*args, backend="reference", **kw)
    assert a.n_intersections == b.n_intersections > n  # several tiles really covered
    assert 0.3 < b.alpha.mean().item() < 1.0
    for name in ("image", "alpha", "depth"):
        err = (getattr(a, name) - getattr(b, name)).abs().max().item()
        assert err <= 1e-5, f"{name}: {err}"
    assert torch.equal(a.radii, b.radii)


def test_one_gaussian_lands_on_its_pixel_with_its_depth():
    # Nadir camera 10 units above the origin, 4 px per unit; the Gaussian at world
    # (2.125, -1.375, 3) sits on the centre of pixel (i, j) = (fx x + cx - 0.5, ...).
    fx, cx, cy, w, h = 4.0, 16.0, 12.0, 32, 24
    R = torch.tensor([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])  # x east, y south, z down
    vm = torch.eye(4)
    vm[:3, :3] = R
    vm[:3, 3] = -R @ torch.tensor([0.0, 0.0, 10.0])
    K = torch.tensor([[fx, 0, cx], [0, fx, cy], [0, 0, 1]])
    mean = torch.tensor([[2.125, -1.375, 3.0]])
    sigma = 0.5
    args = (
        mean, torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), sigma), torch.tensor([0.7]),
        torch.tensor([[0.9, 0.4, 0.1]]), vm, K, w, h,
    )  # fmt: skip
    proj = project_ortho(*args[:3], vm, K, w, h)
    u, v = fx * 2.125 + cx, fx * 1.375 + cy  # y down = south
    assert proj.means2d[0].tolist() == pytest.approx([u, v])
    assert proj.depths[0].item() == pytest.approx(7.0)  # 10 - 3, whatever x and y
    var = (fx * sigma) ** 2 + 0.3
    assert proj.conics[0].tolist() == pytest.approx([1 / var, 0.0, 1 / var], rel=1e-6)
    assert proj.radii[0].item() == math.ceil(3 * math.sqrt(var))
    assert view_direction(vm).tolist() == [0.0, 0.0, -1.0]  # looking down
    for backend in ("cpu", "reference"):
        out = rasterize_ortho(*args, backend=backend)
        i, j = int(u - 0.5), int(v - 0.5)
        peak = torch.nonzero(out.alpha[..., 0] == out.alpha.max())[0].tolist()
        assert peak == [j, i]
        assert out.alpha[j, i, 0].item() == pytest.approx(0.7, abs=1e-6)
        assert out.depth[j, i, 0].item() == pytest.approx(7.0, abs=1e-5)
        assert out.image[j, i].tolist() == pytest.approx([0.63, 0.28, 0.07], abs=1e-5)


def test_a_far_perspective_camera_tends_to_the_orthographic_one():
    # Perspective camera pulled back by D with focal fx * D: its projection converges to the
    # orthographic one as D grows (same pixels, same footprints, depth shifted by D).
    means, quats, scales, _, _, vm, K, w, h = ortho_scene(200, 60, 40, seed=4)
    D = 1e6
    vm_p = vm.double().clone()
    vm_p[2, 3] += D
    K_p = K.double().clone()
    K_p[0, 0] *= D
    K_p[1, 1] *= D
    o = project_ortho(
        means.double(), quats.double(), scales.double(), vm.double(), K.double(), w, h
    )
    p = reference.project(means.double(), quats.double(), scales.double(), vm_p, K_p, w, h, 0.3,
                          0.01, 1e10)  # fmt: skip
    assert torch.allclose(p[0], o.means2d, atol=1e-3)
    assert torch.allclose(p[1], o.conics, rtol=1e-3, atol=1e-6)
    assert torch.allclose(p[2] - D, o.depths, atol=1e-9)


def test_a_flat_plane_renders_a_flat_depth_map():
    # A horizontal layer of overlapping flat Gaussians 4 units below a nadir camera: the
    # orthographic depth is 4 everywhere it is opaque (a perspective one would vary only by
    # the plane's tilt; here there is none).
    n_side, w, h, fx = 24, 48, 48, 8.0
    xs = (torch.arange(n_side) + 0.5) / n_side * (w / fx)
    gx, gy = torch.meshgrid(xs, xs, indexing="xy")
    means = torch.stack([gx.reshape(-1), -gy.reshape(-1), torch.full((n_side**2,), 1.0)], -1)
    n = means.shape[0]
    scales = torch.tensor([[0.4, 0.4, 0.001]]).expand(n, 3).contiguous()
    R = torch.tensor([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
    vm = torch.eye(4)
    vm[:3, :3] = R
    vm[:3, 3] = -R @ torch.tensor([0.0, 0.0, 5.0])
    K = torch.tensor([[fx, 0, 0], [0, fx, 0], [0, 0, 1]])
    quats = torch.tensor([[1.0, 0, 0, 0]]).expand(n, 4).contiguous()
    out = rasterize_ortho(means, quats, scales, torch.full((n,), 0.9), torch.rand(n, 3), vm, K,
                          w, h, backend="cpu")  # fmt: skip
    solid = out.alpha[..., 0] > 0.5
    assert solid.float().mean() > 0.9
    assert (out.depth[..., 0][solid] - 4.0).abs().max() < 1e-5


def test_bad_backend_and_device_are_refused():
    args = ortho_scene(10, 16, 16)
    with pytest.raises(ValueError, match="backends cpu and reference"):
        rasterize_ortho(*args, backend="cuda")
    with pytest.raises(ValueError, match="means must have shape"):
        rasterize_ortho(args[0][:, :2], *args[1:], backend="reference")
