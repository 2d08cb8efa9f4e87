"""`sharpsplat train DATA --edges CACHE --out RUN`: train 3DGS (+ the edge term).

The flags are generated from the config dataclasses (sharpsplat/options.py), so each default is
the one in sharpsplat/config.py; every flag defaults to None so that --resume can tell what the
user changed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sharpsplat.config import (
    AppearanceConfig,
    DensifyConfig,
    InitConfig,
    LossConfig,
    MCMCConfig,
    OptimConfig,
    TrainConfig,
    load_config,
)
from sharpsplat.options import add_options, apply_options

# (config field, its class, argument group title)
_GROUPS = (
    ("loss", LossConfig, "losses"),
    ("densify", DensifyConfig, "densification (--strategy default)"),
    ("mcmc", MCMCConfig, "MCMC densification (--strategy mcmc)"),
    ("optim", OptimConfig, "learning rates"),
    ("init", InitConfig, "initialisation"),
    ("appearance_settings", AppearanceConfig, "exposure compensation (--appearance affine)"),
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", nargs="?", metavar="DATA", help="dataset folder (images/ + sparse/0)")
    p.add_argument("--out", metavar="RUN", help="run folder to create")
    p.add_argument("--resume", metavar="RUN", help="continue RUN from its last checkpoint")
    add_options(p, TrainConfig)
    for name, cls, title in _GROUPS:
        add_options(p.add_argument_group(title), cls, dest_prefix=f"{name}.")


def build_config(args: argparse.Namespace) -> TrainConfig:
    """TrainConfig from the parsed options (on --resume: the run's config + changed options)."""
    if args.resume:
        run = Path(args.resume)
        cfg = load_config(run / "config.json")
        if args.out and Path(args.out) != run:
            raise ValueError("--resume continues in the run's own folder; drop --out")
        cfg.resume = cfg.out = str(run)
        if args.data:
            cfg.data = args.data
    else:
        if not args.data:
            raise ValueError("give the dataset folder DATA (or --resume RUN)")
        if not args.out:
            raise ValueError("give the run folder with --out RUN")
        cfg = TrainConfig(data=args.data, out=args.out)
    if args.background == "random":  # `--background random` is the switch, spelt as a colour
        args.background, args.random_background = None, True
    elif args.background is not None and args.random_background is None:
        args.random_background = False
    cfg = apply_options(cfg, args)
    if cfg.loss.lambda_edge > 0 and not cfg.edges:
        raise ValueError(
            f"edge weight {cfg.loss.lambda_edge} needs an edge cache: pass --edges CACHE "
            "(made by `sharpsplat edges`), or --lambda-edge 0 for plain 3DGS"
        )
    return cfg


def run(args: argparse.Namespace) -> int:
    cfg = build_config(args)  # before torch loads: a bad option is refused at once

    from sharpsplat.train.loop import train  # torch and the extensions: only when training

    run_dir = train(cfg)
    evals = (
        (run_dir / "eval.jsonl").read_text().splitlines()
        if (run_dir / "eval.jsonl").exists()
        else []
    )
    last = json.loads(evals[-1]) if evals else None
    if last is not None and last["test_psnr"] is not None:
        print(
            f"done: {run_dir} (step {last['step']}, {last['num_gaussians']} Gaussians, "
            f"test PSNR {last['test_psnr']:.2f} dB)"
        )
    else:
        print(f"done: {run_dir}")
    return 0
