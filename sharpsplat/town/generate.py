"""The procedural UAV town: SharpSplat's built-in example scene, written as a COLMAP dataset.

``generate_town(out_dir, seed=0)`` lays out a small town (``layout``), flies a survey over
it (two oblique orbits plus an oblique lawn-mower grid), ray-casts each view with supersampling
(``raycast``), and writes::

    OUT/images/0000.png ...         RGB, 8 bit
    OUT/masks/0000.png ...          ground-truth building masks, 255 building / 0 other
    OUT/sparse/0/                   COLMAP binary model (PINHOLE cameras, OpenCV poses, points3D)
    OUT/town.json                   seed, parameters, layout, flight plan
    OUT/gt_mesh.ply                 ground-truth building surfaces (``surface``), world frame

The points3D are sampled where a real SfM run finds them (textured pixels: window corners,
markings, roof tiles), lifted to their exact 3D hit point, perturbed by a little Gaussian noise
and given a track of every view that sees them unoccluded, with 2D keypoints at their exact
projections -- so the model has realistic reprojection errors of a fraction of a pixel.

Mask rule: a pixel is building when strictly more than half of its ``samples x samples`` rays
hit a building part (walls, roofs, chimneys, rooftop units). Trees, cars, roads, ground and
sky are never building.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from sharpsplat.options import check_fields, option
from sharpsplat.town import layout, raycast
from sharpsplat.town.surface import GT_MESH_FILE, write_gt_mesh

FORMAT_VERSION = 1
MATCH_ANGLE_DEG = 50.0  # a feature is tracked only in views within this angle of its own


@dataclass
class TownParams:
    """Everything that defines a generated town (saved in town.json); the fields declared with
    `option` are also the flags of `sharpsplat town`."""

    seed: int = option(0, "layout/flight/texture seed", ge=0)
    # 96 views hold out 12 at every 8th: enough test views that one bad view moves the mean
    # little (the comparison protocol's town, docs/evaluation.md)
    num_views: int = option(96, "number of drone views", flag="views", ge=1)
    width: int = option(320, "image width in pixels", ge=8)
    height: int = option(240, "image height in pixels", ge=8)
    num_buildings: int = option(10, "buildings to place", flag="buildings", ge=0)
    num_trees: int = option(26, "trees", flag="trees", ge=0)
    num_cars: int = option(10, "cars on the roads", flag="cars", ge=0)
    # supersampling: samples x samples stratified rays per pixel
    samples: int = option(3, "anti-aliasing: N x N rays per pixel", ge=1)
    hfov_deg: float = option(65.0, "horizontal field of view, degrees", flag="fov", gt=0, le=170)
    points_per_view: int = 160
    point_noise_m: float = 0.03
    keypoint_noise_px: float = 0.3  # feature localisation error, like SIFT's
    shadows: bool = True


def look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """[4, 4] world-to-camera (OpenCV: x right, y down, z forward) for a camera at ``position``
    looking at ``target`` with the world's +z up."""
    f = target - position
    f = f / np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    dn = np.cross(f, r)
    R = np.stack([r, dn, f])
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, -R @ position
    return M


def flight_plan(num_views: int, half_size: float, rng: np.random.Generator) -> list[dict]:
    """Survey poses: two oblique orbits (2/3 of the views) and an oblique lawn-mower grid.

    Returns one dict per view with ``viewmat`` ([4, 4] world-to-camera), ``leg`` and position.
    The orbit looks at the town centre; each grid view looks at its grid point from 29 m
    behind it along the flight direction, 50 m up (about 60 degrees below the horizon).
    """
    if num_views < 1:
        raise ValueError("town: num_views must be >= 1")
    n_grid = num_views // 3 if num_views >= 6 else 0
    n_orbit = num_views - n_grid
    n_in = n_orbit // 2
    rings = [(1.55 * half_size, 34.0, n_orbit - n_in, 0.0), (1.1 * half_size, 48.0, n_in, 0.5)]
    poses = []
    for ring, (radius, alt, n, phase) in enumerate(rings):
        for k in range(n):
            az = 2 * np.pi * (k + phase) / n + rng.normal(0, 0.02)
            pos = np.array([radius * np.cos(az), radius * np.sin(az), alt + rng.normal(0, 0.8)])
            target = np.array([0.0, 0.0, 4.0]) + rng.normal(0, 1.5, 3) * [1, 1, 0.3]
            poses.append({"leg": f"orbit{ring}", "position": pos, "viewmat": look_at(pos, target)})
    if n_grid:
        rows = max(int(round(np.sqrt(n_grid))), 1)
        per_row = [n_grid // rows + (1 if r < n_grid % rows else 0) for r in range(rows)]
        span = 0.7 * half_size
        for r, nr in enumerate(per_row):
            y = -span + 2 * span * (r + 0.5) / rows
            heading = 1.0 if r % 2 == 0 else -1.0  # lawn-mower: alternate flight direction
            for k in range(nr):
                x = heading * (-span + 2 * span * (k + 0.5) / nr)
                target = np.array([x, y, 0.0])
                yaw_err = rng.normal(0, 0.05)
                back = 29.0 * np.array([heading * np.cos(yaw_err), np.sin(yaw_err), 0.0])
                pos = target - back + np.array([0.0, 0.0, 50.0 + rng.normal(0, 0.8)])
                poses.append({"leg": "grid", "position": pos, "viewmat": look_at(pos, target)})
    return poses


def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """[3, 3] PINHOLE K with square pixels and the principal point at the image centre."""
    f = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])


def _save_png(path: Path, array: np.ndarray) -> None:

    Image.fromarray(array).save(path, optimize=False, compress_level=6)


def _to_u8(image: np.ndarray) -> np.ndarray:
    return (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)


def _pick_points(vr, rng: np.random.Generator, count: int, max_dist: float) -> np.ndarray:
    """Pixel indices [count] where SfM would find features: weighted by gradient magnitude."""
    gray = vr.image @ np.array([0.299, 0.587, 0.114], np.float32)
    gx = np.zeros_like(gray)
    gy = np.zeros_like(gray)
    gx[:, 1:-1] = gray[:, 2:] - gray[:, :-2]
    gy[1:-1] = gray[2:] - gray[:-2]
    g = np.hypot(gx, gy).ravel()
    ok = (vr.centre_oid.ravel() >= 0) & (
        np.linalg.norm(vr.centre_p.reshape(-1, 3)[:, :2], axis=1) < max_dist
    )
    # Features live on texture: weight by gradient, with a small floor so flat areas get a few.
    w = np.where(ok, g + 0.01, 0.0)
    if w.sum() <= 0:
        return np.zeros(0, np.int64)
    k = min(count, int((w > 0).sum()))
    return rng.choice(len(w), size=k, replace=False, p=w / w.sum())


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


_JOB: dict | None = None  # the render job, inherited by forked workers


def _resolve_workers(workers: int | None, n_views: int) -> int:

    if workers is None:
        workers = min(os.cpu_count() or 1, 8)
    if "fork" not in mp.get_all_start_methods():
        workers = 1  # no fork (Windows): render in this process
    return max(1, min(int(workers), n_views))


def _progress(it, total: int, show: bool):
    if not show:
        return it

    return tqdm(it, total=total, desc="town: rendering", unit="view")


def _render_one(i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render view i of the current job, write its image and mask; return its depth buffer
    ([H, W] min z over the pixel's samples) and the picked SfM-like points (xyz [k, 3], rgb)."""
    job = _JOB
    assert job is not None
    p = job["params"]
    vr = raycast.render_view(
        job["town"], job["tables"], job["smap"], job["plan"][i]["viewmat"], job["K"], p.width,
        p.height, p.samples, job["cam"],
    )  # fmt: skip
    name = job["names"][i]
    _save_png(job["dir"] / "images" / name, _to_u8(vr.image))
    mask = np.where(vr.building_frac > 0.5, 255, 0).astype(np.uint8)
    _save_png(job["dir"] / "masks" / name, mask)
    pk = _pick_points(vr, np.random.default_rng([p.seed, 3, i]), p.points_per_view, job["max_dist"])
    return vr.zmin, vr.centre_p.reshape(-1, 3)[pk], vr.image.reshape(-1, 3)[pk]


def generate_town(
    out_dir: str | os.PathLike,
    *,
    seed: int = TownParams.seed,
    num_views: int = TownParams.num_views,
    width: int = TownParams.width,
    height: int = TownParams.height,
    num_buildings: int = TownParams.num_buildings,
    num_trees: int = TownParams.num_trees,
    num_cars: int = TownParams.num_cars,
    samples: int = TownParams.samples,
    hfov_deg: float = TownParams.hfov_deg,
    overwrite: bool = False,
    progress: bool = False,
    workers: int | None = None,
) -> Path:
    """Generate the procedural UAV town as a COLMAP dataset in ``out_dir``.

    Deterministic: the same arguments give byte-identical images, masks and model.
    The dataset is built in ``<out_dir>.tmp`` and renamed into place at the end, so an
    interrupted run never leaves a complete-looking folder.

    Args:
        out_dir: output folder (must not exist unless ``overwrite``).
        seed: layout, flight-jitter and texture seed.
        num_views: images in the survey (orbit 2/3, grid 1/3).
        width, height: image size in pixels.
        num_buildings, num_trees, num_cars: object counts.
        samples: supersampling, ``samples x samples`` rays per pixel (>= 1).
        hfov_deg: horizontal field of view of the (PINHOLE) camera in degrees.
        overwrite: replace an existing ``out_dir``.
        progress: show a tqdm progress bar and a summary line.
        workers: processes rendering views in parallel (None: one per CPU core, at most 8;
            1: in this process). The output does not depend on it.

    Returns:
        The dataset folder.
    """

    params = TownParams(
        seed=int(seed), num_views=int(num_views), width=int(width), height=int(height),
        num_buildings=int(num_buildings), num_trees=int(num_trees), num_cars=int(num_cars),
        samples=int(samples), hfov_deg=float(hfov_deg),
    )  # fmt: skip
    # (workers is not a parameter of the town: it never changes the output.)
    if params.width < 8 or params.height < 8:
        raise ValueError(f"town: image size {params.width}x{params.height} is too small (min 8x8)")
    if params.samples < 1:
        raise ValueError("town: samples must be >= 1")
    check_fields(params)
    if not 10.0 <= params.hfov_deg <= 150.0:
        raise ValueError(f"town: field of view {params.hfov_deg} deg is outside [10, 150]")
    if params.num_views < 1:
        raise ValueError("town: num_views must be >= 1")
    if min(params.num_buildings, params.num_trees, params.num_cars) < 0:
        raise ValueError("town: object counts must be >= 0")
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise ValueError(f"{out} already exists (use overwrite=True / --force to replace it)")
    tmp = out.with_name(out.name + ".tmp")
    _remove(tmp)
    try:
        stats = _write_dataset(tmp, params, workers, progress)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # nothing half-written is left behind
        raise
    if out.exists():
        # Swap in the new folder, then delete the old one: a crash between the two renames
        # leaves OUT.old and the complete OUT.tmp, never a half-written OUT.
        old = out.with_name(out.name + ".old")
        _remove(old)
        os.replace(out, old)
        os.replace(tmp, out)
        _remove(old)
    else:
        os.replace(tmp, out)
    if stats["buildings"] < params.num_buildings:
        print(
            f"town: placed {stats['buildings']} of {params.num_buildings} buildings "
            "(the four blocks have no room for more)",
            file=sys.stderr,
        )
    if progress:
        print(
            f"town: {stats['views']} views {params.width}x{params.height}, "
            f"{stats['points']} points, {stats['buildings']} buildings, rendered in "
            f"{stats['render_s']:.1f} s, total {stats['total_s']:.1f} s -> {out}"
        )
    return out


def _write_dataset(tmp: Path, params: TownParams, workers: int | None, progress: bool) -> dict:
    """Render and write the whole dataset into ``tmp``; returns a few statistics."""
    import pycolmap

    (tmp / "images").mkdir(parents=True)
    (tmp / "masks").mkdir()
    (tmp / "sparse" / "0").mkdir(parents=True)

    t0 = time.perf_counter()
    town = layout.build_town(
        params.seed, num_buildings=params.num_buildings, num_trees=params.num_trees,
        num_cars=params.num_cars,
    )  # fmt: skip
    tables = raycast.Tables(town)
    smap = raycast.shadow_map(town) if params.shadows and town.solids else None
    rng = np.random.default_rng([params.seed, 1])
    plan = flight_plan(params.num_views, town.half_size, rng)
    K = intrinsics(params.width, params.height, params.hfov_deg)
    cam = raycast.camera_dirs(
        K, params.width, params.height, params.samples, np.random.default_rng([params.seed, 2])
    )

    names = [f"{i:04d}.png" for i in range(len(plan))]
    global _JOB
    _JOB = {
        "town": town, "tables": tables, "smap": smap, "plan": plan, "K": K, "cam": cam,
        "params": params, "dir": tmp, "names": names, "max_dist": town.half_size * 1.6,
    }  # fmt: skip
    workers = _resolve_workers(workers, len(plan))
    try:
        if workers > 1:
            # fork: workers inherit the town (no pickling); each view is seeded by its index,
            # so the output does not depend on the number of workers.
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("fork")) as ex:
                results = list(
                    _progress(ex.map(_render_one, range(len(plan))), len(plan), progress)
                )
        else:
            results = list(_progress(map(_render_one, range(len(plan))), len(plan), progress))
    finally:
        _JOB = None
    t_render = time.perf_counter() - t0

    # --- sparse points: exact 3D of the picked pixels, tracks by visibility in every view.
    zbufs = [r[0] for r in results]
    xyz = np.concatenate([r[1] for r in results]).astype(np.float64)
    rgb = np.concatenate([r[2] for r in results])
    src = np.concatenate([np.full(len(r[1]), j) for j, r in enumerate(results)]).astype(np.int64)
    centres = np.array([p["position"] for p in plan])
    to_src = centres[src] - xyz
    to_src /= np.linalg.norm(to_src, axis=1, keepdims=True)
    W, H = params.width, params.height
    obs_uv = np.zeros((len(plan), len(xyz), 2))
    seen = np.zeros((len(plan), len(xyz)), bool)
    for j, pose in enumerate(plan):
        vm = pose["viewmat"]
        pc = xyz @ vm[:3, :3].T + vm[:3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * pc[:, 0] / z + K[0, 2]
            v = K[1, 1] * pc[:, 1] / z + K[1, 2]
        inside = (z > 0.1) & (u >= 0.5) & (u < W - 0.5) & (v >= 0.5) & (v < H - 0.5)
        ui = np.clip(u.astype(np.int64), 0, W - 1)
        vi = np.clip(v.astype(np.int64), 0, H - 1)
        zb = zbufs[j][vi, ui]
        # Visible: nothing in that pixel is clearly nearer than the point (2% + 5 cm slack).
        vis = inside & (z <= zb * 1.02 + 0.05)
        # Matching fails across large viewpoint changes: like SIFT, keep views within 50
        # degrees of the view the feature was found in.
        to_j = centres[j] - xyz
        cos = (to_j * to_src).sum(1) / np.linalg.norm(to_j, axis=1)
        vis &= (cos > np.cos(np.radians(MATCH_ANGLE_DEG))) | (src == j)
        seen[j], obs_uv[j] = vis, np.stack([u, v], 1)
    keep = seen.sum(0) >= 2  # SfM only triangulates points seen at least twice
    xyz, rgb, seen, obs_uv = xyz[keep], rgb[keep], seen[:, keep], obs_uv[:, keep]
    # Merge near-duplicates (two views picking the same window corner) on a 5 cm grid.
    _, first = np.unique(np.round(xyz / 0.05).astype(np.int64), axis=0, return_index=True)
    first = np.sort(first)
    xyz, rgb, seen, obs_uv = xyz[first], rgb[first], seen[:, first], obs_uv[:, first]
    nrng = np.random.default_rng([params.seed, 4])
    noisy = xyz + nrng.normal(0, params.point_noise_m, xyz.shape)
    obs_uv = obs_uv + nrng.normal(0, params.keypoint_noise_px, obs_uv.shape)
    obs_uv[..., 0] = np.clip(obs_uv[..., 0], 0, params.width - 1e-3)
    obs_uv[..., 1] = np.clip(obs_uv[..., 1], 0, params.height - 1e-3)

    # --- COLMAP model
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(
        model="PINHOLE", width=W, height=H, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
        camera_id=1,
    )  # fmt: skip
    rec.add_camera_with_trivial_rig(cam)
    point_index = []  # per image: point column of each keypoint
    for j, (pose, name) in enumerate(zip(plan, names, strict=True)):
        cols = np.nonzero(seen[j])[0]
        point_index.append(cols)
        img = pycolmap.Image(
            name=name, keypoints=obs_uv[j, cols].astype(np.float64), camera_id=1, image_id=j + 1
        )
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pose["viewmat"][:3, :4]))
    # Track elements: (image_id, keypoint index within that image).
    kp_of = np.full((len(plan), len(xyz)), -1, np.int64)
    for j, cols in enumerate(point_index):
        kp_of[j, cols] = np.arange(len(cols))
    col_u8 = _to_u8(rgb)
    for p in range(len(xyz)):
        views = np.nonzero(seen[:, p])[0]
        track = pycolmap.Track([pycolmap.TrackElement(int(j + 1), int(kp_of[j, p])) for j in views])
        rec.add_point3D(noisy[p], track, col_u8[p])
    rec.update_point_3d_errors()  # so the model reports its reprojection error, like SfM's
    rec.write(str(tmp / "sparse" / "0"))

    info = {
        "format_version": FORMAT_VERSION,
        "generator": "sharpsplat.town.generate",
        "params": asdict(params),
        "mask_rule": (
            "building = strictly more than half of a pixel's samples x samples rays hit a "
            "building part (walls, roofs, chimneys, rooftop units); trees, cars, roads, "
            "ground and sky are never building"
        ),
        "conventions": (
            "world in metres, z up, ground z = 0, town centred on the origin; poses in "
            "sparse/0 are world-to-camera, COLMAP/OpenCV axes (x right, y down, z forward)"
        ),
        "camera": {"model": "PINHOLE", "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]},
        "num_points3D": len(xyz),
        "views": [
            {"name": n, "leg": p["leg"], "position": [round(float(v), 4) for v in p["position"]]}
            for n, p in zip(names, plan, strict=True)
        ],
        "town": town.summary(),
    }
    with open(tmp / "town.json", "w") as f:
        json.dump(info, f, indent=1)
    write_gt_mesh(town, tmp / GT_MESH_FILE)  # the building surfaces, for mesh accuracy
    return {
        "views": len(plan), "points": len(xyz), "buildings": len(town.buildings),
        "render_s": t_render, "total_s": time.perf_counter() - t0,
    }  # fmt: skip
