"""The fused C++ D-SSIM computes what the tensor version (its definition) computes."""

from __future__ import annotations

import kornia
import pytest
import torch

from sharpsplat.train import fused_ssim as fused
from sharpsplat.train.losses import dssim_loss, dssim_loss_reference

pytestmark = pytest.mark.skipif(fused._ext() is None, reason="no C++ compiler for the extension")

# (B, C, H, W): down to one pixel more than the window's radius, odd sizes, and sizes above the
# kernel's threshold for sharing rows among threads.
SHAPES = [(1, 3, 6, 6), (1, 3, 6, 9), (1, 1, 17, 23), (2, 3, 48, 64), (1, 3, 130, 150)]


def _case(shape, seed: int, smooth: bool):
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(shape, generator=g)
    if smooth:  # a render close to its photo, where SSIM is near 1 (late in training)
        pred = (target + 0.03 * torch.randn(shape, generator=g)).clamp(0, 1)
    else:
        pred = torch.rand(shape, generator=g)
    return pred, target


def _loss_and_grad(fn, pred, target, mask, window=11):
    x = pred.clone().requires_grad_(True)
    loss = fn(x, target, mask, window)
    (g,) = torch.autograd.grad(loss * 3.0, x)  # an upstream gradient other than 1
    return loss.detach(), g


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("with_mask", [False, True])
@pytest.mark.parametrize("smooth", [False, True])
def test_fused_matches_tensor_version(shape, with_mask, smooth) -> None:
    pred, target = _case(shape, seed=sum(shape), smooth=smooth)
    b, _, h, w = shape
    g = torch.Generator().manual_seed(sum(shape) + 7)  # fixed inputs, as for the edge loss
    mask = (torch.rand(b, 1, h, w, generator=g) > 0.3).float() if with_mask else None
    l_fused, g_fused = _loss_and_grad(fused.fused_dssim, pred, target, mask)
    l_ref, g_ref = _loss_and_grad(dssim_loss_reference, pred, target, mask)
    torch.testing.assert_close(l_fused, l_ref, rtol=1e-5, atol=1e-6)
    scale = g_ref.abs().max().clamp_min(1e-12)
    assert ((g_fused - g_ref).abs().max() / scale) < 1e-4


@pytest.mark.parametrize("window", [7, 11])
def test_matches_kornia_in_value_and_gradient(window) -> None:
    pred, target = _case((1, 3, 33, 41), seed=window, smooth=True)
    x = pred.clone().requires_grad_(True)
    loss = fused.fused_dssim(x, target, None, window)
    (g,) = torch.autograd.grad(loss, x)
    y = pred.clone().requires_grad_(True)
    ref = 1.0 - kornia.metrics.ssim(y, target, window, eps=0.0).mean()
    (g_ref,) = torch.autograd.grad(ref, y)
    torch.testing.assert_close(loss, ref.detach(), rtol=1e-5, atol=1e-6)
    assert ((g - g_ref).abs().max() / g_ref.abs().max()) < 1e-4


def test_identical_images_and_non_contiguous_input() -> None:
    hwc = torch.rand(1, 40, 50, 3)
    pred = hwc.permute(0, 3, 1, 2)  # the trainer's layout: a permuted view
    assert not pred.is_contiguous()
    x = pred.clone().requires_grad_(True)
    loss = fused.fused_dssim(x, pred.contiguous())
    (g,) = torch.autograd.grad(loss, x)
    assert abs(float(loss.detach())) < 1e-5 and g.abs().max() < 1e-3  # SSIM = 1 is its maximum


def test_thread_count_does_not_change_a_bit() -> None:
    pred, target = _case((2, 3, 130, 150), seed=3, smooth=True)
    mask = (torch.rand(2, 1, 130, 150) > 0.3).float()
    threads = torch.get_num_threads()
    results = []
    try:
        for n in (1, 2, 3):
            torch.set_num_threads(n)  # also OpenMP's thread count for the kernel
            results.append(_loss_and_grad(fused.fused_dssim, pred, target, mask))
    finally:
        torch.set_num_threads(threads)
    for loss, grad in results[1:]:
        assert torch.equal(loss, results[0][0]) and torch.equal(grad, results[0][1])


def test_dssim_loss_dispatches_to_the_fused_path_only_where_it_is_exact(monkeypatch) -> None:
    calls = []
    real = fused.fused_dssim
    monkeypatch.setattr(fused, "fused_dssim", lambda *a, **k: calls.append(1) or real(*a, **k))
    pred, target = _case((1, 3, 20, 30), seed=0, smooth=False)
    dssim_loss(pred.clone().requires_grad_(True), target)
    assert len(calls) == 1  # training: render needs a gradient
    dssim_loss(pred, target)  # evaluation (no gradient)
    dssim_loss(pred.double().requires_grad_(True), target.double())  # float64
    dssim_loss(pred.clone().requires_grad_(True), target.clone().requires_grad_(True))
    dssim_loss(torch.rand(1, 3, 5, 30).requires_grad_(True), torch.rand(1, 3, 5, 30))  # too small
    assert len(calls) == 1


def test_a_failed_build_warns_and_falls_back_to_the_tensor_version(monkeypatch) -> None:
    from sharpsplat import extensions

    def fail(*args, **kwargs):
        raise RuntimeError("building the C++ extension of the fused D-SSIM failed")

    monkeypatch.setattr(extensions, "build_extension", fail)
    fused._ext.cache_clear()
    try:
        with pytest.warns(UserWarning, match="falls back to tensor operations"):
            assert fused._ext() is None
        pred, target = _case((1, 3, 20, 30), seed=1, smooth=False)
        loss = dssim_loss(pred.clone().requires_grad_(True), target)
        torch.testing.assert_close(loss.detach(), dssim_loss_reference(pred, target))
    finally:
        monkeypatch.undo()
        fused._ext.cache_clear()
