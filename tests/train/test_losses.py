"""Losses and schedules."""

from __future__ import annotations

import math

import kornia
import pytest
import torch

from sharpsplat.edges.maps import EdgeParams, image_edges
from sharpsplat.train.edge_term import edge_loss
from sharpsplat.train.losses import dssim_loss, l1_loss, psnr, ssim
from sharpsplat.train.schedules import active_sh_degree, exponential_lr


@pytest.mark.parametrize("hw", [(24, 32), (37, 53), (11, 16)])
def test_ssim_matches_kornia(hw):
    g = torch.Generator().manual_seed(0)
    a = torch.rand(2, 3, *hw, generator=g)
    b = (a + 0.2 * torch.rand(2, 3, *hw, generator=g)).clamp(0, 1)
    assert torch.allclose(ssim(a, b), kornia.metrics.ssim(a, b, 11, eps=0.0), atol=2e-5)


def test_ssim_gradient_matches_kornia():
    g = torch.Generator().manual_seed(1)
    a = torch.rand(1, 3, 20, 28, generator=g, requires_grad=True)
    b = torch.rand(1, 3, 20, 28, generator=g)
    (ga,) = torch.autograd.grad(ssim(a, b).mean(), a)
    (gk,) = torch.autograd.grad(kornia.metrics.ssim(a, b, 11, eps=0.0).mean(), a)
    assert torch.allclose(ga, gk, atol=1e-6, rtol=1e-3)


def test_dssim_l1_psnr_values():
    a = torch.rand(1, 3, 16, 16)
    assert dssim_loss(a, a).abs() < 1e-6
    assert l1_loss(a, a) == 0 and psnr(a, a) == math.inf
    b = a.clone()
    b[..., :8] = 1 - b[..., :8]  # only the left half differs
    mask = torch.zeros(1, 1, 16, 16)
    mask[..., 8:] = 1
    assert l1_loss(a, b, mask) == 0
    assert torch.isclose(l1_loss(a, b), (a - b).abs().mean())
    assert math.isclose(psnr(torch.zeros(1, 3, 4, 4), torch.full((1, 3, 4, 4), 0.1)), 20.0)


def test_edge_loss_is_the_edge_function_of_the_edges_package():
    g = torch.Generator().manual_seed(2)
    render = torch.rand(1, 3, 20, 24, generator=g, requires_grad=True)
    target = torch.rand(1, 1, 20, 24, generator=g)
    params = EdgeParams(normalize="percentile", percentile=95.0)
    got = edge_loss(render, target, params)
    want = (image_edges(render, params) - target).abs().mean()
    assert torch.allclose(got, want)
    got.backward()
    assert render.grad is not None and render.grad.abs().sum() > 0
    # The loss falls when the render's edges move towards the target's.
    flat = torch.full((1, 3, 20, 24), 0.5)
    step = flat.clone()
    step[..., 12:] = 1.0
    assert edge_loss(step, image_edges(step)) < 1e-6 < edge_loss(flat, image_edges(step))
    with pytest.raises(ValueError, match="edge map is"):
        edge_loss(render, torch.zeros(1, 1, 10, 12))


def test_schedules():
    assert math.isclose(exponential_lr(0, 1.6e-4, 1.6e-6, 100), 1.6e-4)
    assert math.isclose(exponential_lr(100, 1.6e-4, 1.6e-6, 100), 1.6e-6)
    assert math.isclose(exponential_lr(50, 1.6e-4, 1.6e-6, 100), 1.6e-5)
    assert exponential_lr(500, 1.0, 0.01, 100) == pytest.approx(0.01)
    assert [active_sh_degree(s, 3, 1000) for s in (1, 999, 1000, 2500, 3000, 9000)] == [
        0, 0, 1, 2, 3, 3,
    ]  # fmt: skip
    assert active_sh_degree(5000, 1, 1000) == 1
