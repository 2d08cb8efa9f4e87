"""Optional TensorBoard logging: the event files hold the same numbers as metrics.jsonl."""

from __future__ import annotations

import builtins

import pytest

from sharpsplat.train.loop import train

from .test_loop import build_edge_cache, read_jsonl, small_config


def read_scalars(run_dir) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir / "tensorboard"))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_tensorboard_events_match_the_metrics_file(tiny_scene, tmp_path):
    pytest.importorskip("tensorboard")
    cache = build_edge_cache(tiny_scene, tmp_path / "edges")
    cfg = small_config(tmp_path / "run", iterations=12, eval_at=(8,), edges=str(cache))
    cfg.loss.lambda_edge = 0.05
    cfg.log_every = 4
    cfg.tensorboard = True
    run = train(cfg, tiny_scene)

    scalars = read_scalars(run)
    metrics = read_jsonl(run / "metrics.jsonl")
    for key in ("loss", "l1", "ssim", "edge", "psnr", "num_gaussians"):
        logged = scalars[f"train/{key}"]
        assert [s for s, _ in logged] == [4, 8, 12]
        # Event files store float32.
        assert [v for _, v in logged] == pytest.approx([m[key] for m in metrics], rel=1e-6)
    evals = read_jsonl(run / "eval.jsonl")
    assert [s for s, _ in scalars["test/psnr"]] == [8, 12]
    assert [v for _, v in scalars["test/psnr"]] == pytest.approx(
        [e["test_psnr"] for e in evals], rel=1e-6
    )


def test_tensorboard_missing_warns_and_trains_on(tiny_scene, tmp_path, monkeypatch):
    real_import = builtins.__import__

    def no_tensorboard(name, *args, **kwargs):
        if name.startswith("torch.utils.tensorboard") or name.startswith("tensorboard"):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_tensorboard)
    cfg = small_config(tmp_path / "run", iterations=4, tensorboard=True)
    with pytest.warns(UserWarning, match="tensorboard is not installed"):
        run = train(cfg, tiny_scene)
    assert not (run / "tensorboard").exists()
    assert read_jsonl(run / "metrics.jsonl")[-1]["step"] == 4
