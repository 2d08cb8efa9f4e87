"""Training configuration: every default of the trainer in one readable place.

The numbers follow the Inria 3DGS reference (``arguments/__init__.py`` of
graphdeco-inria/gaussian-splatting) unless a comment says otherwise; docs/training.md explains
each choice. A run saves its full config as ``config.json``; :func:`load_config` reads it back.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sharpsplat.atomic import atomic_write_text


@dataclass
class OptimConfig:
    """Adam learning rates, one per parameter (Inria defaults)."""

    means_lr_init: float = 1.6e-4  # times the scene extent; decays exponentially ...
    means_lr_final: float = 1.6e-6  # ... to this (times extent) at the last iteration
    sh_dc_lr: float = 2.5e-3
    sh_rest_lr: float = 2.5e-3 / 20.0  # view-dependent colour learns 20x slower
    # Inria's current release uses 0.025; older releases (and the paper) 0.05. We take 0.025:
    # with opacity resets it recovers fast enough and is steadier on few views.
    opacity_lr: float = 0.025
    scaling_lr: float = 5e-3
    rotation_lr: float = 1e-3
    adam_eps: float = 1e-15  # Inria/gsplat: tiny eps so rarely-seen Gaussians still move


@dataclass
class DensifyConfig:
    """Adaptive density control (clone / split / prune / opacity reset), Inria defaults."""

    start_iter: int = 500  # first densification happens after this iteration
    stop_iter: int | None = None  # None = half the run, at most 15000 (Inria: 15000 of 30000)
    every: int = 100
    # Threshold on the average view-space gradient norm of the 2D means, in NDC units
    # (pixel gradient times (W/2, H/2), as Inria and gsplat measure it).
    grad_threshold: float = 2e-4
    percent_dense: float = 0.01  # clone if max scale <= this * extent, else split
    split_samples: int = 2
    opacity_reset_every: int = 3000
    reset_opacity_value: float = 0.01  # = 2 * prune_opacity, as gsplat
    prune_opacity: float = 0.005
    prune_world_size: float = 0.1  # prune max scale > this * extent, after the first reset
    max_gaussians: int | None = None  # optional cap: no growth beyond this count

    def resolved_stop_iter(self, iterations: int) -> int:
        """Last iteration at which densification may happen."""
        if self.stop_iter is not None:
            return self.stop_iter
        return min(15000, iterations // 2)


@dataclass
class LossConfig:
    """loss = (1 - lambda_ssim) L1 + lambda_ssim (1 - SSIM) + lambda_edge L_edge."""

    lambda_ssim: float = 0.2
    # The paper sweeps 0.001-0.1. Both edge maps live in [0, 1] and are sparse, so L_edge is
    # ~0.05-0.15 where L1 is ~0.02-0.1 late in training: 0.01 makes the edge term a few per
    # cent of the loss -- enough to sharpen facade edges without fighting the photometric fit.
    lambda_edge: float = 0.01
    edge_start_iter: int = 0  # the edge term is added from this iteration on
    ssim_window: int = 11  # Gaussian window, sigma 1.5 (fixed, as in 3DGS)


@dataclass
class InitConfig:
    """How the Gaussians start."""

    opacity: float = 0.1
    # Only used when the scene has no points: this many random points inside the cameras'
    # view frusta, with a warning.
    random_points: int = 20000
    ply: str | None = None  # start from a PLY (e.g. trained elsewhere) instead of the points


@dataclass
class TrainConfig:
    """Everything a training run needs; saved as ``config.json`` in the run folder."""

    data: str = ""  # dataset folder (DATA/images, DATA/sparse/0)
    edges: str | None = None  # edge cache folder; required when loss.lambda_edge > 0
    out: str = "runs/run"  # run folder
    downscale: int = 1
    test_every: int = 8
    iterations: int = 15000
    eval_at: tuple[int, ...] = (7000, 15000)  # save PLY + checkpoint + test PSNR; the
    # final iteration is always saved too
    sh_degree: int = 3  # maximum SH degree ...
    sh_degree_every: int = 1000  # ... raised by one every this many iterations
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)  # RGB in [0, 1]
    random_background: bool = False  # a fresh random colour each step (Inria --random_background)
    seed: int = 0
    backend: str = "auto"  # rasterizer backend: auto | cpu | cuda | reference
    device: str = "auto"  # auto = cuda when the backend is cuda/auto and a GPU exists
    log_every: int = 10  # metrics.jsonl / progress bar update interval
    checkpoint_every: int = 1000
    keep_checkpoints: int = 2  # periodic checkpoints kept (evaluation ones are always kept)
    tensorboard: bool = False  # also log to TensorBoard (only if it is installed)
    progress: bool = True  # tqdm progress bar
    resume: str | None = None  # run folder to continue from its last checkpoint
    optim: OptimConfig = field(default_factory=OptimConfig)
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    init: InitConfig = field(default_factory=InitConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error (a typo must not pass)."""
        return _from_dict(cls, d)

    def save(self, path: str | os.PathLike) -> None:
        """Write as JSON, atomically."""
        atomic_write_text(Path(path), json.dumps(self.to_dict(), indent=2) + "\n")


def load_config(path: str | os.PathLike) -> TrainConfig:
    """Read a ``config.json`` written by :meth:`TrainConfig.save`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no training config at {path}")
    return TrainConfig.from_dict(json.loads(path.read_text()))


def _from_dict(cls: type, d: dict[str, Any]) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(fields)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys: {sorted(unknown)}")
    kwargs = {}
    for name, value in d.items():
        default = getattr(cls(), name)
        if dataclasses.is_dataclass(default):
            value = _from_dict(type(default), value)
        elif isinstance(default, tuple):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)
