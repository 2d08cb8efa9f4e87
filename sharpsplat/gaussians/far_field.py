"""Far-field initialisation: points on a shell around the scene, where SfM has none.

Structure from motion triangulates what several photos see in detail; the distant ground and
horizon of a drone flight get few or no points, and the primitives must grow there from the
edge of the point cloud. Gaussians manage (they swell into blurry blobs that cover the far
field from every camera); 2DGS surfels barely do: a disk seen at a grazing angle covers a
sliver, and on the town the four views over the horizon stay empty (black) at 11-12 dB
(docs/mesh.md). This module puts ``n`` extra points on a sphere of radius ``radius`` x the
scene extent around the cameras' centroid, each where the ray of a random pixel of a random
training photo meets the sphere, coloured by that pixel and facing that camera (so a surfel
there is seen face-on). Everything nearer than the shell hides it; what stays visible is the
backdrop the photos show beyond the reconstructed scene.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def scene_radius(views: Sequence, points: np.ndarray, extent: float) -> float:
    """The scene's size seen from the cameras' centroid: ``extent`` (1.1 x the cameras'
    largest distance from it) or, when larger, the 95th percentile of the SfM points'
    distances from it (a facade photographed from close by lies beyond its cameras' spread;
    the top 5 % leaves stray points out)."""
    origin = np.stack([v.camera_center for v in views]).astype(np.float64).mean(0)
    dist = np.linalg.norm(np.asarray(points, np.float64) - origin, axis=1)
    return max(float(extent), float(np.percentile(dist, 95)) if len(dist) else 0.0)


def shell_points(
    views: Sequence, n: int, radius: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` far-field points from the training ``views``.

    Args:
        views: training views (camera_center, viewmat world-to-camera, K, width, height and
            their photos through `scene.loader.load_image`).
        n: number of points (>= 1). radius: the shell's radius in world units, larger than
            every camera's distance from the centroid (so each ray leaves the sphere once).
        seed: the draws of views and pixels.
    Returns:
        points [n, 3] float64 on the sphere, colours [n, 3] float32 in [0, 1] (the photos'
        pixels), normals [n, 3] unit, pointing from each point back to its camera.
    """
    from sharpsplat.scene.loader import load_image

    if n < 1 or not views:
        raise ValueError("shell_points needs n >= 1 and at least one view")
    centers = np.stack([v.camera_center for v in views]).astype(np.float64)
    origin = centers.mean(0)
    if np.linalg.norm(centers - origin, axis=1).max() >= radius:
        raise ValueError(f"the far-field shell (radius {radius:g}) must enclose every camera")
    rng = np.random.default_rng(seed)
    which = rng.integers(0, len(views), n)
    points = np.empty((n, 3))
    colors = np.empty((n, 3), np.float32)
    normals = np.empty((n, 3))
    for i, view in enumerate(views):
        sel = np.nonzero(which == i)[0]
        if len(sel) == 0:
            continue
        u = rng.uniform(0, view.width, len(sel))
        v = rng.uniform(0, view.height, len(sel))
        rays = np.stack([u, v, np.ones(len(sel))], 1) @ np.linalg.inv(np.asarray(view.K)).T
        R = np.asarray(view.viewmat, np.float64)[:3, :3]
        d = rays @ R  # world directions (R^T x, row-wise)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        c = centers[i] - origin
        # |c + t d| = radius, t > 0: the camera is inside, so the larger root is the exit
        b = d @ c
        t = -b + np.sqrt(b * b - (c @ c - radius * radius))
        points[sel] = origin + c + t[:, None] * d
        normals[sel] = -d
        img = load_image(view)
        px = np.clip(u.astype(int), 0, view.width - 1)
        py = np.clip(v.astype(int), 0, view.height - 1)
        colors[sel] = img[py, px]
    return points, colors, normals


def quats_facing(normals: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) [n, 4] rotating the local z axis onto ``normals`` [n, 3]
    (unit): a surfel's disk normal is its local z, so it faces along the normal."""
    n = np.asarray(normals, np.float64)
    # the half-way rotation: q = (1 + z.n, z x n) normalised, z = (0, 0, 1)
    q = np.stack([1.0 + n[:, 2], -n[:, 1], n[:, 0], np.zeros(len(n))], 1)
    flip = q[:, 0] < 1e-6  # n = -z: any half turn about an axis in the plane
    q[flip] = [0.0, 1.0, 0.0, 0.0]
    return q / np.linalg.norm(q, axis=1, keepdims=True)
