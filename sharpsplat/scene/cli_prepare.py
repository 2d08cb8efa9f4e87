"""``sharpsplat prepare``: photos -> a COLMAP dataset the rest of the tool reads.

sharpsplat prepare PHOTOS_DIR OUT_DIR                      # SfM from raw photos
sharpsplat prepare DATA OUT_DIR --known-poses              # DATA/images + DATA/sparse/0
sharpsplat prepare PHOTOS_DIR OUT_DIR --known-poses MODEL  # poses from MODEL, triangulate
sharpsplat prepare DATA OUT_DIR --known-poses --init random   # no matching: random points
sharpsplat prepare PHOTOS_DIR OUT_DIR --gcp gcp_list.txt   # georeference with GCPs too
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .cli_georef import add_gcp_arguments, check_gcp_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = "examples:\n" + __doc__.split("\n\n")[1].rstrip()
    parser.add_argument(
        "photos", metavar="PHOTOS_DIR", type=Path, help="folder of photos, or a dataset folder"
    )
    parser.add_argument(
        "out", metavar="OUT_DIR", type=Path, help="output dataset (images/, sparse/0)"
    )
    parser.add_argument(
        "--known-poses",
        metavar="MODEL",
        nargs="?",
        const="auto",
        default=None,
        help="the photos have known poses in this COLMAP model or transforms.json (default: "
        "PHOTOS_DIR's sparse/0 or transforms.json): keep them fixed and only create points",
    )
    parser.add_argument(
        "--init",
        choices=("triangulate", "random"),
        default="triangulate",
        help="with --known-poses: triangulate matched features (default) or place random "
        "points inside the cameras' view volume",
    )
    parser.add_argument(
        "--num-points", type=int, default=100_000, help="points for --init random (100000)"
    )
    parser.add_argument(
        "--matcher",
        choices=("auto", "exhaustive", "sequential", "spatial"),
        default="auto",
        help="auto: exhaustive up to 60 photos, else spatial (GPS), pose-based pairs "
        "(known poses) or sequential",
    )
    parser.add_argument(
        "--camera-model",
        default="OPENCV",
        help="COLMAP camera model SfM estimates (OPENCV; SIMPLE_RADIAL for few photos)",
    )
    parser.add_argument(
        "--camera-per-image",
        action="store_true",
        help="one camera per photo (default: one per folder and image size)",
    )
    parser.add_argument(
        "--max-image-size", type=int, default=3200, help="SIFT on photos at most this large"
    )
    parser.add_argument("--max-features", type=int, default=8192, help="SIFT features/photo")
    parser.add_argument("--threads", type=int, default=-1, help="CPU threads (-1: all)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (0)")
    parser.add_argument(
        "--overwrite", action="store_true", help="replace images/ and sparse/ in OUT_DIR"
    )
    parser.add_argument("--verbose", action="store_true", help="show COLMAP's own log")
    add_gcp_arguments(parser)  # georef.json: from the photos' GPS, and GCPs when given
    parser.add_argument(
        "--no-georef", action="store_true", help="do not georeference (no OUT_DIR/georef.json)"
    )


def _known_model(photos: Path, given: str) -> Path:
    from .colmap import find_model_dir, is_model_dir

    if given != "auto":
        model = Path(given)
        if model.is_file() and model.suffix.lower() == ".json":
            return model  # nerfstudio transforms.json
        if not is_model_dir(model):
            found = find_model_dir(model) if model.is_dir() else None
            if found is None:
                raise FileNotFoundError(f"no COLMAP model in {model} (--known-poses)")
            model = found
        return model
    for cand in (photos, photos.parent):
        if (cand / "sparse").is_dir():
            found = find_model_dir(cand)
            if found is not None:
                return found
    for cand in (photos, photos.parent):
        if (cand / "transforms.json").is_file():
            return cand / "transforms.json"
    raise FileNotFoundError(
        f"--known-poses: no COLMAP model found in {photos}/sparse/0; give its folder"
    )


def run(args: argparse.Namespace) -> int:
    from . import sfm

    check_gcp_arguments(args)
    if args.gcp is not None and args.no_georef:
        raise ValueError("--gcp georeferences the dataset; drop --no-georef")
    if args.init == "random" and args.known_poses is None:
        raise ValueError("--init random needs --known-poses (random points need the poses)")
    if args.known_poses is None:
        result = sfm.run_sfm(
            args.photos,
            args.out,
            matcher=args.matcher,
            camera_model=args.camera_model,
            camera_per_image=args.camera_per_image,
            max_image_size=args.max_image_size,
            max_features=args.max_features,
            num_threads=args.threads,
            seed=args.seed,
            overwrite=args.overwrite,
            verbose=args.verbose,
        )
    else:
        model = _known_model(args.photos, args.known_poses)
        if args.init == "random":
            result = sfm.random_init(
                args.photos,
                model,
                args.out,
                num_points=args.num_points,
                seed=args.seed,
                overwrite=args.overwrite,
            )
        else:
            matcher = "pairs" if args.matcher == "spatial" else args.matcher
            result = sfm.triangulate_known_poses(
                args.photos,
                model,
                args.out,
                matcher=matcher,
                max_image_size=args.max_image_size,
                max_features=args.max_features,
                num_threads=args.threads,
                seed=args.seed,
                overwrite=args.overwrite,
                verbose=args.verbose,
            )
    print(result.summary())
    if not args.no_georef:
        _georeference(args, sfm.resolve_photos_dir(args.photos))
    return 0


def _georeference(args: argparse.Namespace, photos: Path) -> None:
    """OUT_DIR/georef.json from the photos' GPS (and --gcp); without either, one note."""
    from .georef import GEOREF_FILE, georeference_dataset

    try:
        geo = georeference_dataset(
            args.out, photos=photos, gcp_file=args.gcp, gcp_pixel_scale=args.gcp_pixel_scale
        )
    except ValueError as exc:
        if args.gcp is not None:  # asked for: an error, though the dataset itself is complete
            raise ValueError(
                f"{exc} (the dataset {args.out} is complete; georeference it later with "
                f"`sharpsplat georef {args.out} --gcp FILE`)"
            ) from exc
        print(f"sharpsplat prepare: not georeferenced: {exc}", file=sys.stderr)
        return
    print(geo.summary())
    print(f"wrote {Path(args.out) / GEOREF_FILE}")
