"""The ``cpu`` backend for 2DGS surfels: csrc/surfel.cpp behind an autograd Function.

The per-surfel image-space geometry and footprints come from `surfel_setup_cpu` (C++, the
formulas of `surfel.camera_frame`, `surfel_geometry` and `surfel_footprint`, with a
hand-written backward to means, rotations, scales and the screen-space shift); the C++ kernel
composites that geometry and returns its gradients, the features' and the opacities'.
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


class _SurfelSetup(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, means2d, opacities, viewmat, K, width, height, near,
                far):  # fmt: skip
        geom, normals, radius, rect, box = load_extension().surfel_setup_forward(
            means, quats, scales, opacities, viewmat, K, width, height, near, far
        )
        ctx.save_for_backward(means, quats, scales, viewmat, K)
        ctx.mark_non_differentiable(radius, rect, box)
        return geom, normals, radius, rect, box

    @staticmethod
    def backward(ctx, v_geom, v_normals, _v_radius, _v_rect, _v_box):
        means, quats, scales, viewmat, K = ctx.saved_tensors
        v_means, v_quats, v_scales, v_m2 = load_extension().surfel_setup_backward(
            means, quats, scales, viewmat, K, _dense(v_geom), _dense(v_normals)
        )
        return v_means, v_quats, v_scales, v_m2, None, None, None, None, None, None, None


def surfel_setup_cpu(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    means2d: torch.Tensor,
    opacities: torch.Tensor,
    viewmat: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    near_plane: float,
    far_plane: float,
) -> tuple[torch.Tensor, ...]:
    """`surfel.camera_frame`, `surfel_geometry` and `surfel_footprint` in C++ with a
    hand-written backward (the same formulas; float32).

    Args: means [N, 3], quats [N, 4], scales [N, 2], means2d [N, 2] the projected centres as a
        leaf (its value is not read: the surfels' zero screen-space shift, whose gradient
        densification thresholds), opacities [N] (footprint only), viewmat [4, 4], K [3, 3].
    Returns: geom [N, GEOM_DIM], normals [N, 3] (facing the camera), radius [N], rect [N, 4]
        (tiles), box [N, 4] (pixels), as the PyTorch functions.
    """
    f32 = torch.float32

    def c(t: torch.Tensor) -> torch.Tensor:
        return t.to(f32).contiguous()

    return _SurfelSetup.apply(
        c(means), c(quats), c(scales), means2d, c(opacities.detach()), c(viewmat.detach()),
        c(K.detach()), int(width), int(height), float(near_plane), float(far_plane),
    )  # fmt: skip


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
