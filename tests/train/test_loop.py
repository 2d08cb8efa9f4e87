"""The training loop end to end on a tiny synthetic scene (rendered with the C++ backend)."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest
import torch

from sharpsplat.config import TrainConfig, load_config
from sharpsplat.gaussians.model import GaussianModel
from sharpsplat.train import checkpoint as ckpt
from sharpsplat.train.loop import Trainer, TrainingInterrupted, train
from sharpsplat.train.view_data import CompactViews

from .conftest import make_scene, write_colmap_text


def small_config(out: Path, iterations: int = 40, **kw) -> TrainConfig:
    base = dict(
        eval_at=(),
        backend="auto",
        progress=False,
        log_every=5,
        checkpoint_every=0,
        sh_degree_every=10,
    )
    cfg = TrainConfig(out=str(out), iterations=iterations, **{**base, **kw})
    cfg.loss.lambda_edge = 0.0
    cfg.densify.start_iter = 10
    cfg.densify.every = 10
    cfg.densify.stop_iter = 25
    # Learning rates for a 40-step run (the defaults are tuned for 15000 steps).
    cfg.optim.sh_dc_lr = 0.05
    cfg.optim.means_lr_init, cfg.optim.means_lr_final = 1.6e-3, 1.6e-4
    cfg.optim.opacity_lr = 0.05
    cfg.optim.scaling_lr = 0.02
    return cfg


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def final_params(run: Path) -> dict[str, torch.Tensor]:
    return ckpt.load_checkpoint(ckpt.latest_checkpoint(run))["model"]["params"]


def assert_resume_exact(config, scene, root: Path, stop_after: int = 15) -> tuple[Path, Path]:
    """Train ``config(folder)`` straight through and in two parts (stopped after
    ``stop_after``, then resumed); assert the final parameters are bitwise equal. Returns the
    (uninterrupted, resumed) run folders for further checks."""
    full = train(config(root / "full"), scene)
    part = train(config(root / "part"), scene, stop_after=stop_after)
    assert ckpt.latest_checkpoint(part).name == f"step_{stop_after:06d}.pt"
    resumed = config(root / "ignored")
    resumed.resume = str(part)
    train(resumed, scene)
    a, b = final_params(full), final_params(part)
    assert a["means"].shape == b["means"].shape
    for k in a:
        assert torch.equal(a[k], b[k]), k
    return full, part


def test_training_fits_and_writes_the_run_folder(tiny_scene, tmp_path):
    cfg = small_config(tmp_path / "run", iterations=40, eval_at=(30,))
    run = train(cfg, tiny_scene)
    metrics = read_jsonl(run / "metrics.jsonl")
    assert [m["step"] for m in metrics] == list(range(5, 41, 5))
    keys = {"step", "loss", "l1", "ssim", "psnr", "num_gaussians", "it_per_s"}
    # Plain 3DGS (lambda_edge = 0) runs no edge term and logs none.
    assert keys <= set(metrics[0]) and "edge" not in metrics[0]
    assert metrics[-1]["psnr"] > metrics[0]["psnr"] + 1.0
    assert metrics[-1]["loss"] < 0.85 * metrics[0]["loss"]
    assert metrics[-1]["num_gaussians"] != 60  # densification acted
    assert load_config(run / "config.json") == cfg
    evals = read_jsonl(run / "eval.jsonl")
    assert [e["step"] for e in evals] == [30, 40]  # eval_at plus the final step
    assert evals[-1]["test_psnr"] > 10 and list(evals[-1]["views"]) == ["004.png"]
    for step in (30, 40):
        ply = run / "point_cloud" / f"iteration_{step}" / "point_cloud.ply"
        assert ply.is_file()
        assert ckpt.checkpoint_path(run, step).is_file()
    model = GaussianModel.from_ply(run / "point_cloud" / "iteration_40" / "point_cloud.ply")
    assert model.num_gaussians == metrics[-1]["num_gaussians"]
    assert torch.equal(model.params["means"], final_params(run)["means"])


@pytest.mark.parametrize(
    ("backend", "strategy"), [("reference", "default"), ("cpu", "default"), ("cpu", "mcmc")]
)
def test_resume_matches_an_uninterrupted_run(tiny_scene, tmp_path, backend, strategy):
    def config(out):
        cfg = small_config(out, iterations=30, random_background=True, seed=3)
        cfg.backend = backend
        cfg.strategy = strategy
        cfg.densify.start_iter = cfg.mcmc.start_iter = 5
        # refinements at 10 (before the stop) and 20 (after it)
        cfg.densify.stop_iter = cfg.mcmc.stop_iter = 25
        cfg.mcmc.every, cfg.mcmc.growth_factor = 10, 1.1  # MCMC: relocation, growth, noise
        return cfg

    full, part = assert_resume_exact(config, tiny_scene, tmp_path)
    # The metrics log has each step once.
    steps = [m["step"] for m in read_jsonl(part / "metrics.jsonl")]
    assert steps == [m["step"] for m in read_jsonl(full / "metrics.jsonl")]


def test_sigterm_saves_a_checkpoint_and_resumes(tiny_scene, tmp_path, monkeypatch):
    real_step = Trainer.step

    def step(self, i, timings=None):
        out = real_step(self, i, timings)
        if i == 7:
            os.kill(os.getpid(), signal.SIGTERM)
        return out

    monkeypatch.setattr(Trainer, "step", step)
    cfg = small_config(tmp_path / "run", iterations=12)
    with pytest.raises(TrainingInterrupted) as info:
        train(cfg, tiny_scene)
    assert info.value.step == 7 and "--resume" in str(info.value)
    assert ckpt.latest_checkpoint(tmp_path / "run").name == "step_000007.pt"
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handler restored
    cfg.resume = str(tmp_path / "run")
    train(cfg, tiny_scene)
    assert read_jsonl(tmp_path / "run" / "metrics.jsonl")[-1]["step"] == 12


def build_edge_cache(scene, out: Path) -> Path:
    from sharpsplat.edges.cache import build_cache
    from sharpsplat.edges.masks import NoMasks

    build_cache(scene.train, NoMasks(), out, previews=False, progress=False)
    return out


def test_edge_loss_is_used_from_its_start_iteration(tiny_scene, tmp_path):
    cache = build_edge_cache(tiny_scene, tmp_path / "edges")
    cfg = small_config(tmp_path / "sharp", iterations=10, edges=str(cache))
    cfg.loss.lambda_edge = 0.1
    cfg.loss.edge_start_iter = 6
    cfg.log_every = 1
    train(cfg, tiny_scene)
    edge = [m["edge"] for m in read_jsonl(tmp_path / "sharp" / "metrics.jsonl")]
    assert edge[:5] == [None] * 5 and all(e is not None and e > 0 for e in edge[5:])
    base = small_config(tmp_path / "base", iterations=10)
    train(base, tiny_scene)
    # Identical until step 5, different after: the term really reaches the parameters.
    a = final_params(tmp_path / "sharp")["means"]
    b = final_params(tmp_path / "base")["means"]
    assert a.shape == b.shape and not torch.allclose(a, b)


def test_edge_aware_densification_grows_more_gaussians_without_an_edge_loss(tiny_scene, tmp_path):
    cache = build_edge_cache(tiny_scene, tmp_path / "edges")
    cfg = small_config(tmp_path / "dens", iterations=30, edges=str(cache))
    cfg.loss.edge_densify = 50.0  # strong, so the tiny scene's counts must differ
    # above every unweighted statistic of this scene (max ~0.009), below the weighted (~0.1)
    cfg.densify.grad_threshold = 0.02
    cfg.log_every = 1
    train(cfg, tiny_scene)
    assert all(m.get("edge") is None for m in read_jsonl(tmp_path / "dens" / "metrics.jsonl"))
    base = small_config(tmp_path / "base", iterations=30)
    base.densify.grad_threshold = 0.02
    train(base, tiny_scene)
    n = final_params(tmp_path / "dens")["means"].shape[0]
    n_base = final_params(tmp_path / "base")["means"].shape[0]
    assert n > n_base


def test_edge_cache_problems_are_clear_errors(tiny_scene, tmp_path):
    cfg = small_config(tmp_path / "r1", iterations=2)
    cfg.loss.lambda_edge = 0.01
    with pytest.raises(ValueError, match="no edge cache"):
        Trainer(cfg, tiny_scene)
    cfg.edges = str(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="edge cache"):
        Trainer(cfg, tiny_scene)
    partial = tiny_scene.__class__(**{**tiny_scene.__dict__, "train": tiny_scene.train[:2]})
    cfg.edges = str(build_edge_cache(partial, tmp_path / "partial"))
    with pytest.raises(ValueError, match="missing: 002.png, 003.png"):
        Trainer(cfg, tiny_scene)
    small = make_scene(tmp_path / "small", width=20, height=15)
    cfg.edges = str(build_edge_cache(small, tmp_path / "small_edges"))
    with pytest.raises(ValueError, match="another resolution"):
        Trainer(cfg, tiny_scene)


def test_divergence_stops_with_the_last_good_checkpoint(tiny_scene, tmp_path):
    cfg = small_config(tmp_path / "run", iterations=20)
    train(cfg, tiny_scene, stop_after=5)
    cfg.resume = str(tmp_path / "run")
    tr = Trainer(cfg, tiny_scene)
    with torch.no_grad():
        tr.model.params["log_scales"][3] = float("nan")
    with pytest.raises(RuntimeError, match=r"diverged at step 6.*log_scales.*step_000005\.pt"):
        tr.run()
    assert ckpt.latest_checkpoint(tmp_path / "run").name == "step_000005.pt"
    tr = Trainer(cfg, tiny_scene)  # the kept checkpoint is intact
    nan = torch.full_like(tr.images.get(0), float("nan"))
    tr.images = CompactViews([nan] * len(tr.images), [1.0] * len(tr.images))
    with pytest.raises(RuntimeError, match="diverged at step 6.*the loss is nan"):
        tr.run()


def test_a_long_window_on_few_views_gets_one_note(tiny_scene, tmp_path, capsys):
    cfg = small_config(tmp_path / "run", iterations=7000)
    cfg.densify.stop_iter = None  # the default window: half the run
    Trainer(cfg, tiny_scene)
    err = capsys.readouterr().err
    assert err.count("sharpsplat: note: densification runs from step 10 to 3500") == 1
    chosen = small_config(tmp_path / "run2", iterations=7000)
    chosen.densify.stop_iter, chosen.densify.stop_epochs = None, 55.0  # the user's window
    Trainer(chosen, tiny_scene)
    assert "densification runs" not in capsys.readouterr().err


def test_a_window_in_passes_trains_as_the_same_window_in_steps(tiny_scene, tmp_path):
    """stop_epochs only moves where the window ends: ending it at step 22 (3 passes over the
    4 training views after step 10) or at 25 leaves the same refinements (step 20), so the
    runs are bitwise equal -- what makes the protocol's stop_iter runs stand for it."""
    steps = small_config(tmp_path / "steps", iterations=80)  # stop_iter 25
    passes = small_config(tmp_path / "passes", iterations=80)
    passes.densify.stop_iter, passes.densify.stop_epochs = None, 3.0  # before half the run
    probe = small_config(tmp_path / "probe", iterations=80)
    probe.densify = passes.densify
    assert Trainer(probe, tiny_scene).strategy.stop_iter == 22  # 4 training views
    a, b = final_params(train(steps, tiny_scene)), final_params(train(passes, tiny_scene))
    for k in a:
        assert torch.equal(a[k], b[k]), k
    longer = small_config(tmp_path / "longer", iterations=80)
    longer.densify.stop_iter, longer.densify.stop_epochs = None, 6.0  # to 34: refines at 30 too
    c = final_params(train(longer, tiny_scene))
    assert any(not torch.equal(a[k], c[k]) for k in a)  # ... and a window that differs differs


def test_refuses_to_overwrite_a_run(tiny_scene, tmp_path):
    cfg = small_config(tmp_path / "run", iterations=2)
    train(cfg, tiny_scene)
    with pytest.raises(ValueError, match="already holds a run"):
        train(cfg, tiny_scene)


def test_cli_train_and_resume(tmp_path, capsys):
    from sharpsplat.cli import main

    data = tmp_path / "data"
    write_colmap_text(make_scene(data), data)
    run = tmp_path / "run"
    common = ["--backend", "auto", "--no-progress", "--log-every", "2"]
    args = ["train", str(data), "--out", str(run), "--lambda-edge", "0", "--iterations", "6"]
    assert main([*args, "--eval-at", "4", *common]) == 0
    assert "test PSNR" in capsys.readouterr().out
    assert (run / "point_cloud" / "iteration_4" / "point_cloud.ply").is_file()
    assert main(["train", "--resume", str(run), "--iterations", "8", *common]) == 0
    assert read_jsonl(run / "metrics.jsonl")[-1]["step"] == 8
    assert load_config(run / "config.json").iterations == 8
    assert main(["train", str(data), "--out", str(tmp_path / "r2"), *common]) == 1
    assert "needs an edge cache" in capsys.readouterr().err
    # Fine-tune from a PLY (e.g. one trained elsewhere).
    ply = run / "point_cloud" / "iteration_8" / "point_cloud.ply"
    args = ["train", str(data), "--out", str(tmp_path / "ft"), "--edge-weight", "0"]  # old name
    assert main([*args, "--iterations", "2", "--init-ply", str(ply), *common]) == 0
    assert read_jsonl(tmp_path / "ft" / "metrics.jsonl")[0]["num_gaussians"] == (
        GaussianModel.from_ply(ply).num_gaussians
    )


def test_last_logged_step_reads_the_tail_and_skips_a_torn_line(tmp_path):
    from sharpsplat.train.loop import last_logged_step

    assert last_logged_step(tmp_path) == 0  # no metrics.jsonl yet
    lines = [json.dumps({"step": s, "loss": 0.1, "pad": "x" * 200}) for s in range(1, 101)]
    (tmp_path / "metrics.jsonl").write_text("\n".join(lines) + '\n{"step": 10')  # killed mid-write
    assert last_logged_step(tmp_path) == 100  # > 8 KiB: found in the tail
    (tmp_path / "metrics.jsonl").write_text(lines[0] + "\n" + "x" * 20000)  # a tail of garbage
    assert last_logged_step(tmp_path) == 1  # falls back to the whole file
