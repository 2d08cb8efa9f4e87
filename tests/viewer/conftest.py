"""Fixtures of the viewer tests: a tiny trained run (through the CLI) and synthetic run folders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sharpsplat import cli
from sharpsplat.config import TrainConfig
from sharpsplat.gaussians.ply import write_gaussian_ply


def random_gaussians(n: int = 500, seed: int = 0, spread: float = 5.0, degree: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    k = (degree + 1) ** 2 - 1
    return {
        "means": rng.uniform(-spread, spread, (n, 3)).astype(np.float32),
        "sh_dc": rng.uniform(-1.5, 1.5, (n, 1, 3)).astype(np.float32),
        "sh_rest": rng.uniform(-0.3, 0.3, (n, k, 3)).astype(np.float32),
        "opacity_logits": rng.uniform(-4, 4, n).astype(np.float32),
        "log_scales": rng.uniform(-4, 0, (n, 3)).astype(np.float32),
        "quats": rng.normal(0, 1, (n, 4)).astype(np.float32),
    }


def make_run(folder: Path, *, data: str | None = None, iteration: int = 7, **kw) -> Path:
    """A run folder: point_cloud/iteration_<N>/point_cloud.ply (+ config.json naming ``data``)."""
    g = random_gaussians(**kw)
    ply = folder / "point_cloud" / f"iteration_{iteration}" / "point_cloud.ply"
    ply.parent.mkdir(parents=True)
    write_gaussian_ply(ply, **g)
    if data is not None:
        TrainConfig(data=data, out=str(folder)).save(folder / "config.json")
    return folder


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 12-view 64x48 town trained 100 steps through the CLI (about 10 s on 2 cores)."""
    root = tmp_path_factory.mktemp("viewer_run")
    data, run = root / "town", root / "run"
    town = ["town", str(data), "--views", "12", "--width", "64", "--height", "48", "--quiet"]
    assert cli.main(town) == 0
    train = [
        "train", str(data), "--out", str(run), "--iterations", "100", "--eval-at", "100",
        "--lambda-edge", "0", "--no-progress",
    ]  # fmt: skip
    assert cli.main(train) == 0
    return run
