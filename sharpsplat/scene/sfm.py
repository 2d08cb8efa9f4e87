"""From photos to a COLMAP dataset with pycolmap on the CPU.

- :func:`run_sfm`: raw photos -> SIFT, matching (exhaustive for small sets, spatial with GPS
  priors or sequential for large ones), incremental mapping, undistortion -> ``OUT/images``,
  ``OUT/sparse/0`` (PINHOLE) and ``OUT/distorted/`` (database, distorted model).
- :func:`triangulate_known_poses`: photos + a model with poses but no points -> the same
  model with triangulated points, poses and intrinsics held fixed.
- :func:`random_init`: the fallback a user may choose instead: random points inside the
  cameras' common view volume, coloured from the photos.

Every function builds its output in a temporary folder inside OUT and renames it into place
at the end, so an interrupted run never leaves a ``sparse/0`` that looks complete.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import colmap
from .io import IMAGE_EXTENSIONS, image_size, list_images, read_rgb

MIN_SFM_IMAGES = 3
EXHAUSTIVE_MAX_IMAGES = 60  # up to 1770 pairs; beyond that, pairs grow quadratically
_EXTRACT_CHUNK = 8  # images per extraction call, so the progress bar moves


@dataclass
class PrepareResult:
    """What a prepare step produced, for the CLI's summary and for tests.

    Attributes:
        out_dir: the dataset folder written (``images/``, ``sparse/0``).
        num_images: photos given.
        num_registered: images with a pose in the output model.
        num_points: 3D points in the output model.
        mean_reprojection_error: pixels, over all observations (0 when there are no tracks).
        mean_track_length: observations per point.
        seconds: wall time, by stage.
        unregistered: names of photos SfM could not place.
    """

    out_dir: Path
    num_images: int
    num_registered: int
    num_points: int
    mean_reprojection_error: float
    mean_track_length: float
    seconds: dict[str, float] = field(default_factory=dict)
    unregistered: list[str] = field(default_factory=list)

    def summary(self) -> str:
        total = sum(self.seconds.values())
        stages = ", ".join(f"{k} {v:.1f}s" for k, v in self.seconds.items())
        return (
            f"{self.out_dir}: {self.num_registered}/{self.num_images} images registered, "
            f"{self.num_points} points, mean reprojection error "
            f"{self.mean_reprojection_error:.3f} px, mean track length "
            f"{self.mean_track_length:.2f}; {total:.1f}s ({stages})"
        )


def _say(msg: str) -> None:
    print(f"sharpsplat prepare: {msg}", file=sys.stderr, flush=True)


@contextlib.contextmanager
def _colmap_log(verbose: bool):
    """Silence COLMAP's own INFO log unless asked; our stage lines and bars show progress."""
    import pycolmap

    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if verbose else 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def resolve_photos_dir(photos: Path) -> Path:
    """PHOTOS_DIR itself, or its ``images/`` folder when given a dataset folder.

    A dataset folder is one with ``images/`` and either a model (``sparse/``,
    ``transforms.json``) or no photos of its own at the top; other top-level files (the
    town's town.json, a README) do not make it a photos folder.
    """
    photos = Path(photos)
    if not photos.is_dir():
        raise FileNotFoundError(f"photos folder not found: {photos}")
    if (photos / "images").is_dir():
        has_model = (photos / "sparse").is_dir() or (photos / "transforms.json").is_file()
        own_photos = any(
            p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS for p in photos.iterdir()
        )
        if has_model or not own_photos:
            return photos / "images"
    return photos


class _Staging:
    """Builds OUT's folders in OUT/.prepare-tmp-<pid>, then moves them into OUT."""

    def __init__(self, out_dir: Path, overwrite: bool, keep: tuple[str, ...] = ()):
        # keep: folders of OUT that are inputs (photos prepared in place): never replaced.
        self.out = Path(out_dir)
        self.keep = keep
        clash = [n for n in ("images", "sparse", "distorted") if (self.out / n).exists()]
        clash = [n for n in clash if n not in keep]
        if clash and not overwrite:
            raise ValueError(
                f"{self.out} already holds {', '.join(clash)}; pass --overwrite to replace them"
            )
        self.out.mkdir(parents=True, exist_ok=True)
        self.tmp = self.out / f".prepare-tmp-{os.getpid()}"
        shutil.rmtree(self.tmp, ignore_errors=True)
        self.tmp.mkdir()

    def commit(self) -> None:
        # sparse goes last: its presence means the dataset is complete.
        for name in ("distorted", "images", "sparse"):
            src = self.tmp / name
            if not src.exists() or name in self.keep:
                continue
            dst = self.out / name
            if dst.exists():
                shutil.rmtree(dst)
            src.rename(dst)
        shutil.rmtree(self.tmp, ignore_errors=True)

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)


def _cpu_device():
    import pycolmap

    return pycolmap.Device.cpu


def _extract(
    db_path: Path,
    image_dir: Path,
    groups: list[list[str]],
    *,
    camera_model: str,
    max_image_size: int,
    max_features: int,
    num_threads: int,
    known_cameras: bool,
) -> None:
    """SIFT features for every image, a group of images sharing one camera.

    Extraction runs in chunks so a progress bar can move; within a group the first chunk
    creates the camera and later chunks reuse it (``existing_camera_id``). With
    ``known_cameras`` the database already holds cameras and images, which COLMAP reuses.
    """
    import pycolmap
    from tqdm import tqdm

    eo = pycolmap.FeatureExtractionOptions()
    eo.num_threads = num_threads
    eo.use_gpu = False
    eo.max_image_size = max_image_size
    eo.sift.max_num_features = max_features
    total = sum(len(g) for g in groups)
    bar = tqdm(total=total, desc="features", unit="img", file=sys.stderr, leave=False)
    try:
        for group in groups:
            cam_id = -1
            for i in range(0, len(group), _EXTRACT_CHUNK):
                chunk = group[i : i + _EXTRACT_CHUNK]
                ro = pycolmap.ImageReaderOptions()
                ro.camera_model = camera_model
                if cam_id >= 0 and not known_cameras:
                    ro.existing_camera_id = cam_id
                # Known cameras: PER_IMAGE makes the reader take each image's own camera from
                # the database (SINGLE would force the first one onto all of them).
                mode = (
                    pycolmap.CameraMode.PER_IMAGE if known_cameras else pycolmap.CameraMode.SINGLE
                )
                pycolmap.extract_features(
                    str(db_path),
                    str(image_dir),
                    image_names=chunk,
                    camera_mode=mode,
                    reader_options=ro,
                    extraction_options=eo,
                    device=_cpu_device(),
                )
                if cam_id < 0 and not known_cameras:
                    with _open_db(db_path) as db:
                        cam_id = db.read_image_with_name(chunk[0]).camera_id
                bar.update(len(chunk))
    finally:
        bar.close()
    # COLMAP skips images it cannot use with only a log line; make that an error.
    names = [n for g in groups for n in g]
    with _open_db(db_path) as db:
        failed = []
        for n in names:
            try:
                ok = db.num_keypoints_for_image(db.read_image_with_name(n).image_id) > 0
            except Exception:
                ok = False
            if not ok:
                failed.append(n)
    if len(failed) == len(names):
        raise RuntimeError(
            f"feature extraction failed for all {len(names)} images in {image_dir} "
            "(run with --verbose for COLMAP's log)"
        )
    if failed:
        shown = ", ".join(failed[:5]) + (" ..." if len(failed) > 5 else "")
        _say(f"  no features in {len(failed)} of {len(names)} images: {shown}")


@contextlib.contextmanager
def _open_db(path: Path):
    import pycolmap

    db = pycolmap.Database.open(str(path))
    try:
        yield db
    finally:
        db.close()


def _match(
    db_path: Path,
    n_images: int,
    matcher: str,
    num_threads: int,
    pairs: list[tuple[str, str]] | None = None,
    work: Path | None = None,
) -> str:
    """Match features; returns the strategy used.

    ``auto``: exhaustive up to EXHAUSTIVE_MAX_IMAGES images; beyond, pose-based pairs when
    known poses give them, spatial matching when the photos carry GPS priors, else sequential
    (name order, as a flight records them).
    """
    import pycolmap

    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = num_threads
    mo.use_gpu = False
    if matcher == "auto":
        if n_images <= EXHAUSTIVE_MAX_IMAGES:
            matcher = "exhaustive"
        elif pairs is not None:
            matcher = "pairs"
        else:
            with _open_db(db_path) as db:
                has_gps = db.num_pose_priors() > 0
            matcher = "spatial" if has_gps else "sequential"
    t0 = time.perf_counter()
    if matcher == "exhaustive":
        _say(f"matching exhaustively ({n_images * (n_images - 1) // 2} pairs)")
        pycolmap.match_exhaustive(str(db_path), matching_options=mo, device=_cpu_device())
    elif matcher == "sequential":
        po = pycolmap.SequentialPairingOptions()
        po.overlap = 20
        po.quadratic_overlap = True
        _say(f"matching sequentially (each image with the next {po.overlap}, in name order)")
        pycolmap.match_sequential(
            str(db_path), matching_options=mo, pairing_options=po, device=_cpu_device()
        )
    elif matcher == "spatial":
        po = pycolmap.SpatialPairingOptions()
        po.max_num_neighbors = 30
        _say(f"matching spatially (GPS priors, {po.max_num_neighbors} nearest neighbours)")
        pycolmap.match_spatial(
            str(db_path), matching_options=mo, pairing_options=po, device=_cpu_device()
        )
    elif matcher == "pairs":
        if pairs is None or work is None:
            raise ValueError("pose-based matching needs known poses")
        path = work / "pairs.txt"
        path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
        po = pycolmap.ImportedPairingOptions()
        po.match_list_path = str(path)
        _say(f"matching {len(pairs)} pairs chosen from the known poses")
        pycolmap.match_image_pairs(
            str(db_path), matching_options=mo, pairing_options=po, device=_cpu_device()
        )
    else:
        raise ValueError(f"unknown matcher {matcher!r} (auto, exhaustive, sequential, spatial)")
    with _open_db(db_path) as db:
        n_ok = db.num_verified_image_pairs()
    _say(f"  {n_ok} verified image pairs ({time.perf_counter() - t0:.1f}s)")
    return matcher


def _camera_groups(photos: Path, names: list[str], per_image: bool) -> list[list[str]]:
    """Images sharing a camera: one per image, or one per (folder, image size)."""
    if per_image:
        return [[n] for n in names]
    groups: dict[tuple[str, int, int], list[str]] = {}
    for n in names:
        w, h = image_size(photos / n)  # also rejects unreadable files early, naming them
        groups.setdefault((str(Path(n).parent), w, h), []).append(n)
    return list(groups.values())


def run_sfm(
    photos_dir: str | Path,
    out_dir: str | Path,
    *,
    matcher: str = "auto",
    camera_model: str = "OPENCV",
    camera_per_image: bool = False,
    max_image_size: int = 3200,
    max_features: int = 8192,
    num_threads: int = -1,
    seed: int = 0,
    overwrite: bool = False,
    verbose: bool = False,
) -> PrepareResult:
    """Structure from motion on raw photos, writing a standard (undistorted) COLMAP dataset.

    Args:
        photos_dir: folder of photos (searched recursively; a dataset folder with an
            ``images/`` subfolder works too).
        out_dir: output dataset: ``images/`` (undistorted), ``sparse/0`` (PINHOLE, binary),
            ``distorted/database.db`` and ``distorted/sparse/0`` (the model before undistortion).
        matcher: ``auto`` | ``exhaustive`` | ``sequential`` | ``spatial``.
        camera_model: COLMAP model to estimate (OPENCV as in Inria's convert.py; SIMPLE_RADIAL
            is steadier for few photos; PINHOLE for already undistorted photos).
        camera_per_image: one camera per photo instead of one per (folder, image size).
        max_image_size: SIFT runs on photos downsized to this many pixels on the long side.
        max_features: SIFT features per image.
        num_threads: -1 = all cores.
        seed: RANSAC / mapper seed, for repeatable results.
        overwrite: replace existing ``images/``, ``sparse/``, ``distorted/`` in OUT.
        verbose: show COLMAP's own log.

    Raises:
        FileNotFoundError: no photos folder.
        ValueError: fewer than 3 photos, or an unreadable photo.
        RuntimeError: SfM registered fewer than 3 images (the message says how many).
    """
    import pycolmap

    photos = resolve_photos_dir(Path(photos_dir))
    names = list_images(photos)
    if len(names) < MIN_SFM_IMAGES:
        raise ValueError(
            f"{photos} has {len(names)} image(s); structure from motion needs at least "
            f"{MIN_SFM_IMAGES} overlapping photos"
        )
    stage = _Staging(Path(out_dir), overwrite)
    seconds: dict[str, float] = {}
    try:
        with _colmap_log(verbose):
            pycolmap.set_random_seed(seed)
            work = stage.tmp / "distorted"
            (work / "sparse").mkdir(parents=True)
            db_path = work / "database.db"

            t0 = time.perf_counter()
            groups = _camera_groups(photos, names, camera_per_image)
            _say(f"[1/4] extracting SIFT features from {len(names)} photos in {photos}")
            _extract(
                db_path,
                photos,
                groups,
                camera_model=camera_model,
                max_image_size=max_image_size,
                max_features=max_features,
                num_threads=num_threads,
                known_cameras=False,
            )
            seconds["features"] = time.perf_counter() - t0

            t0 = time.perf_counter()
            _say("[2/4] matching features")
            _match(db_path, len(names), matcher, num_threads)
            seconds["matching"] = time.perf_counter() - t0

            t0 = time.perf_counter()
            _say("[3/4] incremental mapping")
            recon = _map(db_path, photos, work / "sparse", len(names), num_threads, seed)
            seconds["mapping"] = time.perf_counter() - t0
            registered = {im.name for im in colmap.registered_images(recon)}
            missing = [n for n in names if n not in registered]
            if len(registered) < MIN_SFM_IMAGES:
                raise RuntimeError(
                    f"SfM registered {len(registered)} of {len(names)} images in {photos}; "
                    "the photos need more overlap or texture"
                )
            if missing:
                shown = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
                _say(f"  registered {len(registered)} of {len(names)} images; not placed: {shown}")

            t0 = time.perf_counter()
            _say("[4/4] undistorting images to PINHOLE")
            model0 = work / "sparse" / "0"
            shutil.rmtree(work / "sparse")
            model0.mkdir(parents=True)
            recon.write(str(model0))
            _undistort_into(stage.tmp, model0, photos)
            seconds["undistortion"] = time.perf_counter() - t0
            result = _result(stage.out, len(names), stage.tmp / "sparse" / "0", seconds)
            result.unregistered = missing
        stage.commit()
    except BaseException:
        stage.abort()
        raise
    return result


def _map(db_path: Path, photos: Path, out: Path, n_images: int, num_threads: int, seed: int):
    """Incremental mapping; returns the reconstruction with the most registered images."""
    import pycolmap
    from tqdm import tqdm

    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = num_threads
    opts.random_seed = seed
    opts.min_model_size = MIN_SFM_IMAGES  # the default (10) would drop small scenes
    bar = tqdm(total=n_images, desc="registered", unit="img", file=sys.stderr, leave=False)
    try:
        recs = pycolmap.incremental_mapping(
            str(db_path),
            str(photos),
            str(out),
            options=opts,
            initial_image_pair_callback=lambda: bar.update(2),
            next_image_callback=lambda: bar.update(1),
        )
    finally:
        bar.close()
    if not recs:
        raise RuntimeError(
            f"SfM registered 0 of {n_images} images in {photos}: no initial image pair "
            "found (too little overlap or texture)"
        )
    return max(recs.values(), key=lambda r: r.num_reg_images())


def _undistort_into(dst: Path, model_dir: Path, photos: Path) -> None:
    """pycolmap undistortion into dst/images and dst/sparse/0 (it writes dst/sparse)."""
    import pycolmap

    tmp = dst / "undistort-tmp"
    pycolmap.undistort_images(
        output_path=str(tmp),
        input_path=str(model_dir),
        image_path=str(photos),
        output_type="COLMAP",
    )
    (dst / "sparse").mkdir(exist_ok=True)
    (tmp / "sparse").rename(dst / "sparse" / "0")
    (tmp / "images").rename(dst / "images")
    shutil.rmtree(tmp)


def _result(out: Path, n_images: int, model_dir: Path, seconds: dict) -> PrepareResult:
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    n_obs = rec.compute_num_observations()
    return PrepareResult(
        out_dir=out,
        num_images=n_images,
        num_registered=rec.num_reg_images(),
        num_points=rec.num_points3D(),
        mean_reprojection_error=float(rec.compute_mean_reprojection_error()) if n_obs else 0.0,
        mean_track_length=float(rec.compute_mean_track_length()) if n_obs else 0.0,
        seconds=dict(seconds),
    )


def _read_known_model(model_dir: Path, photos: Path):
    """Read a posed model (COLMAP folder, or a nerfstudio transforms.json whose image paths
    resolve beside it) and check its images exist and match their cameras.

    Returns:
        (pycolmap.Reconstruction, folder the image names resolve in).
    """
    if model_dir.is_file() and model_dir.suffix.lower() == ".json":
        from .nerfstudio import read_transforms

        tm = read_transforms(model_dir)
        recon, photos, cams_label = tm.recon, tm.image_dir, model_dir
        recon.delete_all_points2D_and_points3D()  # its ply points are replaced
    else:
        recon = colmap.read_model(model_dir)
        cams_label = colmap.model_file(model_dir, "cameras")
    posed = colmap.registered_images(recon)
    if not posed:
        raise ValueError(f"{model_dir}: empty model (no images with a pose)")
    colmap.check_cameras(recon, cams_label)
    for im in posed:
        cam = recon.cameras[im.camera_id]
        w, h = image_size(photos / im.name)
        if (w, h) != (cam.width, cam.height):
            raise ValueError(
                f"image {photos / im.name} is {w}x{h} but its camera {im.camera_id} in "
                f"{model_dir} is {cam.width}x{cam.height}"
            )
    return recon, photos


def pose_pairs(centers: np.ndarray, dirs: np.ndarray, k: int = 20) -> list[tuple[int, int]]:
    """Candidate pairs from known poses: each camera with its k nearest that look the same way.

    Args:
        centers: [N, 3] camera centres.
        dirs: [N, 3] unit viewing directions.
        k: neighbours per camera.

    Returns:
        Sorted unique index pairs (i < j) whose viewing directions differ by under 90 degrees.
    """
    d = np.linalg.norm(centers[:, None] - centers[None], axis=2)
    facing = dirs @ dirs.T > 0.0
    d = np.where(facing, d, np.inf)
    np.fill_diagonal(d, np.inf)
    pairs = set()
    for i in range(len(centers)):
        for j in np.argsort(d[i])[:k]:
            if np.isfinite(d[i, j]):
                pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def triangulate_known_poses(
    photos_dir: str | Path,
    model_dir: str | Path,
    out_dir: str | Path,
    *,
    matcher: str = "auto",
    max_image_size: int = 3200,
    max_features: int = 8192,
    num_threads: int = -1,
    seed: int = 0,
    overwrite: bool = False,
    verbose: bool = False,
) -> PrepareResult:
    """Triangulate 3D points from photos whose poses (and intrinsics) are known and fixed.

    The model's own cameras, rigs, frames and images are written into a fresh database
    first, keeping their ids; feature extraction then reuses them. (Letting extraction create
    them itself can number cameras differently from the model, so images pair with the wrong
    camera and triangulation fails a rig check.) Then matching and pycolmap's point
    triangulation with every pose held fixed. A distorted model is undistorted afterwards,
    like :func:`run_sfm`'s output.

    Args:
        photos_dir: folder the model's image names resolve in (or a dataset folder with
            ``images/``).
        model_dir: COLMAP model with poses (its points, if any, are replaced), or a
            nerfstudio transforms.json (image paths relative to it; ``photos_dir`` unused).
        out_dir: output dataset (``images/``, ``sparse/0``, ``distorted/database.db``).
        matcher: ``auto`` (exhaustive up to 60 images, else pairs of nearby cameras that look
            the same way), ``exhaustive``, ``sequential`` or ``pairs``.
        other arguments: as in :func:`run_sfm`.
    """
    import pycolmap

    photos = resolve_photos_dir(Path(photos_dir))
    model_dir = Path(model_dir)
    recon, photos = _read_known_model(model_dir, photos)
    posed = colmap.registered_images(recon)
    names = [im.name for im in posed]
    distorted = any(
        recon.cameras[im.camera_id].model.name not in colmap.PINHOLE_MODELS for im in posed
    )
    in_place = Path(out_dir).absolute() / "images" == photos.absolute()
    if in_place and distorted:
        raise ValueError(
            f"{photos} would be replaced by undistorted copies; choose an OUT_DIR other than "
            f"{out_dir}"
        )
    stage = _Staging(Path(out_dir), overwrite, keep=("images",) if in_place else ())
    seconds: dict[str, float] = {}
    try:
        with _colmap_log(verbose):
            pycolmap.set_random_seed(seed)
            work = stage.tmp / "distorted"
            work.mkdir()
            db_path = work / "database.db"
            with _open_db(db_path) as db:
                for cam_id in sorted(recon.cameras):
                    db.write_camera(recon.cameras[cam_id], use_camera_id=True)
                for rig_id in sorted(recon.rigs):
                    db.write_rig(recon.rigs[rig_id], use_rig_id=True)
                for frame_id in sorted(recon.frames):
                    db.write_frame(recon.frames[frame_id], use_frame_id=True)
                for image_id in sorted(recon.images):
                    db.write_image(recon.images[image_id], use_image_id=True)

            t0 = time.perf_counter()
            _say(f"[1/3] extracting SIFT features from {len(names)} posed photos in {photos}")
            _extract(
                db_path,
                photos,
                [names],
                camera_model="PINHOLE",
                max_image_size=max_image_size,
                max_features=max_features,
                num_threads=num_threads,
                known_cameras=True,
            )
            seconds["features"] = time.perf_counter() - t0

            t0 = time.perf_counter()
            _say("[2/3] matching features")
            centers = np.stack([np.asarray(im.projection_center()) for im in posed])
            dirs = np.stack([np.asarray(im.viewing_direction()) for im in posed])
            pairs = [(names[i], names[j]) for i, j in pose_pairs(centers, dirs)]
            _match(db_path, len(names), matcher, num_threads, pairs=pairs, work=work)
            seconds["matching"] = time.perf_counter() - t0

            t0 = time.perf_counter()
            _say("[3/3] triangulating points with the poses held fixed")
            tri_dir = work / "sparse" / "0"
            tri_dir.mkdir(parents=True)
            opts = pycolmap.IncrementalPipelineOptions()
            opts.num_threads = num_threads
            opts.random_seed = seed
            out = pycolmap.triangulate_points(
                recon, str(db_path), str(photos), str(tri_dir), options=opts
            )
            out.write(str(tri_dir))
            seconds["triangulation"] = time.perf_counter() - t0
            if out.num_points3D() == 0:
                raise RuntimeError(
                    f"triangulation from {model_dir} found no points: check that the poses "
                    "match the photos and that the photos overlap"
                )

            if distorted:
                t0 = time.perf_counter()
                _say("undistorting images to PINHOLE")
                _undistort_into(stage.tmp, tri_dir, photos)
                seconds["undistortion"] = time.perf_counter() - t0
            else:
                (stage.tmp / "sparse").mkdir()
                shutil.copytree(tri_dir, stage.tmp / "sparse" / "0")
                if not in_place:
                    _copy_images(photos, names, stage.tmp / "images")
            result = _result(stage.out, len(names), stage.tmp / "sparse" / "0", seconds)
        stage.commit()
    except BaseException:
        stage.abort()
        raise
    return result


def _copy_images(src: Path, names: list[str], dst: Path) -> None:
    """Hard-link the images when the file system allows it, else copy them."""
    for n in names:
        target = dst / n
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(src / n, target)
        except OSError:
            shutil.copy2(src / n, target)


def random_points_in_view_volume(
    cameras: list[tuple[np.ndarray, np.ndarray, int, int]],
    num_points: int,
    *,
    seed: int = 0,
    images: list[np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Random points inside the volume the cameras look at.

    A point is drawn along the ray of a random pixel of a random camera, at a depth uniform in
    inverse depth over [0.2 D, 3 D], where D is the median distance from the cameras to the
    point nearest to all their optical axes (the scene's focus); when the axes are nearly
    parallel (nadir grids) D is the distance spanned by the cameras. With two or more
    cameras a point is kept only when it projects inside at least two images, so points fill
    the shared view volume rather than one camera's frustum.

    Args:
        cameras: (K [3, 3], viewmat [4, 4] world-to-camera, width, height) per camera.
        num_points: how many points.
        seed: random seed.
        images: optional [H, W, 3] float32 images, one per camera, to colour points by the
            pixel that spawned them; grey (0.5) otherwise.

    Returns:
        (points [num_points, 3] float32 world, colours [num_points, 3] float32 in [0, 1]).
    """
    rng = np.random.default_rng(seed)
    Ks = np.stack([np.asarray(c[0], np.float64) for c in cameras])
    w2c = np.stack([np.asarray(c[1], np.float64) for c in cameras])
    sizes = np.array([(c[2], c[3]) for c in cameras], np.float64)
    R, t = w2c[:, :3, :3], w2c[:, :3, 3]
    centers = -np.einsum("nji,nj->ni", R, t)
    axes = R[:, 2, :]  # camera z axis in world coordinates
    depth = _focus_distance(centers, axes)

    n_cam = len(cameras)
    need_two = n_cam >= 2
    out_pts, out_col = [], []
    have = 0
    for _ in range(100):
        m = max(4 * (num_points - have), 1024)
        cam = rng.integers(0, n_cam, m)
        u = rng.uniform(0, sizes[cam, 0])
        v = rng.uniform(0, sizes[cam, 1])
        inv = rng.uniform(1 / (3 * depth), 1 / (0.2 * depth), m)
        z = 1.0 / inv
        K = Ks[cam]
        xc = np.stack(
            [(u - K[:, 0, 2]) / K[:, 0, 0] * z, (v - K[:, 1, 2]) / K[:, 1, 1] * z, z], axis=1
        )
        pts = np.einsum("nji,nj->ni", R[cam], xc - t[cam])  # R^T (x_c - t)
        if need_two:
            keep = _visible_count(pts, Ks, R, t, sizes) >= 2
        else:
            keep = np.ones(m, bool)
        pts, cam, u, v = pts[keep], cam[keep], u[keep], v[keep]
        if images is not None:
            col = _sample_colors(images, cam, u, v)
        else:
            col = np.full((len(pts), 3), 0.5)
        out_pts.append(pts)
        out_col.append(col)
        have += len(pts)
        if have >= num_points:
            break
    pts = np.concatenate(out_pts)[:num_points].astype(np.float32)
    col = np.concatenate(out_col)[:num_points].astype(np.float32)
    if len(pts) < num_points:
        raise RuntimeError(
            f"random initialisation found only {len(pts)} of {num_points} points seen by two "
            "cameras; do the cameras overlap?"
        )
    return pts, col


def _sample_colors(images, cam, u, v) -> np.ndarray:
    """[M, 3] colours of pixel (u, v) of image cam[m] (nearest pixel)."""
    col = np.zeros((len(cam), 3))
    for c in np.unique(cam):
        sel = cam == c
        img = images[c]
        x = np.clip(u[sel].astype(np.int64), 0, img.shape[1] - 1)
        y = np.clip(v[sel].astype(np.int64), 0, img.shape[0] - 1)
        col[sel] = img[y, x]
    return col


def _focus_distance(centers: np.ndarray, axes: np.ndarray) -> float:
    """Median camera distance to the least-squares closest point to all optical axes."""
    spread = float(np.linalg.norm(centers - centers.mean(0), axis=1).max()) if len(centers) else 0
    if len(centers) >= 2:
        # sum_i (I - a_i a_i^T) (p - c_i) = 0
        P = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]
        A = P.sum(0)
        b = np.einsum("nij,nj->i", P, centers)
        if np.linalg.cond(A) < 1e6:
            p = np.linalg.solve(A, b)
            rel = p[None] - centers
            ahead = np.einsum("ni,ni->n", rel, axes)
            if np.all(ahead > 0):
                return float(np.median(np.linalg.norm(rel, axis=1)))
    return max(2.0 * spread, 1.0)


def _visible_count(pts, Ks, R, t, sizes) -> np.ndarray:
    """[M] how many cameras see each of pts [M, 3] in front and inside the image."""
    count = np.zeros(len(pts), np.int64)
    for i in range(len(Ks)):
        xc = pts @ R[i].T + t[i]
        z = xc[:, 2]
        ok = z > 1e-6
        zs = np.where(ok, z, 1.0)
        u = Ks[i, 0, 0] * xc[:, 0] / zs + Ks[i, 0, 2]
        v = Ks[i, 1, 1] * xc[:, 1] / zs + Ks[i, 1, 2]
        count += ok & (u >= 0) & (u < sizes[i, 0]) & (v >= 0) & (v < sizes[i, 1])
    return count


def random_init(
    photos_dir: str | Path,
    model_dir: str | Path,
    out_dir: str | Path,
    *,
    num_points: int = 100_000,
    seed: int = 0,
    overwrite: bool = False,
) -> PrepareResult:
    """Write the posed model with random points in the cameras' view volume (no matching).

    The fallback when triangulation is not wanted or fails. Distorted models are written as
    they are (the loader undistorts them); points are coloured from the photos.
    """
    import pycolmap

    photos = resolve_photos_dir(Path(photos_dir))
    model_dir = Path(model_dir)
    recon, photos = _read_known_model(model_dir, photos)
    posed = colmap.registered_images(recon)
    t0 = time.perf_counter()
    cams, imgs = [], []
    for im in posed:
        cam = recon.cameras[im.camera_id]
        K = colmap.pinhole_K(cam)  # distortion ignored: only the view volume matters here
        cams.append((K, colmap.world_to_camera(im), cam.width, cam.height))
        imgs.append(read_rgb(photos / im.name))
    pts, cols = random_points_in_view_volume(cams, num_points, seed=seed, images=imgs)
    in_place = Path(out_dir).absolute() / "images" == photos.absolute()
    stage = _Staging(Path(out_dir), overwrite, keep=("images",) if in_place else ())
    try:
        recon.delete_all_points2D_and_points3D()
        rgb = np.clip(np.round(cols * 255), 0, 255).astype(np.uint8)
        for p, c in zip(pts.astype(np.float64), rgb, strict=True):
            recon.add_point3D(p, pycolmap.Track(), c)
        out = stage.tmp / "sparse" / "0"
        out.mkdir(parents=True)
        recon.write(str(out))
        if not in_place:
            _copy_images(photos, [im.name for im in posed], stage.tmp / "images")
        seconds = {"random init": time.perf_counter() - t0}
        result = _result(stage.out, len(posed), out, seconds)
        stage.commit()
    except BaseException:
        stage.abort()
        raise
    _say(f"wrote {num_points} random points inside the view volume of {len(posed)} cameras")
    return result
