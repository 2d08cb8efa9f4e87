"""`sharpsplat edges DATA`: building masks + edge maps of every training image, cached on disk."""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

# Kept in sync with sharpsplat.edges.sam3.DEFAULT_PROMPTS (not imported: --help stays light).
_PROMPTS_HELP = (
    '"building", "concrete structure", "modern architecture", "white building facade", "roof"'
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", metavar="DATA", help="dataset folder (images/ + sparse/0/)")
    p.add_argument(
        "--masks",
        choices=("auto", "sam3", "clipseg", "folder", "scene", "none"),
        default="auto",
        help="mask source: sam3 (text prompts), clipseg (lighter, ungated, coarser), folder (your PNGs, --mask-dir), scene (DATA/masks/), "
        "none (whole image); auto = scene when every image has one, else sam3 (default: auto)",
    )
    p.add_argument(
        "--mask-dir",
        metavar="DIR",
        help="folder of masks for --masks folder, matched by image stem",
    )
    p.add_argument(
        "--out",
        metavar="CACHE",
        help="cache folder (default: DATA/edges, or ~/.cache/sharpsplat/... when DATA is read-only)",
    )
    p.add_argument(
        "--downscale", type=float, default=1, help="training resolution factor (as for train)"
    )
    p.add_argument(
        "--test-every", type=int, default=8, help="held-out split, as for train (default: 8)"
    )
    p.add_argument(
        "--all-views", action="store_true", help="also the held-out views (for evaluation)"
    )
    g = p.add_argument_group("SAM 3")
    g.add_argument(
        "--sam3-model",
        metavar="PATH_OR_HUB_ID",
        default=None,
        help="local folder or Hub id of the weights (default: $SHARPSPLAT_SAM3_MODEL or facebook/sam3)",
    )
    g.add_argument(
        "--prompt",
        action="append",
        dest="prompts",
        metavar="TEXT",
        help=f"text prompt, repeat for several (replaces the defaults: {_PROMPTS_HELP})",
    )
    g.add_argument(
        "--score-threshold", type=float, default=0.5, help="keep instances scoring above (0.5)"
    )
    g.add_argument(
        "--mask-threshold", type=float, default=0.5, help="mask probability threshold (0.5)"
    )
    g.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:N (default: auto)")
    g.add_argument("--sam3-dtype", default="float32", choices=("float32", "bfloat16", "float16"))
    g.add_argument("--batch-size", type=int, default=1, help="images per SAM 3 vision batch (1)")
    c = p.add_argument_group("CLIPSeg (--masks clipseg; --prompt, --device, --batch-size as above)")
    c.add_argument(
        "--clipseg-model",
        metavar="PATH_OR_HUB_ID",
        default="CIDAS/clipseg-rd64-refined",
        help="local folder or Hub id (default: CIDAS/clipseg-rd64-refined)",
    )
    c.add_argument("--clipseg-threshold", type=float, default=0.4, help="relevance threshold (0.4)")
    e = p.add_argument_group("edge maps (docs/edges.md)")
    e.add_argument("--bilateral-kernel", type=int, default=5, help="bilateral window side, px (5)")
    e.add_argument(
        "--sigma-color", type=float, default=0.1, help="bilateral range sigma, intensity (0.1)"
    )
    e.add_argument(
        "--sigma-space", type=float, default=1.5, help="bilateral spatial sigma, px (1.5)"
    )
    e.add_argument(
        "--bilateral-on",
        choices=("gray", "rgb"),
        default="gray",
        help="filter gray or colour (gray)",
    )
    e.add_argument("--dilate", type=int, default=5, help="mask dilation kernel side, px (5)")
    e.add_argument(
        "--normalize", choices=("max", "percentile"), default="max", help="normalisation (max)"
    )
    e.add_argument("--percentile", type=float, default=99.0, help="for --normalize percentile (99)")
    e.add_argument(
        "--min-scale", type=float, default=0.01, help="normaliser floor, Sobel units (0.01)"
    )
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
    from sharpsplat.scene.loader import default_cache_dir

    return default_cache_dir(data) / "edges"


def run(args: argparse.Namespace) -> int:
    from sharpsplat.edges.cache import NoBuildingWarning, build_cache
    from sharpsplat.edges.maps import EdgeParams
    from sharpsplat.edges.masks import make_mask_source
    from sharpsplat.scene import load_scene

    params = EdgeParams(
        bilateral_kernel=args.bilateral_kernel,
        sigma_color=args.sigma_color,
        sigma_space=args.sigma_space,
        bilateral_on=args.bilateral_on,
        dilate_kernel=args.dilate,
        normalize=args.normalize,
        percentile=args.percentile,
        min_scale=args.min_scale,
    )
    data = Path(args.data)
    with warnings.catch_warnings():
        # The edges stage needs no 3D points; the loader's advice about them is for training.
        warnings.filterwarnings("ignore", message=".*no 3D points.*")
        scene = load_scene(data, downscale=args.downscale, test_every=args.test_every)
    views = scene.views if args.all_views else scene.train
    kind = args.masks
    if kind == "auto":
        kind = "scene" if views and all(v.building_mask_path for v in views) else "sam3"
        print(f"masks: {kind} (auto)", file=sys.stderr)
    if args.mask_dir and kind != "folder":
        raise ValueError(f"--mask-dir is only used with --masks folder (masks are {kind})")
    sam3_model = args.sam3_model or os.environ.get("SHARPSPLAT_SAM3_MODEL") or "facebook/sam3"
    source = make_mask_source(
        kind,
        mask_dir=args.mask_dir,
        sam3_model=sam3_model,
        prompts=args.prompts,
        score_threshold=args.score_threshold,
        mask_threshold=args.mask_threshold,
        device=args.device,
        dtype=args.sam3_dtype,
        batch_size=args.batch_size,
        clipseg_model=args.clipseg_model,
        clipseg_threshold=args.clipseg_threshold,
    )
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
