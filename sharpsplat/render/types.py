"""Types shared by `rasterize()` and its backends (kept apart so no backend imports the API)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

TILE_SIZE = 16  # pixels per tile side, as in the Inria rasterizer and gsplat


@dataclass
class RenderOutput:
    """What `rasterize` returns. All tensors float32 unless said, on the inputs' device.

    Attributes:
        image: [H, W, 3] composited colour, background included.
        alpha: [H, W, 1] accumulated opacity, 1 - final transmittance.
        depth: [H, W, 1] expected camera-space depth sum(w z) / sum(w) with w = alpha_i T_i;
            0 where no Gaussian contributes.
        radii: [N] int32 screen radius in pixels (3 sigma of the largest eigenvalue);
            0 = culled (behind the near plane, beyond the far plane, degenerate, off-image).
        visible: [N] bool, radii > 0.
        means2d: [N, 2] projected means in pixels (K's coordinates, pixel centres at i + 0.5).
            A non-leaf tensor with ``retain_grad()`` already called: after ``backward()`` its
            ``.grad`` holds dL/d(means2d) in pixels (what 3DGS densification thresholds).
            With ``rasterize(..., absgrad=True)`` it also carries ``.absgrad`` [N, 2]: None
            until a backward, then the sum over pixels of |each pixel's dL/d(means2d)| per
            axis, in pixels (gsplat's absgrad, for absgrad densification).
        depths: [N] camera-space z of every Gaussian's mean.
        n_intersections: number of (tile, Gaussian) pairs that were rasterized.
        backend: the backend that produced this output.
        normals: [H, W, 3] composited camera-frame normals facing the camera (2DGS surfels;
            None for 3DGS).
        median_depth: [H, W, 1] the depth where transmittance first falls to 0.5 (2DGS; 0
            where it never does; no gradient); None for 3DGS.
        distortion: [H, W, 1] the 2DGS depth distortion sum_{i<j} w_i w_j (z_i - z_j)^2 per
            pixel (render/surfel.py, ``distortion``); None for 3DGS.
    """

    image: torch.Tensor
    alpha: torch.Tensor
    depth: torch.Tensor
    radii: torch.Tensor
    visible: torch.Tensor
    means2d: torch.Tensor
    depths: torch.Tensor
    n_intersections: int
    backend: str
    normals: torch.Tensor | None = None
    median_depth: torch.Tensor | None = None
    distortion: torch.Tensor | None = None


@dataclass(frozen=True)
class SplitSH:
    """SH coefficients as a model stores them, for `rasterize`'s ``colors``: ``dc`` [N, 1, 3]
    (degree 0) and ``rest`` [N, R, 3] (the higher bases; R >= (sh_degree + 1)^2 - 1, extra ones
    ignored, their gradient zero). The cpu backend reads both in place: joining them into one
    [N, 1 + R, 3] tensor copied every coefficient on each render, and splitting its gradient
    back two more times (~12 % of a training step at 230k Gaussians). Other backends join them.
    """

    dc: torch.Tensor
    rest: torch.Tensor

    def joined(self, degree: int) -> torch.Tensor:
        """[N, (degree + 1)^2, 3]: the one tensor the other backends take (autograd flows back
        to both parts)."""
        return torch.cat([self.dc, self.rest[:, : num_sh_bases(degree) - 1]], dim=1)


def num_sh_bases(degree: int) -> int:
    """Number of SH coefficients per channel for a degree (0..3): (degree + 1)^2."""
    return (degree + 1) ** 2
