"""Orthophoto and DSM of a georeferenced run: a top-down orthographic render into GeoTIFFs.

The Gaussians are moved into the run's CRS (its georef.json: UTM or the GCPs' CRS, metres,
z up) in float64, then, relative to the map's corner, rendered in float32 by a nadir
orthographic camera (`sharpsplat.render.ortho`): image x = east, image y = south, depth =
down. Per pixel:

- ``orthophoto.tif``: RGBA uint8, the composited colour divided by its alpha (the colour of
  the surface, not darkened at soft edges), alpha 255 where the accumulated opacity reaches
  ``min_alpha`` and 0 (transparent) elsewhere;
- ``dsm.tif``: float32 height of the expected surface in the CRS's vertical datum,
  ``camera height - expected depth`` (depth sum(w z) / sum(w) along the vertical), nodata
  ``-9999`` where alpha < ``min_alpha``; rendered without the Gaussians wider than
  ``dsm_max_scale`` (a second pass), which would drag the expected depth;
- ``preview.png``: the orthophoto scaled to at most 1600 pixels a side.

Both GeoTIFFs share one grid: pixel (i, j) covers east [E0 + i gsd, E0 + (i + 1) gsd] and
north [N0 - (j + 1) gsd, N0 - j gsd] (the affine transform ``from_origin(E0, N0, gsd, gsd)``).
View-dependent colour is evaluated looking straight down. Gaussians above the lowest camera
are left out of both (no camera looking down saw them). The map is rendered in blocks so a
large map needs no more memory than one block.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sharpsplat.atomic import atomic_save
from sharpsplat.export._common import normalized_quats, sigmoid
from sharpsplat.export.dispatch import find_run_ply
from sharpsplat.scene.georef import Georef, find_georef

__all__ = ["DSM_NODATA", "OrthoResult", "default_bounds", "gaussians_in_crs", "render_ortho"]

DSM_NODATA = -9999.0
MAX_PIXELS = 400_000_000  # refuse maps larger than this (a typo in --gsd, usually)
MAX_SCALE_M = 10.0  # Gaussians with a larger standard deviation (metres) are left out


@dataclass
class OrthoResult:
    """What `render_ortho` wrote."""

    orthophoto: Path
    dsm: Path
    preview: Path
    crs: str
    gsd: float
    bounds: tuple[float, float, float, float]  # west, south, east, north (CRS metres)
    width: int
    height: int
    valid_fraction: float  # orthophoto pixels with alpha >= min_alpha
    dsm_fraction: float  # DSM pixels with a height (the surface's alpha >= min_alpha)
    dsm_range: tuple[float, float]  # 1st and 99th percentile of the DSM's valid pixels
    num_gaussians: int
    seconds: float
    left_out: int = 0  # Gaussians above max_height (in neither product)
    dsm_left_out: int = 0  # further Gaussians over max_scale (not in the DSM)
    max_height: float | None = None
    max_scale: float | None = None

    def summary(self) -> str:
        w, s, e, n = self.bounds
        above = "none" if self.max_height is None else f"above {self.max_height:.1f} m"
        big = "none" if self.max_scale is None else f"sigma > {self.max_scale:g} m"
        return (
            f"ortho {self.width}x{self.height} px at {self.gsd:g} m/px in {self.crs} "
            f"(E {w:.2f}..{e:.2f}, N {s:.2f}..{n:.2f}); orthophoto covers "
            f"{100 * self.valid_fraction:.1f} %, DSM {100 * self.dsm_fraction:.1f} % of the "
            f"pixels, heights {self.dsm_range[0]:.2f}..{self.dsm_range[1]:.2f} m (1st-99th "
            f"percentile); {self.num_gaussians} Gaussians ({self.left_out} left out, {above}; "
            f"{self.dsm_left_out} more not in the DSM, {big}), {self.seconds:.1f}s\n"
            f"  {self.orthophoto}\n  {self.dsm}\n  {self.preview}"
        )


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of [.., 4] (w, x, y, z) quaternions."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def _rot_to_quat(R: np.ndarray) -> np.ndarray:
    """[3, 3] rotation -> [4] unit quaternion (w, x, y, z) (Shepperd's method)."""
    tr = np.trace(R)
    if tr > 0:
        k = math.sqrt(tr + 1.0) * 2
        q = [0.25 * k, (R[2, 1] - R[1, 2]) / k, (R[0, 2] - R[2, 0]) / k, (R[1, 0] - R[0, 1]) / k]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        k = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / k, 0.25 * k, (R[0, 1] + R[1, 0]) / k, (R[0, 2] + R[2, 0]) / k]
    elif R[1, 1] > R[2, 2]:
        k = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / k, (R[0, 1] + R[1, 0]) / k, 0.25 * k, (R[1, 2] + R[2, 1]) / k]
    else:
        k = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / k, (R[0, 2] + R[2, 0]) / k, (R[1, 2] + R[2, 1]) / k, 0.25 * k]
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def gaussians_in_crs(g: dict[str, np.ndarray], geo: Georef) -> dict[str, np.ndarray]:
    """The Gaussians of read_gaussian_ply moved into the CRS: means [N, 3] float64 (metres),
    quats [N, 4] rotated by the georeference, scales [N, 3] linear metres, opacities [N]."""
    q = normalized_quats(g["quats"]).astype(np.float64)
    return {
        "means": geo.apply(g["means"]),
        "quats": _quat_mul(_rot_to_quat(geo.rotation)[None], q),
        "scales": np.exp(g["log_scales"].astype(np.float64)) * geo.scale,
        "opacities": sigmoid(g["opacity_logits"]).astype(np.float64),
    }


def default_bounds(
    means: np.ndarray, opacities: np.ndarray, gsd: float
) -> tuple[float, float, float, float]:
    """West, south, east, north around the Gaussians that matter: the 0.5th to 99.5th
    percentile of the centres with opacity >= 0.5 (all when fewer than 100), plus 2 % a side,
    snapped outwards to the GSD grid (floaters far out do not blow up the map)."""
    sel = opacities >= 0.5
    pts = means[sel] if sel.sum() >= 100 else means
    lo = np.percentile(pts[:, :2], 0.5, axis=0)
    hi = np.percentile(pts[:, :2], 99.5, axis=0)
    pad = 0.02 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    w, s = math.floor(lo[0] / gsd) * gsd, math.floor(lo[1] / gsd) * gsd
    e, n = math.ceil(hi[0] / gsd) * gsd, math.ceil(hi[1] / gsd) * gsd
    return float(w), float(s), float(e), float(n)


def _colors_looking_down(g: dict[str, np.ndarray], geo: Georef, degree: int):
    """[N, 3] RGB of each Gaussian seen from above (SH along the model-frame down direction)."""
    import torch

    from sharpsplat.render.reference import eval_sh

    sh = np.concatenate([g["sh_dc"].reshape(-1, 1, 3), g["sh_rest"]], axis=1)
    coeffs = torch.from_numpy(sh[:, : (degree + 1) ** 2].astype(np.float32))
    down = geo.rotation.T @ np.array([0.0, 0.0, -1.0])  # CRS down in the model frame
    dirs = torch.tensor(down, dtype=torch.float32).expand(coeffs.shape[0], 3)
    return torch.clamp_min(eval_sh(degree, coeffs, dirs) + 0.5, 0.0)


def _write_geotiff(path: Path, arrays: np.ndarray, profile: dict[str, Any], interp=None) -> None:
    """[C, H, W] into a GeoTIFF, atomically (a temporary file beside it, then a rename)."""
    import rasterio

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp.tif", dir=path.parent)
    os.close(fd)
    try:
        with rasterio.open(tmp, "w", **profile) as dst:
            dst.write(arrays)
            if interp is not None:
                dst.colorinterp = interp
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)  # mkstemp made it 0600; finished files: the usual mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def render_ortho(
    run: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    gsd: float,
    iteration: int | None = None,
    bounds: tuple[float, float, float, float] | None = None,
    min_alpha: float = 0.5,
    backend: str = "cpu",
    block: int = 2048,
    dsm_max_scale: float | None = MAX_SCALE_M,
    max_height: float | str | None = "cameras",
) -> OrthoResult:
    """Render RUN's model top-down into ``out_dir``/orthophoto.tif, dsm.tif and preview.png.

    Args:
        run: a run folder (its last ``point_cloud/iteration_<N>/point_cloud.ply``) or a PLY;
            it must be georeferenced (see `sharpsplat.scene.georef.find_georef`).
        gsd: ground sampling distance, metres per pixel.
        bounds: (west, south, east, north) in CRS metres; default `default_bounds`.
        min_alpha: accumulated opacity below which a pixel is nodata.
        backend: "cpu" (C++ compositor) or "reference" (PyTorch; slow, for tests).
        block: render the map in blocks of at most block x block pixels.
        dsm_max_scale: the DSM leaves out Gaussians whose largest standard deviation exceeds
            this many metres (None: keep all): the few huge Gaussians a model grows under
            thin ground (a background plate, tens of metres wide and deep) would drag the
            expected depth far down; the orthophoto keeps them (they are part of its colour).
        max_height: both leave out Gaussians centred above this CRS height; "cameras"
            (default): the lowest camera of the georeference (nothing above the flight is in
            front of a camera looking down: untrained, they veil the map); None: keep all.

    Raises:
        ValueError: a run that is not georeferenced, a bad GSD or bounds, a map over
            MAX_PIXELS.
    """
    import rasterio
    import torch
    from PIL import Image
    from rasterio.enums import ColorInterp
    from rasterio.transform import Affine

    from sharpsplat.gaussians.ply import read_gaussian_ply
    from sharpsplat.render.ortho import rasterize_ortho

    t_start = time.perf_counter()
    if not (gsd > 0 and math.isfinite(gsd)):
        raise ValueError(f"--gsd must be a positive number of metres per pixel, got {gsd}")
    if not 0.0 < min_alpha < 1.0:
        raise ValueError(f"--min-alpha must lie in (0, 1), got {min_alpha}")
    run = Path(run)
    ply = find_run_ply(run, iteration)
    geo_path = find_georef(run)
    if geo_path is None:
        raise ValueError(
            f"{run} is not georeferenced (no georef.json in the run or its dataset): run "
            "`sharpsplat georef DATA` (photos with GPS, or --gcp FILE), then train or ortho again"
        )
    geo = Georef.load(geo_path)
    g = read_gaussian_ply(ply)
    n = len(g["means"])
    if n == 0:
        raise ValueError(f"{ply} holds no Gaussians")
    c = gaussians_in_crs(g, geo)
    if max_height == "cameras":
        heights = geo.report.get("camera_heights_m")
        max_height = float(heights[0]) if heights else None
    keep = np.ones(n, bool)
    if max_height is not None:
        keep &= c["means"][:, 2] <= float(max_height)
    dropped = int(n - keep.sum())
    if not keep.any():
        raise ValueError(f"no Gaussian of {ply} lies under --max-height {max_height}")
    c = {k: v[keep] for k, v in c.items()}
    g = {k: v[keep] for k, v in g.items()}
    # The DSM's surface: without the few huge Gaussians (the colour keeps them: they are
    # part of the trained appearance, a background plate under thin ground).
    surface = np.ones(len(c["means"]), bool)
    if dsm_max_scale is not None:
        surface &= c["scales"].max(axis=1) <= dsm_max_scale
    if not surface.any():
        raise ValueError(f"no Gaussian of {ply} has a standard deviation under {dsm_max_scale} m")
    if bounds is None:
        bounds = default_bounds(c["means"], c["opacities"], gsd)
    west, south, east, north = (float(v) for v in bounds)
    if not (east > west and north > south):
        raise ValueError("--bounds must be west south east north with east > west, north > south")
    width = max(1, int(round((east - west) / gsd)))
    height = max(1, int(round((north - south) / gsd)))
    if width * height > MAX_PIXELS:
        raise ValueError(
            f"the map would be {width}x{height} pixels at {gsd} m/px; choose a larger --gsd or "
            "smaller --bounds"
        )

    # Local frame: east, north relative to the map's north-west corner; heights as they are.
    origin = np.array([west, north, 0.0])
    means = c["means"] - origin
    sigma = c["scales"].max(axis=1)
    top = float((means[:, 2] + 3.0 * sigma).max()) + 1.0  # the camera: above every Gaussian
    # How far a Gaussian's footprint reaches on the map: its 3-sigma radius after the 0.3 px^2
    # dilation, rounded up to pixels (render.ortho), with room to spare, in metres.
    reach = 3.0 * np.sqrt(sigma**2 + gsd**2) + 2.0 * gsd
    degree = int(round(math.sqrt(g["sh_rest"].shape[1] + 1))) - 1
    colors = _colors_looking_down(g, geo, degree)
    f32 = torch.float32
    t_means = torch.tensor(means, dtype=f32)
    t_quats = torch.tensor(c["quats"], dtype=f32)
    t_scales = torch.tensor(c["scales"], dtype=f32)
    t_op = torch.tensor(c["opacities"], dtype=f32)
    R = torch.tensor([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])  # x east, y south, z down

    # Blocks are whole 16-pixel tiles, so each block bins its Gaussians into the tiles the
    # whole map would have: the map does not depend on the block size.
    block = max(16, -(-int(block) // 16) * 16)
    rgba = np.zeros((4, height, width), np.uint8)
    dsm = np.full((1, height, width), DSM_NODATA, np.float32)
    px = 1.0 / gsd
    ex, ny = means[:, 0], means[:, 1]
    vm = torch.eye(4)
    vm[:3, :3] = R
    vm[:3, 3] = -R @ torch.tensor([0.0, 0.0, top])

    def render(sel: np.ndarray, bx: int, by: int, bw: int, bh: int):
        idx = torch.from_numpy(np.flatnonzero(sel))
        K = torch.tensor([[px, 0.0, -bx], [0.0, px, -by], [0.0, 0.0, 1.0]])
        return rasterize_ortho(
            t_means[idx], t_quats[idx], t_scales[idx], t_op[idx], colors[idx], vm, K, bw, bh,
            backend=backend,
        )  # fmt: skip

    for by in range(0, height, block):
        for bx in range(0, width, block):
            bw, bh = min(block, width - bx), min(block, height - by)
            # Gaussians that can reach this block, in local metres.
            x0, x1 = bx * gsd, (bx + bw) * gsd
            y0, y1 = -(by + bh) * gsd, -by * gsd
            sel = (ex + reach > x0) & (ex - reach < x1) & (ny + reach > y0) & (ny - reach < y1)
            if not sel.any():
                continue
            out = render(sel, bx, by, bw, bh)
            alpha = out.alpha[..., 0].numpy()
            ok = alpha >= min_alpha
            rgb = out.image.numpy() / np.maximum(alpha, 1e-6)[..., None]
            rgb = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
            rgb[~ok] = 0
            rgba[:3, by : by + bh, bx : bx + bw] = np.moveaxis(rgb, -1, 0)
            rgba[3, by : by + bh, bx : bx + bw] = np.where(ok, 255, 0)
            if not surface.all():
                if not (sel & surface).any():
                    continue
                out = render(sel & surface, bx, by, bw, bh)
                ok = out.alpha[..., 0].numpy() >= min_alpha
            height_m = top - out.depth[..., 0].numpy().astype(np.float64)
            dsm[0, by : by + bh, bx : bx + bw] = np.where(ok, height_m, DSM_NODATA)

    out_dir = Path(out_dir)
    crs = rasterio.crs.CRS.from_wkt(geo.crs_wkt) if geo.crs_wkt else geo.crs
    transform = Affine(gsd, 0.0, west, 0.0, -gsd, north)  # rasterio's from_origin
    common = dict(
        driver="GTiff", width=width, height=height, crs=crs, transform=transform,
        tiled=True, blockxsize=256, blockysize=256, compress="deflate", BIGTIFF="IF_SAFER",
    )  # fmt: skip
    ortho_path = out_dir / "orthophoto.tif"
    dsm_path = out_dir / "dsm.tif"
    interp = [ColorInterp.red, ColorInterp.green, ColorInterp.blue, ColorInterp.alpha]
    _write_geotiff(
        ortho_path,
        rgba,
        dict(common, count=4, dtype="uint8", photometric="RGB", alpha="YES"),
        interp,
    )
    _write_geotiff(
        dsm_path, dsm, dict(common, count=1, dtype="float32", nodata=DSM_NODATA, predictor=3)
    )
    preview_path = out_dir / "preview.png"
    im = Image.fromarray(np.moveaxis(rgba, 0, -1), "RGBA")
    im.thumbnail((1600, 1600), Image.Resampling.LANCZOS)
    atomic_save(preview_path, lambda f: im.save(f, format="PNG"))

    valid = rgba[3] > 0
    vals = dsm[0][dsm[0] != DSM_NODATA]
    rng = (float(np.percentile(vals, 1)), float(np.percentile(vals, 99))) if vals.size else (0, 0)
    return OrthoResult(
        orthophoto=ortho_path,
        dsm=dsm_path,
        preview=preview_path,
        crs=geo.crs,
        gsd=float(gsd),
        bounds=(west, south, east, north),
        width=width,
        height=height,
        valid_fraction=float(valid.mean()),
        dsm_fraction=float(vals.size / dsm[0].size),
        dsm_range=rng,
        num_gaussians=n - dropped,
        seconds=time.perf_counter() - t_start,
        left_out=dropped,
        dsm_left_out=int((~surface).sum()),
        max_height=None if max_height is None else float(max_height),
        max_scale=dsm_max_scale,
    )
