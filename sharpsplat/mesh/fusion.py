"""TSDF fusion of depth maps into a coloured triangle mesh (Open3D), and the run-folder driver.

- :func:`fuse_depth_maps`: any posed depth (+ colour) images -> mesh (no Gaussians involved:
  tests feed analytic depth maps);
- :func:`gaussian_frames`: a trained model's expected depth and colour from a list of views,
  depth kept only where the accumulated alpha exceeds a threshold;
- :func:`extract_run_mesh`: a run folder -> mesh file (+ a JSON sidecar with the settings).

Conventions: ``viewmat`` world-to-camera (OpenCV axes), ``K`` in pixels with pixel centres at
i + 0.5 (COLMAP, as the renderer), depth = camera z (``RenderOutput.depth``).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sharpsplat.atomic import atomic_write_text
from sharpsplat.mesh.io import MESH_EXTENSIONS, check_mesh_extension, write_mesh
from sharpsplat.mesh.o3d import open3d

DEFAULT_VOXEL_DIVISOR = 256  # voxel = extent / this; /512 was worse on the town (docs/mesh.md)
DEFAULT_TRUNC_VOXELS = 4.0  # TSDF truncation, in voxels
DEFAULT_MIN_ALPHA = 0.5
DEFAULT_RADIUS_FACTOR = 1.5  # fuse only points within this many extents of the cameras' centre


@dataclass
class Frame:
    """One posed depth image. ``depth`` [H, W] camera z (0 or non-finite = no depth),
    ``color`` [H, W, 3] float in [0, 1] or uint8 (None = grey), ``K`` [3, 3], ``viewmat`` [4, 4]."""

    depth: np.ndarray
    K: np.ndarray
    viewmat: np.ndarray
    color: np.ndarray | None = None
    name: str = ""


def _progress(it: Iterable, total: int | None, show: bool, desc: str) -> Iterable:
    if not show:
        return it
    from tqdm import tqdm

    return tqdm(it, total=total, desc=desc, unit="view", leave=False)


def fuse_depth_maps(
    frames: Iterable[Frame],
    *,
    voxel: float,
    trunc: float | None = None,
    depth_max: float = math.inf,
    center: Sequence[float] | None = None,
    radius: float | None = None,
    progress: bool = False,
    total: int | None = None,
) -> Any:
    """TSDF-fuse ``frames`` and run marching cubes (Open3D's hashed ``VoxelBlockGrid``, the
    tensor API: the legacy ``ScalableTSDFVolume`` of open3d-cpu 0.20 extracts empty meshes).

    Args:
        voxel: voxel edge in scene units.
        trunc: truncation distance of the signed distance (default 4 voxels).
        depth_max: depths beyond this are ignored.
        center, radius: when both are given, pixels whose 3D point lies farther than
            ``radius`` from ``center`` are ignored (far background of an aerial survey).
        progress: a tqdm bar over the frames (``total`` = their number, if known).
    Returns:
        ``open3d.geometry.TriangleMesh`` (legacy) with vertex colours and normals (may be
        empty).
    """
    o3d = open3d()
    o3c = o3d.core

    if not (voxel > 0 and math.isfinite(voxel)):
        raise ValueError(f"voxel size must be a positive number, got {voxel}")
    trunc = DEFAULT_TRUNC_VOXELS * voxel if trunc is None else float(trunc)
    if not trunc > 0:
        raise ValueError(f"truncation must be positive, got {trunc}")
    cpu = o3c.Device("CPU:0")
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=float(voxel),
        block_resolution=16,
        block_count=10_000,  # the hash map grows as needed
        device=cpu,
    )
    mult = trunc / voxel
    ctr = None if center is None or radius is None else np.asarray(center, np.float64)
    dmax = float(depth_max) if math.isfinite(depth_max) else 1e9
    fused = 0
    for fr in _progress(frames, total, progress, "mesh: fusing"):
        depth = np.asarray(fr.depth, np.float32).copy()
        if depth.ndim == 3:
            depth = depth[..., 0]
        h, w = depth.shape
        depth[~np.isfinite(depth) | (depth <= 0) | (depth > dmax)] = 0.0
        K = np.asarray(fr.K, np.float64)
        if ctr is not None:
            depth[_outside_sphere(depth, K, np.asarray(fr.viewmat, np.float64), ctr, radius)] = 0
        if not (depth > 0).any():
            continue
        if fr.color is None:
            color = np.full((h, w, 3), 0.5, np.float32)
        elif np.asarray(fr.color).dtype == np.uint8:
            color = np.asarray(fr.color, np.float32)[..., :3] / 255.0
        else:
            color = np.clip(np.asarray(fr.color, np.float32)[..., :3], 0, 1)
        # K as is: the grid's integration looks a voxel up in pixel floor(K x), the pixel
        # whose square [i, i + 1) holds it -- our convention (centres at i + 0.5). Shifting
        # by half a pixel biases surfaces seen at grazing angles by half a pixel's depth step.
        intr = o3c.Tensor(K, o3c.float64)
        extr = o3c.Tensor(np.asarray(fr.viewmat, np.float64), o3c.float64)
        dimg = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth)))
        cimg = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(color)))
        blocks = grid.compute_unique_block_coordinates(dimg, intr, extr, 1.0, dmax, mult)
        grid.integrate(blocks, dimg, cimg, intr, intr, extr, 1.0, dmax, mult)
        fused += 1
    if fused == 0:
        return o3d.geometry.TriangleMesh()
    mesh = grid.extract_triangle_mesh(weight_threshold=1.0).to_legacy()
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    return mesh


def _outside_sphere(
    depth: np.ndarray, K: np.ndarray, viewmat: np.ndarray, center: np.ndarray, radius: float
) -> np.ndarray:
    """[H, W] bool: pixels whose back-projected point lies farther than radius from center."""
    h, w = depth.shape
    u = (np.arange(w) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(h) + 0.5 - K[1, 2]) / K[1, 1]
    cam = (
        np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((h, w))), -1)
        * depth[..., None]
    )
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    world = (cam - t) @ R  # R^T (x - t)
    return np.linalg.norm(world - center, axis=-1) > radius


def gaussian_frames(
    model: Any,
    views: Sequence[Any],
    *,
    min_alpha: float = DEFAULT_MIN_ALPHA,
    background: Sequence[float] = (0.0, 0.0, 0.0),
    backend: str = "auto",
    alpha_max: float | None = None,
    antialias: str = "none",
) -> Iterator[Frame]:
    """Renders each view of ``model`` and yields its :class:`Frame`: the expected depth
    (``RenderOutput.depth``, already normalised by the accumulated weight; for 2DGS surfels the
    median depth) where the alpha exceeds ``min_alpha``, 0 elsewhere, and the rendered colour."""
    import torch

    from sharpsplat.gaussians.filter3d import render_settings
    from sharpsplat.gaussians.render import render_view

    bg = torch.tensor(list(background), dtype=torch.float32)
    extra: dict[str, Any] = dict(render_settings(antialias))
    if alpha_max is not None:
        extra["alpha_max"] = alpha_max
    for view in views:
        with torch.no_grad():
            out = render_view(model, view, background=bg, backend=backend, **extra)
        # 2DGS: the median depth (the paper meshes from it: the surface where transmittance
        # halves, not an average over the surfels behind it)
        d = out.median_depth if out.median_depth is not None else out.depth
        depth = d[..., 0].detach().float().cpu().numpy()
        alpha = out.alpha[..., 0].detach().float().cpu().numpy()
        depth = np.where(alpha > min_alpha, depth, 0.0).astype(np.float32)
        color = out.image.detach().float().cpu().clamp(0, 1).numpy()
        yield Frame(depth, np.asarray(view.K), np.asarray(view.viewmat), color, view.name)


def decimate(mesh: Any, triangles: int) -> Any:
    """Quadric decimation to at most ``triangles`` triangles (no-op when already smaller)."""
    if triangles < 1:
        raise ValueError(f"--decimate wants a positive triangle count, got {triangles}")
    if len(mesh.triangles) <= triangles:
        return mesh
    out = mesh.simplify_quadric_decimation(target_number_of_triangles=int(triangles))
    out.remove_degenerate_triangles()
    out.remove_unreferenced_vertices()
    out.compute_vertex_normals()
    return out


@dataclass
class MeshResult:
    """What :func:`extract_run_mesh` wrote and how."""

    path: Path
    info: dict[str, Any]


def extract_run_mesh(
    run: str | os.PathLike,
    out: str | os.PathLike | None = None,
    *,
    iteration: int | None = None,
    voxel: float | None = None,
    trunc_voxels: float = DEFAULT_TRUNC_VOXELS,
    min_alpha: float = DEFAULT_MIN_ALPHA,
    radius_factor: float | None = DEFAULT_RADIUS_FACTOR,
    decimate_to: int | None = None,
    data: str | os.PathLike | None = None,
    backend: str = "auto",
    georeference: bool = True,
    progress: bool = False,
) -> MeshResult:
    """Fuses the run's rendered depth and colour over its training views into a mesh file.

    Args:
        run: run folder (``config.json``, ``point_cloud/iteration_<N>/point_cloud.ply``).
        out: mesh file (.ply, .obj, .glb, .gltf); default ``RUN/mesh/iteration_<N>.ply``.
            A .obj/.glb/.gltf is written with a .ply of the same stem beside it.
        iteration: which saved iteration (default the last).
        voxel: voxel edge (default scene extent / 256); ``trunc_voxels``: TSDF truncation.
        min_alpha: depth only where the rendered alpha exceeds it.
        radius_factor: fuse only points within this many scene extents of the mean camera
            centre (None: all); Gaussians centred beyond it are left out of the depth renders.
        decimate_to: quadric decimation to this many triangles (None: none).
        data: the dataset (default the run's config.json ``data``).
        georeference: apply the run's georef.json (if any) to the vertices.
    Raises:
        FileNotFoundError: no run / PLY / dataset; ValueError: a bad option or extension.
    """
    import torch

    from sharpsplat.config import load_config
    from sharpsplat.export.dispatch import find_run_ply
    from sharpsplat.gaussians.model import GaussianModel
    from sharpsplat.scene import load_scene

    t0 = time.perf_counter()
    run = Path(run)
    if not run.is_dir():
        raise FileNotFoundError(f"run folder {run} does not exist")
    if out is not None:
        check_mesh_extension(out)
    if voxel is not None and not (voxel > 0 and math.isfinite(voxel)):
        raise ValueError(f"--voxel must be a positive size in scene units, got {voxel}")
    if not trunc_voxels > 0:
        raise ValueError(f"--trunc must be a positive number of voxels, got {trunc_voxels}")
    if not 0.0 <= min_alpha < 1.0:
        raise ValueError(f"--min-alpha must lie in [0, 1), got {min_alpha}")
    if decimate_to is not None and decimate_to < 1:
        raise ValueError(f"--decimate wants a positive triangle count, got {decimate_to}")
    cfg = load_config(run / "config.json")
    ply = find_run_ply(run, iteration)
    it_name = ply.parent.name.removeprefix("iteration_")
    data_path = Path(data) if data is not None else Path(cfg.data)
    if not data_path.exists():
        raise FileNotFoundError(
            f"the run's dataset {data_path} (from {run / 'config.json'}) is not there; "
            "pass --data DATA"
        )
    scene = load_scene(data_path, downscale=cfg.downscale, test_every=cfg.test_every)
    views = scene.train or scene.test
    if not views:
        raise ValueError(f"{data_path} has no views to fuse")
    extent = float(scene.extent)
    voxel = float(voxel) if voxel is not None else extent / DEFAULT_VOXEL_DIVISOR
    centres = np.array([v.camera_center for v in views])
    center = centres.mean(0)
    radius = None if radius_factor is None else float(radius_factor) * extent
    if out is None:
        out = run / "mesh" / f"iteration_{it_name}.ply"
    out = Path(out)

    model = GaussianModel.from_ply(ply)
    if radius is not None:
        # What lies beyond the fused sphere is left out of the depth renders too: a far
        # backdrop (init.far_points) would otherwise pull the expected depth of every pixel
        # that is not fully opaque back towards it.
        far = torch.linalg.norm(
            model.params["means"].detach().double() - torch.from_numpy(center), dim=1
        )
        keep = far <= radius
        if not bool(keep.all()):
            params = {k: v.detach()[keep] for k, v in model.params.items()}
            model = GaussianModel(params, model.sh_degree, primitive=model.primitive)
    if backend in ("auto", "cuda") and torch.cuda.is_available():
        model = model.to("cuda")
    frames = gaussian_frames(
        model,
        views,
        min_alpha=min_alpha,
        background=tuple(cfg.background),
        backend=backend,
        alpha_max=cfg.alpha_max,
        antialias=cfg.antialias,
    )
    mesh = fuse_depth_maps(
        frames,
        voxel=voxel,
        trunc=trunc_voxels * voxel,
        depth_max=(radius + float(np.linalg.norm(centres - center, axis=1).max()))
        if radius is not None
        else math.inf,
        center=center if radius is not None else None,
        radius=radius,
        progress=progress,
        total=len(views),
    )
    n_fused = len(mesh.triangles)
    if n_fused == 0:
        raise ValueError(
            f"the fused mesh is empty: no rendered pixel of {ply} has alpha > {min_alpha} "
            "within the fusion radius (try --min-alpha lower or --radius larger)"
        )
    if decimate_to is not None:
        mesh = decimate(mesh, decimate_to)

    geo_info = None
    if georeference:
        from sharpsplat.scene.georef import Georef, find_georef

        gpath = find_georef(run)
        if gpath is not None:
            geo = Georef.load(gpath)
            v = np.asarray(mesh.vertices)
            mesh.vertices = type(mesh.vertices)(geo.apply(v))
            if mesh.has_vertex_normals():
                mesh.vertex_normals = type(mesh.vertex_normals)(
                    np.asarray(mesh.vertex_normals) @ geo.rotation.T
                )
            geo_info = {"file": str(gpath), "crs": geo.crs, "model_to_crs": geo.matrix.tolist()}

    written = write_mesh(mesh, out)
    info = {
        "run": str(run),
        "ply": str(ply),
        "data": str(data_path),
        "views": len(views),
        "scene_extent": extent,
        "voxel": voxel,
        "trunc": trunc_voxels * voxel,
        "min_alpha": min_alpha,
        "fusion_center": center.tolist(),
        "fusion_radius": radius,
        "triangles_fused": n_fused,
        "triangles": len(mesh.triangles),
        "vertices": len(mesh.vertices),
        "decimate": decimate_to,
        "georeference": geo_info,
        "files": [str(p) for p in written],
        "seconds": round(time.perf_counter() - t0, 2),
    }
    atomic_write_text(sidecar_path(out), json.dumps(info, indent=1) + "\n")
    return MeshResult(out, info)


def sidecar_path(mesh_path: str | os.PathLike) -> Path:
    """``mesh.ply`` -> ``mesh.json``: the settings a mesh was extracted with."""
    return Path(mesh_path).with_suffix(".json")


__all__ = [
    "MESH_EXTENSIONS",
    "Frame",
    "MeshResult",
    "decimate",
    "extract_run_mesh",
    "fuse_depth_maps",
    "gaussian_frames",
    "sidecar_path",
]
