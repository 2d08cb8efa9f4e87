"""The fused C++ edge loss computes what the tensor version (its definition) computes."""

from __future__ import annotations

import pytest
import torch

from sharpsplat.edges.maps import EdgeParams
from sharpsplat.train import fused_edge_loss as fused
from sharpsplat.train.edge_term import edge_loss, edge_loss_reference

pytestmark = pytest.mark.skipif(fused._ext() is None, reason="no C++ compiler for the extension")


def _fused(render, target_edges, params=None, mask=None) -> torch.Tensor:
    """`fused_edge_loss` with `edge_loss`'s argument order."""
    return fused.fused_edge_loss(render, target_edges, (params or EdgeParams()).min_scale, mask)


def _case(b: int, h: int, w: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    hwc = torch.rand(b, h, w, 3, generator=g)
    render = hwc.permute(0, 3, 1, 2)  # the trainer's layout: a permuted view, not contiguous
    target = torch.rand(b, 1, h, w, generator=g) * (torch.rand(b, 1, h, w, generator=g) > 0.7)
    return hwc, render, target


def _grads(loss_fn, hwc, target, params, mask):
    x = hwc.clone().requires_grad_(True)
    loss = loss_fn(x.permute(0, 3, 1, 2), target, params, mask)
    (g,) = torch.autograd.grad(loss * 3.0, x)  # an upstream gradient other than 1
    return loss.detach(), g


# (1, 130, 150) and (2, 96, 200): above the kernel's threshold for sharing rows among threads.
SHAPES = [(1, 1, 1), (1, 2, 3), (1, 5, 1), (1, 17, 23), (2, 48, 64), (1, 130, 150), (2, 96, 200)]


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("with_mask", [False, True])
def test_fused_matches_tensor_version(shape, with_mask) -> None:
    b, h, w = shape
    hwc, _, target = _case(b, h, w, seed=h * 31 + w)
    # A seeded mask: a draw that keeps only the maximum pixel of a tiny image makes the true
    # gradient zero, and both versions' rounding noise (~1e-7) would be compared.
    g = torch.Generator().manual_seed(b * 1000 + h * 31 + w)
    mask = (torch.rand(b, 1, h, w, generator=g) > 0.3).float() if with_mask else None
    params = EdgeParams()
    l_fused, g_fused = _grads(_fused, hwc, target, params, mask)
    l_ref, g_ref = _grads(edge_loss_reference, hwc, target, params, mask)
    torch.testing.assert_close(l_fused, l_ref, rtol=1e-5, atol=1e-7)
    scale = g_ref.abs().max().clamp_min(1e-12)
    assert ((g_fused - g_ref).abs().max() / scale) < 1e-4


@pytest.mark.parametrize("with_mask", [False, True])
def test_thread_count_does_not_change_a_bit(with_mask) -> None:
    hwc, _, target = _case(2, 130, 150, seed=5)
    mask = (torch.rand(2, 1, 130, 150) > 0.3).float() if with_mask else None
    threads = torch.get_num_threads()
    results = []
    try:
        for n in (1, 2, 3):
            torch.set_num_threads(n)  # also OpenMP's thread count for the kernel
            results.append(_grads(_fused, hwc, target, EdgeParams(), mask))
    finally:
        torch.set_num_threads(threads)
    for loss, grad in results[1:]:
        assert torch.equal(loss, results[0][0]) and torch.equal(grad, results[0][1])


def test_flat_image_uses_the_floor_and_the_gradient_stays_finite() -> None:
    # All-flat render: every magnitude is 0, the normaliser is min_scale, ties everywhere.
    hwc = torch.full((1, 6, 7, 3), 0.5)
    target = torch.zeros(1, 1, 6, 7)
    target[0, 0, 2, 3] = 1.0
    l_fused, g_fused = _grads(_fused, hwc, target, EdgeParams(), None)
    l_ref, g_ref = _grads(edge_loss_reference, hwc, target, EdgeParams(), None)
    torch.testing.assert_close(l_fused, l_ref)
    assert torch.isfinite(g_fused).all()
    torch.testing.assert_close(g_fused, g_ref, rtol=1e-4, atol=1e-7)


def test_edge_loss_dispatches_to_the_fused_path_only_where_it_is_exact(monkeypatch) -> None:
    calls = []
    real = fused.fused_edge_loss

    def spy(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(fused, "fused_edge_loss", spy)
    hwc, render, target = _case(1, 12, 10, seed=1)
    x = render.clone().requires_grad_(True)
    edge_loss(x, target, EdgeParams())
    assert len(calls) == 1
    edge_loss(x, target, EdgeParams(normalize="percentile"))  # not fused: percentile mode
    edge_loss(x.detach(), target, EdgeParams())  # not fused: no gradient wanted
    edge_loss(x.double(), target.double(), EdgeParams())  # not fused: float64
    assert len(calls) == 1


def test_a_failed_build_warns_and_falls_back_to_the_tensor_version(monkeypatch) -> None:
    from sharpsplat import extensions

    def fail(*args, **kwargs):
        raise RuntimeError("building the C++ extension of the fused edge loss failed")

    monkeypatch.setattr(extensions, "build_extension", fail)
    fused._ext.cache_clear()
    try:
        with pytest.warns(UserWarning, match="falls back to tensor operations"):
            assert fused._ext() is None
        hwc, render, target = _case(1, 9, 8, seed=2)
        x = render.clone().requires_grad_(True)
        assert not fused.supported(x, EdgeParams(), None)
        loss = edge_loss(x, target, EdgeParams())
        torch.testing.assert_close(loss, edge_loss_reference(x, target, EdgeParams()))
    finally:
        monkeypatch.undo()
        fused._ext.cache_clear()
