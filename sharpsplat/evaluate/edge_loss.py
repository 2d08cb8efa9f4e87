"""L_edge on held-out views, without gradient: does the edge term lower edge error off the
training set?

    edge_loss = mean |normalise(Sobel(gray(render))) - E_SAM|

over every pixel of a test view, against that view's E_SAM from an edge cache, normalised with
the cache's EdgeParams: the training loss's definition (``sharpsplat.edges.maps.edge_alignment``,
which training uses too) on a held-out view, with no mask.
It is computed for every method alike (plain 3DGS too) whenever the cache holds the test views,
as ``compare`` builds it (over all views).
"""

from __future__ import annotations

import math
import os

import torch

from sharpsplat.config import EdgeParams
from sharpsplat.edges.cache import EdgeCache
from sharpsplat.edges.maps import edge_alignment
from sharpsplat.scene.types import View


def edge_loss_value(
    render: torch.Tensor, target: torch.Tensor, params: EdgeParams | None = None
) -> float:
    """L_edge of one render: ``render`` [H, W, 3] RGB, ``target`` [H, W] E_SAM in [0, 1]."""
    if render.shape[:2] != target.shape:
        raise ValueError(
            f"edge map is {tuple(target.shape)} but the render is {tuple(render.shape[:2])}"
        )
    img = render.detach().float().permute(2, 0, 1)[None]
    e = target.to(device=img.device, dtype=torch.float32)[None, None]
    with torch.no_grad():
        return float(edge_alignment(img, e, params))


class HeldOutEdgeLoss:
    """Per-view L_edge against an edge cache.

    Args:
        cache: an edge cache folder (or an open :class:`EdgeCache`).
    Raises:
        FileNotFoundError / ValueError: no finished cache there (as ``EdgeCache.open``).
    """

    def __init__(self, cache: str | os.PathLike | EdgeCache) -> None:
        self.cache = cache if isinstance(cache, EdgeCache) else EdgeCache.open(cache)
        self._names = set(self.cache.names)

    def holds(self, view: View) -> bool:
        """True when the cache has ``view``'s map at the view's resolution."""
        return view.name in self._names and self.cache.size(view.name) == (view.width, view.height)

    def __call__(self, view: View, render: torch.Tensor) -> float:
        """L_edge of ``render`` [H, W, 3] for ``view``; nan when the cache lacks the view."""
        if not self.holds(view):
            return math.nan
        return edge_loss_value(render, self.cache.load(view.name), self.cache.params)
