"""Densification strategies: objects the training loop calls at two fixed points per step.

The loop knows only this interface (as gsplat's ``Strategy``)::

    out = render(...)                                  # RenderOutput
    info = {"means2d": out.means2d, "radii": out.radii, "width": W, "height": H}
    # (+ "absgrad": [N, 2] when densify.absgrad renders with absgrad=True;
    #  + "densify_weight": [N] from a loss plug-in, multiplying this step's statistic)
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
from kornia.geometry.conversions import quaternion_to_rotation_matrix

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
    camera_centers: torch.Tensor | None = None,
) -> Strategy:
    """The strategy called ``name`` ("default" or "mcmc") for a run.

    Args:
        cfg: the run's TrainConfig (its ``densify`` or ``mcmc`` settings are used).
        camera_centers: [V, 3] the training cameras' centres (read by the default
            strategy's ``prune_near_camera``; MCMC ignores them).
    """
    if name == "default":
        return DefaultStrategy(
            cfg.densify, extent, iterations, generator=generator, camera_centers=camera_centers
        )
    if name == "mcmc":
        return MCMCStrategy(cfg.mcmc, extent, iterations, generator=generator)
    raise ValueError(f"unknown densification strategy {name!r}; choose default or mcmc")


def split_opacity_logits(logits: torch.Tensor, copies: int) -> torch.Tensor:
    """Opacity logits of ``copies`` stacked copies that block as much light as the original.

    Bulò et al., "Revising Densification in Gaussian Splatting" (2024): n exact copies of a
    Gaussian of opacity o composite to 1 - (1 - o)^n, so each gets 1 - (1 - o)^(1/n)
    (1 - sqrt(1 - o) for a clone pair). Worked in log space, in float64, so that an opacity
    that rounds to 1 in float32 still gives a finite logit.

    Args:
        logits: [M] opacity logits. copies: n >= 1.
    Returns: [M] logits, the dtype of ``logits``.
    """
    x = logits.double()
    a = torch.nn.functional.logsigmoid(-x) / copies  # log(1 - o_new), < 0
    return (torch.log(-torch.expm1(a)) - a).to(logits.dtype)


def mahalanobis_to_points(model: Any, points: torch.Tensor, chunk: int = 16) -> torch.Tensor:
    """Smallest Mahalanobis distance from each Gaussian to any of ``points``.

    ``|S^-1 R^T (c - mu)|`` minimised over the points c (for a camera centre: how many of
    the Gaussian's own standard deviations the camera is from it; < 3 = inside its 3-sigma
    ellipsoid).

    Args:
        model: the Gaussians (N of them). points: [V, 3] world positions (V >= 1).
        chunk: points per batch (memory N x chunk x 3).
    Returns: [N] float32.
    """
    mu = model.means.detach()
    rot = quaternion_to_rotation_matrix(model.quats.detach())  # [N, 3, 3], columns = axes
    scales = model.scales.detach()
    if model.primitive == "2dgs":  # a flat disk: measure it as the oblate ellipsoid it bounds
        scales = torch.cat([scales[:, :2], scales[:, :2].min(dim=1, keepdim=True).values], 1)
    inv_s = 1.0 / scales.clamp_min(1e-12)
    best = torch.full((mu.shape[0],), float("inf"), device=mu.device)
    pts = points.to(mu)
    for i in range(0, len(pts), chunk):
        d = pts[None, i : i + chunk] - mu[:, None]  # [N, C, 3]
        local = torch.einsum("nji,ncj->nci", rot, d) * inv_s[:, None]  # S^-1 R^T d
        best = torch.minimum(best, local.norm(dim=-1).min(dim=1).values)
    return best


# A densification window longer than this many passes over the training views gets a note at
# the start of training: on the Strecha facades (8-9 photos) a 7000-step run's 333-375 passes
# overfit the held-out views (docs/training.md, "Sparse captures"); the town's 7000-step run
# makes 36, a 15000-step run on the 150-photo flight 47.
LONG_WINDOW_PASSES = 150


def long_window_note(cfg: Any, iterations: int, views: int) -> str | None:
    """One line for a run whose default densification window is many passes over few views
    (None otherwise, or where the user set the window: stop_iter or stop_epochs)."""
    if views <= 0 or cfg.stop_iter is not None or cfg.stop_epochs > 0:
        return None
    stop = cfg.resolved_stop_iter(iterations, views)
    passes = (stop - cfg.start_iter) / views
    if passes <= LONG_WINDOW_PASSES:
        return None
    return (
        f"sharpsplat: note: densification runs from step {cfg.start_iter} to {stop}, "
        f"{passes:.0f} passes over the {views} training views; so long a window overfits few "
        "photos, and --densify-stop-epochs 55 (a 2000-step run's window there) scored higher "
        'on the held-out views of a 9-photo facade (docs/training.md, "Sparse captures")'
    )


class DefaultStrategy:
    """Adaptive density control of Inria 3DGS, with optional floater and veil control.

    Between refinements it accumulates, per Gaussian, the norm of the view-space gradient of its
    2D mean in NDC units (pixel gradient times (W/2, H/2)) over the steps where it was visible
    (with ``absgrad``, the norm of gsplat's absolute gradient instead, AbsGS). Every
    ``cfg.every`` iterations in (start_iter, stop_iter): Gaussians whose average exceeds the
    threshold are cloned when small (max scale <= percent_dense * extent) or split in
    two when large (also, before ``split_screen_stop_iter``, when their largest screen radius in
    the window exceeds ``split_screen_size`` of the image); then those with opacity <
    prune_opacity, and from ``prune_large_after`` (default: after the first opacity reset)
    those larger than prune_world_size * extent (with ``prune_world_size_far``, * the larger of
    extent and the distance from the cameras' centre) or, with ``prune_screen_size``, wider on
    screen than that many pixels, are removed. Every ``opacity_reset_every`` iterations (before
    stop_iter) opacities are clamped to ``reset_opacity_value``. ``opacity_correction`` gives
    each copy of a clone / split the opacity that keeps the composite (Bulò et al. 2024).
    ``prune_near_camera`` removes, at every refinement and every ``cfg.every`` steps after the
    window until the end of the run, Gaussians that hold a training camera centre within that
    many standard deviations (docs/evaluation.md, "the veil").

    Args:
        cfg: config.DensifyConfig.
        extent: scene extent (world units). iterations: run length (resolves stop_iter).
        generator: CPU generator for the split noise (checkpointed by the loop).
        camera_centers: [V, 3] training camera centres (needed by ``prune_near_camera``).
    """

    def __init__(
        self,
        cfg,
        extent: float,
        iterations: int,
        generator: torch.Generator | None = None,
        camera_centers: torch.Tensor | None = None,
    ) -> None:
        self.cfg = cfg
        self.extent = float(extent)
        self.iterations = int(iterations)
        views = None if camera_centers is None else len(camera_centers)
        self.stop_iter = cfg.resolved_stop_iter(iterations, views)
        self.generator = generator
        if camera_centers is None or len(camera_centers) == 0:
            for key in ("prune_near_camera", "prune_world_size_far"):
                if getattr(cfg, key):
                    raise ValueError(f"densify.{key} needs the training camera centres")
        self.camera_centers = camera_centers
        self.grad2d: torch.Tensor | None = None  # [N] summed NDC gradient norms
        self.count: torch.Tensor | None = None  # [N] steps visible
        # [N] largest screen radius in the window, pixels and fraction of max(W, H); kept only
        # when a rule reads them (no cost otherwise)
        self.track_radii = cfg.prune_screen_size > 0 or cfg.split_screen_stop_iter > 0
        self.max_radii: torch.Tensor | None = None
        self.max_radii_frac: torch.Tensor | None = None

    def regularization(self, model: Any) -> torch.Tensor | None:
        """Inria's densification adds nothing to the loss."""
        return None

    def step_pre_backward(self, model: Any, step: int, info: dict[str, Any]) -> None:
        if step < self.stop_iter and info["means2d"].requires_grad:
            info["means2d"].retain_grad()  # idempotent if the rasterizer already did

    @torch.no_grad()
    def step_post_backward(self, model: Any, step: int, info: dict[str, Any]) -> dict[str, int]:
        cfg = self.cfg
        if step >= self.stop_iter:
            # Past the window nothing grows, but Gaussians still drift towards the cameras.
            if cfg.prune_near_camera > 0 and step % cfg.every == 0:
                n = self._remove(model, self._near_camera(model))
                return {"pruned": n} if n else {}
            return {}
        self._accumulate(model, info)
        report: dict[str, int] = {}
        if step > cfg.start_iter and step % cfg.every == 0:
            report = self._refine(model, step)
        if cfg.opacity_reset_every > 0 and step % cfg.opacity_reset_every == 0:
            ops.reset_opacity(model.params, model.optimizers, cfg.reset_opacity_value)
            report["reset"] = 1
        return report

    @property
    def threshold(self) -> float:
        """The clone/split threshold of the statistic in use (absgrad has its own scale)."""
        return self.cfg.absgrad_threshold if self.cfg.absgrad else self.cfg.grad_threshold

    def _screen_grad(self, info: dict[str, Any]) -> torch.Tensor | None:
        """[N, 2] pixel gradient statistic of this step, None when nothing was visible."""
        if not self.cfg.absgrad:
            return info["means2d"].grad
        grad = info.get("absgrad")
        if grad is None:  # the renderer's gsplat-style attribute
            grad = getattr(info["means2d"], "absgrad", None)
        if grad is None and info["means2d"].grad is not None:
            raise RuntimeError(
                "densify.absgrad is on but the render gave no absolute gradient "
                '(info["absgrad"] or means2d.absgrad); render with absgrad=True'
            )
        return grad

    def _accumulate(self, model: Any, info: dict[str, Any]) -> None:
        n = model.num_gaussians
        device = model.device
        if self.grad2d is None or self.grad2d.shape[0] != n:
            self.grad2d = torch.zeros(n, device=device)
            self.count = torch.zeros(n, device=device)
            if self.track_radii:
                self.max_radii = torch.zeros(n, device=device)
                self.max_radii_frac = torch.zeros(n, device=device)
        grad = self._screen_grad(info)
        if grad is None:  # nothing visible this step
            return
        visible = info["radii"] > 0
        # Dense [N] operations, zero where culled: masked indexing (a gather and a scatter per
        # statistic) cost ~4x more at 230k Gaussians. Adding +0 leaves every sum's bits as they
        # were (the statistics are sums of norms, never -0).
        scale = torch.tensor([info["width"] / 2.0, info["height"] / 2.0], device=grad.device)
        norm = (grad * scale).norm(dim=-1)
        weight = info.get("densify_weight")  # [N], from a plug-in (edge-aware densification)
        if weight is not None:
            norm = norm * weight
        self.grad2d += torch.where(visible, norm, 0.0)
        self.count += visible
        if self.track_radii:
            r = info["radii"].to(self.max_radii.dtype)
            torch.maximum(self.max_radii, r, out=self.max_radii)
            frac = r / float(max(info["width"], info["height"]))
            torch.maximum(self.max_radii_frac, frac, out=self.max_radii_frac)

    def _large_prunes_active(self, step: int) -> bool:
        """World- and screen-size prunes: from prune_large_after, or after the first reset."""
        cfg = self.cfg
        if cfg.prune_large_after is not None:
            return step > cfg.prune_large_after
        return cfg.opacity_reset_every > 0 and step > cfg.opacity_reset_every

    def _world_size_limit(self, model: Any) -> torch.Tensor | float:
        """The world-size prune's limit: prune_world_size x extent, or with
        ``prune_world_size_far`` [N] prune_world_size x max(extent, distance to the cameras'
        centre)."""
        cfg = self.cfg
        if not cfg.prune_world_size_far:
            return cfg.prune_world_size * self.extent
        centre = self.camera_centers.mean(dim=0)
        dist = (model.means.detach() - centre).norm(dim=-1)
        return cfg.prune_world_size * dist.clamp_min(self.extent)

    def _near_camera(self, model: Any) -> torch.Tensor:
        """[N] bool: a training camera centre lies within prune_near_camera sigmas."""
        dist = mahalanobis_to_points(model, self.camera_centers)
        return dist < self.cfg.prune_near_camera

    def _remove(self, model: Any, mask: torch.Tensor) -> int:
        n = int(mask.sum())
        if n:
            ops.remove(model.params, model.optimizers, mask)
        return n

    def _refine(self, model: Any, step: int) -> dict[str, int]:
        cfg = self.cfg
        params, optimizers = model.params, model.optimizers
        n0 = model.num_gaussians
        avg = self.grad2d / self.count.clamp_min(1)
        high = avg > self.threshold
        large_prunes = self._large_prunes_active(step)
        # Decided on this window's radii before anything grows, so a Gaussian about to be
        # removed is neither cloned nor split (its copies would inherit its size).
        screen_prune: torch.Tensor | None = None
        if large_prunes and cfg.prune_screen_size > 0:
            screen_prune = self.max_radii > cfg.prune_screen_size
            high &= ~screen_prune
        if cfg.max_gaussians is not None:
            budget = max(0, cfg.max_gaussians - n0)
            if int(high.sum()) > budget:  # keep the strongest candidates only
                # rows left out of `high` (to be pruned) rank last
                ranked = avg if screen_prune is None else avg.masked_fill(~high, -1.0)
                order = torch.argsort(ranked, descending=True)
                high = torch.zeros_like(high)
                high[order[:budget]] = True
        max_scale = model.scales.max(dim=-1).values
        small = max_scale <= cfg.percent_dense * self.extent
        if step < cfg.split_screen_stop_iter:  # gsplat's refine_scale2d_stop_iter
            small &= ~(self.max_radii_frac > cfg.split_screen_size)
        clone_mask = high & small
        split_mask = high & ~small
        n_clone, n_split = int(clone_mask.sum()), int(split_mask.sum())
        if n_clone:
            if cfg.opacity_correction:
                logits = params["opacity_logits"].detach()[clone_mask]
                ops.set_rows(
                    params, optimizers, clone_mask,
                    {"opacity_logits": split_opacity_logits(logits, 2)},
                )  # fmt: skip
            ops.duplicate(params, optimizers, clone_mask)
            split_mask = torch.cat([split_mask, split_mask.new_zeros(n_clone)])
            if screen_prune is not None:
                screen_prune = torch.cat([screen_prune, screen_prune.new_zeros(n_clone)])
        if n_split:
            if cfg.opacity_correction:
                logits = params["opacity_logits"].detach()[split_mask]
                ops.set_rows(
                    params, optimizers, split_mask,
                    {"opacity_logits": split_opacity_logits(logits, cfg.split_samples)},
                )  # fmt: skip
            if screen_prune is not None:  # split keeps the other rows first, children last
                children = screen_prune.new_zeros(cfg.split_samples * n_split)
                screen_prune = torch.cat([screen_prune[~split_mask], children])
            ops.split(
                params,
                optimizers,
                split_mask,
                samples=cfg.split_samples,
                generator=self.generator,
            )
        prune = model.opacities < cfg.prune_opacity
        if large_prunes:
            prune |= model.scales.max(dim=-1).values > self._world_size_limit(model)
            if screen_prune is not None:
                prune |= screen_prune
        if cfg.prune_near_camera > 0:
            prune |= self._near_camera(model)
        n_prune = self._remove(model, prune)
        self.grad2d = None  # restart the statistics for the new set of Gaussians
        self.count = None
        self.max_radii = None
        self.max_radii_frac = None
        return {"cloned": n_clone, "split": n_split, "pruned": n_prune, "before": n0}

    def state_dict(self) -> dict[str, Any]:
        return {
            "grad2d": self.grad2d,
            "count": self.count,
            "max_radii": self.max_radii,
            "max_radii_frac": self.max_radii_frac,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.grad2d = state["grad2d"]
        self.count = state["count"]
        # absent in checkpoints written before the screen-size rules
        self.max_radii = state.get("max_radii")
        self.max_radii_frac = state.get("max_radii_frac")
