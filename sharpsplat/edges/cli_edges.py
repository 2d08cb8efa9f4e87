"""`sharpsplat edges DATA`: building masks + edge maps of every training image, cached on disk."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import warnings
from pathlib import Path

from sharpsplat.config import SAM3_PROMPTS, EdgeParams, MaskConfig, TrainConfig
from sharpsplat.options import add_options, apply_options
from sharpsplat.scene.loader import default_cache_dir


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", metavar="DATA", help="dataset folder (images/ + sparse/0/)")
    p.add_argument(
        "--out",
        metavar="CACHE",
        help="cache folder (default: DATA/edges, or ~/.cache/sharpsplat/... when DATA is read-only)",
    )
    p.add_argument(
        "--downscale",
        type=float,
        default=TrainConfig.downscale,
        help=f"training resolution factor, as for train (default {TrainConfig.downscale})",
    )
    p.add_argument(
        "--test-every",
        type=int,
        default=TrainConfig.test_every,
        help=f"held-out split, as for train (default {TrainConfig.test_every})",
    )
    p.add_argument(
        "--all-views", action="store_true", help="also the held-out views (for evaluation)"
    )
    g = p.add_argument_group("masks (SAM 3, CLIPSeg, folder, scene, none)")
    add_options(g, MaskConfig)
    g.add_argument(
        "--prompt",
        action="append",
        dest="prompts",
        metavar="TEXT",
        help="text prompt, repeat for several (replaces the defaults: "
        + ", ".join(f'"{t}"' for t in SAM3_PROMPTS)
        + "); SAM 3 also reads $SHARPSPLAT_SAM3_MODEL",
    )
    add_options(p.add_argument_group("edge maps (docs/edges.md)"), EdgeParams)
    p.add_argument(
        "--no-previews", action="store_true", help="skip the preview images and contact sheet"
    )
    p.add_argument("--force", action="store_true", help="recompute everything")
    p.add_argument("--workers", type=int, default=None, help="images in parallel (default: 2)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def default_out(data: Path) -> Path:
    """DATA/edges when DATA is writable, else a per-dataset folder under the user cache."""
    data = Path(data).resolve()
    if os.access(data, os.W_OK):
        return data / "edges"
    return default_cache_dir(data) / "edges"


def run(args: argparse.Namespace) -> int:
    # The options first (a bad one is refused before torch loads), then the heavy imports
    if args.test_every < 0:  # split_views would hold none out, as 0 does: say it instead
        raise ValueError(f"--test-every must be >= 0 (0 holds no view out), got {args.test_every}")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    params = apply_options(EdgeParams(), args)
    masks = apply_options(MaskConfig(), args)

    # torch, kornia and the cache load only when the verb runs (--help stays fast)
    from sharpsplat.edges.cache import NoBuildingWarning, build_cache
    from sharpsplat.edges.sources import make_mask_source
    from sharpsplat.scene import load_scene

    if args.prompts:
        masks = dataclasses.replace(masks, prompts=tuple(args.prompts))
    if args.sam3_model is None and os.environ.get("SHARPSPLAT_SAM3_MODEL"):
        masks = dataclasses.replace(masks, sam3_model=os.environ["SHARPSPLAT_SAM3_MODEL"])
    data = Path(args.data)
    with warnings.catch_warnings():
        # The edges stage needs no 3D points; the loader's advice about them is for training.
        warnings.filterwarnings("ignore", message=".*no 3D points.*")
        scene = load_scene(data, downscale=args.downscale, test_every=args.test_every)
    views = scene.views if args.all_views else scene.train
    kind = masks.source
    if kind == "auto":
        kind = "scene" if views and all(v.building_mask_path for v in views) else "sam3"
        print(f"masks: {kind} (auto)", file=sys.stderr)
    if masks.mask_dir and kind != "folder":
        raise ValueError(f"--mask-dir is only used with --masks folder (masks are {kind})")
    source = make_mask_source(kind, masks)
    out = Path(args.out) if args.out else default_out(data)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", NoBuildingWarning)
        report = build_cache(
            views,
            source,
            out,
            params,
            previews=not args.no_previews,
            force=args.force,
            progress=not args.quiet,
            workers=args.workers,
        )
    for w in caught:
        if issubclass(w.category, NoBuildingWarning):
            print(f"warning: {w.message}", file=sys.stderr)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    print(
        f"edge cache {out}: {report.total} images ({len(report.computed)} computed, "
        f"{len(report.edges_only)} edge maps redone with stored masks, "
        f"{len(report.up_to_date)} up to date) in {report.seconds:.1f} s"
    )
    if report.empty:
        print(f"  {len(report.empty)} image(s) without building: no edge supervision there")
    if not args.no_previews:
        print(f"  previews: {out / 'previews'}/, contact sheet: {out / 'contact_sheet.png'}")
    print(
        f"  next: sharpsplat train {data} --edges {out}"
        + (f" --downscale {args.downscale:g}" if args.downscale != 1 else "")
    )
    return 0
