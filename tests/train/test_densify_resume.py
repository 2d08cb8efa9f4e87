"""Resume stays bitwise exact with the default strategy's floater and veil options on."""

from __future__ import annotations

import pytest

from .test_loop import assert_resume_exact, read_jsonl, small_config

OPTIONS = {
    "screen": dict(prune_screen_size=25.0, prune_large_after=0, split_screen_stop_iter=20),
    "opacity+near": dict(opacity_correction=True, prune_near_camera=6.0),
    "absgrad": dict(absgrad=True, absgrad_threshold=2e-4),
    "world-far": dict(prune_world_size_far=True, prune_large_after=0, prune_world_size=0.05),
}


@pytest.mark.parametrize("options", list(OPTIONS))
def test_resume_matches_an_uninterrupted_run_with_densify_options(tiny_scene, tmp_path, options):
    def config(out):
        cfg = small_config(out, iterations=30, random_background=True, seed=3)
        cfg.backend = "cpu"  # the backend that computes absgrad
        cfg.densify.start_iter = 5
        cfg.densify.stop_iter = 25  # refinements at 10 and 20; near-camera prunes go on
        for k, v in OPTIONS[options].items():
            setattr(cfg.densify, k, v)
        return cfg

    full, part = assert_resume_exact(config, tiny_scene, tmp_path)
    counts = [m["num_gaussians"] for m in read_jsonl(full / "metrics.jsonl")]
    assert counts[0] == 60 and len(set(counts)) > 1  # the options' densification acted
