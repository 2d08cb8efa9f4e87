"""The ``cpu`` backend for 2DGS surfels: csrc/surfel.cpp behind an autograd Function.

The per-surfel image-space geometry comes from `surfel.surfel_geometry` (PyTorch, so autograd
carries the kernel's geometry gradients on to means, rotations and scales); the C++ kernel
composites it and returns the gradients of that geometry, the features and the opacities.
"""

from __future__ import annotations

import functools
from types import ModuleType

import torch

from sharpsplat import extensions
from sharpsplat.render.cpu import CSRC


@functools.cache
def load_extension() -> ModuleType:
    """Compile (first time or after a source change) and import the surfel extension."""
    return extensions.build_extension(
        "sharpsplat_surfel", CSRC, ("surfel.cpp",), "the 'cpu' surfel rasterizer"
    )


def _dense(g: torch.Tensor | None) -> torch.Tensor:
    """An output's gradient as a contiguous float32 tensor; empty for None (zeros)."""
    return torch.empty(0) if g is None else g.detach().float().contiguous()


class _SurfelRaster(torch.autograd.Function):
    @staticmethod
    def forward(ctx, geom, feats, opac, rect, box, cam, width, height, alpha_max):
        fx, fy, cx, cy = cam
        out = load_extension().surfel_forward(
            geom, feats, opac, rect, box, fx, fy, cx, cy, width, height, alpha_max
        )
        img, alpha, depth, median, zz, last, tfinal, offsets, ids, order = out
        ctx.save_for_backward(geom, feats, opac, box, offsets, ids, order, last, tfinal, depth)
        ctx.cfg = (cam, width, height, alpha_max)
        ctx.mark_non_differentiable(median)
        return img, alpha, depth, median, zz

    @staticmethod
    def backward(ctx, v_img, v_alpha, v_depth, _v_median, v_zz):
        geom, feats, opac, box, offsets, ids, order, last, tfinal, depth = ctx.saved_tensors
        (fx, fy, cx, cy), width, height, alpha_max = ctx.cfg
        v_geom, v_feats, v_opac = load_extension().surfel_backward(
            geom, feats, opac, box, fx, fy, cx, cy, width, height, alpha_max, offsets, ids,
            order, last, tfinal, depth, _dense(v_img), _dense(v_alpha), _dense(v_depth),
            _dense(v_zz),
        )  # fmt: skip
        return v_geom, v_feats, v_opac, None, None, None, None, None, None


def composite_surfels_cpu(
    geom: torch.Tensor,
    feats: torch.Tensor,
    opacities: torch.Tensor,
    rect: torch.Tensor,
    box: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    alpha_max: float,
) -> tuple[torch.Tensor, ...]:
    """feats [H, W, F], alpha [H, W], expected depth [H, W], median depth [H, W], sum(w z^2)
    [H, W] (float32);
    ``rect`` [N, 4] tiles and ``box`` [N, 4] pixels from `surfel.surfel_footprint`."""
    cam = tuple(float(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    f32 = torch.float32
    return _SurfelRaster.apply(
        geom.to(f32).contiguous(), feats.to(f32).contiguous(), opacities.to(f32).contiguous(),
        rect.to(torch.int32).contiguous(), box.to(f32).contiguous(), cam, int(width),
        int(height), float(alpha_max),
    )  # fmt: skip
