"""Far-field initialisation (gaussians/far_field.py): a shell of points behind the scene,
coloured from the photos and facing their cameras."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sharpsplat.cli import main
from sharpsplat.gaussians.far_field import quats_facing, scene_radius, shell_points
from sharpsplat.gaussians.model import GaussianModel
from sharpsplat.render.reference import quat_to_rotmat
from sharpsplat.scene import load_scene
from sharpsplat.scene.loader import load_image


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    root = tmp_path_factory.mktemp("far") / "town"
    args = ["town", str(root), "--views", "8", "--width", "48", "--height", "36", "--quiet"]
    assert main([*args, "--workers", "1"]) == 0
    return load_scene(root)


def test_shell_points_lie_on_the_shell_seen_by_their_pixel(town):
    radius = 3.0 * town.extent
    pts, cols, normals = shell_points(town.train, 300, radius, seed=4)
    centers = np.stack([v.camera_center for v in town.train])
    origin = centers.mean(0)
    assert np.allclose(np.linalg.norm(pts - origin, axis=1), radius, rtol=1e-9)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    # each point projects inside some training photo, with that pixel's colour, and its normal
    # points back at that camera
    matched = 0
    for p, c, n in zip(pts, cols, normals, strict=True):
        for v in town.train:
            to_cam = v.camera_center - p
            if not np.allclose(to_cam / np.linalg.norm(to_cam), n, atol=1e-6):
                continue
            x = np.asarray(v.viewmat)[:3, :3] @ p + np.asarray(v.viewmat)[:3, 3]
            uv = (np.asarray(v.K) @ x)[:2] / x[2]
            assert x[2] > 0 and 0 <= uv[0] < v.width and 0 <= uv[1] < v.height
            assert np.allclose(load_image(v)[int(uv[1]), int(uv[0])], c, atol=1e-6)
            matched += 1
            break
    assert matched == len(pts)
    with pytest.raises(ValueError, match="must enclose every camera"):
        shell_points(town.train, 10, 0.5 * town.extent / 1.1)


@pytest.mark.parametrize("seed", [0, 1])
def test_quats_face_the_normals(seed):
    g = np.random.default_rng(seed)
    n = g.normal(size=(50, 3))
    n = np.concatenate([n, [[0, 0, 1.0], [0, 0, -1.0], [1e-9, 0, -1.0]]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    q = quats_facing(n)
    R = quat_to_rotmat(torch.from_numpy(q)).numpy()
    assert np.allclose(R[:, :, 2], n, atol=1e-6)  # local z (a surfel's normal) onto n


def test_from_scene_adds_the_shell_facing_the_cameras(town):
    base = GaussianModel.from_scene(town, sh_degree=1)
    far = GaussianModel.from_scene(town, sh_degree=1, far_points=120, far_radius=3.0, seed=2)
    P = len(town.points)
    assert len(base.params["means"]) == P and len(far.params["means"]) == P + 120
    assert torch.equal(far.params["means"][:P], base.params["means"])
    assert torch.equal(far.params["quats"][:P], base.params["quats"])  # SfM points untouched
    R = quat_to_rotmat(far.params["quats"][P:].detach().double()).numpy()
    radius = 3.0 * scene_radius(town.train, town.points, town.extent)
    _, _, normals = shell_points(town.train, 120, radius, seed=2)
    assert np.allclose(R[:, :, 2], normals, atol=1e-5)


def test_train_with_far_points(town, tmp_path):
    run = tmp_path / "run"
    argv = ["train", str(town.root), "--out", str(run), "--iterations", "5", "--eval-at", "5",
            "--primitive", "2dgs", "--init-far-points", "50", "--lambda-edge", "0", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    model = GaussianModel.from_ply(run / "point_cloud" / "iteration_5" / "point_cloud.ply")
    assert len(model.params["means"]) >= len(town.points) + 50 - 5  # a few may be pruned


def test_scene_radius_reaches_beyond_the_points(town):
    origin = np.stack([v.camera_center for v in town.train]).mean(0)
    # points inside the cameras' spread: the extent decides
    near = origin + np.random.default_rng(0).normal(size=(100, 3)) * 1e-3 * town.extent
    assert scene_radius(town.train, near, town.extent) == town.extent
    # a facade far beyond the cameras (and 2 stray points farther still): its 95th percentile
    d = np.concatenate([np.full(98, 10.0), [1e6, 1e6]]) * town.extent
    far = origin + d[:, None] * np.array([[0.0, 0.6, 0.8]])
    assert scene_radius(town.train, far, town.extent) == pytest.approx(10.0 * town.extent)


def test_the_shell_joins_a_random_init_too(town):
    import dataclasses

    bare = dataclasses.replace(
        town, points=np.zeros((0, 3), np.float32), colors=np.zeros((0, 3), np.float32)
    )
    with pytest.warns(UserWarning, match="no 3D points"):
        m = GaussianModel.from_scene(bare, sh_degree=0, random_points=100, far_points=40)
    assert len(m.params["means"]) == 140
