"""LAS 1.4 point clouds of the Gaussian centres, for GIS and point-cloud tools (CloudCompare,
QGIS, PDAL), via ``laspy``.

Point format 7 (x y z + 16-bit RGB; the 1.4 format with colour). RGB is the DC colour
``0.5 + SH_C0 * f_dc`` clipped to [0, 1] and scaled to 0..65535, as the LAS spec wants 16-bit
colour. An extra float32 dimension ``opacity`` (sigmoid of the logit) keeps the one other
per-point value a GIS user filters on. An optional CRS goes into the file as a WKT VLR.

A georeferenced run (its ``georef.json``, `sharpsplat.scene.georef`) passes ``model_to_crs``:
the centres are moved into the CRS in float64 (UTM eastings and northings are millions of
metres, beyond float32's resolution) and stored at a resolution the model's float32 positions
carry (a power of ten, metres), with the CRS recorded.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from sharpsplat.atomic import atomic_save
from sharpsplat.export._common import as_gaussians, dc_to_rgb, sigmoid

__all__ = ["las_scale", "write_las"]

_MAX_INT32 = 2**31 - 1


def las_scale(means: np.ndarray, resolution: float | None = None) -> tuple[np.ndarray, float]:
    """(offset [3], scale) for storing ``means`` [N, 3] as LAS int32 coordinates.

    The scale is a power of ten at or below float32's resolution at the largest coordinate (so
    storing loses nothing the PLY had), or at or below ``resolution`` when given (coordinates
    computed in float64 from float32 ones), coarsened only if the extent would overflow int32.
    """
    if not len(means):
        return np.zeros(3), 0.001
    lo, hi = means.min(axis=0).astype(np.float64), means.max(axis=0).astype(np.float64)
    offset = np.floor((lo + hi) / 2)  # centred: half the int32 range each way
    peak = float(np.abs(means).max())
    ulp = max(peak, 1e-3) * 2.0**-23 if resolution is None else max(float(resolution), 1e-9)
    scale = 10.0 ** math.floor(math.log10(ulp))
    extent = float((np.maximum(hi - offset, offset - lo)).max())
    while extent / scale >= _MAX_INT32 - 1:
        scale *= 10.0
    return offset, scale


def _to_pyproj(crs: Any) -> Any:
    try:
        import pyproj
    except ModuleNotFoundError as exc:
        raise ModuleNotFoundError(
            "writing a CRS into LAS needs pyproj (pip install pyproj)"
        ) from exc
    if isinstance(crs, pyproj.CRS):
        return crs
    try:
        return (
            pyproj.CRS.from_epsg(crs) if isinstance(crs, int) else pyproj.CRS.from_user_input(crs)
        )
    except pyproj.exceptions.CRSError as exc:
        raise ValueError(f"not a coordinate reference system: {crs!r} ({exc})") from exc


def write_las(
    gaussians: Mapping[str, np.ndarray],
    path: str | os.PathLike,
    *,
    crs: Any = None,
    scale: float | None = None,
    model_to_crs: np.ndarray | None = None,
) -> Path:
    """Write the Gaussian centres as a LAS 1.4 file (atomically); returns the path.

    Args:
        gaussians: means [N, 3], sh_dc [N, 1, 3], opacity_logits [N] (the other keys of
            read_gaussian_ply are checked but not stored).
        crs: a pyproj CRS, an EPSG code (int) or any string pyproj accepts ("EPSG:32633", WKT);
            None writes no CRS. The coordinates are written as they are: this only labels them.
        scale: coordinate resolution in scene units (default: see las_scale).
        model_to_crs: [4, 4] similarity from the model frame to the CRS (a georeference's
            ``matrix``): the centres are written transformed (float64), at a default
            resolution of the model's float32 resolution times the scale factor.
    Raises:
        ValueError: bad arrays or CRS. ModuleNotFoundError: laspy absent (or pyproj, with a CRS;
        or a LAZ backend, for a .laz path).
    """
    try:
        import laspy
    except ModuleNotFoundError as exc:
        raise ModuleNotFoundError("LAS export needs laspy (pip install laspy)") from exc

    g = as_gaussians(gaussians)
    means = g["means"].astype(np.float64)
    resolution = None
    if model_to_crs is not None:
        m = np.asarray(model_to_crs, np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise ValueError(f"model_to_crs must be a finite [4, 4] matrix, got {m.shape}")
        _, model_res = las_scale(means)  # what the float32 positions resolve, model units
        resolution = model_res * float(np.cbrt(abs(np.linalg.det(m[:3, :3]))))
        means = means @ m[:3, :3].T + m[:3, 3]
    offset, auto_scale = las_scale(means, resolution)
    scale = auto_scale if scale is None else float(scale)
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale}")

    header = laspy.LasHeader(point_format=7, version="1.4")
    header.offsets = offset
    header.scales = np.full(3, scale)
    header.add_extra_dim(
        laspy.ExtraBytesParams(name="opacity", type=np.float32, description="3DGS alpha")
    )
    if crs is not None:
        header.add_crs(_to_pyproj(crs))
    las = laspy.LasData(header)
    las.x, las.y, las.z = means[:, 0], means[:, 1], means[:, 2]
    rgb = np.rint(dc_to_rgb(g["sh_dc"]).astype(np.float64) * 65535.0).astype(np.uint16)
    las.red, las.green, las.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    las.opacity = sigmoid(g["opacity_logits"])

    path = Path(path)
    compress = path.suffix.lower() == ".laz"
    if compress and not laspy.LazBackend.detect_available():
        raise ModuleNotFoundError("LAZ output needs a LAZ backend (pip install lazrs), or use .las")
    atomic_save(path, lambda f: las.write(f, do_compress=compress))
    return path


def run_georef_options(
    run: str | os.PathLike, crs: Any = None
) -> tuple[dict[str, Any], str | None]:
    """The write_las options that georeference a run's export, and a line saying so.

    ``run``: a run folder or PLY; its georef.json (or its dataset's, see
    `sharpsplat.scene.georef.find_georef`) gives ``crs`` and ``model_to_crs``. A ``crs`` the user
    gave must name the same CRS (the coordinates are in the georeference's). Returns ({}, None)
    for a run that is not georeferenced.
    """
    from sharpsplat.scene.georef import Georef, find_georef, parse_crs_name

    path = find_georef(run)
    if path is None:
        return {}, None
    geo = Georef.load(path)
    if crs is not None and parse_crs_name(str(crs)) != parse_crs_name(geo.crs):
        raise ValueError(
            f"--crs {crs} differs from the run's georeference {geo.crs} ({path}); drop --crs, "
            "or pass --no-georef to write model coordinates labelled with --crs"
        )
    options = {"crs": geo.crs_wkt or geo.crs, "model_to_crs": geo.matrix}
    return options, f"georeferenced by {path}: centres in {geo.crs} coordinates (metres)"
