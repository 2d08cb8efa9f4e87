"""Floater and veil control of DefaultStrategy: screen-size prune and split, absgrad, opacity
correction, near-camera prune; defaults keep Inria's behaviour bitwise."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix

from sharpsplat.config import DensifyConfig
from sharpsplat.gaussians import ops
from sharpsplat.gaussians.model import PARAM_NAMES, GaussianModel
from sharpsplat.gaussians.strategy import (
    DefaultStrategy,
    mahalanobis_to_points,
    split_opacity_logits,
)

from .test_densify import check_consistent, fake_step, moments, trained_model


def small_model(n: int, seed: int = 0) -> GaussianModel:
    """``n`` small (clone-sized), fairly opaque Gaussians with non-zero Adam moments."""
    m = trained_model(n, seed)
    with torch.no_grad():
        m.params["log_scales"][:] = math.log(0.001)
        m.params["opacity_logits"][:] = 1.0
    return m


def run_window(s: DefaultStrategy, m: GaussianModel, steps, grad, radii=None, **info):
    report = {}
    for step in steps:
        st = fake_step(m, grad.clone(), radii=None if radii is None else radii.clone())
        st.update(info)
        report = s.step_post_backward(m, step, st)
    return report


# --------------------------------------------------------------------- defaults are today's
def legacy_refine(cfg, m, avg, step, extent, generator):
    """DefaultStrategy._refine as it was before these options (the reference)."""
    params, optimizers = m.params, m.optimizers
    high = avg > cfg.grad_threshold
    small = m.scales.max(dim=-1).values <= cfg.percent_dense * extent
    clone_mask, split_mask = high & small, high & ~small
    n_clone = int(clone_mask.sum())
    if n_clone:
        ops.duplicate(params, optimizers, clone_mask)
        split_mask = torch.cat([split_mask, split_mask.new_zeros(n_clone)])
    if int(split_mask.sum()):
        ops.split(params, optimizers, split_mask, samples=cfg.split_samples, generator=generator)
    prune = m.opacities < cfg.prune_opacity
    if cfg.opacity_reset_every > 0 and step > cfg.opacity_reset_every:
        prune |= m.scales.max(dim=-1).values > cfg.prune_world_size * extent
    if int(prune.sum()):
        ops.remove(params, optimizers, prune)


@pytest.mark.parametrize("step", [10, 40])  # before / after the first reset (at 20)
def test_default_options_refine_bitwise_as_before(step):
    cfg = DensifyConfig(
        prune_near_camera=0.0, start_iter=0, every=step, opacity_reset_every=20, stop_iter=100
    )
    torch.manual_seed(0)  # trained_model draws its loss weights from the global generator
    a = trained_model(40, seed=1)
    torch.manual_seed(0)
    b = trained_model(40, seed=1)
    rng = torch.Generator().manual_seed(0)
    with torch.no_grad():
        logs = torch.log(torch.rand(40, 3, generator=rng) * 0.3)
        logits = torch.randn(40, generator=rng) * 4
        for m in (a, b):
            m.params["log_scales"][:] = logs
            m.params["opacity_logits"][:] = logits
    grad = torch.rand(40, 2, generator=rng) * 6e-6
    s = DefaultStrategy(cfg, 1.0, 200, generator=torch.Generator().manual_seed(5))
    run_window(s, a, range(1, step + 1), grad)
    acc = torch.zeros(40)
    for _ in range(step):  # the same float32 sums as the strategy's (fake_step: W 200, H 100)
        acc += (grad * torch.tensor([100.0, 50.0])).norm(dim=-1)
    avg = acc / torch.full((40,), float(step)).clamp_min(1)
    if step > cfg.opacity_reset_every:  # the strategy reset at step 20
        ops.reset_opacity(b.params, b.optimizers, cfg.reset_opacity_value)
    legacy_refine(cfg, b, avg, step, 1.0, torch.Generator().manual_seed(5))
    assert a.num_gaussians == b.num_gaussians != 40
    for k in PARAM_NAMES:
        assert torch.equal(a.params[k], b.params[k]), k
        assert torch.equal(moments(a, k), moments(b, k)), k
    assert s.max_radii is None  # no rule reads the radii: they are not tracked


def test_new_keys_default_to_off():
    cfg = DensifyConfig()
    assert cfg.prune_screen_size == 0 and cfg.prune_large_after is None
    assert cfg.split_screen_stop_iter == 0 and cfg.split_screen_size == 0.05
    assert not cfg.absgrad and cfg.absgrad_threshold == 8e-4
    assert not cfg.opacity_correction and not cfg.prune_world_size_far
    assert cfg.prune_near_camera == 5.0  # the one rule on by default (docs/evaluation.md)
    with pytest.raises(ValueError, match="prune_screen_size"):
        DensifyConfig(prune_screen_size=-1.0)


# --------------------------------------------------------------------- screen-size prune
def test_screen_size_prune_uses_the_largest_radius_of_the_window():
    cfg = DensifyConfig(
        prune_near_camera=0.0,
        start_iter=0,
        every=4,
        prune_screen_size=20.0,
        prune_large_after=0,
        stop_iter=100,
    )
    m = small_model(4)
    m_id = m.params["means"].detach().clone()
    s = DefaultStrategy(cfg, 1.0, 200)
    # Gaussian 1 is 25 px wide on one step of the window only, Gaussian 2 exactly 20 px (kept);
    # Gaussian 3 also has a high gradient: still removed, not cloned.
    g = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [3e-6, 0.0]])
    for step in range(1, 5):
        radii = torch.tensor([3, 25 if step == 2 else 3, 20, 30], dtype=torch.int32)
        report = s.step_post_backward(m, step, fake_step(m, g.clone(), radii=radii))
    assert report == {"cloned": 0, "split": 0, "pruned": 2, "before": 4}
    assert torch.equal(m.params["means"].detach(), m_id[[0, 2]])
    check_consistent(m)
    assert s.max_radii is None  # restarted for the new set


def test_large_prunes_wait_for_the_first_reset_unless_told():
    def run(after):
        cfg = DensifyConfig(prune_near_camera=0.0,
            start_iter=0, every=5, prune_screen_size=20.0, prune_large_after=after,
            opacity_reset_every=3000, stop_iter=100,
        )  # fmt: skip
        m = small_model(3)
        with torch.no_grad():
            m.params["log_scales"][0] = math.log(0.5)  # > 0.1 * extent
        s = DefaultStrategy(cfg, 1.0, 200)
        radii = torch.tensor([3, 40, 3], dtype=torch.int32)
        return run_window(s, m, range(1, 11), torch.zeros(3, 2), radii)["pruned"]

    assert run(None) == 0  # Inria: only after the first reset (3000)
    assert run(5) == 2  # world size (row 0) and screen size (row 1), at step 10 > 5
    assert run(10) == 0  # "after": not at step 10 itself


# --------------------------------------------------------------------- screen-size split
@pytest.mark.parametrize(("stop", "split"), [(0, False), (10, True), (5, False)])
def test_split_by_screen_size_until_its_stop_iteration(stop, split):
    cfg = DensifyConfig(
        prune_near_camera=0.0,
        start_iter=0,
        every=5,
        split_screen_size=0.05,
        split_screen_stop_iter=stop,
        stop_iter=100,
    )
    m = small_model(2)
    s = DefaultStrategy(cfg, 1.0, 200)
    # Both have a high gradient and a small world size; Gaussian 1 spans 11 px of a 200 px
    # wide image in one step (> 0.05 * 200 = 10 px): split before `stop`, else cloned.
    g = torch.tensor([[3e-6, 0.0], [3e-6, 0.0]])
    for step in range(1, 6):
        radii = torch.tensor([3, 11 if step == 3 else 3], dtype=torch.int32)
        report = s.step_post_backward(m, step, fake_step(m, g.clone(), radii=radii))
    want = {"cloned": 1, "split": 1} if split else {"cloned": 2, "split": 0}
    assert {k: report[k] for k in want} == want
    assert m.num_gaussians == 4  # split: 2 + 1 clone + 2 halves - the parent; else 2 clones
    check_consistent(m)
    small = torch.tensor(0.001)
    if split:  # the children are the parent's scale / 1.6
        assert torch.allclose(m.scales[-2:], (small / 1.6).expand(2, 3), rtol=1e-5)


# --------------------------------------------------------------------- absgrad
def test_absgrad_thresholds_the_absolute_gradient_from_info():
    cfg = DensifyConfig(prune_near_camera=0.0, start_iter=0, every=3, absgrad=True, stop_iter=100)
    m = small_model(3)
    s = DefaultStrategy(cfg, 1.0, 200)
    assert s.threshold == 8e-4
    # The plain gradient is high for every Gaussian and must be ignored; the absolute one is
    # 1e-3 (above 8e-4) for Gaussian 0 only, in NDC units (x times W/2 = 100).
    grad = torch.full((3, 2), 1e-4)
    absgrad = torch.tensor([[1e-5, 0.0], [7e-6, 0.0], [0.0, 1e-6]])
    report = run_window(s, m, range(1, 4), grad, absgrad=absgrad)
    assert report["cloned"] == 1 and m.num_gaussians == 4
    assert torch.equal(m.params["means"][3], m.params["means"][0])


def test_absgrad_is_read_from_the_renderers_attribute_and_required():
    cfg = DensifyConfig(prune_near_camera=0.0, start_iter=0, every=2, absgrad=True, stop_iter=100)
    m = small_model(2)
    s = DefaultStrategy(cfg, 1.0, 200)
    for step in (1, 2):
        info = fake_step(m, torch.zeros(2, 2))
        info["means2d"].absgrad = torch.tensor([[1e-5, 0.0], [0.0, 0.0]])  # as gsplat
        report = s.step_post_backward(m, step, info)
    assert report["cloned"] == 1
    with pytest.raises(RuntimeError, match="absgrad"):
        s.step_post_backward(m, 3, fake_step(m, torch.zeros(3, 2)))


# --------------------------------------------------------------------- opacity correction
def test_split_opacity_logits_keeps_the_composite():
    o = torch.tensor([1e-6, 0.005, 0.3, 0.9, 0.999])
    for n in (1, 2, 3):
        o_new = torch.sigmoid(split_opacity_logits(torch.logit(o.double()), n))
        assert torch.allclose(1 - (1 - o_new) ** n, o.double(), rtol=1e-9, atol=0)
    # Saturated in float32 (sigmoid(40) == 1): still finite.
    x = split_opacity_logits(torch.tensor([40.0, -40.0]), 2)
    assert torch.isfinite(x).all()
    assert torch.allclose(x, torch.tensor([20.0, -40.0 - math.log(2.0)]), atol=1e-4)


@pytest.mark.parametrize("samples", [2, 3])
def test_opacity_correction_on_clone_and_split(samples):
    cfg = DensifyConfig(
        prune_near_camera=0.0,
        start_iter=0,
        every=2,
        opacity_correction=True,
        split_samples=samples,
        stop_iter=100,
    )
    m = small_model(3)
    with torch.no_grad():
        m.params["log_scales"][1] = math.log(0.5)  # large: split
        m.params["opacity_logits"][:] = torch.tensor([0.5, 2.0, -1.0])
    o = m.opacities.detach().clone().double()
    st_before = moments(m, "opacity_logits").clone()
    g = torch.tensor([[3e-6, 0.0], [3e-6, 0.0], [0.0, 0.0]])
    report = run_window(DefaultStrategy(cfg, 1.0, 200), m, (1, 2), g)
    assert report["cloned"] == 1 and report["split"] == 1
    check_consistent(m)
    op = m.opacities.detach().double()
    # rows: 0 (clone parent), 2 (untouched), clone copy of 0, then the split children of 1
    assert torch.equal(m.params["opacity_logits"][1], torch.tensor(-1.0))
    pair = op[[0, 2]]
    assert torch.allclose(1 - (1 - pair).prod(), o[0], rtol=1e-6)
    kids = op[3:]
    assert len(kids) == samples
    assert torch.allclose(1 - (1 - kids).prod(), o[1], rtol=1e-6)
    # Adam: the clone parent keeps its moments, copies and children start at zero.
    mo = moments(m, "opacity_logits")
    assert torch.equal(mo[0], st_before[0]) and torch.equal(mo[1], st_before[2])
    assert not mo[2:].any()


def test_set_rows_keeps_adam_state():
    m = trained_model(5)
    before = {k: moments(m, k).clone() for k in PARAM_NAMES}
    mask = torch.tensor([False, True, False, True, False])
    ops.set_rows(m.params, m.optimizers, mask, {"opacity_logits": torch.tensor([3.0, -3.0])})
    check_consistent(m)
    assert m.params["opacity_logits"][[1, 3]].tolist() == [3.0, -3.0]
    for k in PARAM_NAMES:
        assert torch.equal(moments(m, k), before[k])
    with pytest.raises(ValueError, match="3 values for 2"):
        ops.set_rows(m.params, m.optimizers, mask, {"opacity_logits": torch.zeros(3)})
    m.params["opacity_logits"].sum().backward()  # Adam keeps working on the new tensor
    m.optimizer_step()


# --------------------------------------------------------------------- near-camera prune
def test_mahalanobis_to_points_matches_the_definition():
    rng = np.random.default_rng(0)
    m = GaussianModel.from_points(rng.uniform(-1, 1, (7, 3)), rng.uniform(0, 1, (7, 3)))
    with torch.no_grad():
        m.params["quats"][:] = torch.randn(7, 4)
        m.params["log_scales"][:] = torch.randn(7, 3) - 1
    pts = torch.randn(20, 3)
    got = mahalanobis_to_points(m, pts, chunk=3)
    R = quaternion_to_rotation_matrix(m.quats.detach()).double()
    S = m.scales.detach().double()
    cov = R @ torch.diag_embed(S**2) @ R.transpose(1, 2)
    d = pts.double()[None] - m.means.detach().double()[:, None]  # [N, V, 3]
    want = torch.einsum("nvi,nij,nvj->nv", d, torch.linalg.inv(cov), d).sqrt().min(1).values
    assert torch.allclose(got.double(), want, rtol=1e-4)


def test_near_camera_prune_at_refinements_and_after_the_window():
    cams = torch.tensor([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    cfg = DensifyConfig(start_iter=0, every=5, prune_near_camera=5.0, stop_iter=10)
    m = small_model(3)
    with torch.no_grad():
        m.params["means"][:] = torch.tensor([[0.0, 0.0, 0.0045], [3.0, 3.0, 3.0], [0, 0, 0.1]])
        m.params["quats"][:] = torch.tensor([1.0, 0.0, 0.0, 0.0])
        # Gaussian 0: the camera at the origin is 4.5 sigma away (pruned); 2: 100 sigma.
        m.params["log_scales"][:] = math.log(0.001)
    s = DefaultStrategy(cfg, 1.0, 30, camera_centers=cams)
    report = run_window(s, m, range(1, 6), torch.zeros(3, 2))
    assert report["pruned"] == 1 and m.num_gaussians == 2
    check_consistent(m)
    # After the window (stop_iter 10): every `every` steps, nothing else happens.
    with torch.no_grad():
        m.params["means"][1] = torch.tensor([10.0, 0.0, 0.004])  # drifted onto camera 1
    assert s.step_post_backward(m, 12, fake_step(m, torch.zeros(2, 2))) == {}
    assert s.step_post_backward(m, 15, fake_step(m, torch.zeros(2, 2))) == {"pruned": 1}
    assert m.num_gaussians == 1
    check_consistent(m)


def test_near_camera_prune_needs_the_cameras():
    with pytest.raises(ValueError, match="camera centres"):
        DefaultStrategy(DensifyConfig(prune_near_camera=5.0), 1.0, 100)


# --------------------------------------------------------------------- far world-size prune
@pytest.mark.parametrize("far", [False, True])
def test_world_size_prune_scaled_with_distance_spares_a_far_field(far):
    # Cameras around the origin, extent 1. Scales 0.25: Gaussian 0 at the centre (a floater by
    # any rule), 1 at distance 2 (12.5 % of it: still too large), 2 at distance 4 with
    # scale 0.3 (7.5 % of its distance: a far-field Gaussian, kept only when scaled).
    cams = torch.tensor([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    cfg = DensifyConfig(start_iter=0, every=5, stop_iter=100, prune_near_camera=0.0,
                        prune_large_after=0, prune_world_size_far=far)  # fmt: skip
    m = small_model(4)
    with torch.no_grad():
        m.params["means"][:] = torch.tensor([[0.0, 0, 0], [0, 2, 0], [0, 0, 4], [0, 0, 0.5]])
        m.params["log_scales"][:3] = torch.tensor([0.25, 0.25, 0.3]).log()[:, None]
    s = DefaultStrategy(cfg, 1.0, 200, camera_centers=cams)
    report = run_window(s, m, range(1, 6), torch.zeros(4, 2))
    assert report["pruned"] == (2 if far else 3)
    kept = m.params["means"].detach()
    expected = [[0, 0, 4], [0, 0, 0.5]] if far else [[0, 0, 0.5]]
    assert torch.equal(kept, torch.tensor(expected))
    check_consistent(m)


def test_world_size_prune_scaled_with_distance_needs_the_cameras():
    with pytest.raises(ValueError, match="prune_world_size_far needs the training camera"):
        DefaultStrategy(DensifyConfig(prune_near_camera=0.0, prune_world_size_far=True), 1.0, 9)


# --------------------------------------------------------------------- checkpoints
def test_state_dict_round_trip_with_radii():
    cfg = DensifyConfig(
        prune_near_camera=0.0, start_iter=0, every=50, prune_screen_size=20.0, stop_iter=100
    )
    m = small_model(3)
    s = DefaultStrategy(cfg, 1.0, 200)
    radii = torch.tensor([3, 7, 5], dtype=torch.int32)
    run_window(s, m, (1, 2), torch.full((3, 2), 1e-6), radii)
    state = s.state_dict()
    assert torch.equal(state["max_radii"], torch.tensor([3.0, 7.0, 5.0]))
    assert torch.allclose(state["max_radii_frac"], torch.tensor([3.0, 7.0, 5.0]) / 200)
    t = DefaultStrategy(cfg, 1.0, 200)
    t.load_state_dict(state)
    assert torch.equal(t.max_radii, s.max_radii) and torch.equal(t.grad2d, s.grad2d)
    old = {k: v for k, v in state.items() if k in ("grad2d", "count")}  # an older checkpoint
    t.load_state_dict(old)
    assert t.max_radii is None


def test_every_option_on_keeps_rows_and_adam_state_aligned():
    cams = torch.tensor([[0.0, 0.0, 0.0]])
    cfg = dataclasses.replace(
        DensifyConfig(prune_near_camera=0.0, start_iter=0, every=5, stop_iter=100, max_gaussians=60),
        prune_screen_size=20.0, prune_large_after=0, split_screen_stop_iter=50,
        opacity_correction=True, prune_near_camera=5.0,
    )  # fmt: skip
    m = trained_model(30, seed=3)
    rng = torch.Generator().manual_seed(1)
    with torch.no_grad():
        m.params["log_scales"][:] = torch.log(torch.rand(30, 3, generator=rng) * 0.05)
    s = DefaultStrategy(cfg, 1.0, 200, generator=torch.Generator().manual_seed(0),
                        camera_centers=cams)  # fmt: skip
    for step in range(1, 31):
        n = m.num_gaussians
        grad = torch.rand(n, 2, generator=rng) * 5e-6
        radii = torch.randint(0, 30, (n,), generator=rng, dtype=torch.int32)
        s.step_post_backward(m, step, fake_step(m, grad, radii=radii))
        check_consistent(m)
        assert m.num_gaussians <= 60
        m.params["means"].sum().backward()
        m.optimizer_step()
