"""`sharpsplat train DATA --edges CACHE --out RUN`: train 3DGS (+ the edge loss)."""

from __future__ import annotations

import argparse
from pathlib import Path


def _floats3(text: str) -> tuple[float, float, float] | str:
    names = {"black": (0.0, 0.0, 0.0), "white": (1.0, 1.0, 1.0)}
    if text in names or text == "random":
        return names.get(text, "random")
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(0.0 <= v <= 1.0 for v in vals):
        raise argparse.ArgumentTypeError("want black, white, random or R,G,B in [0, 1]")
    return vals  # type: ignore[return-value]


def _steps(text: str) -> tuple[int, ...]:
    try:
        steps = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            "want comma-separated iterations, e.g. 7000,15000"
        ) from None
    if any(s <= 0 for s in steps):
        raise argparse.ArgumentTypeError("iterations must be positive")
    return steps


def add_arguments(p: argparse.ArgumentParser) -> None:
    # Every option defaults to None so that --resume can tell what the user changed.
    p.add_argument("data", nargs="?", metavar="DATA", help="dataset folder (images/ + sparse/0)")
    p.add_argument("--edges", metavar="CACHE", help="edge cache from `sharpsplat edges`")
    p.add_argument("--out", metavar="RUN", help="run folder to create")
    p.add_argument(
        "--edge-weight",
        type=float,
        metavar="L",
        help="lambda_edge (default 0.01; 0 = plain 3DGS, no edge cache needed)",
    )
    p.add_argument("--edge-start", type=int, metavar="N", help="add the edge term from step N")
    p.add_argument("--iterations", type=int, metavar="N", help="training steps (default 15000)")
    p.add_argument(
        "--eval-at", type=_steps, metavar="N,M", help="save + test PSNR at (default 7000,15000)"
    )
    p.add_argument("--downscale", type=int, metavar="D", help="image downscale factor (1)")
    p.add_argument("--test-every", type=int, metavar="K", help="hold out every K-th view (8)")
    p.add_argument(
        "--backend", choices=("auto", "cpu", "cuda", "reference"), help="rasterizer (auto)"
    )
    p.add_argument("--seed", type=int, help="random seed (0)")
    p.add_argument(
        "--background", type=_floats3, metavar="BG", help="black | white | random | R,G,B"
    )
    p.add_argument("--init-ply", metavar="PLY", help="start from a 3DGS PLY instead of points")
    p.add_argument("--max-gaussians", type=int, metavar="N", help="cap densification growth")
    p.add_argument("--log-every", type=int, metavar="N", help="metrics.jsonl interval (10)")
    p.add_argument("--checkpoint-every", type=int, metavar="N", help="periodic checkpoints (1000)")
    p.add_argument("--tensorboard", action="store_true", default=None, help="TensorBoard logs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--resume", metavar="RUN", help="continue RUN from its last checkpoint")


def build_config(args: argparse.Namespace):
    """TrainConfig from the parsed options (on --resume: the run's config + changed options)."""
    from sharpsplat.config import TrainConfig, load_config

    if args.resume:
        run = Path(args.resume)
        cfg = load_config(run / "config.json")
        if args.out and Path(args.out) != run:
            raise ValueError("--resume continues in the run's own folder; drop --out")
        cfg.resume = str(run)
        cfg.out = str(run)
        if args.data:
            cfg.data = args.data
    else:
        if not args.data:
            raise ValueError("give the dataset folder DATA (or --resume RUN)")
        if not args.out:
            raise ValueError("give the run folder with --out RUN")
        cfg = TrainConfig(data=args.data, out=args.out)

    simple = {
        "edges": "edges",
        "iterations": "iterations",
        "eval_at": "eval_at",
        "downscale": "downscale",
        "test_every": "test_every",
        "backend": "backend",
        "seed": "seed",
        "log_every": "log_every",
        "checkpoint_every": "checkpoint_every",
        "tensorboard": "tensorboard",
    }
    for arg, field in simple.items():
        value = getattr(args, arg)
        if value is not None:
            setattr(cfg, field, value)
    if args.edge_weight is not None:
        if args.edge_weight < 0:
            raise ValueError(f"--edge-weight must be >= 0, got {args.edge_weight}")
        cfg.loss.lambda_edge = args.edge_weight
    if args.edge_start is not None:
        cfg.loss.edge_start_iter = args.edge_start
    if args.background is not None:
        if args.background == "random":
            cfg.random_background = True
        else:
            cfg.random_background = False
            cfg.background = args.background
    if args.init_ply is not None:
        cfg.init.ply = args.init_ply
    if args.max_gaussians is not None:
        cfg.densify.max_gaussians = args.max_gaussians
    if args.no_progress:
        cfg.progress = False
    if cfg.loss.lambda_edge > 0 and not cfg.edges:
        raise ValueError(
            f"edge weight {cfg.loss.lambda_edge} needs an edge cache: pass --edges CACHE "
            "(made by `sharpsplat edges`), or --edge-weight 0 for plain 3DGS"
        )
    return cfg


def run(args: argparse.Namespace) -> int:
    import json

    from sharpsplat.train.loop import train

    cfg = build_config(args)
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
