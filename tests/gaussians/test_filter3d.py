"""Mip-Splatting's 3D smoothing filter: sampling rates from hand-made cameras, the filtered
scales and opacities against the determinant formula, render_view and the baked PLY model."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from sharpsplat.gaussians.filter3d import (
    FILTER_VARIANCE,
    baked_model,
    compute_filter3d,
    filtered_opacities,
    filtered_scales,
    max_sampling_rate,
    render_settings,
    update_filter3d,
)
from sharpsplat.gaussians.model import GaussianModel
from sharpsplat.gaussians.render import render_view
from sharpsplat.render.reference import quat_to_rotmat
from sharpsplat.scene.types import View


def _view(name: str, eye_z: float, f: float, w: int = 100, h: int = 80) -> View:
    """A camera on the z axis at z = eye_z looking along +z (identity rotation)."""
    vm = np.eye(4)
    vm[2, 3] = -eye_z  # camera-space z = world z - eye_z
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    return View(name, Path(name), vm, K, w, h)


def test_rate_is_the_best_focal_over_depth_of_the_cameras_that_see_it():
    near_cam = _view("a", 0.0, 100.0)  # a centre at world z has depth z
    far_cam = _view("b", -3.0, 400.0)  # depth z + 3, 4x the focal
    means = torch.tensor(
        [
            [0.0, 0.0, 2.0],  # a: 100/2 = 50, b: 400/5 = 80 -> 80
            [0.0, 0.0, 9.0],  # a: 100/9, b: 400/12 -> 33.3
            [0.6, 0.0, 1.0],  # u = 100*0.6 + 50 = 110 (in a's 15 % margin: <= 115): 100;
            # b: u = 400*0.6/4 + 50 = 110 as well: 400/4 = 100 -> 100
            [1.0, 0.0, 1.0],  # a: u = 150 > 115: not seen; b: u = 400/4 + 50 = 150: not seen
            [0.0, 0.0, -5.0],  # behind both cameras
        ]
    )
    rate = max_sampling_rate(means, [near_cam, far_cam])
    torch.testing.assert_close(rate, torch.tensor([80.0, 400 / 12, 100.0, 0.0, 0.0]))
    s2 = compute_filter3d(means, [near_cam, far_cam])
    # Unseen centres take the lowest rate seen (the widest filter), as Mip-Splatting.
    want = FILTER_VARIANCE / torch.tensor([80.0, 400 / 12, 100.0, 400 / 12, 400 / 12]) ** 2
    torch.testing.assert_close(s2, want)
    # Near plane: a camera counts only beyond depth 0.2 (Mip-Splatting's constant).
    assert max_sampling_rate(torch.tensor([[0.0, 0.0, 0.1]]), [near_cam]).item() == 0.0
    # Nothing seen at all: no filter.
    assert compute_filter3d(means[3:], [near_cam]).abs().max() == 0


def test_rate_uses_the_larger_focal_and_the_principal_point():
    v = _view("a", 0.0, 100.0)
    v.K = np.array([[100.0, 0, 10.0], [0, 160.0, 70.0], [0, 0, 1.0]])
    # u = 100 * (-0.2 / 2) + 10 = 0 (inside), v = 160 * 0 + 70 = 70 (inside)
    assert max_sampling_rate(torch.tensor([[-0.2, 0.0, 2.0]]), [v]).item() == pytest.approx(80.0)
    # u = 100 * (-0.4 / 2) + 10 = -10 (inside the 15 px margin); -0.5 -> -15; -0.6 -> -20 (out)
    pts = torch.tensor([[-0.4, 0.0, 2.0], [-0.6, 0.0, 2.0]])
    assert max_sampling_rate(pts, [v]).tolist() == pytest.approx([80.0, 0.0])


def test_filtered_values_match_the_covariance_formula():
    g = torch.Generator().manual_seed(0)
    n = 20
    scales = torch.exp(torch.randn(n, 3, generator=g, dtype=torch.float64) - 2)
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    s2 = 0.05 * torch.rand(n, generator=g, dtype=torch.float64)
    opac = torch.rand(n, generator=g, dtype=torch.float64)
    R = quat_to_rotmat(quats)
    cov = R @ torch.diag_embed(scales**2) @ R.transpose(1, 2)
    cov_f = cov + s2[:, None, None] * torch.eye(3, dtype=torch.float64)
    # Sigma + s^2 I = R (S^2 + s^2 I) R^T: the filtered scales, same rotation.
    fs = filtered_scales(scales, s2)
    torch.testing.assert_close(R @ torch.diag_embed(fs**2) @ R.transpose(1, 2), cov_f)
    want = opac * torch.sqrt(torch.linalg.det(cov) / torch.linalg.det(cov_f))
    torch.testing.assert_close(filtered_opacities(opac, scales, s2), want)
    # No underflow for tiny Gaussians in float32 (det Sigma = 1e-48 would be 0 there): s = scale.
    tiny = filtered_opacities(torch.ones(1), torch.full((1, 3), 1e-8), torch.full((1,), 1e-16))
    assert tiny.item() == pytest.approx(2**-1.5, rel=1e-5)


def _model(n: int = 40, seed: int = 0) -> GaussianModel:
    g = torch.Generator().manual_seed(seed)
    params = {
        "means": (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([2.0, 1.5, 1.0])
        + torch.tensor([0.0, 0.0, 4.0]),
        "log_scales": torch.log(0.002 + 0.05 * torch.rand(n, 3, generator=g)),
        "quats": torch.randn(n, 4, generator=g),
        "opacity_logits": torch.randn(n, generator=g),
        "sh_dc": torch.randn(n, 1, 3, generator=g) * 0.5,
        "sh_rest": torch.randn(n, 3, 3, generator=g) * 0.1,
    }
    return GaussianModel(params, sh_degree=1)


def test_render_view_applies_the_filter_differentiably():
    model = _model()
    view = _view("v", 0.0, 60.0, 64, 48)
    f3d = update_filter3d(model, [view])
    assert f3d.shape == (40,) and bool((f3d > 0).all())
    out = render_view(model, view, filter3d=f3d, backend="cpu")
    plain = render_view(model, view, backend="cpu")
    assert (out.image - plain.image).abs().max() > 1e-3  # tiny Gaussians are widened
    out.image.sum().backward()
    for k in ("means", "log_scales", "quats", "opacity_logits", "sh_dc"):
        assert model.params[k].grad is not None and model.params[k].grad.abs().max() > 0, k
    with pytest.raises(ValueError, match=r"filter3d must have shape \[40\]"):
        render_view(model, view, filter3d=f3d[:-1], backend="cpu")
    # No filter: bitwise the plain render.
    again = render_view(model, view, filter3d=None, backend="cpu")
    assert torch.equal(again.image, plain.image)


def test_filter_gradient_matches_autograd_of_the_formula():
    model = _model(8, seed=1)
    view = _view("v", 0.0, 60.0, 48, 32)
    f3d = update_filter3d(model, [view])
    w = torch.rand(32, 48, 3, generator=torch.Generator().manual_seed(2))
    (render_view(model, view, filter3d=f3d, backend="cpu").image * w).sum().backward()
    got = {k: model.params[k].grad.clone() for k in ("log_scales", "opacity_logits")}
    # The same through rasterize directly with the filtered values computed here.
    from sharpsplat.render import rasterize

    ls = model.params["log_scales"].detach().clone().requires_grad_(True)
    ol = model.params["opacity_logits"].detach().clone().requires_grad_(True)
    sc = torch.sqrt(torch.exp(2 * ls) + f3d[:, None])
    op = torch.sigmoid(ol) * torch.sqrt(
        torch.exp(2 * ls) / (torch.exp(2 * ls) + f3d[:, None])
    ).prod(-1)
    out = rasterize(model.means.detach(), model.params["quats"].detach(), sc, op,
                    model.sh().detach(), torch.tensor(view.viewmat, dtype=torch.float32),
                    torch.tensor(view.K, dtype=torch.float32), 48, 32, sh_degree=1,
                    backend="cpu")  # fmt: skip
    (out.image * w).sum().backward()
    torch.testing.assert_close(got["log_scales"], ls.grad, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(got["opacity_logits"], ol.grad, rtol=1e-4, atol=1e-6)


def test_baked_model_renders_as_the_filtered_one(tmp_path):
    model = _model()
    view = _view("v", 0.0, 60.0, 64, 48)
    f3d = update_filter3d(model, [view])
    aa = render_settings("mip")
    with torch.no_grad():
        want = render_view(model, view, filter3d=f3d, backend="cpu", **aa).image
        baked = baked_model(model, f3d)
        assert torch.equal(baked.means, model.means) and baked.num_gaussians == 40
        got = render_view(baked, view, backend="cpu", **aa).image
        assert (got - want).abs().max() < 1e-5
        # ... also after the PLY round trip (the standard layout, nothing added).
        baked.save_ply(tmp_path / "m.ply")
        back = GaussianModel.from_ply(tmp_path / "m.ply")
        got = render_view(back, view, backend="cpu", **aa).image
        assert (got - want).abs().max() < 1e-5
    assert render_settings("none") == {}
    with pytest.raises(ValueError, match="antialias"):
        render_settings("msaa")


def test_mip_settings_are_mip_splattings():
    aa = render_settings("mip")
    assert aa == {"antialiased": True, "eps2d": 0.1}
    # s = sqrt(0.2) depth / focal, as Mip-Splatting's compute_3D_filter
    v = _view("a", 0.0, 500.0)
    s2 = compute_filter3d(torch.tensor([[0.0, 0.0, 10.0]]), [v])
    assert math.sqrt(s2.item()) == pytest.approx(math.sqrt(0.2) * 10.0 / 500.0, rel=1e-6)
