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


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("meshcli")
    data, run = root / "town", root / "run"
    town = ["town", str(data), "--views", "12", "--width", "64", "--height", "48", "--quiet"]
    assert main([*town, "--workers", "1", "--samples", "1"]) == 0
    assert (data / "gt_mesh.ply").is_file()
    train = ["train", str(data), "--out", str(run), "--lambda-edge", "0", "--iterations", "100"]
    assert main([*train, "--eval-at", "100", "--no-progress", "--backend", "cpu"]) == 0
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
