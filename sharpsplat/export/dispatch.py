"""One entry point for every export format, and the run-folder conventions of ``sharpsplat export``."""

from __future__ import annotations

import inspect
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from sharpsplat.export._common import as_gaussians
from sharpsplat.export.formats import FORMATS
from sharpsplat.export.las import write_las
from sharpsplat.export.splat import write_splat
from sharpsplat.export.spz import encode_spz, write_spz
from sharpsplat.gaussians.ply import find_run_ply as ply_of_run
from sharpsplat.gaussians.ply import read_gaussian_ply, write_gaussian_ply

__all__ = ["FORMATS", "export_model", "find_run_ply"]

# format -> file extension of its output.


def find_run_ply(run: str | os.PathLike, iteration: int | None = None) -> Path:
    """The PLY to export (`sharpsplat.gaussians.ply.find_run_ply`'s rules, path only)."""
    return ply_of_run(run, iteration)[0]


def export_model(
    source: str | os.PathLike | Mapping[str, np.ndarray],
    fmt: str,
    out_path: str | os.PathLike,
    **options: Any,
) -> Path:
    """Write a Gaussian model as ``fmt`` to ``out_path`` (atomically); returns the path.

    Args:
        source: a 3DGS PLY file, or the arrays read_gaussian_ply returns (means [N, 3], ...).
        fmt: "ply", "splat", "spz" or "las".
        options: passed to the writer (spz: from_rdf, version, ...; las: crs, scale).
    Raises:
        ValueError: unknown format, an option the format does not take, or a bad model.
        FileNotFoundError: ``source`` names no file.
    """
    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r} (choose from {', '.join(FORMATS)})")
    # Checked here rather than by catching TypeError, which would also hide a writer's bug.
    takes = {
        "ply": (),
        "splat": (),
        "spz": _keyword_only(encode_spz),
        "las": _keyword_only(write_las),
    }
    unknown = sorted(set(options) - set(takes[fmt]))
    if unknown:
        allowed = ", ".join(takes[fmt]) or "none"
        raise ValueError(f"{fmt} export does not take {unknown} (options: {allowed})")
    gaussians = source if isinstance(source, Mapping) else read_gaussian_ply(Path(source))
    out_path = Path(out_path)
    if fmt == "splat":
        return write_splat(gaussians, out_path)
    if fmt == "spz":
        return write_spz(gaussians, out_path, **options)
    if fmt == "las":
        return write_las(gaussians, out_path, **options)
    g = as_gaussians(gaussians)  # re-written rather than copied: validated, standard layout
    write_gaussian_ply(
        out_path,
        g["means"],
        g["sh_dc"],
        g["sh_rest"],
        g["opacity_logits"],
        g["log_scales"],
        g["quats"],
    )
    return out_path


def _keyword_only(fn: Any) -> tuple[str, ...]:
    params = inspect.signature(fn).parameters.values()
    return tuple(p.name for p in params if p.kind is inspect.Parameter.KEYWORD_ONLY)
