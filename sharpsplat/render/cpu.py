"""The ``cpu`` backend: our C++ rasterizer (csrc/rasterizer.cpp) behind autograd Functions.

Three Functions, each with a hand-written C++ backward: projection (means, quats, scales ->
means2d, conics, depths, and with ``antialiased`` the 2D Mip filter's opacity compensations),
SH colour evaluation, and tile rasterization. ``means2d`` is the projection's output and the
rasterizer's input, so after ``backward()`` its ``.grad`` is dL/d(means2d) as 3DGS
densification expects; with ``absgrad`` the rasterizer's backward also sets
``means2d.absgrad`` (gsplat's name), the sum over pixels of |each pixel's dL/d(means2d)|.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from types import ModuleType

import torch

from sharpsplat import extensions
from sharpsplat.render.types import RenderOutput, SplitSH

CSRC = Path(__file__).resolve().parent / "csrc"
SOURCES = ("rasterizer.cpp",)  # the SIMD build; both include csrc/rasterizer_impl.h
SCALAR_SOURCES = ("rasterizer_scalar.cpp",)  # the same code with portable scalar pixel loops


def simd_enabled() -> bool:
    """False when ``SHARPSPLAT_SIMD=0``: `load_extension` then builds the scalar variant."""
    return os.environ.get("SHARPSPLAT_SIMD", "1") != "0"


def _build(simd: bool) -> ModuleType:
    if simd:
        return extensions.build_extension(
            "sharpsplat_rasterizer", CSRC, SOURCES, "the 'cpu' rasterizer"
        )
    return extensions.build_extension(
        "sharpsplat_rasterizer_scalar", CSRC, SCALAR_SOURCES, "the 'cpu' rasterizer (scalar)"
    )


@functools.cache
def load_extension_variant(simd: bool = True) -> ModuleType:
    """The SIMD (native vector pixel loops) or the portable scalar build of the rasterizer.

    Each is its own extension (``sharpsplat_rasterizer_<hash>`` and
    ``sharpsplat_rasterizer_scalar_<hash>``), so both can be loaded side by side; they give the
    same images bit for bit (and the same gradients to float rounding, see docs/rendering.md).
    """
    return _build(simd)


@functools.cache
def load_extension() -> ModuleType:
    """Compile (first time or after a source change) and import the rasterizer extension:
    the SIMD build, or the scalar one when ``SHARPSPLAT_SIMD=0`` is set."""
    return _build(simd_enabled())


class _Project(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, viewmat, K, width, height, eps2d, near, far, aa):
        means2d, conics, depths, radii, rects, visible, comp = load_extension().project_forward(
            means, quats, scales, viewmat, K, width, height, eps2d, near, far, aa
        )
        ctx.save_for_backward(means, quats, scales, viewmat, K)
        ctx.cfg = (width, height, eps2d, near, far, aa)
        ctx.mark_non_differentiable(radii, rects, visible)
        return means2d, conics, depths, radii, rects, visible, comp

    @staticmethod
    def backward(ctx, v_means2d, v_conics, v_depths, _v_radii, _v_rects, _v_visible, v_comp):
        means, quats, scales, viewmat, K = ctx.saved_tensors
        v_means, v_quats, v_scales = load_extension().project_backward(
            means, quats, scales, viewmat, K, *ctx.cfg,
            _dense(v_means2d), _dense(v_conics), _dense(v_depths), _dense(v_comp),
        )  # fmt: skip
        return v_means, v_quats, v_scales, None, None, None, None, None, None, None, None


class _SH(torch.autograd.Function):
    # Coefficients: dc [N, K, 3] alone (rest None), or dc [N, 1, 3] + rest [N, R, 3] read in
    # place (render/types.SplitSH). radii [N] int32 (0 = culled: colour 0, no gradient) or
    # empty (every Gaussian).
    @staticmethod
    def forward(ctx, dc, rest, means, campos, degree, radii):
        split = rest is not None
        rest_t = rest if split else _EMPTY
        ctx.save_for_backward(dc, rest_t, means, campos, radii)
        ctx.degree, ctx.split = degree, split
        return load_extension().sh_forward(degree, dc, rest_t, split, means, campos, radii)

    @staticmethod
    def backward(ctx, v_colors):
        dc, rest, means, campos, radii = ctx.saved_tensors
        v_dc, v_rest, v_means = load_extension().sh_backward(
            ctx.degree, dc, rest, ctx.split, means, campos, v_colors.contiguous(), radii
        )
        return v_dc, v_rest if ctx.split else None, v_means, None, None, None


def sh_colors_cpu(
    degree: int, coeffs: torch.Tensor | SplitSH, means: torch.Tensor, viewmat: torch.Tensor
) -> torch.Tensor:
    """`reference.sh_colors` (RGB [N, 3] = max(SH(dir) + 0.5, 0)) through the C++ kernel and
    its hand-written backward: ~7x faster at degree 3 (the 2DGS path's colours).

    Args: degree; coeffs [N, K, 3] float32 with K >= (degree + 1)^2, or the two parts of
        `SplitSH` (read in place); means [N, 3]; viewmat [4, 4] world-to-camera (not
        differentiated).
    """
    vm = viewmat.detach().to(torch.float32)
    campos = (-vm[:3, :3].T @ vm[:3, 3]).contiguous()
    if isinstance(coeffs, SplitSH):
        dc, rest = coeffs.dc.contiguous(), coeffs.rest.contiguous()
    else:
        dc, rest = coeffs.contiguous(), None
    return _SH.apply(dc, rest, means.contiguous(), campos, int(degree), _EMPTY_I32)


class _Rasterize(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx, means2d, conics, colors, opacities, depths, radii, rects, width, height, bg, amax,
        absgrad,
    ):  # fmt: skip
        ext = load_extension()
        image, alpha, depth, offsets, ids, last, tfinal, order, packed = ext.rasterize_forward(
            means2d, conics, colors, opacities, depths, radii, rects, width, height, bg, amax
        )
        # packed: each visible Gaussian's record as the tile loops read it; the backward reuses
        # it instead of gathering it again
        ctx.save_for_backward(
            means2d, conics, colors, opacities, depths, bg, offsets, ids, order, packed, last,
            tfinal, depth,
        )  # fmt: skip
        ctx.cfg = (width, height, amax, absgrad)
        ctx.n_isect = int(ids.numel())
        return image, alpha, depth, ids

    @staticmethod
    def backward(ctx, v_image, v_alpha, v_depth, _v_ids):
        m2, con, col, op, dep, bg, offsets, ids, order, packed, last, tfinal, depth = (
            ctx.saved_tensors
        )
        width, height, amax, absgrad = ctx.cfg
        v_m2, v_con, v_col, v_op, v_dep, v_abs = load_extension().rasterize_backward(
            m2, con, col, op, dep, width, height, bg, amax, offsets, ids, order, packed, last,
            tfinal, depth,
            _dense(v_image), _dense(v_alpha), _dense(v_depth), absgrad,
        )  # fmt: skip
        if absgrad:  # m2 is the caller's means2d (a saved input unpacks as the same tensor)
            _set_absgrad(m2, v_abs)
        return v_m2, v_con, v_col, v_op, v_dep, None, None, None, None, None, None, None


_EMPTY = torch.empty(0)
_EMPTY_I32 = torch.empty(0, dtype=torch.int32)


def _set_absgrad(means2d: torch.Tensor, v_abs: torch.Tensor) -> None:
    """Add [N, 2] ``v_abs`` to ``means2d.absgrad`` (None before the first backward), so it
    accumulates over backward passes as ``.grad`` does."""
    prev = getattr(means2d, "absgrad", None)
    means2d.absgrad = v_abs if prev is None else prev + v_abs


def _dense(g: torch.Tensor | None) -> torch.Tensor:
    """A contiguous gradient; autograd's None (output unused) goes to C++ as an empty tensor,
    which it reads as zeros (no zero-filled images allocated per backward)."""
    return _EMPTY if g is None else g.contiguous()


def rasterize_cpu(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor | SplitSH,
    viewmat: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    *,
    sh_degree: int | None,
    background: torch.Tensor,
    alpha_max: float,
    near_plane: float,
    far_plane: float,
    eps2d: float,
    antialiased: bool = False,
    absgrad: bool = False,
) -> RenderOutput:
    """Validated float32 CPU inputs -> RenderOutput (contract: `sharpsplat.render.rasterize`)."""
    # Inputs arrive contiguous (api.rasterize makes them so before validating them).
    vm, Kd = viewmat.detach(), K.detach()
    means2d, conics, depths, radii, rects, visible, comp = _Project.apply(
        means, quats, scales, vm, Kd, width, height, eps2d, near_plane, far_plane, antialiased
    )
    if antialiased:  # the 2D Mip filter keeps each Gaussian's integral: opacity * comp
        opacities = opacities * comp
    if means2d.requires_grad:
        means2d.retain_grad()
        if absgrad:
            means2d.absgrad = None  # filled by the backward
    if sh_degree is None:
        rgb = colors
    else:
        campos = (-vm[:3, :3].T @ vm[:3, 3]).contiguous()
        dc, rest = (colors.dc, colors.rest) if isinstance(colors, SplitSH) else (colors, None)
        # only the Gaussians the projection kept (the others are never rasterized)
        rgb = _SH.apply(dc, rest, means, campos, sh_degree, radii)
    image, alpha, depth, ids = _Rasterize.apply(
        means2d, conics, rgb, opacities, depths, radii, rects, width, height,
        background.detach().contiguous(), alpha_max, absgrad and means2d.requires_grad,
    )  # fmt: skip
    return RenderOutput(
        image=image,
        alpha=alpha,
        depth=depth,
        radii=radii,
        visible=visible,
        means2d=means2d,
        depths=depths,
        n_intersections=int(ids.numel()),
        backend="cpu",
    )
