"""Covisibility masks: the pixels of a held-out view that the training views could teach.

A held-out pixel is *covisible* when the surface the model renders there is also a surface
that at least ``min_views`` training cameras see:

1. the pixel's rendered alpha is above ``alpha_threshold`` (0.5): the model has a surface
   there; its point is back-projected from the rendered expected depth;
2. for each training camera, the point lies in front of it (z > 0) and projects inside its
   image;
3. and that camera's own rendered depth at the projected pixel (nearest pixel, alpha above the
   threshold there too) agrees with the point's depth within ``tolerance`` (relative, 5 %):
   otherwise something else is in front of the point in that camera (an occluder), or the
   camera sees through the place where the held-out view shows a surface.

The metrics restricted to this mask (``psnr_covisible``, ...) score what multi-view training
can be held responsible for; the full-image metrics also count regions no training view saw.
The mask comes from the model's own depth, so two models are scored on slightly different
pixel sets: compare ``covisible`` (the pixel fraction) too. Definitions and the choice of the
defaults: docs/evaluation.md, "Covisible pixels".

Depths are z-depths in each camera's frame (what ``RenderOutput.depth`` holds). The projection
goes from the held-out camera to each training camera through their relative pose (composed in
float64), so georeferenced world coordinates never pass through float32.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from sharpsplat.evaluate.metrics import edge_band, psnr, ssim
from sharpsplat.scene.types import View

# A surface point needs this many training cameras that see it (two: what triangulation needs).
MIN_VIEWS = 2
# Relative depth agreement. Nearest-pixel lookup on a facade seen at grazing angles moves the
# depth by ~tan(angle)/f per pixel (about 1 % at 80 degrees and f = 500 px), and a 3DGS expected
# depth spreads over its Gaussians' thickness (a few per cent of the distance in our runs); an
# occluder in a building scene stands metres in front, well beyond 5 %.
DEPTH_TOLERANCE = 0.05
# A pixel has a surface when the model is mostly opaque there (same threshold on both sides).
ALPHA_THRESHOLD = 0.5


def pixel_rays(K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Camera-frame rays of every pixel centre with z = 1: [H * W, 3] (row-major).

    ``K`` [3, 3] in pixels; pixel (row i, column j) has its centre at (j + 0.5, i + 0.5).
    """
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=K.dtype, device=K.device) + 0.5,
        torch.arange(width, dtype=K.dtype, device=K.device) + 0.5,
        indexing="ij",
    )
    pix = torch.stack([xs, ys, torch.ones_like(xs)], dim=-1).reshape(-1, 3)  # [H * W, 3]
    return pix @ torch.linalg.inv(K).T


def surface_depth(depth: torch.Tensor, alpha: torch.Tensor, threshold: float) -> torch.Tensor:
    """Rendered depth [H, W] where alpha > ``threshold``, 0 elsewhere (no surface).

    ``depth``, ``alpha``: [H, W] or [H, W, 1] (as RenderOutput holds them).
    """
    d = depth.reshape(depth.shape[0], depth.shape[1]).float()
    a = alpha.reshape(alpha.shape[0], alpha.shape[1]).float()
    return torch.where((a > threshold) & (d > 0), d, torch.zeros_like(d))


def seen_by(
    points: torch.Tensor,
    rel_pose: np.ndarray,
    K: np.ndarray,
    depth: torch.Tensor,
    tolerance: float = DEPTH_TOLERANCE,
) -> torch.Tensor:
    """Which points a camera sees as its own surface: [N] bool.

    The test for one camera, as plainly as it reads; the masks count through
    :func:`seen_count`, its batched form (tested equal to this summed over the cameras,
    timed against it in benchmarks/bench_covisibility.py).

    Args:
        points: [N, 3] in the frame of the held-out camera.
        rel_pose: [4, 4] held-out camera frame -> this camera's frame (float64).
        K: [3, 3] this camera's intrinsics (pixels).
        depth: [H, W] this camera's rendered z-depth, 0 where it has no surface.
        tolerance: relative depth agreement, |z - depth| <= tolerance * depth.
    """
    h, w = depth.shape
    # One 3x4 matrix: intrinsics times relative pose (float64 until here).
    P = torch.as_tensor(K @ rel_pose[:3], dtype=points.dtype, device=points.device)  # [3, 4]
    q = points @ P[:, :3].T + P[:, 3]  # [N, 3] = (z u, z v, z)
    z = q[:, 2]
    front = z > 0
    zs = torch.where(front, z, torch.ones_like(z))
    u, v = q[:, 0] / zs, q[:, 1] / zs
    inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    col = u.clamp(0, w - 1).floor().long()
    row = v.clamp(0, h - 1).floor().long()
    d = depth.reshape(-1)[row * w + col]  # nearest pixel: no blend across depth edges
    return inside & (d > 0) & ((z - d).abs() <= tolerance * d)


# Elements per tensor in one batch of cameras (512 KB of float32): a batch's temporaries stay
# in a core's L2. Larger batches are memory-bound: 16 MB tensors made the town's count 1.5x
# slower than one camera at a time, 512 KB 1.6x faster (docs/evaluation.md, "Covisible pixels").
_BATCH_ELEMENTS = 1 << 17


def seen_count(
    points: torch.Tensor,
    rel_poses: np.ndarray,
    Ks: np.ndarray,
    depths: Sequence[torch.Tensor],
    tolerance: float = DEPTH_TOLERANCE,
) -> torch.Tensor:
    """How many of the cameras see each point as their own surface: [N] int32.

    :func:`seen_by` for many cameras at once, summed: the cameras go through the same test
    in batches of one image size (small images share torch ops), and the 3x4 projection is
    written out per coordinate (seen_by's 3x3 matmul through BLAS took ~a third of its time;
    it may also round the last bit otherwise: tests compare the two counts).

    Args:
        points: [N, 3] in the frame of the held-out camera.
        rel_poses: [C, 4, 4] held-out camera frame -> each camera's frame (float64).
        Ks: [C, 3, 3] the cameras' intrinsics (pixels).
        depths: C rendered z-depths [H_c, W_c], 0 where a camera has no surface.
    """
    n = points.shape[0]
    count = torch.zeros(n, dtype=torch.int32, device=points.device)
    if n == 0 or not len(depths):
        return count
    # One 3x4 matrix a camera: intrinsics times relative pose, float64 until the cast.
    P = torch.as_tensor(
        np.einsum(
            "cij,cjk->cik", np.asarray(Ks, np.float64), np.asarray(rel_poses, np.float64)[:, :3]
        ),
        dtype=points.dtype,
        device=points.device,
    )  # [C, 3, 4]
    x, y, zp = (points[:, k].contiguous()[None] for k in range(3))  # [1, N] each
    by_size: dict[tuple[int, int], list[int]] = {}
    for c, d in enumerate(depths):
        by_size.setdefault((int(d.shape[0]), int(d.shape[1])), []).append(c)
    step = max(1, _BATCH_ELEMENTS // n)
    for (h, w), cams in by_size.items():
        for lo in range(0, len(cams), step):
            sel = cams[lo : lo + step]
            Pb = P[sel]  # [B, 3, 4]
            # (x p0 + y p1) + z p2 + p3 per row: [B, N] each
            q = [
                x * Pb[:, r, 0, None]
                + y * Pb[:, r, 1, None]
                + zp * Pb[:, r, 2, None]
                + Pb[:, r, 3, None]
                for r in range(3)
            ]
            z = q[2]
            front = z > 0
            zs = torch.where(front, z, torch.ones_like(z))
            u, v = q[0] / zs, q[1] / zs
            inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            pix = v.clamp(0, h - 1).floor().long() * w + u.clamp(0, w - 1).floor().long()
            stack = torch.stack([depths[c].to(points.device).reshape(-1) for c in sel])  # [B, h*w]
            d = stack.gather(1, pix)  # nearest pixel: no blend across depth edges
            seen = inside & (d > 0) & ((z - d).abs() <= tolerance * d)
            count += seen.sum(0, dtype=torch.int32)
    return count


def covisible_mask(
    depth: torch.Tensor,
    alpha: torch.Tensor,
    view: View,
    others: Sequence[tuple[View, torch.Tensor]],
    *,
    min_views: int = MIN_VIEWS,
    tolerance: float = DEPTH_TOLERANCE,
    alpha_threshold: float = ALPHA_THRESHOLD,
) -> torch.Tensor:
    """The covisible pixels of ``view``: [H, W] bool (see the module docstring).

    Args:
        depth, alpha: the held-out view's render, [H, W] or [H, W, 1].
        view: the held-out camera (viewmat world-to-camera, K, width, height).
        others: (training view, its surface depth [H_k, W_k], 0 = no surface) pairs, e.g.
            from :func:`surface_depth`; on the device the mask is computed on.
        min_views: training cameras that must see a point (>= 1).
    """
    if min_views < 1:
        raise ValueError(f"min_views must be >= 1, got {min_views}")
    d = surface_depth(depth, alpha, alpha_threshold)
    h, w = d.shape
    flat = d.reshape(-1)
    idx = torch.nonzero(flat > 0).squeeze(1)  # only pixels with a surface are projected
    count = torch.zeros(idx.numel(), dtype=torch.int32, device=d.device)
    if idx.numel():
        K = torch.as_tensor(view.K, dtype=torch.float64)
        rays = pixel_rays(K, h, w).to(device=d.device, dtype=torch.float32)[idx]
        points = rays * flat[idx, None]  # [N, 3] in the held-out camera's frame
        to_world = np.linalg.inv(np.asarray(view.viewmat, dtype=np.float64))
        if others:
            rels = np.stack([np.asarray(o.viewmat, dtype=np.float64) @ to_world for o, _ in others])
            Ks = np.stack([np.asarray(o.K, dtype=np.float64) for o, _ in others])
            count = seen_count(points, rels, Ks, [od for _, od in others], tolerance)
    mask = torch.zeros(h * w, dtype=torch.bool, device=d.device)
    mask[idx] = count >= min_views
    return mask.reshape(h, w)


class Covisibility:
    """Covisibility masks against a fixed set of training views, their depths rendered once.

    Args:
        render_fn: view -> RenderOutput (``depth`` and ``alpha`` [H, W, 1]); the depths of
            the renderer the held-out views are scored with (its colours are not used).
        train_views: the training views.
        min_views, tolerance, alpha_threshold: as :func:`covisible_mask`.

    The training depths are rendered on first use and kept (float32, 4 bytes per training
    pixel, on the renderer's device) for every held-out view of the evaluation.
    """

    def __init__(
        self,
        render_fn: Callable[[View], Any],
        train_views: Sequence[View],
        *,
        min_views: int = MIN_VIEWS,
        tolerance: float = DEPTH_TOLERANCE,
        alpha_threshold: float = ALPHA_THRESHOLD,
    ) -> None:
        if min_views < 1:
            raise ValueError(f"min_views must be >= 1, got {min_views}")
        if not 0 < tolerance < 1:
            raise ValueError(f"depth tolerance must be in (0, 1), got {tolerance}")
        self.render_fn = render_fn
        self.train_views = list(train_views)
        self.min_views = int(min_views)
        self.tolerance = float(tolerance)
        self.alpha_threshold = float(alpha_threshold)
        self._depths: list[torch.Tensor] | None = None

    @property
    def depths(self) -> list[torch.Tensor]:
        """Surface depth [H_k, W_k] of every training view (rendered on first access)."""
        if self._depths is None:
            depths = []
            with torch.no_grad():
                for v in self.train_views:
                    out = self.render_fn(v)
                    depths.append(surface_depth(out.depth, out.alpha, self.alpha_threshold))
            self._depths = depths
        return self._depths

    def mask(self, view: View, render: Any) -> torch.Tensor:
        """[H, W] bool covisible pixels of ``view`` from its render (``depth``, ``alpha``)."""
        return covisible_mask(
            render.depth,
            render.alpha,
            view,
            list(zip(self.train_views, self.depths, strict=True)),
            min_views=self.min_views,
            tolerance=self.tolerance,
            alpha_threshold=self.alpha_threshold,
        )

    def settings(self) -> dict[str, Any]:
        """What the masks were made with (for the evaluation's ``info``)."""
        return {
            "min_views": self.min_views,
            "depth_tolerance": self.tolerance,
            "alpha_threshold": self.alpha_threshold,
            "train_views": len(self.train_views),
        }


def covisible_metrics(
    pred: torch.Tensor,
    gt: torch.Tensor,
    covisible: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    band_radius: int = 3,
) -> dict[str, float]:
    """Metrics on the covisible pixels only, as Python floats.

    Args:
        pred, gt: [H, W, 3] in [0, 1] (render, photo). covisible: [H, W] bool.
        mask: the building mask [H, W] (None = all building), for the edge band.
    Returns:
        ``covisible`` (fraction of pixels), ``psnr_covisible`` (MSE over covisible pixels),
        ``ssim_covisible`` (SSIM map averaged over covisible pixels where the 11x11 window
        fits), ``edge_psnr_covisible`` (the edge band of ``image_metrics`` intersected with
        the covisible pixels); nan where that set is empty. No LPIPS: it has no mask (its
        deep features see whole neighbourhoods).
    """
    p = pred.permute(2, 0, 1)[None].float().clamp(0, 1)
    g = gt.permute(2, 0, 1)[None].float()
    c = covisible.reshape(1, 1, *covisible.shape[-2:]).bool().cpu()
    m = None if mask is None else mask.reshape(1, 1, *mask.shape[-2:])
    with torch.no_grad():
        band = edge_band(g, m, radius=band_radius)
        out = {  # an empty set gives 0 / 0 = nan, as the band metrics do
            "covisible": c.float().mean(),
            "psnr_covisible": psnr(p, g, c),
            "ssim_covisible": ssim(p, g, c),
            "edge_psnr_covisible": psnr(p, g, band & c),
        }
    return {k: float(v.reshape(-1)[0]) for k, v in out.items()}
