"""MCMC densification: Kheradmand et al., "3D Gaussian Splatting as Markov Chain Monte Carlo"
(NeurIPS 2024).

The Gaussians are read as samples of a distribution, training as Stochastic Gradient Langevin
Dynamics, and densification as moves of that sampler, which must leave the rendered image
unchanged in expectation:

* **Relocation.** Dead Gaussians (opacity <= ``min_opacity``) are moved onto live ones drawn
  with probability proportional to opacity. A source drawn ``n - 1`` times becomes ``n``
  identical copies, each with opacity ``1 - (1 - o)^(1/n)`` (so ``n`` of them stacked let as
  much light through as the original) and its scales shrunk by Eq. 9 of the paper (so the
  stack's opacity profile integrates to the original's; see :func:`scale_factor`).
* **Growth.** Every refinement adds ``growth_factor - 1`` more Gaussians the same way, up to
  ``cap_max``; nothing is ever pruned, so the count only rises.
* **Noise.** After every optimizer step the means get Gaussian noise shaped by each
  Gaussian's covariance, scaled by the means learning rate, and gated to (nearly) transparent
  Gaussians: the Langevin term that lets dead Gaussians explore.
* **Regularisation.** L1 terms on opacities and scales (:func:`mcmc_regularization`, added
  to the loss by the training loop) push unneeded Gaussians towards death, feeding relocation.

All randomness comes from the CPU generator the loop passes in (and checkpoints), so a run
replays bitwise and resumes exactly; all row changes go through gaussians/ops.py.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import torch

from sharpsplat.gaussians import ops

# A source drawn more often than this in one refinement is updated as if split into this many
# copies (the paper's code and gsplat use the same bound); with sampling proportional to
# opacity among thousands of Gaussians it is practically never reached.
MAX_COPIES = 51
# Noise gate sigmoid(k * ((1 - o) - t)) of the paper: ~1 for opacity below 1 - t = 0.005,
# ~0.5 at it, < 1e-8 above ~0.2. k = 100, t = 0.995 as in the paper and its code.
NOISE_K = 100.0
NOISE_T = 0.995
_EPS32 = float(torch.finfo(torch.float32).eps)


# ----------------------------------------------------------------------------- the maths
def split_opacity(opacities: torch.Tensor, copies: torch.Tensor) -> torch.Tensor:
    """Opacity of each of ``n`` stacked copies so that together they block as much light as
    one Gaussian of opacity ``o``: ``1 - (1 - o)^(1/n)``.

    Args:
        opacities: [M] in [0, 1). copies: [M] integers n >= 1.
    Returns: [M] float64.
    """
    o = opacities.double()
    n = copies.double()
    return -torch.expm1(torch.log1p(-o) / n)  # the same, accurate for small o


@functools.lru_cache(maxsize=8)
def _eq9_table(device: torch.device) -> torch.Tensor:
    """[MAX_COPIES + 1, MAX_COPIES] float64: row n, column j - 1 holds
    C(n, j) (-1)^(j-1) / sqrt(j) for 1 <= j <= n, zero for j > n."""
    t = torch.zeros(MAX_COPIES + 1, MAX_COPIES, dtype=torch.float64)
    for n in range(1, MAX_COPIES + 1):
        for j in range(1, n + 1):
            t[n, j - 1] = math.comb(n, j) * (-1) ** (j - 1) / math.sqrt(j)
    return t.to(device)


def scale_factor(opacities: torch.Tensor, copies: torch.Tensor) -> torch.Tensor:
    """Factor on the scales (standard deviations) of a Gaussian split into ``n`` copies.

    Eq. 9 of the paper: ``s_new = o / D * s_old`` with
    ``D = sum_{i=1..n} sum_{k=0..i-1} C(i-1, k) (-1)^k o_new^(k+1) / sqrt(k+1)``,
    ``o_new`` from :func:`split_opacity`. Collecting the terms of each power (hockey-stick
    identity, sum_{i=k+1..n} C(i-1, k) = C(n, k+1)) gives the single sum used here,
    ``D = sum_{j=1..n} C(n, j) (-1)^(j-1) o_new^j / sqrt(j)``. It is the integral along a line
    through the centre of the stack's opacity ``1 - (1 - o_new g(x / s_new))^n`` (g the unit
    Gaussian profile) divided by s_new, so the factor makes that integral equal ``o s_old``,
    the original's. Evaluated in float64: the alternating terms cancel.

    Args:
        opacities: [M] in [0, 1). copies: [M] integers n in [1, MAX_COPIES].
    Returns: [M] float64.
    """
    o = opacities.double()
    o_new = split_opacity(o, copies)
    j = torch.arange(1, MAX_COPIES + 1, dtype=torch.float64, device=o.device)
    powers = o_new[:, None] ** j  # [M, MAX_COPIES]
    denom = (_eq9_table(o.device)[copies.long()] * powers).sum(dim=-1)
    return o / denom


def relocation_update(
    opacities: torch.Tensor, scales: torch.Tensor, copies: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """New opacity and scales of each copy when a Gaussian is split into ``copies`` copies.

    Args:
        opacities: [M]. scales: [M, 3] standard deviations. copies: [M] integers n >= 1
            (clamped to MAX_COPIES).
    Returns: opacities [M] and scales [M, 3], in the dtype of the inputs.
    """
    n = copies.clamp(1, MAX_COPIES)
    # An opacity of exactly 1 (float32 sigmoid saturates) would give o_new = 1 and the worst
    # cancellation in Eq. 9; keep it a float32 step below.
    o = opacities.double().clamp(0.0, 1.0 - _EPS32)
    o_new = split_opacity(o, n)
    s_new = scales.double() * scale_factor(o, n)[:, None]
    return o_new.to(opacities.dtype), s_new.to(scales.dtype)


def sample_rows(
    weights: torch.Tensor, count: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Draw ``count`` row indices with replacement, with probability proportional to
    ``weights`` ([N] >= 0, positive sum), by inverting the CDF with uniforms from the CPU
    ``generator`` (no category limit, unlike torch.multinomial, and one uniform per draw).

    Returns: [count] long, on the device of ``weights``.
    """
    cdf = torch.cumsum(weights.detach().double().cpu(), dim=0)
    total = float(cdf[-1]) if len(cdf) else 0.0
    if not (total > 0.0 and math.isfinite(total)):
        raise ValueError(f"cannot sample rows from weights summing to {total}")
    cdf = cdf / cdf[-1]  # the last entry is exactly 1, above every uniform in [0, 1)
    u = torch.rand(count, generator=generator, dtype=torch.float64)
    # Row i covers [cdf[i-1], cdf[i]); zero-weight rows cover nothing and are never drawn.
    idx = torch.searchsorted(cdf, u, right=True).clamp_max(len(cdf) - 1)
    return idx.to(weights.device)


def position_noise(
    model: Any, scale: float, generator: torch.Generator | None = None
) -> torch.Tensor:
    """The paper's SGLD noise on the means: ``scale * gate(o) * Sigma @ z``, z ~ N(0, I).

    ``Sigma = R diag(s^2) R^T`` is each Gaussian's covariance (as in the authors' code, the
    covariance itself, not its square root, shapes the step), ``gate(o) =
    sigmoid(NOISE_K * ((1 - o) - NOISE_T))`` restricts it to nearly transparent Gaussians,
    and ``scale`` is noise_lr times the current means learning rate.

    Returns: [N, 3] displacements (not applied).
    """
    with torch.no_grad():
        o = model.opacities
        gate = torch.sigmoid(NOISE_K * ((1.0 - o) - NOISE_T))  # [N]
        q = model.quats  # [N, 4] unit
        q_inv = torch.cat([q[:, :1], -q[:, 1:]], dim=-1)
        z = torch.randn((model.num_gaussians, 3), generator=generator).to(o.device)
        # Sigma z = R (s^2 * (R^T z)), rotating by the quaternion directly: several times
        # faster on the CPU than building the [N, 3, 3] matrices (this runs every step).
        local = _rotate(q_inv, z) * model.scales**2
        return (scale * gate)[:, None] * _rotate(q, local)


def _rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate v: [N, 3] by unit quaternions q: [N, 4] (w x y z), i.e. R(q) v."""
    w, u = q[:, :1], q[:, 1:]
    t = 2.0 * torch.linalg.cross(u, v)
    return v + w * t + torch.linalg.cross(u, t)


def mcmc_regularization(model: Any, cfg: Any) -> torch.Tensor:
    """The paper's L1 regularisers: ``opacity_reg * mean(o) + scale_reg * mean(s)``.

    Means (over [N] opacities and [N, 3] scales), as gsplat, so the weights do not depend on
    the count. Both are positive, so L1 = the plain mean. Returns a differentiable scalar.
    """
    return cfg.opacity_reg * model.opacities.mean() + cfg.scale_reg * model.scales.mean()


# ----------------------------------------------------------------------------- the strategy
class MCMCStrategy:
    """MCMC densification with the interface of strategy.DefaultStrategy.

    Every ``cfg.every`` iterations in (start_iter, stop_iter): dead Gaussians are relocated,
    then new ones are added up to ``min(cap_max, floor(growth_factor * N))``. After every
    optimizer step, for the whole run, the means get the position noise.

    Args:
        cfg: config.MCMCConfig.
        extent: scene extent (unused: the noise follows the means learning rate, which is
            already scaled by it; kept for the common interface).
        iterations: run length (resolves stop_iter).
        generator: CPU generator for every draw (checkpointed by the loop).
    """

    def __init__(
        self, cfg, extent: float, iterations: int, generator: torch.Generator | None = None
    ) -> None:
        self.cfg = cfg
        self.extent = float(extent)
        self.stop_iter = cfg.resolved_stop_iter(iterations)
        self.generator = generator

    def regularization(self, model: Any) -> torch.Tensor | None:
        """The paper's L1 terms on opacities and scales (None when both weights are 0)."""
        if self.cfg.opacity_reg == 0 and self.cfg.scale_reg == 0:
            return None
        return mcmc_regularization(model, self.cfg)

    def step_pre_backward(self, model: Any, step: int, info: dict[str, Any]) -> None:
        """Nothing to do: MCMC needs no screen-space gradients."""

    @torch.no_grad()
    def step_post_backward(self, model: Any, step: int, info: dict[str, Any]) -> dict[str, int]:
        cfg = self.cfg
        report: dict[str, int] = {}
        if cfg.start_iter < step < self.stop_iter and step % cfg.every == 0:
            n0 = model.num_gaussians
            relocated = self.relocate_dead(model)
            added = self.add_gaussians(model)
            report = {"relocated": relocated, "added": added, "before": n0}
        self.inject_noise(model)
        return report

    def relocate_dead(self, model: Any) -> int:
        """Move every dead Gaussian onto a live one; returns how many moved."""
        opacities = model.opacities.detach()
        dead = opacities <= self.cfg.min_opacity
        dst = dead.nonzero(as_tuple=True)[0]
        alive = (~dead).nonzero(as_tuple=True)[0]
        if len(dst) == 0 or len(alive) == 0:
            return 0
        src = alive[sample_rows(opacities[alive], len(dst), self.generator)]
        ops.relocate(model.params, model.optimizers, dst, src, self._split_updates(model, src))
        return len(dst)

    def add_gaussians(self, model: Any) -> int:
        """Grow by ``growth_factor`` (capped at ``cap_max``); returns how many were added."""
        n = model.num_gaussians
        # The tiny relative slack keeps e.g. 1.15 * 100 = 114.999... at 115.
        target = min(self.cfg.cap_max, math.floor(self.cfg.growth_factor * n * (1.0 + 1e-12)))
        count = target - n
        if count <= 0:
            return 0
        src = sample_rows(model.opacities.detach(), count, self.generator)
        ops.append_copies(model.params, model.optimizers, src, self._split_updates(model, src))
        return count

    def inject_noise(self, model: Any) -> None:
        """Add :func:`position_noise` to the means, in place (Adam keeps the same tensor)."""
        lr = float(model.optimizers["means"].param_groups[0]["lr"])
        noise = position_noise(model, lr * self.cfg.noise_lr, self.generator)
        with torch.no_grad():
            model.params["means"].add_(noise)

    def _split_updates(self, model: Any, src: torch.Tensor) -> dict[str, torch.Tensor]:
        """Raw opacity logits and log-scales for the rows ``src`` ([M], may repeat) after each
        is split into (times drawn + 1) copies."""
        copies = torch.bincount(src, minlength=model.num_gaussians)[src] + 1
        o_new, s_new = relocation_update(
            model.opacities.detach()[src], model.scales.detach()[src], copies
        )
        # As gsplat: no copy dimmer than min_opacity (splitting a barely-live source; such a
        # copy counts as dead and moves again at the next refinement) and none saturated.
        # Besides MAX_COPIES, this clamp is the only place the update is inexact.
        o_new = o_new.clamp(self.cfg.min_opacity, 1.0 - _EPS32)
        return {"opacity_logits": torch.logit(o_new), "log_scales": torch.log(s_new)}

    def state_dict(self) -> dict[str, Any]:
        """Nothing of its own to save: the draws live in the loop's generator."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state:  # e.g. a DefaultStrategy checkpoint: resuming it as MCMC would be wrong
            raise ValueError(f"not an MCMCStrategy state (keys {sorted(state)})")
