"""Per-image exposure and colour compensation (``--appearance affine``), a plug-in of the loop.

Drone cameras on auto-exposure and auto white balance give every photo of a flight its own
brightness and tint. Plain 3DGS has to explain those changes with the scene itself, which it
does with view-dependent colour and floaters in front of the cameras. With ``affine`` every
training image ``i`` gets a colour transform applied to the render before the photometric loss::

    render_i'(p) = A_i render(p) + b_i        A_i: [3, 3], b_i: [3]; A_i = I, b_i = 0 at start

(the per-image exposure of hierarchical 3DGS, Kerbl et al. 2024, now in Inria's code; the
simplest of NeRF-W's appearance models). The scene keeps the colours common to all photos, the transforms what differs per photo;
held-out views have no transform, so evaluation renders the scene as it is (see
``sharpsplat eval --fit-appearance`` for the NeRF-W protocol).

How it is learned, and why (docs/training.md, "Exposure compensation"):

- the gauge: a colour change common to every photo can be explained by the scene or by all the
  transforms alike. After every update the transforms are shifted so that their mean is the
  identity: what all photos share belongs to the scene, the transforms cannot take over the
  scene's colour, and a held-out view rendered without a transform shows the training photos'
  average exposure. (With only the L2 pull below, on a tiny synthetic scene the transforms of
  *all* views drifted together by ~0.08 in offset while the model was still poor.)
- one Adam *per image*: a transform moves only at the steps that render its photo, with moments
  and bias correction of its own. One Adam over all transforms would keep moving every
  transform on its stale momentum at the V - 1 of V steps that carry no gradient for it.
- each transform pivots about its photo's mean colour (see :class:`AffineAppearance`), which
  makes brightness and contrast nearly independent directions for Adam.
- a weak L2 pull of each transform to identity, ``reg * (|A_i - I|^2 + |d_i|^2)`` on the step's
  photo, added to the loss as a term named ``appearance`` (logged in metrics.jsonl): it leaves
  directions the photo's colours do not determine (off-diagonal terms of a photo with few
  colours) at identity; at 0.01 its gradient is a few per cent of the photometric one at a 20 %
  exposure difference.
- the learning rate decays log-linearly, 0.01 -> 0.001 by default (the defaults of the exposure
  of Inria's gaussian-splatting), fast while the scene settles, steady at the end.

The loop calls :func:`make_appearance` once (None for ``none``: no code of this module runs and
results are bitwise those without it), then for each step, at fixed points::

    render = appearance.apply(index, render)        # before the photometric loss
    loss += appearance.weight * appearance.loss(step, index, render, mask)   # as a loss term
    appearance.optimizer_step(step, index)          # after the model's Adam step

Its :meth:`AffineAppearance.state_dict` (parameters + Adam state) goes into the checkpoint, so a
resumed run is bitwise the uninterrupted one, and :meth:`AffineAppearance.save_json` writes the
transforms in a readable form beside each saved PLY.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from sharpsplat.atomic import atomic_write_text
from sharpsplat.config import APPEARANCES, TrainConfig
from sharpsplat.train.schedules import exponential_lr
from sharpsplat.train.view_data import CompactViews


def apply_affine(image: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
    """``A image + b`` per pixel.

    Args:
        image: [B, 3, H, W] RGB.
        transform: [3, 4] = [A | b] (A: [3, 3] acting on RGB column vectors, b: [3]).
    Returns:
        [B, 3, H, W], not clamped (the loss sees the values the model produces).

    Example: ``apply_affine(img, torch.eye(3, 4))`` is ``img`` (up to rounding).
    """
    a, b = transform[:, :3], transform[:, 3]
    return torch.einsum("ij,bjhw->bihw", a, image) + b.view(1, 3, 1, 1)


def identity_transform(device: torch.device | str = "cpu") -> torch.Tensor:
    """[3, 4] = [I | 0]."""
    return torch.eye(3, 4, dtype=torch.float32, device=device)


class AffineAppearance:
    """One affine colour transform per training image, each with an Adam of its own.

    Args:
        names: the training images' names, in the loop's order (``index`` below).
        lr, lr_final: Adam learning rate at step 0 and at ``iterations``, log-linear between
            (schedules.exponential_lr, as the means').
        iterations: the run's length (for the schedule).
        reg: weight of the L2 pull to identity (the term's ``weight``); 0 = none.
        pivots: [V, 3] colour each transform pivots about (default mid-grey), see below.
        eps: Adam epsilon. betas: Adam's (torch's defaults).
        device: where the transforms live (the training device).

    Attributes:
        transforms: [V, 3, 4] ``torch.nn.Parameter``, row i = ``[A_i | d_i]``, the transform
            ``c -> A_i (c - p_i) + p_i + d_i`` about the pivot ``p_i`` (:meth:`plain` gives
            ``[A_i | b_i]`` with ``b_i = p_i + d_i - A_i p_i``).
        exp_avg, exp_avg_sq: [V, 3, 4] Adam moments; steps: [V] int64, Adam steps per image.

    Why a pivot: in the plain form a brightness change is a steep direction of the loss and a
    contrast change (A up, b down) a shallow valley across it, which Adam, scaling each
    coordinate on its own, crosses in a zig-zag. About the photo's mean colour the two are
    nearly independent (gradients of A weigh ``c - p``, of mean zero). Measured on a synthetic
    view with the model frozen, 50 updates at a constant lr 0.01 (no pull) towards a red gain
    of 0.8: 0.81 about the mean colour, 0.96 in the plain form.

    The Adam update is torch.optim.Adam's (no weight decay, no amsgrad), applied to one row:
    a single torch Adam over all rows would keep moving every transform on its stale
    momentum at the steps that render other images (tested equal to torch's for one row).
    """

    name = "appearance"

    def __init__(
        self,
        names: Sequence[str],
        *,
        lr: float,
        lr_final: float,
        iterations: int,
        reg: float,
        pivots: torch.Tensor | None = None,
        eps: float = 1e-15,
        betas: tuple[float, float] = (0.9, 0.999),
        device: torch.device | str = "cpu",
    ) -> None:
        if not names:
            raise ValueError("appearance compensation needs at least one training image")
        self.names = list(names)
        self.lr, self.lr_final, self.iterations = float(lr), float(lr_final), int(iterations)
        self.weight = float(reg)
        self.eps = float(eps)
        self.betas = (float(betas[0]), float(betas[1]))
        self.device = torch.device(device)
        self._identity = identity_transform(self.device)
        v = len(self.names)
        if pivots is None:
            pivots = torch.full((v, 3), 0.5)
        if tuple(pivots.shape) != (v, 3):
            raise ValueError(f"pivots have shape {tuple(pivots.shape)}, want ({v}, 3)")
        self.pivots = pivots.to(self.device, torch.float32).clone()
        self.transforms = torch.nn.Parameter(self._identity.repeat(v, 1, 1))
        self.exp_avg = torch.zeros(v, 3, 4, device=self.device)
        self.exp_avg_sq = torch.zeros(v, 3, 4, device=self.device)
        self.steps = torch.zeros(v, dtype=torch.int64)

    def __len__(self) -> int:
        return len(self.names)

    def plain(self, index: int | None = None) -> torch.Tensor:
        """``[A | b]`` (``A c + b``) of image ``index`` [3, 4], or of all images [V, 3, 4];
        differentiable."""
        t = self.transforms if index is None else self.transforms[index]
        p = self.pivots if index is None else self.pivots[index]
        a, d = t[..., :3], t[..., 3]
        b = p + d - (a @ p.unsqueeze(-1)).squeeze(-1)
        return torch.cat([a, b.unsqueeze(-1)], dim=-1)

    def apply(self, index: int, render: torch.Tensor) -> torch.Tensor:
        """Image ``index``'s transform applied to ``render`` ([1, 3, H, W]) -> [1, 3, H, W]."""
        return apply_affine(render, self.plain(index))

    def loss(
        self, step: int, index: int, render: torch.Tensor, mask: torch.Tensor | None
    ) -> torch.Tensor | None:
        """|A - I|^2 + |d|^2 of image ``index`` (the loop multiplies by ``weight``); None when
        the pull is off. ``step``, ``render`` and ``mask`` are unused (the LossTerm protocol)."""
        if self.weight <= 0:
            return None
        return (self.transforms[index] - self._identity).square().sum()

    @torch.no_grad()
    def optimizer_step(self, step: int, index: int) -> None:
        """Adam step (iteration ``step``) of image ``index``'s transform, the only one the
        step's loss reaches; then clear the gradient and re-centre the transforms on identity."""
        grad = self.transforms.grad
        if grad is not None:
            g = grad[index]
            b1, b2 = self.betas
            self.steps[index] += 1
            t = int(self.steps[index])
            m, v = self.exp_avg[index], self.exp_avg_sq[index]  # views: updated in place
            m.lerp_(g, 1.0 - b1)
            v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
            lr = exponential_lr(step, self.lr, self.lr_final, self.iterations)
            step_size = lr / (1.0 - b1**t)
            denom = (v.sqrt() / math.sqrt(1.0 - b2**t)).add_(self.eps)
            self.transforms[index].addcdiv_(m, denom, value=-step_size)
            self.transforms.grad = None
        # The gauge: a colour change common to every photo can be explained by the scene or by
        # all transforms alike. Holding the mean mapping (mean of A_i, of b_i) at identity
        # gives it to the scene, so the transforms cannot take over the scene's colour, and a
        # held-out view rendered without a transform shows the photos' average exposure.
        shift = self.plain().mean(0) - self._identity  # [dA | db]
        da, db = shift[:, :3], shift[:, 3]
        self.transforms[..., :3] -= da
        self.transforms[..., 3] -= db + self.pivots @ da.T  # b_i = p_i + d_i - A_i p_i

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """Names, transforms and Adam state, as CPU tensors (for checkpoints)."""
        return {
            "model": "affine",
            "names": list(self.names),
            "transforms": self.transforms.detach().cpu().clone(),
            "pivots": self.pivots.cpu().clone(),
            "exp_avg": self.exp_avg.cpu().clone(),
            "exp_avg_sq": self.exp_avg_sq.cpu().clone(),
            "steps": self.steps.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output; the training images must be the same ones."""
        if list(state["names"]) != self.names:
            raise ValueError(
                "the checkpoint's appearance transforms belong to other training images "
                f"({len(state['names'])} saved, {len(self.names)} now)"
            )
        self.transforms = torch.nn.Parameter(state["transforms"].to(self.device).clone())
        self.pivots = state["pivots"].to(self.device).clone()
        self.exp_avg = state["exp_avg"].to(self.device).clone()
        self.exp_avg_sq = state["exp_avg_sq"].to(self.device).clone()
        self.steps = state["steps"].clone()

    def as_dict(self) -> dict[str, Any]:
        """{"model", "convention", "images": {name: {"matrix": [3][3], "offset": [3]}}}."""
        t = self.plain().detach().cpu().double()
        images = {
            name: {"matrix": t[i, :, :3].tolist(), "offset": t[i, :, 3].tolist()}
            for i, name in enumerate(self.names)
        }
        return {
            "model": "affine",
            "convention": "photo ~ matrix @ render + offset, RGB column vectors in [0, 1]",
            "images": images,
        }

    def save_json(self, path: str | Path) -> None:
        """Write :meth:`as_dict` as JSON (atomically)."""
        atomic_write_text(Path(path), json.dumps(self.as_dict(), indent=2) + "\n")


def make_appearance(
    cfg: TrainConfig, names: Sequence[str], photos: CompactViews, device: torch.device
) -> AffineAppearance | None:
    """The run's appearance model: None for ``appearance="none"`` (the loop runs no code of
    this module), else an :class:`AffineAppearance` over the training images ``names``,
    pivoting about each photo's mean colour (``photos.get(i)``: [1, 3, H, W])."""
    if cfg.appearance == "none":
        return None
    if cfg.appearance != "affine":
        raise ValueError(f"unknown appearance {cfg.appearance!r}: want one of {APPEARANCES}")
    s = cfg.appearance_settings
    pivots = torch.stack([photos.get(i).mean(dim=(0, 2, 3)).cpu() for i in range(len(names))])
    return AffineAppearance(
        names,
        lr=s.lr,
        lr_final=s.lr_final,
        iterations=cfg.iterations,
        reg=s.reg,
        pivots=pivots,
        eps=cfg.optim.adam_eps,
        device=device,
    )
