"""``sharpsplat georef DATA [--gcp FILE]``: tie a prepared dataset to a metric CRS.

sharpsplat georef DATA                                   # camera centres vs the photos' GPS
sharpsplat georef DATA --gcp gcp_list.txt                # GCPs fix the position, GPS the shape
sharpsplat georef DATA --gcp gcp.txt --gcp-pixel-scale 0.2   # GCP pixels of 4000x3000 originals
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_gcp_arguments(parser: argparse.ArgumentParser) -> None:
    """--gcp and --gcp-pixel-scale (shared with ``prepare``)."""
    parser.add_argument(
        "--gcp",
        metavar="FILE",
        type=Path,
        help="ground control points in the gcp_list.txt layout (first line: the CRS, PROJ or "
        "EPSG; then 'x y z pixel_x pixel_y image [name]')",
    )
    parser.add_argument(
        "--gcp-pixel-scale",
        type=float,
        default=1.0,
        metavar="F",
        help="multiply the GCP file's pixel coordinates by F (0.2: a file for 4000x3000 "
        "originals, photos of 800x600) (1.0)",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = "examples:\n" + __doc__.split("\n\n")[1].rstrip()
    parser.add_argument("data", metavar="DATA", type=Path, help="prepared dataset (sparse/0)")
    add_gcp_arguments(parser)
    parser.add_argument(
        "--photos",
        metavar="DIR",
        type=Path,
        help="the photos with GPS in their EXIF (default DATA/images; then the GPS COLMAP "
        "stored in DATA/distorted/database.db)",
    )
    parser.add_argument(
        "--source",
        choices=("auto", "gps", "gcp"),
        default="auto",
        help="fit to the GCPs (gcp; auto when they triangulate) or the camera GPS (gps)",
    )


def check_gcp_arguments(args: argparse.Namespace) -> None:
    if not args.gcp_pixel_scale > 0:
        raise ValueError(f"--gcp-pixel-scale must be > 0, got {args.gcp_pixel_scale}")
    if args.gcp is not None and not Path(args.gcp).is_file():
        raise FileNotFoundError(f"GCP file not found: {args.gcp}")


def run(args: argparse.Namespace) -> int:
    from .georef import GEOREF_FILE, georeference_dataset

    check_gcp_arguments(args)
    geo = georeference_dataset(
        args.data,
        photos=args.photos,
        gcp_file=args.gcp,
        gcp_pixel_scale=args.gcp_pixel_scale,
        source=args.source,
    )
    print(geo.summary())
    print(f"wrote {Path(args.data) / GEOREF_FILE}")
    return 0
