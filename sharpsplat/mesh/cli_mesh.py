"""`sharpsplat mesh RUN --out mesh.ply`: a triangle mesh of a trained run (TSDF fusion of its
rendered depth), and the `sharpsplat eval RUN --mesh MESH` report (accuracy against the town's
ground-truth building surfaces). Heavy imports (torch, Open3D) load only when a verb runs."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from sharpsplat.mesh.io import MESH_EXTENSIONS, check_mesh_extension


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", help="run folder (config.json, point_cloud/iteration_<N>/...)")
    parser.add_argument(
        "--out",
        help=f"mesh file, by extension {'/'.join(MESH_EXTENSIONS)} (a .ply is always written "
        "beside it) (default RUN/mesh/iteration_<N>.ply)",
    )
    parser.add_argument("--iteration", type=int, help="which saved iteration (default: last)")
    parser.add_argument("--data", help="dataset with the cameras (default: the run's)")
    parser.add_argument(
        "--voxel", type=float, help="TSDF voxel size in scene units (default: scene extent / 256)"
    )
    parser.add_argument(
        "--trunc", type=float, default=4.0, help="TSDF truncation, in voxels (default 4)"
    )
    parser.add_argument(
        "--min-alpha",
        type=float,
        default=0.5,
        help="use a pixel's depth only where the rendered alpha exceeds this (default 0.5)",
    )
    parser.add_argument(
        "--radius",
        type=float,
        default=1.5,
        help="fuse only points within this many scene extents of the cameras' mean centre "
        "(0 = everything) (default 1.5)",
    )
    parser.add_argument(
        "--decimate", type=int, metavar="N", help="quadric decimation to N triangles"
    )
    parser.add_argument(
        "--no-georef", action="store_true", help="keep the model frame of a georeferenced run"
    )
    parser.add_argument("--backend", default="auto", choices=("auto", "cpu", "cuda", "reference"))
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.out is not None:
        check_mesh_extension(args.out)  # refused before anything loads
    if not Path(args.run).is_dir():
        raise FileNotFoundError(f"run folder {args.run} does not exist")
    if args.radius < 0 or not math.isfinite(args.radius):
        raise ValueError(f"--radius must be >= 0 scene extents, got {args.radius}")

    from sharpsplat.mesh.fusion import extract_run_mesh

    res = extract_run_mesh(
        args.run,
        args.out,
        iteration=args.iteration,
        voxel=args.voxel,
        trunc_voxels=args.trunc,
        min_alpha=args.min_alpha,
        radius_factor=args.radius or None,
        decimate_to=args.decimate,
        data=args.data,
        backend=args.backend,
        georeference=not args.no_georef,
        progress=not args.quiet,
    )
    i = res.info
    geo = f", georeferenced to {i['georeference']['crs']}" if i["georeference"] else ""
    print(
        f"mesh: {i['triangles']} triangles, {i['vertices']} vertices from {i['views']} views "
        f"(voxel {i['voxel']:.4g}, truncation {i['trunc']:.4g}){geo} in {i['seconds']:.1f} s"
    )
    print("wrote " + ", ".join(i["files"]))
    return 0


def run_eval(args: argparse.Namespace) -> int:
    """`sharpsplat eval [RUN] --mesh MESH [--data DATA] [--out DIR]`: the mesh's accuracy
    against the dataset's ground-truth surface; writes DIR/mesh_metrics.json (default: beside
    the mesh, ``<mesh stem>_metrics.json``)."""
    from sharpsplat.config import load_config
    from sharpsplat.mesh.accuracy import evaluate_mesh

    mesh = Path(args.mesh)
    check_mesh_extension(mesh)
    if not mesh.is_file():
        raise FileNotFoundError(f"mesh {mesh} does not exist")
    if args.data is not None:
        data = Path(args.data)
    elif args.run is not None:
        if not Path(args.run).is_dir():
            raise FileNotFoundError(f"run folder {args.run} does not exist")
        data = Path(load_config(Path(args.run) / "config.json").data)
    else:
        raise ValueError("--mesh needs the dataset: give a run folder or --data DATA")
    if not data.is_dir():
        raise FileNotFoundError(f"dataset {data} does not exist (pass --data DATA)")
    out = (
        Path(args.out) / "mesh_metrics.json"
        if args.out
        else mesh.with_name(mesh.stem + "_metrics.json")
    )
    res = evaluate_mesh(mesh, data, out=out)
    print(format_mesh_metrics(res))
    print(f"wrote {out}")
    return 0


def format_mesh_metrics(res: dict) -> str:
    """A few lines of the mesh metrics (distances in scene units)."""
    lines = [
        f"mesh vs ground truth ({res['samples_pred']} / {res['samples_gt']} samples inside the "
        f"footprints): accuracy {res['accuracy_mean']:.4f} (median {res['accuracy_median']:.4f})"
        f"  completeness {res['completeness_mean']:.4f} (median "
        f"{res['completeness_median']:.4f})  Chamfer {res['chamfer']:.4f}  normal consistency "
        f"{res['normal_consistency']:.3f}"
    ]
    parts = []
    for tau in res["thresholds"]:
        k = f"{tau:.4g}"
        parts.append(
            f"@{k}: F {res[f'fscore@{k}']:.3f} (P {res[f'precision@{k}']:.3f}, "
            f"R {res[f'recall@{k}']:.3f})"
        )
    lines.append("  F-score " + "  ".join(parts))
    return "\n".join(lines)
