"""The viewer's numpy conversions: splat arrays, camera poses, the jump's orbit camera."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sharpsplat.export.splat import SPLAT_DTYPE, encode_splat
from sharpsplat.gaussians.sh import SH_C0
from sharpsplat.render.reference import quat_to_rotmat as torch_quat_to_rotmat
from sharpsplat.scene.types import View
from sharpsplat.viewer import geometry
from sharpsplat.viewer.geometry import (
    camera_to_world,
    estimate_up,
    jump_for_view,
    overview_jump,
    quat_to_rotmat,
    rotmat_to_wxyz,
    splat_arrays,
    vertical_fov,
    viewer_intrinsics,
)

from .conftest import random_gaussians


def look_at(position, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera, OpenCV axes, no roll about ``up`` (as the town's cameras)."""
    f = np.asarray(target, float) - position
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    R = np.stack([r, np.cross(f, r), f])
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, -R @ np.asarray(position, float)
    return M


def make_view(viewmat, w=64, h=48, f=50.0) -> View:
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    return View(name="v.png", image_path=None, viewmat=viewmat, K=K, width=w, height=h)  # type: ignore[arg-type]


def orbit_basis(jump) -> np.ndarray:
    """The camera-to-world rotation (OpenCV columns) that an orbit camera at ``jump`` has:
    forward towards the look-at point, its up the part of ``jump.up`` across the view."""
    z = jump.look_at - jump.position
    z /= np.linalg.norm(z)
    u = jump.up - (jump.up @ z) * z
    y = -u / np.linalg.norm(u)
    return np.stack([np.cross(y, z), y, z], axis=1)


def test_sh_c0_is_the_package_constant():
    assert geometry.SH_C0 == SH_C0


def test_colours_and_alpha_are_the_splat_exports():
    g = random_gaussians(400, seed=3)
    s = splat_arrays(g)
    rec = np.frombuffer(encode_splat(g), SPLAT_DTYPE)
    # encode_splat sorts by importance: compare as matched rows (positions are unique).
    order = np.lexsort(rec["position"].T)
    mine = np.lexsort((s.centers * s.scale).T)
    np.testing.assert_array_equal(s.rgbs[mine], rec["rgba"][order, :3])
    np.testing.assert_array_equal(s.opacities[mine, 0], rec["rgba"][order, 3])


def test_covariances_are_r_s2_rt_of_the_reference_renderer():
    g = random_gaussians(300, seed=1)
    s = splat_arrays(g)
    R = torch_quat_to_rotmat(torch.nn.functional.normalize(torch.from_numpy(g["quats"]), dim=-1))
    S = torch.diag_embed(torch.exp(torch.from_numpy(g["log_scales"])))
    want = (R @ S @ S @ R.transpose(1, 2)).numpy()
    np.testing.assert_allclose(s.covariances * s.scale**2, want, rtol=1e-4, atol=1e-9)
    np.testing.assert_allclose(s.centers * s.scale, g["means"], rtol=1e-6)
    assert quat_to_rotmat(np.zeros((1, 4)))[0] == pytest.approx(np.eye(3))


@pytest.mark.parametrize("log_scale", [-9.0, 0.0, 7.0])  # 0.1 mm ... 1 km standard deviations
def test_covariances_keep_their_precision_in_float16(log_scale):
    # viser sends covariances as float16: the power-of-two rescale keeps small and large models
    # inside its range (no subnormals, no inf) and the scene node's scale undoes it exactly.
    g = random_gaussians(200, seed=2)
    g["log_scales"] = (g["log_scales"] - g["log_scales"].max() + log_scale).astype(np.float32)
    s = splat_arrays(g)
    assert np.log2(s.scale) == int(np.log2(s.scale))
    half = s.covariances.astype(np.float16)
    assert np.isfinite(half).all()
    back = half.astype(np.float64) * s.scale**2
    want = s.covariances.astype(np.float64) * s.scale**2
    diag = np.einsum("nii->ni", want)
    big = diag > diag.max() * 1e-6  # float16 keeps ~9 decades; the rest is far below a pixel
    assert np.allclose(np.einsum("nii->ni", back)[big], diag[big], rtol=2e-3)


def test_splat_arrays_reject_bad_models():
    g = random_gaussians(10)
    with pytest.raises(ValueError, match="lacks"):
        splat_arrays({k: v for k, v in g.items() if k != "quats"})
    g["means"][3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        splat_arrays(g)


def test_rotation_to_quaternion_round_trip():
    rng = np.random.default_rng(0)
    q = rng.normal(0, 1, (50, 4))
    for R in quat_to_rotmat(q):
        np.testing.assert_allclose(quat_to_rotmat(rotmat_to_wxyz(R)[None])[0], R, atol=1e-5)
    for R in (np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])):
        np.testing.assert_allclose(quat_to_rotmat(rotmat_to_wxyz(R)[None])[0], R, atol=1e-6)


def test_camera_to_world_inverts_the_viewmat():
    M = look_at([10.0, -3.0, 20.0], [0.0, 1.0, 0.0])
    R, c = camera_to_world(make_view(M))
    np.testing.assert_allclose(M[:3, :3] @ c + M[:3, 3], 0, atol=1e-12)
    np.testing.assert_allclose(R @ M[:3, :3], np.eye(3), atol=1e-12)


def test_vertical_fov_and_the_viewers_intrinsics():
    v = make_view(np.eye(4), w=64, h=48, f=50.0)
    fov = vertical_fov(v)
    assert fov == pytest.approx(2 * np.arctan(24 / 50))
    K = viewer_intrinsics(fov, 640, 480)  # ten times the size: ten times the focal length
    np.testing.assert_allclose(K, np.diag([10.0, 10.0, 1.0]) @ v.K, rtol=1e-12)


def test_the_jump_reproduces_the_view_exactly():
    up = np.array([0.0, 0.0, 1.0])
    for pos, target in (([30.0, 5.0, 40.0], [0, 0, 0]), ([-3.0, 7.0, 1.0], [2.0, -1.0, 0.5])):
        view = make_view(look_at(np.array(pos), target))
        R, c = camera_to_world(view)
        jump = jump_for_view(view, up, fallback=12.0)
        np.testing.assert_allclose(jump.position, c)
        np.testing.assert_allclose(orbit_basis(jump), R, atol=1e-9)
        np.testing.assert_allclose(jump.up, up, atol=1e-9)  # no roll: the scene's up itself
        assert np.linalg.norm(jump.look_at - c) == pytest.approx(12.0)


def test_a_rolled_view_keeps_its_roll():
    M = look_at(np.array([5.0, 5.0, 8.0]), [0, 0, 0])
    a = np.radians(25)  # roll the camera about its forward axis
    roll = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    M[:3, :3] = roll @ M[:3, :3]
    M[:3, 3] = -M[:3, :3] @ np.array([5.0, 5.0, 8.0])
    view = make_view(M)
    jump = jump_for_view(view, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(orbit_basis(jump), camera_to_world(view)[0], atol=1e-9)


def test_the_look_at_point_is_at_the_median_depth_of_the_model():
    view = make_view(look_at(np.array([0.0, -10.0, 0.0]), [0, 0, 0]))
    centers = np.array([[0, 0, 0], [0, 5, 0], [0, 10, 0], [0, -50, 0]], float)  # one behind
    jump = jump_for_view(view, np.array([0.0, 0.0, 1.0]), centers)
    np.testing.assert_allclose(jump.look_at, [0, 5, 0], atol=1e-9)


def test_up_is_estimated_from_the_cameras_and_snapped():
    views = [
        make_view(look_at(np.array([20 * np.cos(t), 20 * np.sin(t), 15.0]), [0, 0, 0]))
        for t in np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ]
    np.testing.assert_array_equal(estimate_up(views), [0.0, 0.0, 1.0])
    # The same cameras in a world whose up is -y (COLMAP's usual frame): found as -y.
    flip = np.eye(4)
    flip[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # world_new = flip @ world_old
    turned = [make_view(v.viewmat @ np.linalg.inv(flip)) for v in views]
    np.testing.assert_allclose(estimate_up(turned), [0.0, -1.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(estimate_up([]), [0.0, 0.0, 1.0])


def test_overview_looks_at_the_model():
    centers = np.random.default_rng(0).normal(3.0, 1.0, (100, 3))
    jump = overview_jump(centers, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(jump.look_at, np.median(centers, axis=0))
    assert jump.position[2] > jump.look_at[2]
