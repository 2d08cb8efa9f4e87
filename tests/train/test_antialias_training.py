"""Training with ``antialias="mip"``: the 3D filter follows the Gaussians, a resumed run is
bitwise the uninterrupted one, and the PLY (filter baked in) evaluates as trained."""

from __future__ import annotations

import json

import pytest
import torch

from sharpsplat.evaluate.evaluate import evaluate_run
from sharpsplat.gaussians import filter3d
from sharpsplat.gaussians.model import GaussianModel
from sharpsplat.train import checkpoint as ckpt
from sharpsplat.train.loop import Trainer, train

from .conftest import make_scene, write_colmap_text
from .test_loop import assert_resume_exact, final_params, read_jsonl, small_config


@pytest.mark.parametrize("strategy", ["default", "mcmc"])
def test_resume_with_mip_matches_an_uninterrupted_run(tiny_scene, tmp_path, monkeypatch, strategy):
    # Refresh the filter every 7 steps (not only on densification), so the checkpoint at 15
    # holds a filter computed at step 14: recomputing it at resume would not be bitwise.
    monkeypatch.setattr(filter3d, "UPDATE_EVERY", 7)

    def config(out):
        cfg = small_config(out, iterations=30, random_background=True, seed=3, antialias="mip")
        cfg.backend, cfg.strategy = "cpu", strategy
        cfg.densify.start_iter = cfg.mcmc.start_iter = 5
        cfg.densify.stop_iter = cfg.mcmc.stop_iter = 25
        cfg.mcmc.every, cfg.mcmc.growth_factor = 10, 1.1
        return cfg

    full, part = assert_resume_exact(config, tiny_scene, tmp_path)
    a = final_params(full)
    fa = ckpt.load_checkpoint(ckpt.latest_checkpoint(full))["filter3d"]
    fb = ckpt.load_checkpoint(ckpt.latest_checkpoint(part))["filter3d"]
    assert torch.equal(fa, fb) and fa.shape[0] == a["means"].shape[0]
    # ... and the filter changes the run (it is not a no-op).
    plain = config(tmp_path / "plain")
    plain.antialias = "none"
    assert not torch.equal(final_params(train(plain, tiny_scene))["means"], a["means"])


def test_filter_follows_densification(tiny_scene, tmp_path):
    cfg = small_config(tmp_path / "run", iterations=12, antialias="mip")
    cfg.densify.start_iter, cfg.densify.every, cfg.densify.stop_iter = 5, 5, 12
    tr = Trainer(cfg, tiny_scene)
    assert tr.filter3d is not None and tr.filter3d.shape == (tr.model.num_gaussians,)
    counts = [tr.model.num_gaussians]
    for step in range(1, 13):
        report = tr.step(step)["densify"]
        counts.append(tr.model.num_gaussians)
        assert tr.filter3d.shape == (tr.model.num_gaussians,)
        if report:  # refreshed right after each densification (in between: kept)
            assert torch.equal(tr.filter3d, filter3d.update_filter3d(tr.model, tr.views))
    assert len(set(counts)) > 1  # densification changed the count, and the filter kept up
    assert Trainer(small_config(tmp_path / "none", iterations=2), tiny_scene).filter3d is None


def test_ply_holds_the_filtered_model_and_eval_renders_as_trained(tmp_path):
    data = tmp_path / "data"
    write_colmap_text(make_scene(data), data)
    cfg = small_config(tmp_path / "run", iterations=12, antialias="mip")
    cfg.data = str(data)
    run = train(cfg)
    state = ckpt.load_checkpoint(ckpt.latest_checkpoint(run))
    model = GaussianModel(state["model"]["params"], state["model"]["sh_degree"])
    baked = filter3d.baked_model(model, state["filter3d"])
    ply = GaussianModel.from_ply(run / "point_cloud" / "iteration_12" / "point_cloud.ply")
    for k in ("means", "quats", "sh_dc"):
        assert torch.equal(ply.params[k], model.params[k]), k
    for k in ("log_scales", "opacity_logits"):  # the filter, baked in
        assert torch.equal(ply.params[k], baked.params[k]), k
        assert not torch.equal(ply.params[k], model.params[k]), k
    # `sharpsplat eval` of the run renders the PLY with the run's 2D Mip filter: the same
    # test PSNR as the loop's own evaluation.
    loop_psnr = read_jsonl(run / "eval.jsonl")[-1]["test_psnr"]
    res = evaluate_run(run, lpips=False, save_renders=False, backend="cpu")
    assert res.info["antialias"] == "mip"
    assert res.mean["psnr"] == pytest.approx(loop_psnr, abs=1e-3)
    assert json.loads((run / "config.json").read_text())["antialias"] == "mip"
