"""A tiny synthetic dataset: random Gaussians rendered (reference backend) from a few cameras."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from sharpsplat.render import rasterize
from sharpsplat.scene.types import Scene, View

W, H = 40, 30


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """[4, 4] world-to-camera, OpenCV axes (x right, y down, z forward)."""
    f = target - eye
    f = f / np.linalg.norm(f)
    r = np.cross(f, up)
    r = r / np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = -R @ eye
    return M


def make_scene(
    root: Path, n_views: int = 5, n_gauss: int = 60, seed: int = 0, width: int = W, height: int = H
) -> Scene:
    """Write ``n_views`` renders of random Gaussians to root/images; the last view is test."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n_gauss, 3, generator=g) - 0.5) * 1.6
    quats = torch.randn(n_gauss, 4, generator=g)
    scales = 0.06 + 0.1 * torch.rand(n_gauss, 3, generator=g)
    opac = 0.5 + 0.5 * torch.rand(n_gauss, generator=g)
    colors = torch.rand(n_gauss, 3, generator=g)
    f = 45.0 * width / W
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])
    (root / "images").mkdir(parents=True, exist_ok=True)
    views = []
    for i in range(n_views):
        a = 2 * np.pi * i / n_views
        eye = np.array([3.0 * np.cos(a), 3.0 * np.sin(a), 1.0])
        vm = look_at(eye, np.zeros(3))
        out = rasterize(
            means, quats, scales, opac, colors,
            torch.tensor(vm, dtype=torch.float32), torch.tensor(K, dtype=torch.float32),
            width, height, background=torch.full((3,), 0.2), backend="reference",
        )  # fmt: skip
        img = (out.image.clamp(0, 1).numpy() * 255).round().astype(np.uint8)
        path = root / "images" / f"{i:03d}.png"
        Image.fromarray(img).save(path)
        views.append(View(f"{i:03d}.png", path, vm, K, width, height))
    rng = np.random.default_rng(seed)
    pts = means.numpy() + rng.normal(0, 0.05, (n_gauss, 3))
    return Scene(
        root=root,
        train=views[:-1],
        test=views[-1:],
        points=pts.astype(np.float32),
        colors=np.full((n_gauss, 3), 0.5, np.float32),
        extent=3.3,
    )


@pytest.fixture
def tiny_scene(tmp_path: Path) -> Scene:
    return make_scene(tmp_path / "data")


def write_colmap_text(scene: Scene, root: Path) -> Path:
    """Write root/sparse/0/{cameras,images,points3D}.txt for a scene whose images are in
    root/images (one PINHOLE camera per view)."""
    from scipy.spatial.transform import Rotation

    model = root / "sparse" / "0"
    model.mkdir(parents=True, exist_ok=True)
    cams, imgs = [], []
    for i, v in enumerate(sorted(scene.views, key=lambda v: v.name), start=1):
        fx, fy, cx, cy = v.K[0, 0], v.K[1, 1], v.K[0, 2], v.K[1, 2]
        cams.append(f"{i} PINHOLE {v.width} {v.height} {fx} {fy} {cx} {cy}")
        x, y, z, w = Rotation.from_matrix(v.viewmat[:3, :3]).as_quat()
        t = v.viewmat[:3, 3]
        imgs.append(f"{i} {w} {x} {y} {z} {t[0]} {t[1]} {t[2]} {i} {v.name}\n")
    (model / "cameras.txt").write_text("\n".join(cams) + "\n")
    (model / "images.txt").write_text("\n".join(imgs) + "\n")
    pts = [f"{j + 1} {p[0]} {p[1]} {p[2]} 128 128 128 0.5" for j, p in enumerate(scene.points)]
    (model / "points3D.txt").write_text("\n".join(pts) + "\n")
    return root
