"""benchmarks/sh_degrees.py on a tiny trained town: it scores as training's evaluation does,
and its degrees differ only through the SH bands."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from sharpsplat.config import load_config
from sharpsplat.gaussians.model import GaussianModel
from sharpsplat.scene.loader import load_image, load_scene
from tests.conftest import load_benchmark, train_tiny_town


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    return train_tiny_town(tmp_path_factory.mktemp("shdeg"), 90, "--sh-degree-every", "20")


def test_the_models_own_degree_scores_as_training_evaluated_it(tiny_run):
    sh = load_benchmark("sh_degrees")
    table = sh.run_table(tiny_run, [90])["90"]
    assert set(table) == {f"{s}_deg{d}" for s in ("test", "train") for d in range(4)}
    logged = json.loads((tiny_run / "eval.jsonl").read_text().splitlines()[-1])
    assert logged["step"] == 90
    assert table["test_deg3"] == pytest.approx(logged["test_psnr"], abs=1e-4)
    # the bands trained for 30 steps at degree 3: dropping them changes the training fit
    assert table["train_deg0"] != table["train_deg3"]


def test_without_bands_every_degree_scores_the_same(tiny_run, tmp_path):
    sh = load_benchmark("sh_degrees")
    model = GaussianModel.from_ply(tiny_run / "point_cloud" / "iteration_90" / "point_cloud.ply")
    rest = model.params["sh_rest"]
    with_bands = float(rest.detach().abs().max())
    with torch.no_grad():
        rest.zero_()
    cfg = load_config(tiny_run / "config.json")
    scene = load_scene(cfg.data, downscale=cfg.downscale, test_every=cfg.test_every)
    photos = {v.name: torch.from_numpy(load_image(v)) for v in scene.test}
    scores = [sh.mean_psnr(model, scene.test, photos, d, cfg.alpha_max) for d in range(4)]
    assert with_bands > 0 and max(scores) - min(scores) < 1e-5


def test_a_missing_iteration_is_one_line(tiny_run):
    sh = load_benchmark("sh_degrees")
    with pytest.raises(SystemExit, match="no model at iteration 7000"):
        sh.run_table(tiny_run, [7000])
