"""`sharpsplat town OUT_DIR`: generate the procedural UAV town (the built-in example dataset)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out_dir", metavar="OUT_DIR", help="dataset folder to create")
    parser.add_argument("--seed", type=int, default=0, help="layout/flight/texture seed (0)")
    parser.add_argument("--views", type=int, default=48, help="number of drone views (48)")
    parser.add_argument("--width", type=int, default=320, help="image width in pixels (320)")
    parser.add_argument("--height", type=int, default=240, help="image height in pixels (240)")
    parser.add_argument("--buildings", type=int, default=10, help="buildings to place (10)")
    parser.add_argument("--trees", type=int, default=26, help="trees (26)")
    parser.add_argument("--cars", type=int, default=10, help="cars on the roads (10)")
    parser.add_argument(
        "--samples", type=int, default=3, help="anti-aliasing: N x N rays per pixel (3)"
    )
    parser.add_argument(
        "--fov", type=float, default=65.0, help="horizontal field of view, degrees (65)"
    )
    parser.add_argument(
        "--workers", type=int, default=None, help="render processes (default: one per core)"
    )
    parser.add_argument("--force", action="store_true", help="replace OUT_DIR if it exists")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from sharpsplat.town.generate import generate_town

    for flag in ("views", "buildings", "trees", "cars", "samples"):
        if getattr(args, flag) < (1 if flag in ("views", "samples") else 0):
            raise ValueError(f"--{flag} must be >= {1 if flag in ('views', 'samples') else 0}")
    generate_town(
        args.out_dir,
        seed=args.seed,
        num_views=args.views,
        width=args.width,
        height=args.height,
        num_buildings=args.buildings,
        num_trees=args.trees,
        num_cars=args.cars,
        samples=args.samples,
        hfov_deg=args.fov,
        overwrite=args.force,
        progress=not args.quiet,
        workers=args.workers,
    )
    return 0
