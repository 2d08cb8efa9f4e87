"""`sharpsplat mesh` and `sharpsplat eval --mesh` end to end on a tiny trained town, and their
one-line errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from sharpsplat.cli import main
from sharpsplat.mesh.io import read_mesh
from tests.conftest import train_tiny_town


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    run = train_tiny_town(tmp_path_factory.mktemp("meshcli"), 100)
    assert (run.parent / "town" / "gt_mesh.ply").is_file()
    return run


def test_mesh_then_eval_mesh(tiny_run, capsys):
    out = tiny_run.parent / "m" / "mesh.glb"
    args = ["mesh", str(tiny_run), "--out", str(out), "--voxel", "0.5", "--decimate", "1000"]
    assert main([*args, "--quiet"]) == 0
    ply = out.with_suffix(".ply")
    assert out.is_file() and ply.is_file() and out.with_suffix(".json").is_file()
    v_glb, t_glb = read_mesh(out)
    v_ply, t_ply = read_mesh(ply)
    assert np.allclose(v_glb, v_ply, atol=1e-3) and (t_glb == t_ply).all()
    info = json.loads(out.with_suffix(".json").read_text())
    assert info["voxel"] == 0.5 and info["triangles"] == len(t_ply) <= info["triangles_fused"]
    assert main(["eval", str(tiny_run), "--mesh", str(ply)]) == 0
    text = capsys.readouterr().out
    assert "accuracy" in text and "F-score" in text
    res = json.loads((ply.parent / "mesh_metrics.json").read_text())
    for k in ("accuracy_mean", "completeness_mean", "chamfer", "normal_consistency"):
        assert res[k] is not None and math.isfinite(res[k]), k
    assert 0 <= res["fscore@" + f"{res['thresholds'][-1]:.4g}"] <= 1


def test_one_line_errors(tiny_run, tmp_path, capsys):
    assert main(["mesh", str(tmp_path / "nope")]) == 1
    assert "run folder" in capsys.readouterr().err
    empty = tmp_path / "empty_run"
    empty.mkdir()
    (empty / "config.json").write_text((tiny_run / "config.json").read_text())
    assert main(["mesh", str(empty)]) == 1
    err = capsys.readouterr().err
    assert "point_cloud" in err and len(err.strip().splitlines()) == 1
    assert main(["mesh", str(tiny_run), "--out", str(tmp_path / "m.stl")]) == 1
    err = capsys.readouterr().err
    assert "unknown mesh format '.stl'" in err and len(err.strip().splitlines()) == 1
    assert main(["eval", str(tiny_run), "--mesh", str(tmp_path / "none.ply")]) == 1
    assert "does not exist" in capsys.readouterr().err


def test_a_far_backdrop_leaves_the_mesh_alone(tiny_run, tmp_path):
    """Gaussians beyond the fused sphere (a far-field shell) are left out of the depth renders,
    so they cannot pull the expected depth of a half-opaque pixel back: the mesh is the same."""
    import shutil

    import torch

    from sharpsplat.gaussians.model import GaussianModel
    from sharpsplat.mesh.fusion import extract_run_mesh
    from sharpsplat.scene import load_scene

    run2 = tmp_path / "run"
    shutil.copytree(tiny_run, run2)
    ply = run2 / "point_cloud" / "iteration_100" / "point_cloud.ply"
    model = GaussianModel.from_ply(ply)
    scene = load_scene(json.loads((run2 / "config.json").read_text())["data"])
    centre = np.stack([v.camera_center for v in scene.train]).mean(0)
    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(300, 3, generator=g), dim=1)
    far = {k: v.detach()[:300].clone() for k, v in model.params.items()}
    far["means"] = torch.from_numpy(centre).float() + 3.0 * scene.extent * d
    far["log_scales"][:] = math.log(0.3 * scene.extent)  # big and opaque: it would show
    far["opacity_logits"][:] = 4.0
    both = {k: torch.cat([v.detach(), far[k]]) for k, v in model.params.items()}
    GaussianModel(both, model.sh_degree).save_ply(ply)
    a = extract_run_mesh(tiny_run, tmp_path / "a.ply", voxel=0.5).path
    b = extract_run_mesh(run2, tmp_path / "b.ply", voxel=0.5).path
    va, ta = read_mesh(a)
    vb, tb = read_mesh(b)
    # the same surface (Open3D's hashed grid may list the vertices in another order)
    assert len(va) > 0 and len(ta) == len(tb)
    assert np.array_equal(np.unique(va, axis=0), np.unique(vb, axis=0))
