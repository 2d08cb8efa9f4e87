"""`sharpsplat compare DATA`: baseline 3DGS vs SharpSplat, same seeds and settings, one report.

Its flags are generated from :class:`~sharpsplat.config.CompareConfig`, whose
defaults are the trainer's (sharpsplat/config.py).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sharpsplat.config import CompareConfig
from sharpsplat.options import add_options, apply_options


def parse_overrides(items: list[str] | None) -> dict[str, object]:
    """["densify.max_gaussians=50000", "sh_degree=1"] -> dict (values parsed as JSON if they can be)."""
    out: dict[str, object] = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--set wants KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", nargs="+", help="dataset folder(s); one report covers them all")
    parser.add_argument("--out", help="output folder (default runs/compare_<dataset>)")
    parser.add_argument(
        "--edges", nargs="+", help="edge cache per dataset (from `sharpsplat edges`)"
    )
    add_options(parser, CompareConfig)
    parser.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="any training setting for every run, e.g. densify.max_gaussians=50000",
    )


def run(args: argparse.Namespace) -> int:
    # torch, the trainer and the evaluation load only when the verb runs (--help stays fast)
    from sharpsplat.experiments.compare import compare, dataset_label

    if args.edges and len(args.edges) != len(args.data):
        raise ValueError(f"--edges names {len(args.edges)} caches for {len(args.data)} datasets")
    cc = apply_options(CompareConfig(overrides=parse_overrides(args.set)), args)
    out = args.out or str(
        Path("runs") / ("compare_" + "_".join(dataset_label(Path(d)) for d in args.data))
    )
    res = compare(args.data, out, config=cc, edges=args.edges)
    print()
    print(res.table)
    print(f"report: {res.report}")
    return 0
