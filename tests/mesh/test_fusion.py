"""TSDF fusion from analytic depth maps (no Gaussians): the mesh lies on the true surface."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sharpsplat.mesh.accuracy import Crop, Footprint, mesh_metrics
from sharpsplat.mesh.fusion import Frame, decimate, fuse_depth_maps
from sharpsplat.mesh.io import read_mesh, write_mesh
from sharpsplat.town.generate import intrinsics, look_at

W, H = 96, 72
BOX_LO, BOX_HI = np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 1.0])


def _depth(viewmat: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[H, W] camera z of the first hit on the ground z = 0 or the box (pixel centres)."""
    u = (np.arange(W) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(H) + 0.5 - K[1, 2]) / K[1, 1]
    d_cam = np.stack(np.broadcast_arrays(u[None], v[:, None], np.ones((H, W))), -1)
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    o = -R.T @ t
    d = d_cam @ R  # world directions whose camera z is 1: the ray parameter is the depth
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
        t0, t1 = (BOX_LO - o) / d, (BOX_HI - o) / d
        near = np.minimum(t0, t1).max(-1)
        far = np.maximum(t0, t1).min(-1)
    t_box = np.where((near <= far) & (near > 0), near, np.inf)
    z = np.minimum(t_ground, t_box)
    return np.where(np.isfinite(z), z, 0.0).astype(np.float32)


def _frames(n: int = 16) -> list[Frame]:
    K = intrinsics(W, H, 60.0)
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        pos = np.array([4.0 * np.cos(a), 4.0 * np.sin(a), 2.5 + 0.5 * (k % 2)])
        vm = look_at(pos, np.array([0.0, 0.0, 0.3]))
        depth = _depth(vm, K)
        color = np.zeros((H, W, 3), np.float32)
        color[..., 0] = 0.8
        out.append(Frame(depth, K, vm, color, f"{k:02d}"))
    return out


def _box_sdf(p: np.ndarray) -> np.ndarray:
    c, h = (BOX_LO + BOX_HI) / 2, (BOX_HI - BOX_LO) / 2
    q = np.abs(p - c) - h
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)


def test_fused_depth_of_a_box_on_the_ground_lies_on_its_surface():
    voxel = 0.05
    mesh = fuse_depth_maps(_frames(), voxel=voxel, center=(0, 0, 0), radius=2.5)
    v = np.asarray(mesh.vertices)
    t = np.asarray(mesh.triangles)
    assert len(t) > 1000 and mesh.has_vertex_colors() and mesh.has_vertex_normals()
    assert np.allclose(np.asarray(mesh.vertex_colors).mean(0), [0.8, 0, 0], atol=0.02)
    dist = np.minimum(np.abs(v[:, 2]), np.abs(_box_sdf(v)))
    assert np.percentile(dist, 99) < voxel and dist.max() < 2.5 * voxel
    # The radius crop: nothing fused beyond 2.5 (+ a voxel or two)
    assert np.linalg.norm(v, axis=1).max() < 2.5 + 3 * voxel
    # The box's walls and roof are there: against the box itself, inside its footprint
    bv = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (0, 1)], float)
    i = lambda x, y, z: 4 * (x > 0) + 2 * (y > 0) + (z > 0)  # noqa: E731
    quads = [  # outward counter-clockwise: +x, -x, +y, -y, top
        (i(1, -1, 0), i(1, 1, 0), i(1, 1, 1), i(1, -1, 1)),
        (i(-1, 1, 0), i(-1, -1, 0), i(-1, -1, 1), i(-1, 1, 1)),
        (i(1, 1, 0), i(-1, 1, 0), i(-1, 1, 1), i(1, 1, 1)),
        (i(-1, -1, 0), i(1, -1, 0), i(1, -1, 1), i(-1, -1, 1)),
        (i(-1, -1, 1), i(1, -1, 1), i(1, 1, 1), i(-1, 1, 1)),
    ]
    bt = np.array([tri for a, b, c, d in quads for tri in ((a, b, c), (a, c, d))])
    crop = Crop([Footprint(np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float), 1.0)],
                margin=2 * voxel, z_min=2 * voxel)  # fmt: skip
    m = mesh_metrics((v, t), (bv, bt), thresholds=(voxel, 2 * voxel), crop=crop, samples=20000)
    assert m["accuracy_mean"] < 0.5 * voxel and m["completeness_mean"] < voxel
    assert m["fscore@0.1"] > 0.95 and m["normal_consistency"] > 0.9


def test_decimation_keeps_the_surface():
    mesh = fuse_depth_maps(_frames(8), voxel=0.08, center=(0, 0, 0), radius=2.0)
    small = decimate(mesh, 2000)
    assert 0 < len(small.triangles) <= 2000 < len(mesh.triangles)
    v = np.asarray(small.vertices)
    assert np.minimum(np.abs(v[:, 2]), np.abs(_box_sdf(v))).max() < 0.2
    with pytest.raises(ValueError, match="positive triangle count"):
        decimate(mesh, 0)


def test_mesh_files_round_trip(tmp_path):
    mesh = decimate(fuse_depth_maps(_frames(8), voxel=0.1, center=(0, 0, 0), radius=2.0), 3000)
    v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    for ext in (".ply", ".obj", ".glb", ".gltf"):
        written = write_mesh(mesh, tmp_path / f"m{ext}")
        assert written[0] == tmp_path / "m.ply" and written[-1] == tmp_path / f"m{ext}"
        v2, t2 = read_mesh(tmp_path / f"m{ext}")
        assert np.allclose(v2[t2], v[t], atol=1e-5), ext  # OBJ readers may renumber vertices
    with pytest.raises(ValueError, match="unknown mesh format"):
        write_mesh(mesh, tmp_path / "m.stl")


def test_bad_voxel_sizes_are_refused():
    with pytest.raises(ValueError, match="voxel size"):
        fuse_depth_maps([], voxel=0.0)


def test_surfel_frames_use_the_median_depth():
    # Two facing surfels, the near one half transparent: the median depth is the far one's
    # (transmittance halves only there) where the expected depth lies between them.
    import torch

    from sharpsplat.gaussians.model import GaussianModel
    from sharpsplat.mesh.fusion import gaussian_frames
    from sharpsplat.scene.types import View

    def logit(p: float) -> float:
        return float(np.log(p / (1 - p)))

    params = {
        "means": torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 3.0]]),
        "log_scales": torch.tensor([[0.0, 0.0, -20.0]] * 2),
        "quats": torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 2),
        "opacity_logits": torch.tensor([logit(0.4), logit(0.9)]),
        "sh_dc": torch.zeros(2, 1, 3),
        "sh_rest": torch.zeros(2, 0, 3),
    }
    model = GaussianModel(params, 0, primitive="2dgs")
    K = np.array([[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]])
    view = View("v.png", Path("v.png"), np.eye(4), K, 16, 16)
    (frame,) = gaussian_frames(model, [view], min_alpha=0.5, backend="cpu")
    centre = frame.depth[8, 8]
    assert abs(centre - 3.0) < 1e-3  # the median, not the expected ~2.6
