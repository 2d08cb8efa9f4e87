"""Densification strategies: objects the training loop calls at two fixed points per step.

The loop knows only this interface (as gsplat's ``Strategy``)::

    out = render(...)                                  # RenderOutput
    info = {"means2d": out.means2d, "radii": out.radii, "width": W, "height": H}
    strategy.step_pre_backward(model, step, info)
    loss.backward()
    model.optimizer_step()
    report = strategy.step_post_backward(model, step, info)

plus ``regularization(model)`` (a loss term the strategy wants, or None) before the backward,
and ``state_dict()`` / ``load_state_dict()`` for checkpoints. :class:`DefaultStrategy` is
Inria's; `gaussians/mcmc.py` holds the MCMC one; :func:`make_strategy` picks by name. All row
changes go through gaussians/ops.py.
"""

from __future__ import annotations

from typing import Any, Protocol

import torch

from sharpsplat.gaussians import ops
from sharpsplat.gaussians.mcmc import MCMCStrategy


class Strategy(Protocol):
    def step_pre_backward(self, model: Any, step: int, info: dict[str, Any]) -> None: ...

    def step_post_backward(self, model: Any, step: int, info: dict[str, Any]) -> dict[str, int]:
        """Returns counts of what changed (empty when nothing did)."""
        ...

    def regularization(self, model: Any) -> torch.Tensor | None:
        """A term for the loss (differentiable scalar), or None."""
        ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


def make_strategy(
    name: str,
    cfg: Any,
    extent: float,
    iterations: int,
    generator: torch.Generator | None = None,
) -> Strategy:
    """The strategy called ``name`` ("default" or "mcmc") for a run.

    Args:
        cfg: the run's TrainConfig (its ``densify`` or ``mcmc`` settings are used).
    """
    if name == "default":
        return DefaultStrategy(cfg.densify, extent, iterations, generator=generator)
    if name == "mcmc":
        return MCMCStrategy(cfg.mcmc, extent, iterations, generator=generator)
    raise ValueError(f"unknown densification strategy {name!r}; choose default or mcmc")


class DefaultStrategy:
    """Adaptive density control of Inria 3DGS.

    Between refinements it accumulates, per Gaussian, the norm of the view-space gradient of its
    2D mean in NDC units (pixel gradient times (W/2, H/2)) over the steps where it was visible.
    Every ``cfg.every`` iterations in (start_iter, stop_iter): Gaussians whose average exceeds
    ``grad_threshold`` are cloned when small (max scale <= percent_dense * extent) or split in
    two when large; then those with opacity < prune_opacity, and after the first opacity reset
    those larger than prune_world_size * extent, are removed. Every ``opacity_reset_every``
    iterations (before stop_iter) opacities are clamped to ``reset_opacity_value``.

    Args:
        cfg: config.DensifyConfig.
        extent: scene extent (world units). iterations: run length (resolves stop_iter).
        generator: CPU generator for the split noise (checkpointed by the loop).
    """

    def __init__(
        self, cfg, extent: float, iterations: int, generator: torch.Generator | None = None
    ) -> None:
        self.cfg = cfg
        self.extent = float(extent)
        self.stop_iter = cfg.resolved_stop_iter(iterations)
        self.generator = generator
        self.grad2d: torch.Tensor | None = None  # [N] summed NDC gradient norms
        self.count: torch.Tensor | None = None  # [N] steps visible

    def regularization(self, model: Any) -> torch.Tensor | None:
        """Inria's densification adds nothing to the loss."""
        return None

    def step_pre_backward(self, model: Any, step: int, info: dict[str, Any]) -> None:
        if step < self.stop_iter and info["means2d"].requires_grad:
            info["means2d"].retain_grad()  # idempotent if the rasterizer already did

    @torch.no_grad()
    def step_post_backward(self, model: Any, step: int, info: dict[str, Any]) -> dict[str, int]:
        if step >= self.stop_iter:
            return {}
        self._accumulate(model, info)
        report: dict[str, int] = {}
        cfg = self.cfg
        if step > cfg.start_iter and step % cfg.every == 0:
            report = self._refine(model, step)
        if cfg.opacity_reset_every > 0 and step % cfg.opacity_reset_every == 0:
            ops.reset_opacity(model.params, model.optimizers, cfg.reset_opacity_value)
            report["reset"] = 1
        return report

    def _accumulate(self, model: Any, info: dict[str, Any]) -> None:
        n = model.num_gaussians
        device = model.device
        if self.grad2d is None or self.grad2d.shape[0] != n:
            self.grad2d = torch.zeros(n, device=device)
            self.count = torch.zeros(n, device=device)
        grad = info["means2d"].grad
        if grad is None:  # nothing visible this step
            return
        visible = info["radii"] > 0
        g = grad[visible]
        scale = torch.tensor([info["width"] / 2.0, info["height"] / 2.0], device=g.device)
        self.grad2d[visible] += (g * scale).norm(dim=-1)
        self.count[visible] += 1

    def _refine(self, model: Any, step: int) -> dict[str, int]:
        cfg = self.cfg
        params, optimizers = model.params, model.optimizers
        n0 = model.num_gaussians
        avg = self.grad2d / self.count.clamp_min(1)
        high = avg > cfg.grad_threshold
        if cfg.max_gaussians is not None:
            budget = max(0, cfg.max_gaussians - n0)
            if int(high.sum()) > budget:  # keep the strongest candidates only
                order = torch.argsort(avg, descending=True)
                high = torch.zeros_like(high)
                high[order[:budget]] = True
        max_scale = model.scales.max(dim=-1).values
        small = max_scale <= cfg.percent_dense * self.extent
        clone_mask = high & small
        split_mask = high & ~small
        n_clone, n_split = int(clone_mask.sum()), int(split_mask.sum())
        if n_clone:
            ops.duplicate(params, optimizers, clone_mask)
            split_mask = torch.cat([split_mask, split_mask.new_zeros(n_clone)])
        if n_split:
            ops.split(
                params,
                optimizers,
                split_mask,
                samples=cfg.split_samples,
                generator=self.generator,
            )
        prune = model.opacities < cfg.prune_opacity
        if cfg.opacity_reset_every > 0 and step > cfg.opacity_reset_every:
            prune |= model.scales.max(dim=-1).values > cfg.prune_world_size * self.extent
        n_prune = int(prune.sum())
        if n_prune:
            ops.remove(params, optimizers, prune)
        self.grad2d = None  # restart the averages for the new set of Gaussians
        self.count = None
        return {"cloned": n_clone, "split": n_split, "pruned": n_prune, "before": n0}

    def state_dict(self) -> dict[str, Any]:
        return {"grad2d": self.grad2d, "count": self.count}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.grad2d = state["grad2d"]
        self.count = state["count"]
