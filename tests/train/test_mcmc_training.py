"""`--strategy mcmc` through the training loop: the cap holds, the L1 terms act, the CLI works
(resume: tests/train/test_loop.py)."""

from __future__ import annotations

import json

import pytest
import torch

from sharpsplat.config import load_config
from sharpsplat.gaussians.mcmc import MCMCStrategy
from sharpsplat.train.loop import Trainer, train

from .conftest import make_scene, write_colmap_text
from .test_loop import final_params, read_jsonl, small_config


def mcmc_config(out, **kw):
    cfg = small_config(out, iterations=30, strategy="mcmc", seed=2, **kw)
    cfg.mcmc.start_iter = 4
    cfg.mcmc.every = 5
    cfg.mcmc.stop_iter = 25
    cfg.mcmc.cap_max = 70  # the tiny scene starts with 60 points
    cfg.mcmc.growth_factor = 1.1
    return cfg


def test_mcmc_grows_to_its_cap_and_regularises(tiny_scene, tmp_path):
    cfg = mcmc_config(tmp_path / "run")
    tr = Trainer(cfg, tiny_scene)
    assert isinstance(tr.strategy, MCMCStrategy)
    tr.run()
    counts = [m["num_gaussians"] for m in read_jsonl(tmp_path / "run" / "metrics.jsonl")]
    # 60 points, x1.1 at step 5 (logged first), then capped; never pruned.
    assert counts[0] == 66 and max(counts) == 70 and counts == sorted(counts)
    assert load_config(tmp_path / "run" / "config.json").strategy == "mcmc"
    # The L1 terms reach the loss: with them off the same run ends elsewhere.
    off = mcmc_config(tmp_path / "off")
    off.mcmc.opacity_reg = off.mcmc.scale_reg = 0.0
    train(off, tiny_scene)
    a, b = final_params(tmp_path / "run"), final_params(tmp_path / "off")
    assert not torch.equal(a["opacity_logits"], b["opacity_logits"])


def test_cli_strategy_flag_and_mcmc_options(tmp_path, capsys):
    from sharpsplat.cli import main

    data = tmp_path / "data"
    write_colmap_text(make_scene(data), data)
    run = tmp_path / "run"
    argv = ["train", str(data), "--out", str(run), "--lambda-edge", "0", "--iterations", "4"]
    argv += ["--strategy", "mcmc", "--mcmc-cap-max", "500", "--no-progress"]
    assert main(argv) == 0
    saved = json.loads((run / "config.json").read_text())
    assert saved["strategy"] == "mcmc" and saved["mcmc"]["cap_max"] == 500
    with pytest.raises(SystemExit):  # argparse refuses it
        main([*argv[:-5], "--strategy", "magic"])
    assert "invalid choice" in capsys.readouterr().err
