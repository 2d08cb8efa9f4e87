"""The 2DGS cuda backend's glue (render/surfel_cuda.py), checked on the CPU: a stand-in gsplat
``rasterization_2dgs`` with gsplat's conventions (extra channels and the appended expected
depth, world-frame normals, the densification tensor ``gradient_2dgs``), computed by our
reference. What it cannot check, the kernels' own semantics, is the GPU check's
(tests/render/test_cuda.py, scripts/check_cuda.py)."""

from __future__ import annotations

import sys
import types

import pytest
import torch

from sharpsplat.render.parity import measure_surfels, random_surfels
from sharpsplat.render.surfel import (
    _composite_reference,
    camera_frame,
    distortion,
    project,
    rasterize_surfels,
    surfel_footprint,
    surfel_geometry,
)

BG = torch.tensor([0.2, 0.1, 0.3], dtype=torch.float64)


def _fake_rasterization_2dgs(
    means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kw
):  # fmt: skip
    """gsplat's outputs, computed with the reference's pieces: colours [1, H, W, D + 1] (the
    composited features with the backgrounds, then the expected *centre* depth), world-frame
    normals, the median depth, and meta["gradient_2dgs"], the zeros [1, N, 2] that shift each
    surfel on the screen (so its gradient is the screen-space one)."""
    assert kw["render_mode"] == "RGB+ED" and kw["sh_degree"] is None
    assert scales.shape == (means.shape[0], 3) and colors.shape[:2] == (1, means.shape[0])
    vm, K = viewmats[0], Ks[0]
    c, a, b, w = camera_frame(means, quats, scales[:, :2], vm)
    colors = torch.cat((colors, c[None, :, 2:]), dim=-1)[0]  # as gsplat: + its [1, N] depths
    mu = project(c.detach(), K)
    # gsplat's densification tensor: zeros [1, N, 2], a shift of each surfel on the screen
    dens = torch.zeros(1, means.shape[0], 2, dtype=means.dtype, requires_grad=True)
    z = c[:, 2:].detach()
    shift = dens[0] * z / torch.stack([K[0, 0], K[1, 1]])
    geom, normals = surfel_geometry(c + torch.cat([shift, torch.zeros_like(z)], -1), a, b, w, K)
    radius, rect, _ = surfel_footprint(c.detach(), a.detach(), b.detach(), mu,
                                       opacities.detach(), K, width, height, 0.01, 1e10)  # fmt: skip
    allf = torch.cat([colors, normals], -1)
    f, alpha, _, median, _ = _composite_reference(geom, allf, opacities, radius, rect, K, width,
                                                  height, 0.999)  # fmt: skip
    alpha = alpha[..., None]
    bg = torch.cat([kw["backgrounds"][0], torch.zeros(1, dtype=means.dtype)])
    nc = colors.shape[1]
    comp = f[..., :nc] + (1 - alpha) * bg
    comp = torch.cat([comp[..., :-1], comp[..., -1:] / alpha.clamp(min=1e-10)], -1)
    normals_world = f[..., nc:] @ vm[:3, :3]  # R^T n, as gsplat's einsum
    n_isect = int(((rect[:, 1] - rect[:, 0]) * (rect[:, 3] - rect[:, 2])).sum())
    meta = {
        "means2d": mu[None], "radii": radius.to(torch.int32)[None, :, None].expand(1, -1, 2),
        "depths": c[:, 2].detach()[None], "gradient_2dgs": dens,
        "isect_ids": torch.zeros(n_isect),
    }  # fmt: skip
    median = median[..., None]
    return comp[None], alpha[None], normals_world[None], None, None, median[None], meta


@pytest.fixture()
def fake_gsplat(monkeypatch):
    m = types.ModuleType("gsplat")
    m.rasterization_2dgs = _fake_rasterization_2dgs
    m.__version__ = "0-test"
    monkeypatch.setitem(sys.modules, "gsplat", m)


def _scene(n: int = 30, seed: int = 5, w: int = 40, h: int = 32):
    *params, view, K, w, h = random_surfels(n, w, h, seed)
    return params, view, K, w, h


def _render(backend: str, params, view, K, w, h, **kw):
    ps = [p.clone().requires_grad_() for p in params]
    kw = {"background": BG, "alpha_max": 0.999, **kw}
    return ps, rasterize_surfels(*ps, view, K, w, h, backend=backend, **kw)


def test_outputs_in_our_conventions(fake_gsplat):
    params, view, K, w, h = _scene()
    _, cu = _render("cuda", params, view, K, w, h)
    _, ref = _render("reference", params, view, K, w, h)
    assert float(ref["alpha"].detach().mean()) > 0.2
    for k in ("feats", "alpha", "normals", "median_depth", "radii", "depths"):
        torch.testing.assert_close(cu[k], ref[k], msg=k)  # normals back in the camera frame
    assert cu["feats"].shape == (h, w, 3) and cu["n_intersections"] == ref["n_intersections"]
    # depth and distortion from the centre depths (what gsplat composites), not the rays'
    cz = params[0] @ view[2, :3] + view[2, 3]
    _, zs = _render("reference", [*params[:4], torch.stack([cz, cz * cz], -1)], view, K, w, h,
                    background=None)  # fmt: skip
    A = ref["alpha"]
    depth = zs["feats"][..., :1] / A.clamp(min=1e-10)
    torch.testing.assert_close(cu["depth"], depth)
    torch.testing.assert_close(cu["distortion"], distortion(A, depth, zs["feats"][..., 1:]))
    assert not torch.allclose(cu["depth"], ref["depth"])  # the two depths do differ


def test_means2d_grad_is_the_screen_space_gradient(fake_gsplat):
    params, view, K, w, h = _scene(seed=6)
    g = torch.Generator().manual_seed(1)
    wts = torch.rand(h, w, 3, generator=g, dtype=torch.float64)
    grads = []
    for backend in ("cuda", "reference"):
        ps, out = _render(backend, params, view, K, w, h)
        for _ in range(2):  # adds up over backward passes, as .grad does
            (out["feats"] * wts).sum().backward(retain_graph=True)
        assert out["means2d"].is_leaf
        grads.append((out["means2d"].grad, [p.grad for p in ps]))
    (m_cu, p_cu), (m_ref, p_ref) = grads
    assert m_ref.abs().max() > 0
    torch.testing.assert_close(m_cu, m_ref)
    for a, b in zip(p_cu, p_ref, strict=True):
        torch.testing.assert_close(a, b)


def test_no_surfels_is_the_background_and_no_grad_is_plain(fake_gsplat):
    params, view, K, w, h = _scene()
    empty = [p[:0] for p in params]
    out = rasterize_surfels(*empty, view, K, w, h, backend="cuda", background=BG, alpha_max=0.999)
    assert torch.equal(out["feats"], BG.expand(h, w, 3)) and out["alpha"].abs().max() == 0
    out = rasterize_surfels(*params, view, K, w, h, backend="cuda", alpha_max=0.999)
    assert not out["means2d"].requires_grad


def test_render_view_picks_and_refuses_backends(fake_gsplat):
    from sharpsplat.gaussians.model import GaussianModel
    from sharpsplat.gaussians.render import render_view
    from sharpsplat.scene.types import View

    params, view, K, w, h = _scene()
    model = GaussianModel.from_points(params[0].float().numpy(), params[4].float().numpy(),
                                      sh_degree=0).make_surfels()  # fmt: skip
    v = View("v.png", None, view.numpy(), K.numpy(), w, h)
    with pytest.raises(ValueError, match="backend 'cuda' needs CUDA tensors"):
        render_view(model, v, backend="cuda")
    with pytest.raises(ValueError, match="2DGS surfels render on the cpu, reference, cuda"):
        render_view(model, v, backend="gpu")
    assert render_view(model, v, backend="auto").backend == "cpu"  # CPU tensors: our kernel


def test_the_gpu_checks_measure_passes_through_the_glue(fake_gsplat):
    # scripts/check_cuda.py's surfel comparison, run here on the stand-in (float32 against the
    # float64 reference): what the GPU check will call, end to end
    err = measure_surfels(random_surfels(60, 48, 40, 0), backend="cuda", device="cpu")
    assert all(e <= (1e-4 if k.startswith("grad") else 1e-5) for k, e in err.items()), err
