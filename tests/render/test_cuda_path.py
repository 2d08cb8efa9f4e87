"""The CUDA path, checked on the CPU: the input validation's host syncs, the ``auto`` probe and
its fallback, the cuda backend's ``means2d`` contract and the one ``alpha_max`` (a stand-in
``gsplat`` written in PyTorch plays gsplat's part where no GPU is)."""

from __future__ import annotations

import sys
import types
import warnings

import pytest
import torch

from sharpsplat.config import TrainConfig
from sharpsplat.render import api
from sharpsplat.render.cuda import rasterize_cuda
from sharpsplat.render.synthetic import random_scene

# -- a stand-in gsplat: rasterization() with gsplat's outputs and autograd structure -------------

captured: dict[str, torch.Tensor] = {}


def _fake_rasterization(
    means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kw
):  # fmt: skip
    """Like gsplat's: ``meta["means2d"]`` [1, N, 2] is the tensor the image is computed from
    (a blob per Gaussian around its projected mean), its absgrad set by the backward."""
    K, vm = Ks[0], viewmats[0]
    cam = means @ vm[:3, :3].T + vm[:3, 3]
    xy = cam[:, :2] / cam[:, 2:3]
    m2 = torch.stack([K[0, 0] * xy[:, 0] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]], -1)[None]
    ys, xs = torch.meshgrid(
        torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij"
    )  # fmt: skip
    d2 = ((torch.stack([xs, ys], -1)[:, :, None, :] - m2[0][None, None]) ** 2).sum(-1)
    w = opacities * torch.exp(-d2 / 8.0)  # [H, W, N]
    rgb = (w[..., None] * colors[None, None]).sum(2) + backgrounds_of(kw)
    if kw.get("absgrad") and m2.requires_grad:
        # gsplat's rasterizer backward sets means2d.absgrad before means2d's own gradient
        rgb.register_hook(lambda g: setattr(m2, "absgrad", torch.full_like(m2, 0.25)))
    captured["m2"] = m2
    render = torch.cat([rgb, cam[:1, 2:3].expand(height, width, 1)], -1)[None]
    radii = torch.full((1, means.shape[0], 2), 3, dtype=torch.int32)
    meta = {"means2d": m2, "radii": radii, "depths": cam[:, 2][None]}
    return render, w.sum(-1, keepdim=True)[None].clamp(max=1), meta


def backgrounds_of(kw) -> torch.Tensor:
    return kw["backgrounds"][0]


def _fake_gsplat(rasterization=_fake_rasterization) -> types.ModuleType:
    m = types.ModuleType("gsplat")
    m.rasterization = rasterization
    m.__version__ = "0-test"
    return m


@pytest.fixture()
def fresh_probe(monkeypatch):
    """The probe's caches emptied before and after (it runs once per process otherwise)."""
    api.cuda_status.cache_clear()
    api._gsplat_importable.cache_clear()
    yield
    api.cuda_status.cache_clear()
    api._gsplat_importable.cache_clear()


def _cuda_args(n: int = 6, requires_grad: bool = True):
    sc = random_scene(n, 24, 18, sh_degree=None, seed=4)
    params = [p.clone().requires_grad_(requires_grad) for p in sc.params()]
    return params, sc


def _render(params, sc, **kw):
    kw = {"alpha_max": 0.999, "absgrad": False, **kw}
    return rasterize_cuda(
        *params, sc.viewmat, sc.K, sc.width, sc.height, sh_degree=None,
        background=torch.zeros(3), near_plane=0.01, far_plane=1e10, eps2d=0.3, **kw,
    )  # fmt: skip


# -- validation: one device-to-host copy per render ----------------------------------------------


class _SyncCounter:
    """Counts tensor -> Python conversions (each a device-to-host copy and a sync on CUDA)."""

    NAMES = ("item", "tolist", "numpy", "__bool__", "__float__", "__int__", "__index__")

    def __init__(self, monkeypatch) -> None:
        self.n = 0
        for name in self.NAMES:
            real = getattr(torch.Tensor, name)

            def counted(t, *a, _real=real, **k):
                self.n += 1
                return _real(t, *a, **k)

            monkeypatch.setattr(torch.Tensor, name, counted)


def _validate(sc, fast: bool, **over) -> None:
    args = dict(
        means=sc.means, quats=sc.quats, scales=sc.scales, opacities=sc.opacities,
        colors=sc.colors, viewmat=sc.viewmat, K=sc.K, width=sc.width, height=sc.height,
        sh_degree=None, background=torch.zeros(3), alpha_max=0.99, near_plane=0.01,
        far_plane=1e10, eps2d=0.3, dtype=torch.float32, fast=fast,
    )  # fmt: skip
    api.validate_inputs(**{**args, **over})


def test_validation_copies_to_the_host_once(monkeypatch):
    # The torch path (every device but the CPU's C++ one) did ~13 .item()-like copies per
    # render: each a stall of the GPU. Now one.
    sc = random_scene(50, 32, 24, sh_degree=None, seed=0)
    counter = _SyncCounter(monkeypatch)
    _validate(sc, fast=False)
    assert counter.n == 1


@pytest.mark.parametrize("fast", [False, True])
@pytest.mark.parametrize(
    ("field", "change", "message"),
    [
        ("means", lambda t: t.index_fill(0, torch.tensor([3]), float("nan")), "means contains NaN"),
        ("colors", lambda t: t.index_fill(0, torch.tensor([1]), float("inf")), "colors contains"),
        ("K", lambda t: t.index_fill(0, torch.tensor([2]), float("nan")), "K contains NaN"),
        ("scales", lambda t: -t, "scales must be linear and >= 0"),
        ("opacities", lambda t: t + 1.5, "opacities must lie in"),
        ("quats", torch.zeros_like, "zero quaternion"),
        ("K", lambda t: t * torch.tensor([-1.0, 1.0, 1.0])[:, None], "positive focal lengths"),
    ],
)
def test_the_one_reduction_finds_what_the_checks_found(field, change, message, fast):
    sc = random_scene(20, 32, 24, sh_degree=None, seed=1)
    with pytest.raises(ValueError, match=message):
        _validate(sc, fast=fast, **{field: change(getattr(sc, field))})


# -- auto: probed once, falls back to the CPU with one line --------------------------------------


def test_auto_falls_back_to_cpu_when_gsplat_kernels_do_not_build(
    monkeypatch, capsys, fresh_probe
):  # fmt: skip
    def no_kernels(*a, **k):
        raise RuntimeError("Error building extension 'gsplat_cuda': nvcc not found\nninja: ...")

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setitem(sys.modules, "gsplat", _fake_gsplat(no_kernels))
    monkeypatch.setattr(api, "_PROBE_DEVICE", "cpu")  # where the stand-in runs
    assert "cuda" not in api.available_backends()
    assert api.available_backends()[0] == "cpu"  # probed once: no second line
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("sharpsplat: warning: a CUDA GPU is visible but the cuda backend")
    assert "nvcc not found" in line and "--backend auto uses the cpu backend" in line
    with pytest.raises(RuntimeError, match="cuda backend cannot be used: gsplat's CUDA kernels"):
        api.require_cuda()
    from sharpsplat.train.loop import _pick_device

    assert _pick_device(TrainConfig(backend="auto")).type == "cpu"
    with pytest.raises(RuntimeError, match="nvcc not found"):
        _pick_device(TrainConfig(backend="cuda"))  # asked for: one line before any work


def test_auto_picks_cuda_when_the_probe_renders(monkeypatch, capsys, fresh_probe):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setitem(sys.modules, "gsplat", _fake_gsplat())
    monkeypatch.setattr(api, "_PROBE_DEVICE", "cpu")
    assert api.available_backends()[0] == "cuda"
    assert capsys.readouterr().err == ""


def test_without_a_gpu_cuda_is_refused_in_one_line(fresh_probe):
    if torch.cuda.is_available():
        pytest.skip("a GPU is visible")
    assert api.cuda_status() == (False, "no CUDA GPU is visible")
    from sharpsplat.train.loop import _pick_device

    with pytest.raises(RuntimeError, match="no CUDA GPU is visible; use --backend cpu"):
        _pick_device(TrainConfig(backend="cuda"))
    with pytest.raises(RuntimeError, match="--device cuda: no CUDA GPU is visible"):
        _pick_device(TrainConfig(device="cuda", backend="cpu"))
    with pytest.raises(ValueError, match="--device 'tpu': want auto, cpu, cuda or cuda:N"):
        _pick_device(TrainConfig(device="tpu"))


# -- the cuda backend's means2d: gsplat's own tensor, .grad filled -------------------------------


@pytest.fixture()
def fake_gsplat(monkeypatch):
    monkeypatch.setitem(sys.modules, "gsplat", _fake_gsplat())


def test_means2d_is_in_the_graph_and_its_grad_is_dl_dmeans2d(fake_gsplat):
    params, sc = _cuda_args()
    weights = torch.rand(18, 24, 3, generator=torch.Generator().manual_seed(0))
    ref = _render(params, sc)  # dL/d(gsplat's means2d), by autograd itself
    (want,) = torch.autograd.grad((ref.image * weights).sum(), captured["m2"])
    out = _render(params, sc)
    assert not out.means2d.is_leaf and out.means2d.shape == (6, 2)
    assert out.means2d.data_ptr() == captured["m2"].data_ptr()  # gsplat's tensor, not a copy
    out.means2d.retain_grad()  # what the densifier does: no double count
    (out.image * weights).sum().backward()
    torch.testing.assert_close(out.means2d.grad, want[0])
    assert params[0].grad is not None and bool(params[0].grad.abs().sum() > 0)


def test_a_loss_on_means2d_reaches_the_model(fake_gsplat):
    # Before, means2d was a detached copy: nothing computed from it reached the Gaussians.
    params, sc = _cuda_args()
    out = _render(params, sc)
    (g,) = torch.autograd.grad(out.means2d[:, 0].sum(), params[0])
    assert bool(g.abs().sum() > 0)


def test_absgrad_is_copied_and_accumulates(fake_gsplat):
    params, sc = _cuda_args()
    out = _render(params, sc, absgrad=True)
    assert out.means2d.absgrad is None  # until a backward
    out.image.sum().backward(retain_graph=True)
    torch.testing.assert_close(out.means2d.absgrad, torch.full((6, 2), 0.25))
    g1 = out.means2d.grad.clone()
    out.image.sum().backward()
    torch.testing.assert_close(out.means2d.absgrad, torch.full((6, 2), 0.5))
    torch.testing.assert_close(out.means2d.grad, 2 * g1)


def test_without_gradients_means2d_is_plain(fake_gsplat):
    params, sc = _cuda_args(requires_grad=False)
    out = _render(params, sc)
    assert not out.means2d.requires_grad and out.means2d.shape == (6, 2)


# -- one alpha_max ---------------------------------------------------------------------------------


def test_one_alpha_max_from_the_config(monkeypatch, fake_gsplat):
    assert TrainConfig().alpha_max == api.ALPHA_MAX  # config.py keeps the number without torch
    with pytest.raises(ValueError, match="alpha_max must be <="):
        TrainConfig(alpha_max=1.0)
    # render_view hands it to rasterize, which hands it to the backend
    from sharpsplat.gaussians import render as gr
    from sharpsplat.gaussians.model import GaussianModel

    seen = []
    real = gr.rasterize
    monkeypatch.setattr(
        gr, "rasterize", lambda *a, **k: seen.append(k["alpha_max"]) or real(*a, **k)
    )
    sc = random_scene(8, 16, 12, sh_degree=None, seed=2)
    model = GaussianModel.from_points(sc.means.numpy(), sc.colors.numpy(), sh_degree=0)
    from sharpsplat.scene.types import View

    view = View("v.png", None, sc.viewmat.double().numpy(), sc.K.double().numpy(), 16, 12)
    gr.render_view(model, view, backend="reference", alpha_max=0.999)
    gr.render_view(model, view, backend="reference")
    assert seen == [0.999, api.ALPHA_MAX]
    # the cuda backend, whose kernels clamp at 0.999, says so once per value, not per render
    params, sc = _cuda_args(requires_grad=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(3):
            _render(params, sc, alpha_max=0.98)
    msgs = [str(w.message) for w in caught if "clamps alpha" in str(w.message)]
    assert len(msgs) == 1 and "--alpha-max 0.999" in msgs[0]
