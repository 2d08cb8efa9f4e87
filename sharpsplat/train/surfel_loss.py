"""2DGS training (``--primitive 2dgs``): what the surfels need beyond the 3DGS loop.

- `check_primitive`: the settings surfels train with (one line otherwise).
- `normal_consistency`: the 2DGS paper's normal term, 1 - N . N_d per pixel, N the composited
  normal (normalised), N_d the normal of the surface the rendered expected depth describes
  (cross product of its neighbours' back-projections), averaged with alpha as the weight over
  the pixels whose four neighbours exist. It pulls each surfel to lie in the surface it
  renders. The depth-distortion term is a mean of the render's ``distortion`` map (the loop
  adds it; render/surfel.py derives it from three composited sums).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F

from sharpsplat.render.types import RenderOutput


def check_primitive(cfg: Any) -> None:
    """ValueError (one line) for settings 2DGS surfels do not train with."""
    if cfg.primitive != "2dgs":
        return
    bad = []
    if cfg.strategy != "default":
        bad.append(f"--strategy {cfg.strategy} (use default)")
    if cfg.antialias != "none":
        bad.append(f"--antialias {cfg.antialias} (use none)")
    if cfg.densify.absgrad:
        bad.append("--absgrad")
    if bad:
        raise ValueError("--primitive 2dgs does not train with " + ", ".join(bad))


def depth_normals(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """[H, W, 3] unit normals (camera frame, facing the camera) of the surface a depth map
    [H, W, 1] describes; zeros on the border, where a neighbour is missing."""
    H, W = depth.shape[:2]
    ys, xs = torch.meshgrid(
        torch.arange(H, dtype=depth.dtype, device=depth.device) + 0.5,
        torch.arange(W, dtype=depth.dtype, device=depth.device) + 0.5,
        indexing="ij",
    )
    rays = torch.stack(
        [(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], torch.ones_like(xs)], -1
    )
    P = rays * depth  # [H, W, 3] back-projected points
    dx = P[1:-1, 2:] - P[1:-1, :-2]
    dy = P[2:, 1:-1] - P[:-2, 1:-1]
    n = F.normalize(torch.linalg.cross(dx, dy, dim=-1), dim=-1)
    n = torch.where((n * P[1:-1, 1:-1]).sum(-1, keepdim=True) > 0, -n, n)  # towards the camera
    return F.pad(n.permute(2, 0, 1), (1, 1, 1, 1)).permute(1, 2, 0)


def normal_consistency(out: RenderOutput, K: torch.Tensor) -> torch.Tensor:
    """alpha-weighted mean of 1 - normalise(N) . N_d over the interior pixels (0-dim)."""
    assert out.normals is not None, "normal consistency needs a 2DGS render"
    nd = depth_normals(out.depth, K.to(out.depth))
    nr = F.normalize(out.normals, dim=-1)
    w = out.alpha[..., 0] * (nd.abs().sum(-1) > 0)
    err = 1.0 - (nr * nd).sum(-1)
    return (w * err).sum() / w.sum().clamp_min(1e-8)
