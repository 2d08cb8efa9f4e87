"""`sharpsplat export RUN --format ply|splat|spz|las [--out FILE]`: a trained model for viewers
(.splat, .spz), GIS tools (.las) or any 3DGS tool (.ply)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sharpsplat.export.formats import FORMATS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", help="run folder (point_cloud/iteration_<N>/...) or a .ply file")
    parser.add_argument(
        "--format",
        choices=tuple(FORMATS),
        help="output format (default: from --out's extension)",
    )
    parser.add_argument(
        "--out", help="output file (default RUN/export/point_cloud.<ext>; beside a .ply input)"
    )
    parser.add_argument("--iteration", type=int, help="which saved iteration (default: last)")
    parser.add_argument(
        "--crs", help="las: coordinate reference system to record, e.g. EPSG:32633 (needs pyproj)"
    )
    parser.add_argument(
        "--no-georef",
        action="store_true",
        help="las: keep model coordinates even when the run is georeferenced (georef.json)",
    )
    parser.add_argument(
        "--spz-ply-axes",
        action="store_true",
        help="spz: keep the PLY's axes instead of converting to SPZ's RUB frame",
    )


def _format_size(n: int) -> str:
    """1234567 -> "1.2 MB" (decimal units, as file managers show)."""
    i = min(len(str(max(n, 1))) - 1, 9) // 3
    return f"{n} B" if i == 0 else f"{n / 1000**i:.1f} {('KB', 'MB', 'GB')[i - 1]}"


def resolve_output(run: Path, ply: Path, fmt: str | None, out: str | None) -> tuple[str, Path]:
    """(format, output path) from the --format / --out pair; see add_arguments for defaults."""
    if fmt is None:
        if out is None:
            raise ValueError(
                f"give --format ({'|'.join(tuple(FORMATS))}) or an --out file to infer it from"
            )
        fmt = Path(out).suffix.lower().lstrip(".")
        if fmt == "laz":
            fmt = "las"
        if fmt not in tuple(FORMATS):
            raise ValueError(f"cannot tell the format from --out {out!r}; give --format")
    if out is not None:
        return fmt, Path(out)
    base = run if run.is_dir() else ply.parent
    stem = "point_cloud" if run.is_dir() else ply.stem
    return fmt, base / "export" / f"{stem}.{fmt}"


def run(args: argparse.Namespace) -> int:
    from sharpsplat.export.dispatch import export_model, find_run_ply
    from sharpsplat.gaussians.ply import read_gaussian_ply

    run_path = Path(args.run)
    ply = find_run_ply(run_path, args.iteration)
    fmt, out = resolve_output(run_path, ply, args.format, args.out)
    options: dict[str, object] = {}
    if args.crs is not None:
        if fmt != "las":
            raise ValueError(f"--crs applies to las export only, not {fmt}")
        options["crs"] = int(args.crs) if args.crs.isdigit() else args.crs
    georef_note = None
    if fmt == "las" and not args.no_georef:  # a georeferenced run: CRS coordinates and CRS
        from sharpsplat.export.las import run_georef_options

        geo_options, georef_note = run_georef_options(run_path, options.get("crs"))
        options.update(geo_options)
    if args.spz_ply_axes:
        if fmt != "spz":
            raise ValueError(f"--spz-ply-axes applies to spz export only, not {fmt}")
        options["from_rdf"] = False
    if out.resolve() == ply.resolve():
        raise ValueError(f"--out {out} is the input PLY itself")

    gaussians = read_gaussian_ply(ply)
    try:
        path = export_model(gaussians, fmt, out, **options)
    except ModuleNotFoundError as exc:  # laspy / pyproj missing: one line, not a traceback
        raise RuntimeError(str(exc)) from exc
    n = len(gaussians["means"])
    if georef_note:
        print(georef_note)
    print(f"wrote {path} ({fmt}, {n} Gaussians, {_format_size(path.stat().st_size)}) from {ply}")
    return 0
