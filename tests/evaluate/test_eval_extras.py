"""`sharpsplat eval` / evaluate_run with the covisible metrics and held-out L_edge: defaults
(the run's training views and edge cache), the switches, and the extra line printed."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from sharpsplat import cli
from sharpsplat.config import TrainConfig
from sharpsplat.evaluate.cli_eval import format_extras
from sharpsplat.evaluate.evaluate import evaluate_run
from sharpsplat.gaussians.model import GaussianModel
from tests.train.conftest import make_scene, write_colmap_text

EXTRA = ("covisible", "psnr_covisible", "ssim_covisible", "edge_psnr_covisible")


@pytest.fixture
def run_folder(tmp_path: Path) -> tuple[Path, Path]:
    """A run folder (config naming an all-view edge cache, one PLY) on a tiny COLMAP scene."""
    from sharpsplat.edges.cache import build_cache
    from sharpsplat.edges.masks import NoMasks
    from sharpsplat.scene import load_scene

    data = tmp_path / "data"
    scene = make_scene(data, n_views=6)
    write_colmap_text(scene, data)
    loaded = load_scene(data, test_every=3)
    assert loaded.train and loaded.test
    cache = tmp_path / "edges"
    build_cache(loaded.views, NoMasks(), cache, previews=False, progress=False)
    run = tmp_path / "run"
    cfg = TrainConfig(data=str(data), out=str(run), edges=str(cache), test_every=3)
    run.mkdir()
    cfg.save(run / "config.json")
    model = GaussianModel.from_points(scene.points, np.full((len(scene.points), 3), 0.5))
    model.save_ply(run / "point_cloud" / "iteration_5" / "point_cloud.ply")
    return run, cache


def test_eval_prints_and_saves_the_extras(run_folder, capsys):
    run, cache = run_folder
    assert cli.main(["eval", str(run), "--no-lpips"]) == 0
    printed = capsys.readouterr().out
    line = next(s for s in printed.splitlines() if "covisible pixels" in s)
    assert "PSNR" in line and "SSIM" in line and "Edge PSNR" in line and "L_edge" in line
    out = run / "eval" / "iteration_5"
    data = json.loads((out / "metrics.json").read_text())
    assert all(k in data["mean"] for k in (*EXTRA, "edge_loss"))
    assert data["info"]["edges"] == str(cache)  # the run's own cache, by default
    assert data["info"]["covisibility"]["min_views"] == 2
    stems = {Path(r["name"]).stem for r in data["per_image"]}
    assert {p.stem for p in (out / "covisible").glob("*.png")} == stems
    assert data["mean"]["edge_loss"] > 0
    header = (out / "metrics.csv").read_text().splitlines()[0]
    assert "psnr_covisible" in header and "edge_loss" in header


def test_eval_switches(run_folder, capsys, tmp_path):
    run, cache = run_folder
    argv = ["eval", str(run), "--no-lpips", "--no-covisibility", "--no-renders"]
    assert cli.main([*argv, "--out", str(tmp_path / "e")]) == 0
    printed = capsys.readouterr().out
    assert "covisible" not in printed and "L_edge" in printed
    res = evaluate_run(
        run, lpips=False, edges=False, covisibility=False, save_renders=False, out=tmp_path / "f"
    )
    assert not any(k in res.mean for k in (*EXTRA, "edge_loss"))
    assert res.info["edges"] is None and res.info["covisibility"] is None
    with pytest.raises(FileNotFoundError, match="edge cache"):
        evaluate_run(run, lpips=False, edges=tmp_path / "nowhere", out=tmp_path / "g")


def test_format_extras():
    assert format_extras({"psnr": 20.0}) is None
    line = format_extras(
        {
            "covisible": 0.5,
            "psnr_covisible": 21.234,
            "ssim_covisible": 0.81234,
            "edge_psnr_covisible": math.nan,
            "edge_loss": 0.04321,
        }
    )
    assert line == (
        "covisible pixels (50.0 %): PSNR 21.23  SSIM 0.8123  Edge PSNR –    L_edge 0.0432"
    )
    assert format_extras({"edge_loss": 0.1}) == "L_edge 0.1000"
