"""The paper, part 2: the edge-alignment term, as one plug-in of the training loop.

Everything SharpSplat adds to a 3DGS training step lives here: loading and checking the edge
cache (E_SAM of every training view, from `sharpsplat edges`), the loss

    L_edge = mean |normalise(Sobel(gray(render))) - E_SAM|,

and what it logs. The loop builds its terms once with :func:`loss_terms` -- an empty list when
λ_edge = 0, so plain 3DGS runs no edge code at all -- and calls each term at one fixed point of
every step, after the photometric loss::

    value = term.loss(step, view_index, render, loss_mask)   # None = not this step
    loss = loss + term.weight * value                         # logged as term.name

The same plug-in also steers densification when ``loss.edge_densify`` > 0 (beyond the paper):
before the strategy's post-backward step the loop asks each term for ``densify_weight(step,
index, info)`` and hands a non-None answer to the strategy as ``info["densify_weight"]``.
New options for the edge supervision plug in here, not in the loop.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import torch

from sharpsplat.config import TrainConfig
from sharpsplat.edges.cache import EdgeCache
from sharpsplat.edges.maps import EdgeParams, dilate_mask, edge_alignment
from sharpsplat.scene.types import View
from sharpsplat.train import fused_edge_loss as fused
from sharpsplat.train.view_data import CompactViews


class LossTerm(Protocol):
    """A term added to the photometric loss: ``weight * loss(...)``, logged as ``name``."""

    name: str
    weight: float

    def loss(
        self, step: int, index: int, render: torch.Tensor, mask: torch.Tensor | None
    ) -> torch.Tensor | None: ...


def footprint_mean(edges: torch.Tensor, means2d: torch.Tensor, radii: torch.Tensor) -> torch.Tensor:
    """Mean of an edge map over each Gaussian's screen footprint (its radius-r box).

    Args:
        edges: [H, W] map in [0, 1].
        means2d: [N, 2] pixel positions (x, y; pixel centres at i + 0.5).
        radii: [N] screen radii in pixels (0 = not visible).
    Returns:
        [N] float32: the box mean, clipped to the image; 0 where the box misses the image or
        the Gaussian is not visible. One summed-area table per call: O(H W + N).
    """
    h, w = edges.shape
    sat = torch.zeros(h + 1, w + 1, dtype=torch.float64, device=edges.device)
    sat[1:, 1:] = edges.to(torch.float64).cumsum(0).cumsum(1)
    xy = means2d.detach().to(torch.float64)
    r = radii.to(torch.float64)
    x0 = (xy[:, 0] - r).floor().clamp(0, w).long()
    x1 = (xy[:, 0] + r).ceil().clamp(0, w).long()
    y0 = (xy[:, 1] - r).floor().clamp(0, h).long()
    y1 = (xy[:, 1] + r).ceil().clamp(0, h).long()
    area = ((x1 - x0) * (y1 - y0)).to(torch.float64)
    total = sat[y1, x1] - sat[y0, x1] - sat[y1, x0] + sat[y0, x0]
    mean = torch.where((area > 0) & (radii > 0), total / area.clamp_min(1), 0.0)
    return mean.to(torch.float32)


def edge_loss(
    render: torch.Tensor,
    target_edges: torch.Tensor,
    params: EdgeParams | None = None,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """L_edge = mean |E_render - E_SAM|, E_render = sharpsplat.edges.maps.image_edges(render).

    Args:
        render: [B, 3, H, W] rendered RGB in [0, 1] (differentiable).
        target_edges: [B, 1, H, W] E_SAM from the edge cache, in [0, 1].
        params: the cache's EdgeParams, so both sides normalise alike (default EdgeParams()).
        mask: optional [B, 1, H, W] loss mask.

    In CPU training this runs the fused C++ kernel of `sharpsplat.train.fused_edge_loss` where
    it applies: the same value and gradient as :func:`edge_loss_reference`, its definition.
    """
    if target_edges.shape[-2:] != render.shape[-2:]:
        raise ValueError(
            f"edge map is {tuple(target_edges.shape[-2:])} but the render is "
            f"{tuple(render.shape[-2:])} (H, W)"
        )
    if render.requires_grad and fused.supported(render, params, mask):
        min_scale = (params or EdgeParams()).min_scale
        return fused.fused_edge_loss(render, target_edges, min_scale, mask)
    return edge_loss_reference(render, target_edges, params, mask)


def edge_loss_reference(
    render: torch.Tensor,
    target_edges: torch.Tensor,
    params: EdgeParams | None = None,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """`edge_loss` as tensor operations (`edges.maps.edge_alignment`, the definition): the path
    on CUDA, for the percentile normalisation and without gradients. Same arguments."""
    return edge_alignment(render, target_edges, params, mask)


class EdgeTerm:
    """λ_edge · L_edge against the cached building edge maps of the training views.

    Args:
        cache_dir: the edge cache (`sharpsplat edges`); it must hold every training view at
            the training resolution.
        views: the training views, in the loop's order (``index`` in :meth:`loss`).
        weight: λ_edge (> 0).
        start_iter: the term is added from this iteration on.
        region: "image" (the paper: L_edge over every pixel) or "building" (over the building
            mask dilated as for E_SAM only; views without building then add nothing).
        densify: edge-aware densification strength B (0 = off): :meth:`densify_weight`.
        device: where the maps are kept (as uint16, half of float32's memory).
    """

    name = "edge"

    def __init__(
        self,
        cache_dir: str,
        views: Sequence[View],
        *,
        weight: float,
        start_iter: int = 0,
        region: str = "image",
        densify: float = 0.0,
        device: torch.device | str = "cpu",
    ) -> None:
        if region not in ("image", "building"):
            raise ValueError(f"edge region must be 'image' or 'building', got {region!r}")
        cache = EdgeCache.open(cache_dir)
        cache.check(list(views))  # clear error on missing images / wrong resolution
        self.weight = float(weight)
        self.densify = float(densify)
        self.start_iter = int(start_iter)
        self.params: EdgeParams | None = cache.params
        maps, scales = [], []
        for v in views:
            e, scale = cache.load_raw(v.name)
            if tuple(e.shape) != (v.height, v.width):
                raise ValueError(
                    f"edge cache {cache_dir}: map of {v.name} is {tuple(e.shape)} (H, W) but "
                    f"the training image is ({v.height}, {v.width}); rebuild the cache at "
                    "this --downscale"
                )
            maps.append(e[None, None].to(device))
            scales.append(scale)
        self.maps = CompactViews(maps, scales)
        self.regions: CompactViews | None = None
        if region == "building":  # the same dilation that cut E_SAM out of the photo's edges
            kernel = (self.params or EdgeParams()).dilate_kernel
            masks = [
                dilate_mask(cache.load_mask(v.name)[None, None].float(), kernel).bool().to(device)
                for v in views
            ]
            self.regions = CompactViews(masks, [1.0] * len(masks))

    def loss(
        self, step: int, index: int, render: torch.Tensor, mask: torch.Tensor | None
    ) -> torch.Tensor | None:
        """L_edge of ``render`` ([1, 3, H, W]) against view ``index``'s map; None before
        ``start_iter``."""
        if step < self.start_iter or self.weight <= 0:
            return None
        if self.regions is not None:
            region = self.regions.get(index)
            mask = region if mask is None else region * mask
        return edge_loss(render, self.maps.get(index), self.params, mask)

    def densify_weight(self, step: int, index: int, info: dict[str, Any]) -> torch.Tensor | None:
        """[N] factor on this step's densification statistic: 1 + B * (mean E_SAM under each
        Gaussian's footprint in view ``index``); None when edge-aware densification is off.

        Why the footprint mean: the gradient rule misses edges whose photometric gradient
        is weak at the current resolution (a pale roof line against a pale sky); E_SAM marks
        them, and a Gaussian that covers them is the one whose split can resolve them.
        """
        if self.densify <= 0:
            return None
        edges = self.maps.get(index)[0, 0]
        return 1.0 + self.densify * footprint_mean(edges, info["means2d"], info["radii"])


def loss_terms(cfg: TrainConfig, views: Sequence[View], device: torch.device) -> list[Any]:
    """The terms a run adds to the photometric loss: none for plain 3DGS (λ_edge = 0)."""
    if cfg.loss.lambda_edge <= 0 and cfg.loss.edge_densify <= 0:
        return []
    if not cfg.edges:
        what = (
            f"edge weight is {cfg.loss.lambda_edge}"
            if cfg.loss.lambda_edge > 0
            else f"--edge-densify is {cfg.loss.edge_densify}"
        )
        raise ValueError(
            f"{what} but no edge cache was given; pass --edges CACHE (from `sharpsplat "
            "edges`) or --lambda-edge 0 (and --edge-densify 0) for plain 3DGS"
        )
    if cfg.loss.edge_densify > 0 and cfg.strategy != "default":
        raise ValueError(
            f"--edge-densify steers the default strategy's gradient rule; --strategy "
            f"{cfg.strategy} has none (use --strategy default or --edge-densify 0)"
        )
    term = EdgeTerm(
        cfg.edges,
        views,
        weight=cfg.loss.lambda_edge,
        start_iter=cfg.loss.edge_start_iter,
        region=cfg.loss.edge_region,
        densify=cfg.loss.edge_densify,
        device=device,
    )
    return [term]
