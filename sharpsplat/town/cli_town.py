"""`sharpsplat town OUT_DIR`: generate the procedural UAV town (the built-in example dataset).

The town's flags are generated from `TownParams` (sharpsplat/town/generate.py), its defaults.
"""

from __future__ import annotations

import argparse
import dataclasses

from sharpsplat.options import add_options, apply_options
from sharpsplat.town.generate import TownParams, generate_town


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out_dir", metavar="OUT_DIR", help="dataset folder to create")
    add_options(parser, TownParams)
    parser.add_argument(
        "--workers", type=int, default=None, help="render processes (default: one per core)"
    )
    parser.add_argument("--force", action="store_true", help="replace OUT_DIR if it exists")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    params = apply_options(TownParams(), args)
    generate_town(
        args.out_dir,
        **{f.name: getattr(params, f.name) for f in dataclasses.fields(TownParams)
           if f.name in _ARGS},
        overwrite=args.force,
        progress=not args.quiet,
        workers=args.workers,
    )  # fmt: skip
    return 0


# The TownParams fields generate_town takes (the rest are fixed properties of the generator).
_ARGS = ("seed", "num_views", "width", "height", "num_buildings", "num_trees", "num_cars",
         "samples", "hfov_deg")  # fmt: skip
