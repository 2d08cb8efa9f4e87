"""``sharpsplat ortho RUN --gsd 0.05 --out DIR``: orthophoto and DSM GeoTIFFs of a georeferenced
run (see sharpsplat/export/ortho.py and docs/georef.md)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", help="run folder (point_cloud/iteration_<N>/...) or a .ply file")
    parser.add_argument(
        "--gsd", type=float, required=True, help="ground sampling distance, metres per pixel"
    )
    parser.add_argument(
        "--out", metavar="DIR", help="output folder (default RUN/ortho; beside a .ply input)"
    )
    parser.add_argument("--iteration", type=int, help="which saved iteration (default: last)")
    parser.add_argument(
        "--bounds",
        type=float,
        nargs=4,
        metavar=("WEST", "SOUTH", "EAST", "NORTH"),
        help="map extent in CRS metres (default: around the opaque Gaussians)",
    )
    parser.add_argument(
        "--min-alpha",
        type=float,
        default=0.5,
        help="pixels whose accumulated opacity is below this are nodata (0.5)",
    )
    parser.add_argument(
        "--backend",
        choices=("cpu", "reference"),
        default="cpu",
        help="compositor: cpu (C++) or reference (PyTorch, slow)",
    )
    parser.add_argument(
        "--block", type=int, default=2048, help="render in blocks of this many pixels a side"
    )
    parser.add_argument(
        "--dsm-max-scale",
        type=float,
        default=10.0,
        metavar="M",
        help="the DSM leaves out Gaussians with a standard deviation over M metres "
        "(10; 0: keep all)",
    )
    parser.add_argument(
        "--max-height",
        type=float,
        metavar="H",
        help="leave out Gaussians centred above H metres (default: the lowest camera's height)",
    )
    parser.add_argument(
        "--keep-all", action="store_true", help="no --dsm-max-scale / --max-height filtering"
    )


def run(args: argparse.Namespace) -> int:
    from sharpsplat.export.ortho import render_ortho

    run_path = Path(args.run)
    if args.block < 16:
        raise ValueError(f"--block must be >= 16, got {args.block}")
    out = (
        Path(args.out)
        if args.out
        else (run_path if run_path.is_dir() else run_path.parent) / "ortho"
    )
    result = render_ortho(
        run_path,
        out,
        gsd=args.gsd,
        iteration=args.iteration,
        bounds=tuple(args.bounds) if args.bounds else None,
        min_alpha=args.min_alpha,
        backend=args.backend,
        block=args.block,
        dsm_max_scale=None if args.keep_all or args.dsm_max_scale <= 0 else args.dsm_max_scale,
        max_height=None
        if args.keep_all
        else ("cameras" if args.max_height is None else args.max_height),
    )
    print(result.summary())
    return 0
