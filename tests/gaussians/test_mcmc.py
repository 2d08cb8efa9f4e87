"""MCMC densification: the paper's relocation maths, the row ops, and MCMCStrategy's behaviour."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix

from sharpsplat.config import DensifyConfig, MCMCConfig, OptimConfig
from sharpsplat.gaussians import ops
from sharpsplat.gaussians.mcmc import (
    MAX_COPIES,
    MCMCStrategy,
    mcmc_regularization,
    relocation_update,
    sample_rows,
    scale_factor,
    split_opacity,
)
from sharpsplat.gaussians.model import PARAM_NAMES, GaussianModel


def trained_model(n: int = 12, seed: int = 0) -> GaussianModel:
    """A model after one Adam step, so every parameter has non-zero Adam moments."""
    rng = np.random.default_rng(seed)
    m = GaussianModel.from_points(rng.uniform(-1, 1, (n, 3)), rng.uniform(0, 1, (n, 3)))
    m.create_optimizers(OptimConfig(), extent=1.0)
    g = torch.Generator().manual_seed(seed)
    loss = sum((p * torch.randn(p.shape, generator=g)).sum() for p in m.params.values())
    loss.backward()
    m.optimizer_step()
    return m


def set_opacities(m: GaussianModel, opacities) -> None:
    with torch.no_grad():
        m.params["opacity_logits"][:] = torch.logit(torch.as_tensor(opacities, dtype=torch.float32))


def moments(m: GaussianModel, name: str, key: str = "exp_avg") -> torch.Tensor:
    return m.optimizers[name].state[m.params[name]][key]


def snapshot(m: GaussianModel) -> dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    return {
        k: (
            m.params[k].detach().clone(),
            moments(m, k).clone(),
            moments(m, k, "exp_avg_sq").clone(),
        )
        for k in PARAM_NAMES
    }


def check_consistent(m: GaussianModel) -> None:
    n = m.num_gaussians
    for k in PARAM_NAMES:
        opt = m.optimizers[k]
        assert opt.param_groups[0]["params"][0] is m.params[k]
        st = opt.state.get(m.params[k], {})
        assert m.params[k].shape[0] == n
        if st:
            assert st["exp_avg"].shape == m.params[k].shape == st["exp_avg_sq"].shape


def train_step(m: GaussianModel, cfg: MCMCConfig) -> None:
    """A deterministic stand-in for a loss (pulls every parameter towards 0) plus the MCMC
    regularisers, then the Adam step."""
    loss = 1e-3 * sum((p**2).sum() for p in m.params.values()) + mcmc_regularization(m, cfg)
    loss.backward()
    m.optimizer_step()


# ----------------------------------------------------------------------------- the maths
def test_split_opacity_stack_gives_back_the_original_opacity():
    o = torch.tensor([1e-4, 0.006, 0.1, 0.5, 0.9, 0.999, 0.99999])
    for n in (1, 2, 3, 7, 20, MAX_COPIES):
        copies = torch.full_like(o, n, dtype=torch.long)
        o_new = split_opacity(o, copies)
        assert torch.allclose(1 - (1 - o_new) ** n, o.double(), atol=1e-6, rtol=0)
        assert bool((o_new <= o.double() + 1e-12).all())  # a copy is never more opaque
        # Also through the float32 update the strategy uses.
        o32, _ = relocation_update(o, torch.ones(len(o), 3), copies)
        assert o32.dtype == torch.float32
        assert torch.allclose(1 - (1 - o32.double()) ** n, o.double(), atol=1e-6, rtol=0)
    assert torch.equal(split_opacity(o, torch.ones_like(o, dtype=torch.long)), o.double())


def eq9_double_sum(o: float, n: int) -> float:
    """The scale factor written exactly as Eq. 9 of the paper (no simplification)."""
    x = 1.0 - (1.0 - o) ** (1.0 / n)
    d = sum(
        math.comb(i - 1, k) * (-1) ** k * x ** (k + 1) / math.sqrt(k + 1)
        for i in range(1, n + 1)
        for k in range(i)
    )
    return o / d


def test_scale_factor_matches_eq9():
    # Hand-computed: o = 0.5, n = 2 -> o_new = 1 - sqrt(0.5) = 0.2928932;
    # D = o_new + (o_new - o_new^2 / sqrt(2)) = 0.5251263; factor = 0.5 / D = 0.9521520.
    f = scale_factor(torch.tensor([0.5]), torch.tensor([2]))
    assert f.item() == pytest.approx(0.9521520, abs=1e-6)
    assert scale_factor(torch.tensor([0.3]), torch.tensor([1])).item() == pytest.approx(1.0)
    for o in (0.01, 0.2, 0.5, 0.9, 0.999):
        for n in (2, 3, 5, 10, 30, MAX_COPIES):
            got = scale_factor(torch.tensor([o], dtype=torch.float64), torch.tensor([n])).item()
            assert got == pytest.approx(eq9_double_sum(o, n), rel=1e-9), (o, n)
            assert 0.0 < got <= 1.0  # copies are never larger than the original


def test_relocation_preserves_the_opacity_profile_of_a_stack():
    """n copies with the new opacity and scale, stacked at the centre, have the same
    integrated opacity along a line through it as the original Gaussian (the paper's
    condition), and exactly the original's opacity at the centre."""
    x = torch.linspace(-12.0, 12.0, 240001, dtype=torch.float64)
    dx = float(x[1] - x[0])
    for o, n in ((0.5, 2), (0.9, 5), (0.2, 10), (0.999, MAX_COPIES)):
        s_old = 0.7
        o_new, s_new = relocation_update(
            torch.tensor([o], dtype=torch.float64),
            torch.full((1, 3), s_old, dtype=torch.float64),
            torch.tensor([n]),
        )
        original = o * torch.exp(-0.5 * (x / s_old) ** 2)
        stack = 1 - (1 - o_new * torch.exp(-0.5 * (x / s_new[0, 0]) ** 2)) ** n
        assert float(stack.sum() * dx) == pytest.approx(float(original.sum() * dx), rel=1e-8)
        assert float(stack[len(x) // 2]) == pytest.approx(o, abs=1e-12)


def test_sample_rows_is_proportional_and_skips_zero_weights():
    w = torch.tensor([0.0, 1.0, 3.0, 0.0, 6.0])
    idx = sample_rows(w, 20000, torch.Generator().manual_seed(0))
    counts = torch.bincount(idx, minlength=5).double() / 20000
    assert counts[0] == 0 and counts[3] == 0
    assert torch.allclose(counts, w.double() / 10, atol=0.015)
    with pytest.raises(ValueError):
        sample_rows(torch.zeros(3), 1)


# ----------------------------------------------------------------------------- row ops
def test_relocate_op_copies_rows_and_zeroes_only_their_moments():
    m = trained_model()
    before = snapshot(m)
    dst, src = torch.tensor([1, 4, 7]), torch.tensor([0, 0, 9])
    new_logits = torch.tensor([-1.0, -1.0, 0.5])  # row 0 twice: equal values
    ops.relocate(m.params, m.optimizers, dst, src, {"opacity_logits": new_logits})
    check_consistent(m)
    assert m.num_gaussians == 12
    assert m.params["opacity_logits"][[0, 1, 4]].eq(-1.0).all()
    assert m.params["opacity_logits"][[9, 7]].eq(0.5).all()
    touched = [0, 1, 4, 7, 9]
    others = [i for i in range(12) if i not in touched]
    for k, (p, v, v2) in before.items():
        if k != "opacity_logits":
            assert torch.equal(m.params[k][dst], p[src])
        assert torch.equal(m.params[k][others], p[others])
        assert not moments(m, k)[touched].any() and not moments(m, k, "exp_avg_sq")[touched].any()
        assert torch.equal(moments(m, k)[others], v[others])
        assert torch.equal(moments(m, k, "exp_avg_sq")[others], v2[others])
    # Adam keeps working on the new tensors.
    m.params["means"].sum().backward()
    m.optimizer_step()
    with pytest.raises(ValueError):  # a row cannot be both moved and copied from
        ops.relocate(m.params, m.optimizers, torch.tensor([2]), torch.tensor([2]), {})
    with pytest.raises(ValueError):
        ops.relocate(m.params, m.optimizers, torch.tensor([3, 3]), torch.tensor([1, 2]), {})


def test_append_copies_op_appends_with_zero_moments():
    m = trained_model()
    before = snapshot(m)
    src = torch.tensor([2, 5, 2])
    new_ls = torch.full((3, 3), -3.0)
    ops.append_copies(m.params, m.optimizers, src, {"log_scales": new_ls})
    check_consistent(m)
    assert m.num_gaussians == 15
    assert m.params["log_scales"][[2, 5, 12, 13, 14]].eq(-3.0).all()
    others = [i for i in range(12) if i not in (2, 5)]
    for k, (p, v, _) in before.items():
        assert torch.equal(m.params[k][12:], m.params[k][src])
        assert torch.equal(m.params[k][others], p[others])
        assert not moments(m, k)[[2, 5, 12, 13, 14]].any()
        assert torch.equal(moments(m, k)[others], v[others])
    ops.append_copies(m.params, m.optimizers, torch.zeros(0, dtype=torch.long), {})
    assert m.num_gaussians == 15


# ----------------------------------------------------------------------------- strategy
def test_relocation_removes_dead_and_preserves_each_source():
    cfg = MCMCConfig()
    m = trained_model(12)
    dead = [0, 3, 5, 7]
    op = torch.tensor([0.001, 0.3, 0.6, 0.004, 0.9, 0.003, 0.45, 0.0001, 0.8, 0.2, 0.7, 0.5])
    set_opacities(m, op)
    before = snapshot(m)
    o_before, s_before = m.opacities.detach().clone(), m.scales.detach().clone()
    s = MCMCStrategy(cfg, 1.0, 1000, generator=torch.Generator().manual_seed(3))
    assert s.relocate_dead(m) == 4
    check_consistent(m)
    assert m.num_gaussians == 12
    assert bool((m.opacities > cfg.min_opacity).all())  # no dead Gaussian left
    means0 = before["means"][0]
    # Each former dead row is now a copy of a live one (the means are distinct points).
    src_of = {}
    for d in dead:
        match = [i for i in range(12) if i not in dead and torch.equal(m.means[d], means0[i])]
        assert len(match) == 1
        src_of[d] = match[0]
        for k in PARAM_NAMES:
            assert torch.equal(m.params[k][d], m.params[k][match[0]])
    sources = set(src_of.values())
    for i in sources:  # n copies of the updated source give back the original
        n = 1 + sum(1 for v in src_of.values() if v == i)
        o_new = m.opacities[i].detach().double()
        assert float(1 - (1 - o_new) ** n) == pytest.approx(float(o_before[i]), abs=1e-6)
        want = s_before[i] * scale_factor(o_before[i : i + 1], torch.tensor([n])).float()
        assert torch.allclose(m.scales[i], want, rtol=1e-5)
    touched = sorted(set(dead) | sources)
    untouched = [i for i in range(12) if i not in touched]
    assert untouched  # the test needs rows that were neither moved nor drawn
    for k, (p, v, v2) in before.items():
        assert not moments(m, k)[touched].any() and not moments(m, k, "exp_avg_sq")[touched].any()
        assert torch.equal(moments(m, k)[untouched], v[untouched])
        assert torch.equal(moments(m, k, "exp_avg_sq")[untouched], v2[untouched])
        assert torch.equal(m.params[k][untouched], p[untouched])


def test_relocation_without_live_gaussians_is_a_no_op():
    m = trained_model(5)
    set_opacities(m, torch.full((5,), 0.001))
    before = snapshot(m)
    s = MCMCStrategy(MCMCConfig(), 1.0, 1000, generator=torch.Generator().manual_seed(0))
    assert s.relocate_dead(m) == 0
    assert all(torch.equal(m.params[k], before[k][0]) for k in PARAM_NAMES)


def test_growth_follows_the_factor_and_never_exceeds_the_cap():
    cfg = MCMCConfig(cap_max=45, growth_factor=1.05)
    m = trained_model(40)
    set_opacities(m, torch.linspace(0.1, 0.9, 40))
    before = snapshot(m)
    s = MCMCStrategy(cfg, 1.0, 1000, generator=torch.Generator().manual_seed(0))
    assert s.add_gaussians(m) == 2  # floor(1.05 * 40) = 42
    check_consistent(m)
    assert m.num_gaussians == 42
    drawn = [
        i
        for i in range(40)
        if not torch.equal(m.params["opacity_logits"][i], before["opacity_logits"][0][i])
    ]
    assert 1 <= len(drawn) <= 2
    untouched = [i for i in range(40) if i not in drawn]
    for k, (p, v, _) in before.items():
        assert not moments(m, k)[40:].any() and not moments(m, k)[drawn].any()
        assert torch.equal(moments(m, k)[untouched], v[untouched])
        assert torch.equal(m.params[k][untouched], p[untouched])
    counts = []
    for _ in range(4):
        s.add_gaussians(m)
        counts.append(m.num_gaussians)
    assert counts == [44, 45, 45, 45]  # floor(1.05 * 42) = 44, then the cap
    check_consistent(m)
    # A model already over the cap is not grown (nor pruned).
    big = trained_model(50)
    assert s.add_gaussians(big) == 0 and big.num_gaussians == 50
    # Small models: floor(1.05 * N) = N below N = 20, so nothing is added.
    small = trained_model(19)
    assert MCMCStrategy(MCMCConfig(), 1.0, 1000).add_gaussians(small) == 0
    assert MCMCStrategy(MCMCConfig(), 1.0, 1000).add_gaussians(trained_model(20)) == 1


def test_schedule_refines_in_the_window_and_noise_runs_throughout():
    cfg = MCMCConfig(start_iter=5, every=5, stop_iter=20)
    m = trained_model(40)
    set_opacities(m, torch.linspace(0.001, 0.01, 40))  # some dead
    s = MCMCStrategy(cfg, 1.0, 100, generator=torch.Generator().manual_seed(0))
    reports = {}
    for step in range(1, 31):
        means = m.means.detach().clone()
        r = s.step_post_backward(m, step, {})
        if r:
            reports[step] = r
        assert not torch.equal(m.means[: len(means)], means)  # noise moved something
    assert sorted(reports) == [10, 15]
    assert reports[10]["before"] == 40 and reports[10]["added"] == 2
    assert reports[10]["relocated"] > 0
    assert m.num_gaussians == 44
    assert MCMCConfig().resolved_stop_iter(30000) == 15000
    assert MCMCConfig().resolved_stop_iter(4000) == 2000
    assert MCMCConfig().resolved_stop_iter(4000) == DensifyConfig().resolved_stop_iter(4000)


def test_noise_follows_the_formula_and_is_larger_for_transparent_gaussians():
    n = 3000
    rng = np.random.default_rng(0)
    m = GaussianModel.from_points(rng.uniform(-1, 1, (n, 3)), rng.uniform(0, 1, (n, 3)))
    with torch.no_grad():
        m.params["log_scales"][:] = torch.log(torch.tensor([0.2, 0.05, 0.01]))
        m.params["quats"][:] = torch.from_numpy(rng.normal(size=(n, 4))).float()
    levels = torch.tensor([0.001, 0.005, 0.02, 0.05, 0.5])
    set_opacities(m, levels.repeat_interleave(n // 5))
    m.create_optimizers(OptimConfig(), extent=1.0)
    m.set_means_lr(2e-4)
    cfg = MCMCConfig()
    s = MCMCStrategy(cfg, 1.0, 1000, generator=torch.Generator().manual_seed(7))
    means0 = m.means.detach().clone()
    s.inject_noise(m)
    disp = m.means.detach() - means0
    # The same draw by the formula: lr * noise_lr * gate(o) * R diag(s^2) R^T z.
    z = torch.randn((n, 3), generator=torch.Generator().manual_seed(7))
    R = quaternion_to_rotation_matrix(m.quats.detach())
    cov = R @ torch.diag_embed(m.scales.detach() ** 2) @ R.transpose(1, 2)
    gate = torch.sigmoid(100.0 * ((1 - m.opacities.detach()) - 0.995))
    want = 2e-4 * cfg.noise_lr * gate[:, None] * torch.einsum("nij,nj->ni", cov, z)
    assert torch.allclose(disp, want, atol=1e-5, rtol=1e-4)
    assert float(disp.abs().max()) > 0.1  # the noise is not negligible where it applies
    mean_norm = disp.norm(dim=-1).reshape(5, n // 5).mean(dim=1)
    assert bool((mean_norm[:-1] > mean_norm[1:]).all())  # more transparent, more noise
    assert float(mean_norm[0]) > 20 * float(mean_norm[3])  # gates 0.60 and 0.011
    assert float(mean_norm[-1]) < 1e-12  # opaque Gaussians stay put
    # The step follows the means learning rate.
    m.set_means_lr(1e-4)
    s.generator.manual_seed(7)
    means1 = m.means.detach().clone()
    s.inject_noise(m)
    assert torch.allclose(m.means.detach() - means1, 0.5 * disp, atol=2e-6, rtol=1e-4)


def mcmc_run(seed: int, steps: range, m: GaussianModel | None = None, g=None, cfg=None):
    cfg = cfg or MCMCConfig(start_iter=2, every=3, stop_iter=25, min_opacity=0.02)
    if m is None:
        m = trained_model(30)
        set_opacities(m, torch.linspace(0.001, 0.9, 30))
    g = g or torch.Generator().manual_seed(seed)
    s = MCMCStrategy(cfg, 1.0, 40, generator=g)
    for step in steps:
        train_step(m, cfg)
        s.step_post_backward(m, step, {})
    return m, g, s


def assert_same(a: GaussianModel, b: GaussianModel) -> None:
    assert a.num_gaussians == b.num_gaussians
    for k in PARAM_NAMES:
        assert torch.equal(a.params[k], b.params[k])
        for key in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(moments(a, k, key), moments(b, k, key))


def test_same_seed_same_result_bitwise():
    a, _, _ = mcmc_run(5, range(1, 31))
    b, _, _ = mcmc_run(5, range(1, 31))
    assert a.num_gaussians > 30  # it grew
    assert_same(a, b)
    c, _, _ = mcmc_run(6, range(1, 31))
    assert not torch.equal(a.params["means"], c.params["means"])


def test_resume_from_state_dicts_continues_bitwise():
    a, g, s = mcmc_run(5, range(1, 13))
    # Deep copy: Adam's state_dict holds the live moment tensors (a checkpoint is written to
    # disk at once, this test keeps it in memory while `a` trains on).
    model_state = copy.deepcopy(a.state_dict())
    gen_state = g.get_state()
    strategy_state = s.state_dict()
    mcmc_run(5, range(13, 31), m=a, g=g)

    b = trained_model(30)  # different params: everything must come from the states
    b.load_state_dict(model_state, OptimConfig(), extent=1.0)
    gb = torch.Generator()
    gb.set_state(gen_state)
    cfg = MCMCConfig(start_iter=2, every=3, stop_iter=25, min_opacity=0.02)
    sb = MCMCStrategy(cfg, 1.0, 40, generator=gb)
    sb.load_state_dict(strategy_state)
    for step in range(13, 31):
        train_step(b, cfg)
        sb.step_post_backward(b, step, {})
    assert_same(a, b)
    with pytest.raises(ValueError):  # a DefaultStrategy checkpoint
        sb.load_state_dict({"grad2d": None, "count": None})


def test_regularization_value_and_gradient():
    m = GaussianModel.from_points(np.eye(3), np.ones((3, 3)))
    with torch.no_grad():
        m.params["opacity_logits"][:] = torch.tensor([0.0, 1.0, -2.0])
        m.params["log_scales"][:] = torch.log(torch.tensor([[0.1, 0.2, 0.3]] * 3))
    cfg = MCMCConfig(opacity_reg=0.01, scale_reg=0.02)
    reg = mcmc_regularization(m, cfg)
    o = torch.sigmoid(torch.tensor([0.0, 1.0, -2.0]))
    assert reg.dim() == 0
    assert float(reg.detach()) == pytest.approx(0.01 * float(o.mean()) + 0.02 * 0.2, rel=1e-6)
    reg.backward()
    assert torch.allclose(m.params["opacity_logits"].grad, 0.01 * o * (1 - o) / 3, rtol=1e-5)
    want_ls = 0.02 * torch.tensor([[0.1, 0.2, 0.3]] * 3) / 9  # d mean(exp(l)) / dl
    assert torch.allclose(m.params["log_scales"].grad, want_ls, rtol=1e-5)
    assert m.params["means"].grad is None or not m.params["means"].grad.any()
