"""GaussianModel: initialisation, activations, PLY round trip in the standard 3DGS layout."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement

from sharpsplat.gaussians.model import GaussianModel
from sharpsplat.gaussians.sh import SH_C0, sh_dc_to_rgb
from sharpsplat.scene.types import Scene, View


def random_model(n: int = 20, degree: int = 3, seed: int = 0) -> GaussianModel:
    g = torch.Generator().manual_seed(seed)
    k = (degree + 1) ** 2 - 1
    return GaussianModel(
        {
            "means": torch.randn(n, 3, generator=g),
            "log_scales": torch.randn(n, 3, generator=g),
            "quats": torch.randn(n, 4, generator=g),
            "opacity_logits": torch.randn(n, generator=g),
            "sh_dc": torch.randn(n, 1, 3, generator=g),
            "sh_rest": torch.randn(n, k, 3, generator=g),
        },
        degree,
    )


def test_from_points_scales_colours_opacity():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (200, 3))
    cols = rng.uniform(0, 1, (200, 3))
    m = GaussianModel.from_points(pts, cols, sh_degree=2, opacity=0.1)
    # Brute-force 3 nearest neighbours.
    d2 = ((pts[:, None] - pts[None]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    want = np.sqrt(np.sort(d2, axis=1)[:, :3].mean(1))
    np.testing.assert_allclose(m.scales[:, 0].detach().numpy(), want, rtol=1e-5)
    assert torch.equal(m.scales[:, 0], m.scales[:, 2])
    np.testing.assert_allclose(
        sh_dc_to_rgb(m.params["sh_dc"][:, 0]).detach().numpy(), cols, atol=1e-6
    )
    assert torch.allclose(m.opacities, torch.full((200,), 0.1))
    assert m.params["sh_rest"].shape == (200, 8, 3) and not m.params["sh_rest"].any()
    assert torch.equal(m.quats, torch.tensor([1.0, 0, 0, 0]).expand(200, 4))
    assert m.sh(0).shape == (200, 1, 3) and m.sh(2).shape == (200, 9, 3)


def test_from_points_coincident_points_are_finite():
    pts = np.zeros((5, 3))
    m = GaussianModel.from_points(pts, np.full((5, 3), 0.5))
    assert torch.isfinite(m.params["log_scales"]).all()


def test_random_init_warns_and_lands_in_the_frusta(tmp_path: Path):
    K = np.array([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]])
    vm = np.eye(4)
    vm[:3, 3] = [0.3, -0.2, 1.0]
    views = [View("a.png", tmp_path / "a.png", vm, K, 40, 30)]
    scene = Scene(root=tmp_path, train=views, test=[], extent=2.0)
    with pytest.warns(UserWarning, match="no 3D points"):
        m = GaussianModel.from_scene(scene, random_points=500)
    assert m.num_gaussians == 500
    cam = m.means.detach().numpy().astype(np.float64) @ vm[:3, :3].T + vm[:3, 3]
    assert (cam[:, 2] > 0).all()
    uv = cam @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    assert (uv >= -1e-3).all() and (uv[:, 0] <= 40 + 1e-3).all() and (uv[:, 1] <= 30 + 1e-3).all()


def test_ply_round_trip_is_exact(tmp_path: Path):
    m = random_model(17, degree=3)
    path = tmp_path / "pc" / "point_cloud.ply"
    m.save_ply(path)
    assert not list(path.parent.glob(".*tmp"))  # the temporary file is gone
    back = GaussianModel.from_ply(path)
    assert back.sh_degree == 3
    for k, v in m.params.items():
        assert torch.equal(back.params[k], v), k


def test_ply_layout_is_inria(tmp_path: Path):
    m = random_model(3, degree=3)
    path = tmp_path / "m.ply"
    m.save_ply(path)
    v = PlyData.read(str(path))["vertex"]
    names = [p.name for p in v.properties]
    want = (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
        + [f"f_rest_{i}" for i in range(45)]
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    )
    assert names == want
    rest = m.params["sh_rest"].detach().numpy()
    # Channel-major: f_rest_{c*15 + k} holds coefficient k of channel c.
    for c in range(3):
        for k in (0, 7, 14):
            np.testing.assert_array_equal(v[f"f_rest_{c * 15 + k}"], rest[:, k, c])
    np.testing.assert_array_equal(v["opacity"], m.params["opacity_logits"].detach().numpy())
    np.testing.assert_array_equal(v["rot_0"], m.params["quats"][:, 0].detach().numpy())
    np.testing.assert_array_equal(v["scale_2"], m.params["log_scales"][:, 2].detach().numpy())


def test_foreign_ply_of_lower_degree_with_extra_fields(tmp_path: Path):
    n = 4
    fields = (
        ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2"]
        + [f"f_rest_{i}" for i in range(9)]  # degree 1
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
        + ["red"]  # something another tool adds
    )
    arr = np.zeros(n, dtype=[(f, "f4") for f in fields])
    for i, f in enumerate(fields):
        arr[f] = np.arange(n) + 10 * i
    path = tmp_path / "foreign.ply"
    PlyData([PlyElement.describe(arr, "vertex")], text=True).write(str(path))
    m = GaussianModel.from_ply(path)
    assert m.sh_degree == 1 and m.params["sh_rest"].shape == (n, 3, 3)
    # f_rest_{c*3 + k} -> sh_rest[:, k, c]
    assert m.params["sh_rest"][1, 2, 1].item() == float(arr["f_rest_5"][1])
    m3 = GaussianModel.from_ply(path, sh_degree=3)  # padded with zeros to fine-tune at degree 3
    assert m3.params["sh_rest"].shape == (n, 15, 3)
    assert not m3.params["sh_rest"][:, 3:].any()


def test_not_a_gaussian_ply(tmp_path: Path):
    arr = np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    path = tmp_path / "points.ply"
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(path))
    with pytest.raises(ValueError, match="missing vertex properties"):
        GaussianModel.from_ply(path)
    with pytest.raises(FileNotFoundError):
        GaussianModel.from_ply(tmp_path / "nope.ply")


def test_activations():
    m = random_model(5)
    assert torch.allclose(m.scales, m.params["log_scales"].exp())
    assert torch.allclose(m.quats.norm(dim=-1), torch.ones(5))
    assert torch.allclose(m.opacities, torch.sigmoid(m.params["opacity_logits"]))
    assert math.isclose(SH_C0, 0.5 / math.sqrt(math.pi))
