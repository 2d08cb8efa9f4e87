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


def make_scene(root: Path, n_views: int = 5, n_gauss: int = 60, seed: int = 0) -> Scene:
    """Write ``n_views`` renders of random Gaussians to root/images; the last view is test."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n_gauss, 3, generator=g) - 0.5) * 1.6
    quats = torch.randn(n_gauss, 4, generator=g)
    scales = 0.06 + 0.1 * torch.rand(n_gauss, 3, generator=g)
    opac = 0.5 + 0.5 * torch.rand(n_gauss, generator=g)
    colors = torch.rand(n_gauss, 3, generator=g)
    K = np.array([[45.0, 0, W / 2], [0, 45.0, H / 2], [0, 0, 1]])
    (root / "images").mkdir(parents=True, exist_ok=True)
    views = []
    for i in range(n_views):
        a = 2 * np.pi * i / n_views
        eye = np.array([3.0 * np.cos(a), 3.0 * np.sin(a), 1.0])
        vm = look_at(eye, np.zeros(3))
        out = rasterize(
            means, quats, scales, opac, colors,
            torch.tensor(vm, dtype=torch.float32), torch.tensor(K, dtype=torch.float32),
            W, H, background=torch.full((3,), 0.2), backend="reference",
        )  # fmt: skip
        img = (out.image.clamp(0, 1).numpy() * 255).round().astype(np.uint8)
        path = root / "images" / f"{i:03d}.png"
        Image.fromarray(img).save(path)
        views.append(View(f"{i:03d}.png", path, vm, K, W, H))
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
