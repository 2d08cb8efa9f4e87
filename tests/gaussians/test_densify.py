"""Densification: row ops keep Adam state aligned; DefaultStrategy's decisions."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix

from sharpsplat.config import DensifyConfig, OptimConfig
from sharpsplat.gaussians import ops
from sharpsplat.gaussians.model import PARAM_NAMES, GaussianModel
from sharpsplat.gaussians.strategy import DefaultStrategy


def trained_model(n: int = 10, seed: int = 0) -> GaussianModel:
    """A model after one Adam step, so every parameter has non-zero Adam moments."""
    rng = np.random.default_rng(seed)
    m = GaussianModel.from_points(rng.uniform(-1, 1, (n, 3)), rng.uniform(0, 1, (n, 3)))
    m.create_optimizers(OptimConfig(), extent=1.0)
    loss = sum((p * torch.randn_like(p)).sum() for p in m.params.values())
    loss.backward()
    m.optimizer_step()
    return m


def moments(m: GaussianModel, name: str) -> torch.Tensor:
    return m.optimizers[name].state[m.params[name]]["exp_avg"]


def check_consistent(m: GaussianModel) -> None:
    n = m.num_gaussians
    for k in PARAM_NAMES:
        opt = m.optimizers[k]
        assert opt.param_groups[0]["params"][0] is m.params[k]
        st = opt.state.get(m.params[k], {})
        if not st:  # no Adam step yet
            continue
        assert st["exp_avg"].shape == m.params[k].shape == st["exp_avg_sq"].shape
        assert m.params[k].shape[0] == n


def test_duplicate_remove_keep_state_rows():
    m = trained_model()
    before = {k: (m.params[k].detach().clone(), moments(m, k).clone()) for k in PARAM_NAMES}
    mask = torch.zeros(10, dtype=torch.bool)
    mask[[1, 4]] = True
    ops.duplicate(m.params, m.optimizers, mask)
    check_consistent(m)
    assert m.num_gaussians == 12
    for k, (p, v) in before.items():
        assert torch.equal(m.params[k][:10], p) and torch.equal(m.params[k][10:], p[[1, 4]])
        assert torch.equal(moments(m, k)[:10], v) and not moments(m, k)[10:].any()
    remove = torch.zeros(12, dtype=torch.bool)
    remove[[0, 11]] = True
    ops.remove(m.params, m.optimizers, remove)
    check_consistent(m)
    assert torch.equal(m.params["means"][:9], before["means"][0][1:10])
    assert torch.equal(moments(m, "means")[:9], before["means"][1][1:10])
    # Adam keeps working on the new tensors.
    m.params["means"].sum().backward()
    m.optimizer_step()


def test_split_samples_from_the_parent_gaussian():
    torch.manual_seed(0)
    n = 4000  # many copies of one anisotropic, rotated Gaussian
    q = torch.nn.functional.normalize(torch.tensor([0.8, 0.3, -0.4, 0.2]), dim=0)
    scales = torch.tensor([0.5, 0.1, 0.02])
    m = GaussianModel(
        {
            "means": torch.tensor([1.0, 2.0, 3.0]).repeat(n, 1),
            "log_scales": scales.log().repeat(n, 1),
            "quats": (2.0 * q).repeat(n, 1),  # unnormalised on purpose
            "opacity_logits": torch.zeros(n),
            "sh_dc": torch.zeros(n, 1, 3),
            "sh_rest": torch.zeros(n, 15, 3),
        },
        3,
    )
    m.create_optimizers(OptimConfig(), 1.0)
    mask = torch.zeros(n, dtype=torch.bool)
    mask[: n // 2] = True
    ops.split(m.params, m.optimizers, mask, generator=torch.Generator().manual_seed(1))
    check_consistent(m)
    assert m.num_gaussians == n // 2 + n  # half kept, half replaced by two each
    new = m.params["means"][n // 2 :].detach() - torch.tensor([1.0, 2.0, 3.0])
    cov = new.T @ new / len(new)
    R = quaternion_to_rotation_matrix(q[None])[0]
    want = R @ torch.diag(scales**2) @ R.T
    assert torch.allclose(cov, want, atol=0.02 * float(scales[0] ** 2))
    assert torch.allclose(m.scales[n // 2 :], (scales / 1.6).expand(n, 3), rtol=1e-5)
    assert torch.allclose(m.scales[: n // 2], scales.expand(n // 2, 3), rtol=1e-6)


def test_reset_opacity_clamps_and_zeroes_its_moments():
    m = trained_model()
    op_before = m.opacities.detach().clone()
    sc_state = moments(m, "log_scales").clone()
    ops.reset_opacity(m.params, m.optimizers, 0.01)
    check_consistent(m)
    assert torch.allclose(m.opacities, op_before.clamp_max(0.01), atol=1e-6)
    assert not moments(m, "opacity_logits").any()
    assert torch.equal(moments(m, "log_scales"), sc_state)


def fake_step(m: GaussianModel, grad_px: torch.Tensor, width=200, height=100, radii=None):
    means2d = torch.zeros(m.num_gaussians, 2, requires_grad=True)
    means2d.grad = grad_px
    if radii is None:
        radii = torch.full((m.num_gaussians,), 3, dtype=torch.int32)
    return {"means2d": means2d, "radii": radii, "width": width, "height": height}


def test_strategy_clones_small_splits_large_in_ndc_units():
    cfg = DensifyConfig(
        prune_near_camera=0.0, start_iter=0, every=10, grad_threshold=2e-4, opacity_reset_every=1000
    )
    m = trained_model(4)
    with torch.no_grad():
        m.params["log_scales"][:] = math.log(0.001)  # small: <= 0.01 * extent
        m.params["log_scales"][2:] = math.log(0.5)  # large
        m.params["opacity_logits"][:] = 0.0
    s = DefaultStrategy(cfg, extent=1.0, iterations=100)
    # Pixel gradients; in NDC units x is scaled by W/2 = 100, y by H/2 = 50.
    g = torch.tensor([[3e-6, 0.0], [1e-6, 0.0], [0.0, 5e-6], [0.0, 3e-6]])
    # NDC norms: 3e-4 (high), 1e-4 (low), 2.5e-4 (high), 1.5e-4 (low)
    report = {}
    for step in range(1, 11):
        report = s.step_post_backward(m, step, fake_step(m, g.clone()))
    assert report == {"cloned": 1, "split": 1, "pruned": 0, "before": 4}
    assert m.num_gaussians == 6  # 4 + 1 clone + 2 halves - 1 parent
    check_consistent(m)


def test_strategy_ignores_invisible_and_counts_visible_steps():
    cfg = DensifyConfig(
        prune_near_camera=0.0, start_iter=0, every=4, grad_threshold=2e-4, opacity_reset_every=1000
    )
    m = trained_model(2)
    with torch.no_grad():
        m.params["log_scales"][:] = math.log(0.001)
        m.params["opacity_logits"][:] = 0.0
    s = DefaultStrategy(cfg, extent=1.0, iterations=100)
    g = torch.tensor([[3e-6, 0.0], [3e-6, 0.0]])
    for step in range(1, 5):
        # Gaussian 1 is visible (with the large gradient) once in 4 steps, and invisible
        # steps must not dilute its average; Gaussian 0 is visible with zero gradient 3 times.
        radii = torch.tensor([3, 3 if step == 1 else 0], dtype=torch.int32)
        gg = g.clone() if step == 1 else torch.zeros(2, 2)
        report = s.step_post_backward(m, step, fake_step(m, gg, radii=radii))
    # G0 average = 3e-4 / 4 < threshold; G1 average = 3e-4 over 1 visible step.
    assert report["cloned"] == 1 and m.num_gaussians == 3
    assert torch.equal(m.params["means"][2], m.params["means"][1])


def test_strategy_prunes_and_resets_on_schedule():
    cfg = DensifyConfig(
        prune_near_camera=0.0,
        start_iter=0,
        every=10,
        opacity_reset_every=20,
        prune_opacity=0.005,
        stop_iter=100,
    )
    m = trained_model(6)
    with torch.no_grad():
        m.params["log_scales"][:] = math.log(0.001)
        m.params["log_scales"][0] = math.log(0.5)  # > 0.1 * extent: "too big"
        m.params["opacity_logits"][:] = 2.0
        m.params["opacity_logits"][1] = -10.0  # opacity < 0.005
    s = DefaultStrategy(cfg, extent=1.0, iterations=200)
    zero = torch.zeros(6, 2)
    r10 = {}
    for step in range(1, 11):
        r10 = s.step_post_backward(m, step, fake_step(m, zero.clone()))
    # Before the first reset only low opacity is pruned.
    assert r10["pruned"] == 1 and m.num_gaussians == 5
    for step in range(11, 21):
        r20 = s.step_post_backward(m, step, fake_step(m, torch.zeros(5, 2)))
    assert r20.get("reset") == 1
    assert torch.allclose(m.opacities, torch.full((5,), 0.01), atol=1e-6)
    with torch.no_grad():
        m.params["opacity_logits"][:] = 2.0
    for step in range(21, 31):
        r30 = s.step_post_backward(m, step, fake_step(m, torch.zeros(5, 2)))
    # After the first reset the oversized Gaussian goes too.
    assert r30["pruned"] == 1 and m.num_gaussians == 4
    assert m.scales.max().item() < 0.1


def test_window_in_passes_over_the_training_views():
    """stop_epochs ends the window after that many passes over the views, where that comes
    before half the run; an explicit stop_iter, or no views, leave it as it was."""
    cams = lambda n: torch.zeros(n, 3)  # noqa: E731  (only their number matters here)
    cfg = DensifyConfig(prune_near_camera=0.0, stop_epochs=55.0)
    assert DefaultStrategy(cfg, 1.0, 7000, camera_centers=cams(9)).stop_iter == 500 + 495
    assert DefaultStrategy(cfg, 1.0, 7000, camera_centers=cams(84)).stop_iter == 3500
    assert DefaultStrategy(cfg, 1.0, 2000, camera_centers=cams(9)).stop_iter == 995
    assert DefaultStrategy(cfg, 1.0, 2000, camera_centers=cams(84)).stop_iter == 1000
    assert cfg.resolved_stop_iter(7000, views=10) == 1050  # ceil(550), not rounded down
    assert DensifyConfig(stop_epochs=0.5).resolved_stop_iter(7000, views=3) == 502
    assert cfg.resolved_stop_iter(7000) == 3500  # views unknown: half the run
    explicit = DensifyConfig(prune_near_camera=0.0, stop_epochs=55.0, stop_iter=4000)
    assert DefaultStrategy(explicit, 1.0, 7000, camera_centers=cams(9)).stop_iter == 4000
    off = DensifyConfig(prune_near_camera=0.0)
    assert DefaultStrategy(off, 1.0, 7000, camera_centers=cams(9)).stop_iter == 3500


def test_long_window_note_names_sparse_captures_only():
    from sharpsplat.gaussians.strategy import long_window_note

    note = long_window_note(DensifyConfig(), 7000, 9)  # fountain-P11 at the paper's 7K
    assert note is not None and "from step 500 to 3500, 333 passes over the 9 training" in note
    assert "--densify-stop-epochs" in note
    assert long_window_note(DensifyConfig(), 7000, 84) is None  # the town: 36 passes
    assert long_window_note(DensifyConfig(), 15000, 150) is None  # the flight: 47
    assert long_window_note(DensifyConfig(), 2000, 9) is None  # 56 passes
    assert long_window_note(DensifyConfig(stop_epochs=55.0), 7000, 9) is None  # the user chose
    assert long_window_note(DensifyConfig(stop_iter=3500), 7000, 9) is None
    assert long_window_note(DensifyConfig(), 7000, 0) is None


def test_strategy_stops_at_half_the_run_and_respects_the_cap():
    cfg = DensifyConfig(prune_near_camera=0.0, start_iter=0, every=2, max_gaussians=5)
    s = DefaultStrategy(cfg, extent=1.0, iterations=40)
    assert s.stop_iter == 20
    assert DefaultStrategy(DensifyConfig(prune_near_camera=0.0), 1.0, 30000).stop_iter == 15000
    m = trained_model(4)
    with torch.no_grad():
        m.params["log_scales"][:] = math.log(0.001)
        m.params["opacity_logits"][:] = 2.0
    g = torch.tensor([[1e-4, 0.0], [2e-4, 0.0], [3e-4, 0.0], [4e-4, 0.0]])
    for step in (1, 2):
        s.step_post_backward(m, step, fake_step(m, g.clone()))
    assert m.num_gaussians == 5
    assert torch.equal(m.params["means"][4], m.params["means"][3])  # the strongest one
    n = m.num_gaussians
    assert s.step_post_backward(m, 20, fake_step(m, torch.ones(n, 2))) == {}
    assert m.num_gaussians == n


@pytest.mark.parametrize("op", ["duplicate", "split", "remove"])
def test_empty_masks_are_no_ops(op):
    m = trained_model(3)
    before = m.params["means"].detach().clone()
    mask = torch.zeros(3, dtype=torch.bool)
    getattr(ops, op)(m.params, m.optimizers, mask)
    check_consistent(m)
    assert torch.equal(m.params["means"], before)


def test_a_densify_weight_from_a_plug_in_raises_the_statistic():
    """info["densify_weight"] (edge-aware densification) multiplies each step's norm: a
    Gaussian below the threshold crosses it when weighted, the unweighted one does not."""
    cfg = DensifyConfig(
        prune_near_camera=0.0, start_iter=0, every=1, grad_threshold=2e-4, opacity_reset_every=1000
    )

    def refine(weight):
        m = trained_model(2)
        with torch.no_grad():
            m.params["log_scales"][:] = math.log(0.001)
            m.params["opacity_logits"][:] = 0.0
        s = DefaultStrategy(cfg, extent=1.0, iterations=100)
        info = fake_step(m, torch.tensor([[1.5e-6, 0.0], [1.5e-6, 0.0]]))  # NDC 1.5e-4 each
        if weight is not None:
            info["densify_weight"] = weight
        return s.step_post_backward(m, 1, info)

    assert refine(None)["cloned"] == 0
    assert refine(torch.tensor([1.0, 1.0]))["cloned"] == 0  # weight 1 = Inria's rule
    assert refine(torch.tensor([1.5, 1.0]))["cloned"] == 1
