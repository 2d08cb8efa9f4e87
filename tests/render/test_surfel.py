"""2DGS surfels: the reference renderer against closed forms (a single surfel's alpha, depth,
median depth and normal, facing the camera and tilted)."""

from __future__ import annotations

import math

import pytest
import torch

from sharpsplat.render.surfel import MEDIAN_T, rasterize_surfels, rasterize_surfels_reference

W = H = 32
F = 100.0


def _camera() -> tuple[torch.Tensor, torch.Tensor]:
    K = torch.tensor([[F, 0.0, W / 2], [0.0, F, H / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return torch.eye(4, dtype=torch.float64), K


def _pixels() -> tuple[torch.Tensor, torch.Tensor]:
    ys, xs = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    return xs.double() + 0.5, ys.double() + 0.5


def _one(quat, scales, centre=(0.0, 0.0, 2.0), opacity=0.9):
    viewmat, K = _camera()
    d = torch.float64
    return rasterize_surfels_reference(
        torch.tensor([centre], dtype=d), torch.tensor([quat], dtype=d),
        torch.tensor([scales], dtype=d), torch.tensor([opacity], dtype=d),
        torch.ones(1, 3, dtype=d), viewmat, K, W, H, alpha_max=0.99,
    )  # fmt: skip


def test_a_surfel_facing_the_camera_matches_the_closed_form():
    su, sv, o, z0 = 0.1, 0.2, 0.9, 2.0
    out = _one([1.0, 0.0, 0.0, 0.0], [su, sv], opacity=o)
    x, y = _pixels()
    # The plane z = z0: a pixel's ray meets it at X = z0 (x - cx) / f, Y = z0 (y - cy) / f.
    u, v = z0 * (x - W / 2) / F / su, z0 * (y - H / 2) / F / sv
    rho3 = u * u + v * v
    rho2 = 2 * ((x - W / 2) ** 2 + (y - H / 2) ** 2)  # low-pass around the projected centre
    alpha = o * torch.exp(-0.5 * torch.minimum(rho3, rho2))
    alpha = torch.where(alpha >= 1 / 255, alpha, torch.zeros_like(alpha))
    torch.testing.assert_close(out["alpha"][..., 0], alpha, atol=1e-12, rtol=1e-10)
    covered = alpha > 0
    assert covered.sum() > 50  # the disk covers a real patch of pixels
    depth = out["depth"][..., 0]
    torch.testing.assert_close(depth[covered], torch.full_like(depth[covered], z0))
    median = out["median_depth"][..., 0]
    assert torch.equal(median > 0, alpha >= 1 - MEDIAN_T)  # T = 1 - alpha <= 0.5
    torch.testing.assert_close(median[median > 0], torch.full_like(median[median > 0], z0))
    # the normal, composited like a colour: alpha * (0, 0, -1), facing the camera
    want = torch.stack([torch.zeros_like(alpha), torch.zeros_like(alpha), -alpha], dim=-1)
    torch.testing.assert_close(out["normals"], want, atol=1e-12, rtol=1e-10)
    torch.testing.assert_close(out["feats"], alpha[..., None].expand(H, W, 3))


@pytest.mark.parametrize("angle", [30.0, 60.0])
def test_a_tilted_surfel_gives_the_depth_of_its_plane(angle):
    # Rotated about the y axis: normal m = (sin, 0, cos); the plane through c = (0, 0, 2).
    th = math.radians(angle)
    quat = [math.cos(th / 2), 0.0, math.sin(th / 2), 0.0]
    out = _one(quat, [0.3, 0.3], opacity=0.95)
    x, y = _pixels()
    dx, dy = (x - W / 2) / F, (y - H / 2) / F
    m = (math.sin(th), 0.0, math.cos(th))
    lam = (2.0 * m[2]) / (dx * m[0] + dy * m[1] + m[2])  # ray depth at the plane
    alpha = out["alpha"][..., 0]
    # where the surfel itself (not the low-pass bound) covers the pixel, the depth is exact
    far_from_centre = 2 * ((x - W / 2) ** 2 + (y - H / 2) ** 2) > 40
    sel = (alpha > 0.05) & far_from_centre
    assert sel.sum() > 20
    torch.testing.assert_close(out["depth"][..., 0][sel], lam[sel])
    # normal: (sin, 0, cos) points away from the camera at the origin, so it is flipped
    n = out["normals"][sel] / alpha[sel][:, None]
    torch.testing.assert_close(n, torch.tensor([-m[0], 0.0, -m[2]], dtype=n.dtype).expand_as(n))


def test_an_edge_on_surfel_still_covers_its_centre_pixel():
    # Seen exactly edge-on (normal perpendicular to the view direction): the ray never meets
    # the plane's interior except along a line; the low-pass bound keeps a small blob.
    quat = [math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0]  # normal along x
    out = _one(quat, [0.2, 0.2], centre=(0.0, 0.0, 2.0), opacity=0.9)
    alpha = out["alpha"][..., 0]
    assert torch.isfinite(alpha).all() and torch.isfinite(out["depth"]).all()
    assert alpha.max() > 0.3 and alpha[H // 2 - 1 : H // 2 + 1, W // 2 - 1 : W // 2 + 1].min() > 0
    assert int((alpha > 0).sum()) < 200  # a thin line plus the bound, not the whole disk


def test_surfels_behind_the_camera_or_transparent_are_culled():
    out = _one([1.0, 0.0, 0.0, 0.0], [0.1, 0.1], centre=(0.0, 0.0, -2.0))
    assert int(out["radii"][0]) == 0 and out["alpha"].max() == 0
    out = _one([1.0, 0.0, 0.0, 0.0], [0.1, 0.1], opacity=1e-3)  # below 1/255 everywhere
    assert int(out["radii"][0]) == 0 and out["alpha"].max() == 0


def test_gradients_flow_to_every_parameter():
    g = torch.Generator().manual_seed(0)
    n = 6
    means = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * 0.6
    means[:, 2] += 2.0
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    scales = 0.05 + 0.1 * torch.rand(n, 2, generator=g, dtype=torch.float64)
    opac = 0.3 + 0.6 * torch.rand(n, generator=g, dtype=torch.float64)
    cols = torch.rand(n, 3, generator=g, dtype=torch.float64)
    params = [p.requires_grad_() for p in (means, quats, scales, opac, cols)]
    viewmat, K = _camera()
    out = rasterize_surfels_reference(*params, viewmat, K, W, H)
    loss = out["feats"].sum() + out["depth"].sum() + out["normals"].square().sum()
    loss.backward()
    for p in params:
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0


# --- the cpu backend (C++) against the reference ------------------------------------------------


def _scene(n: int, seed: int, w: int = 48, h: int = 40):
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([1.6, 1.2, 1.0])
    means[:, 2] += 2.5
    quats = torch.randn(n, 4, generator=g)
    scales = 0.03 + 0.15 * torch.rand(n, 2, generator=g)
    opac = 0.2 + 0.75 * torch.rand(n, generator=g)
    feats = torch.rand(n, 3, generator=g)
    K = torch.tensor([[60.0, 0, w / 2 + 0.3], [0, 62.0, h / 2 - 0.4], [0, 0, 1]])
    view = torch.eye(4)
    view[:3, 3] = torch.tensor([0.05, -0.02, 0.1])
    return (means, quats, scales, opac, feats), view, K, w, h


def _render(backend, params, view, K, w, h, dtype):
    ps = [p.detach().to(dtype).requires_grad_() for p in params]
    bg = torch.tensor([0.2, 0.1, 0.3], dtype=dtype)
    out = rasterize_surfels(*ps, view.to(dtype), K.to(dtype), w, h, backend=backend, background=bg)
    return ps, out


# the last: a width and height that are no multiple of the tile or the vector width (masked
# columns and rows), and enough surfels for pixels to saturate and stop early
@pytest.mark.parametrize("seed, n, w, h", [(0, 40, 48, 40), (1, 40, 48, 40), (2, 40, 48, 40),
                                           (3, 400, 45, 37)])  # fmt: skip
def test_cpu_matches_the_reference_forward_and_gradients(seed, n, w, h):
    params, view, K, w, h = _scene(n, seed, w, h)
    p_cpu, o_cpu = _render("cpu", params, view, K, w, h, torch.float32)
    p_ref, o_ref = _render("reference", params, view, K, w, h, torch.float64)
    for k in ("feats", "alpha", "depth", "normals", "median_depth"):
        torch.testing.assert_close(o_cpu[k].double(), o_ref[k], atol=1e-5, rtol=1e-5, msg=k)
    assert torch.equal(o_cpu["radii"], o_ref["radii"])
    assert float(o_ref["alpha"].detach().mean()) > 0.1  # the surfels cover a good part of the image
    g = torch.Generator().manual_seed(100 + seed)
    weights = {
        k: torch.rand(o_ref[k].shape, generator=g)
        for k in ("feats", "alpha", "depth", "normals", "distortion")
    }

    def loss(o):
        return sum((o[k] * weights[k].to(o[k].dtype)).sum() for k in weights)

    loss(o_cpu).backward()
    loss(o_ref).backward()
    # the screen-space gradient densification reads
    m_cpu, m_ref = o_cpu["means2d"].grad, o_ref["means2d"].grad
    assert m_ref.abs().max() > 0
    assert (m_cpu.double() - m_ref).abs().max() / m_ref.abs().max() <= 1e-4
    for name, a, b in zip(
        ("means", "quats", "scales", "opacities", "feats"), p_cpu, p_ref, strict=True
    ):
        scale = b.grad.abs().max()
        assert scale > 0, name
        err = (a.grad.double() - b.grad).abs().max() / scale
        assert err <= 1e-4, f"{name}: relative error {err:.2e}"


def test_cpu_gradients_are_reproducible():
    params, view, K, w, h = _scene(40, 3)
    grads = []
    for _ in range(2):
        ps, out = _render("cpu", params, view, K, w, h, torch.float32)
        (out["feats"].sum() + out["depth"].sum()).backward()
        grads.append([p.grad.clone() for p in ps])
    for a, b in zip(*grads, strict=True):
        assert torch.equal(a, b)


def test_distortion_is_the_pairwise_sum():
    # Two facing surfels, one behind the other, at the centre pixel: the pair sum by hand.
    viewmat, K = _camera()
    d = torch.float64
    means = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 3.0]], dtype=d)
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 2, dtype=d)
    scales = torch.tensor([[0.5, 0.5]] * 2, dtype=d)
    opac = torch.tensor([0.6, 0.7], dtype=d)
    out = rasterize_surfels_reference(means, quats, scales, opac, torch.ones(2, 3, dtype=d),
                                      viewmat, K, W, H)  # fmt: skip
    # at pixel (16, 16) the centre ray: alphas o exp(-rho/2) with u = z (0.5 / F) / s
    u = lambda z: z * 0.5 / F / 0.5  # noqa: E731
    a1 = 0.6 * math.exp(-0.5 * 2 * u(2.0) ** 2)
    a2 = 0.7 * math.exp(-0.5 * 2 * u(3.0) ** 2)
    w1, w2 = a1, a2 * (1 - a1)
    want = w1 * w2 * (3.0 - 2.0) ** 2
    torch.testing.assert_close(out["distortion"][16, 16, 0], torch.tensor(want, dtype=d))
    single = rasterize_surfels_reference(means[:1], quats[:1], scales[:1], opac[:1],
                                         torch.ones(1, 3, dtype=d), viewmat, K, W, H)  # fmt: skip
    assert single["distortion"].abs().max() < 1e-12  # one surfel: nothing to spread


def test_the_surfel_parity_measure_passes_the_cpu_kernel():
    # render/parity.py's surfel comparison (scripts/check_cuda.py runs it for cuda) on our kernel
    from sharpsplat.render.parity import measure_surfels, random_surfels

    err = measure_surfels(random_surfels(60, 48, 40, 0), backend="cpu", device="cpu")
    assert all(e <= (1e-4 if k.startswith("grad") else 1e-5) for k, e in err.items()), err
