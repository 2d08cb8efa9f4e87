"""COLMAP models through pycolmap 4.x: finding, reading, checking, undistorting.

pycolmap 4 reads both model generations: the older one (cameras, images, points3D) and the
newer one that adds rigs and frames; an older model gets one trivial rig and frame per image.
``Image.cam_from_world()`` composes rig and frame poses, so multi-camera rigs come out right.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from sharpsplat.atomic import atomic_save

# Used as they are.
PINHOLE_MODELS = frozenset({"PINHOLE", "SIMPLE_PINHOLE"})
# Perspective models with distortion that COLMAP's undistorter maps to PINHOLE.
UNDISTORTABLE_MODELS = frozenset(
    {
        "SIMPLE_RADIAL",
        "RADIAL",
        "OPENCV",
        "FULL_OPENCV",
        "FOV",
        "SIMPLE_RADIAL_FISHEYE",
        "RADIAL_FISHEYE",
        "OPENCV_FISHEYE",
        "THIN_PRISM_FISHEYE",
        "RAD_TAN_THIN_PRISM_FISHEYE",
        "SIMPLE_DIVISION",
        "DIVISION",
        "SIMPLE_FISHEYE",
        "FISHEYE",
        "EUCM",
    }
)

MODEL_FILES = ("cameras", "images", "points3D", "rigs", "frames")

# The parameters each COLMAP camera model takes, in cameras.txt order (COLMAP's
# src/colmap/sensor/models.h; tests/scene/test_bad_inputs.py checks it against pycolmap).
CAMERA_PARAMS: dict[str, tuple[str, ...]] = {
    name: tuple(params.split())
    for name, params in {
        "SIMPLE_PINHOLE": "f cx cy",
        "PINHOLE": "fx fy cx cy",
        "SIMPLE_RADIAL": "f cx cy k",
        "RADIAL": "f cx cy k1 k2",
        "OPENCV": "fx fy cx cy k1 k2 p1 p2",
        "OPENCV_FISHEYE": "fx fy cx cy k1 k2 k3 k4",
        "FULL_OPENCV": "fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6",
        "FOV": "fx fy cx cy omega",
        "SIMPLE_RADIAL_FISHEYE": "f cx cy k",
        "RADIAL_FISHEYE": "f cx cy k1 k2",
        "THIN_PRISM_FISHEYE": "fx fy cx cy k1 k2 p1 p2 k3 k4 sx1 sy1",
        "RAD_TAN_THIN_PRISM_FISHEYE": "fx fy cx cy k0 k1 k2 k3 k4 k5 p0 p1 s0 s1 s2 s3",
        "SIMPLE_DIVISION": "f cx cy k",
        "DIVISION": "fx fy cx cy k",
        "SIMPLE_FISHEYE": "f cx cy",
        "FISHEYE": "fx fy cx cy",
        "EUCM": "fx fy cx cy alpha beta",
        "EQUIRECTANGULAR": "w h",
    }.items()
}


def is_model_dir(folder: Path) -> bool:
    """True if ``folder`` holds a COLMAP model (cameras and images, .bin or .txt)."""
    folder = Path(folder)
    return any(
        (folder / f"cameras{ext}").is_file() and (folder / f"images{ext}").is_file()
        for ext in (".bin", ".txt")
    )


def find_model_dir(root: Path) -> Path | None:
    """The COLMAP model of a dataset: ROOT/sparse/0, ROOT/sparse, or ROOT itself; else None."""
    root = Path(root)
    for cand in (root / "sparse" / "0", root / "sparse", root):
        if is_model_dir(cand):
            return cand
    return None


def model_file(model_dir: Path, stem: str) -> Path:
    """The path of one model file (``cameras``, ``images``...), binary preferred, for messages."""
    for ext in (".bin", ".txt"):
        p = Path(model_dir) / f"{stem}{ext}"
        if p.is_file():
            return p
    return Path(model_dir) / f"{stem}.bin"


def read_model(model_dir: Path):
    """Read a COLMAP model (binary or text, with or without rigs/frames).

    Returns:
        pycolmap.Reconstruction.

    Raises:
        FileNotFoundError: no model files in ``model_dir``.
        ValueError: pycolmap cannot parse the model (the message names the folder).
    """
    import pycolmap

    model_dir = Path(model_dir)
    if not is_model_dir(model_dir):
        raise FileNotFoundError(
            f"no COLMAP model in {model_dir} (expected cameras.bin/images.bin or .txt)"
        )
    _check_camera_lines(model_dir)
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as exc:  # pycolmap raises several types; the user needs the folder
        msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"cannot read COLMAP model {model_dir}: {msg}") from None


def _check_camera_lines(model_dir: Path) -> None:
    """Check cameras.txt line by line before pycolmap reads it: model name, integer id and
    size, and the model's number of numeric parameters (`CAMERA_PARAMS`).

    pycolmap may abort the process on some invalid cameras, or answer with an internal check
    ("camera.VerifyParams()") that names neither the line nor the camera, so this is done here.
    """
    import pycolmap

    txt = model_dir / "cameras.txt"
    if (model_dir / "cameras.bin").is_file() or not txt.is_file():
        return
    # A model newer than the table is let through to pycolmap (its count is not checked).
    known = set(CAMERA_PARAMS) | (set(pycolmap.CameraModelId.__members__) - {"INVALID"})
    for lineno, line in enumerate(txt.read_text(errors="replace").splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        where = f"{txt}:{lineno}"
        model = parts[1] if len(parts) > 1 else "?"
        if model not in known:
            raise ValueError(f"{where}: unknown camera model {model!r}")
        if len(parts) < 4 or not all(_is_int(v) for v in parts[0:1] + parts[2:4]):
            raise ValueError(
                f"{where}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...' with integer id, "
                f"width and height, got {line.strip()!r}"
            )
        names, params = CAMERA_PARAMS.get(model), parts[4:]
        if names is not None and len(params) != len(names):
            raise ValueError(
                f"{where}: camera {parts[0]} is {model}, which takes {len(names)} parameters "
                f"({', '.join(names)}), but the line has {len(params)}"
            )
        bad = [v for v in params if not _is_float(v)]
        if bad:
            raise ValueError(f"{where}: camera {parts[0]} has a non-numeric parameter {bad[0]!r}")


def _is_int(text: str) -> bool:
    try:
        int(text)
    except ValueError:
        return False
    return True


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def registered_images(recon) -> list:
    """Images of a reconstruction that have a pose, sorted by name."""
    images = [im for im in recon.images.values() if im.has_pose]
    return sorted(images, key=lambda im: im.name)


def check_cameras(recon, label: Path) -> bool:
    """Check that every camera used by a posed image can be turned into a pinhole camera.

    Args:
        recon: pycolmap.Reconstruction.
        label: file to name in errors (the cameras file or transforms.json).

    Returns:
        True if some camera needs undistortion.

    Raises:
        ValueError: a camera model that cannot be undistorted (spherical ones), or a camera
            with non-positive size or focal length.
    """
    needs = False
    used = {im.camera_id for im in registered_images(recon)}
    for cid in sorted(used):
        cam = recon.cameras[cid]
        name = cam.model.name  # never call cam.summary(): it crashes on some models
        if name not in PINHOLE_MODELS and name not in UNDISTORTABLE_MODELS:
            raise ValueError(
                f"{label}: camera {cid} has model {name}, which cannot be undistorted to a "
                "pinhole camera (only perspective models are supported)"
            )
        fx, fy = _focals(cam)
        if cam.width <= 0 or cam.height <= 0 or fx <= 0 or fy <= 0:
            raise ValueError(
                f"{label}: camera {cid} has invalid size {cam.width}x{cam.height} or focal "
                f"length {fx:g}, {fy:g}"
            )
        needs |= name not in PINHOLE_MODELS
    return needs


def _focals(cam) -> tuple[float, float]:
    p = np.asarray(cam.params, dtype=np.float64)
    idx = list(cam.focal_length_idxs())
    if len(idx) == 1:
        return float(p[idx[0]]), float(p[idx[0]])
    return float(p[idx[0]]), float(p[idx[1]])


def pinhole_K(cam) -> np.ndarray:
    """[3, 3] float64 intrinsics of a PINHOLE / SIMPLE_PINHOLE pycolmap camera, in pixels."""
    return np.asarray(cam.calibration_matrix(), dtype=np.float64)


def world_to_camera(image) -> np.ndarray:
    """[4, 4] float64 world-to-camera (OpenCV axes) of a posed pycolmap image."""
    m = np.eye(4)
    m[:3, :4] = np.asarray(image.cam_from_world().matrix(), dtype=np.float64)
    return m


def points_and_colors(recon) -> tuple[np.ndarray, np.ndarray]:
    """The model's 3D points: ([P, 3] float32 world, [P, 3] float32 RGB in [0, 1])."""
    pts = recon.points3D
    if len(pts) == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    ids = sorted(pts.keys())
    xyz = np.array([pts[i].xyz for i in ids], dtype=np.float32).reshape(-1, 3)
    rgb = np.array([pts[i].color for i in ids], dtype=np.float32).reshape(-1, 3) / 255.0
    return xyz, rgb


def fingerprint(paths: list[Path]) -> str:
    """A hash of the names, sizes and modification times of files (cache validity)."""
    h = hashlib.sha1()
    for p in paths:
        st = Path(p).stat()
        h.update(f"{p}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def undistort_to_cache(
    recon, image_dir: Path, cache: Path, source_files: list[Path], label: Path
) -> Path:
    """Undistort a model and its images once into ``cache`` as a PINHOLE COLMAP dataset.

    Args:
        recon: pycolmap.Reconstruction with distorted cameras.
        image_dir: folder the model's image names resolve in.
        cache: output folder; gets ``images/``, ``sparse/`` and a ``fingerprint`` file.
        source_files: files whose change invalidates the cache (model files and images).
        label: the model, named in the message.

    Returns:
        ``cache``. Reused as is when its fingerprint matches; otherwise rebuilt in a temp
        folder and renamed into place, so a crash never leaves a half-written cache.
    """
    import pycolmap

    cache = Path(cache)
    stamp = fingerprint(source_files)
    if (cache / "fingerprint").is_file() and (cache / "fingerprint").read_text() == stamp:
        return cache
    n = len(registered_images(recon))
    print(
        f"sharpsplat: {label} has distorted cameras; undistorting {n} images once into "
        f"{cache} (PINHOLE copy, reused next time)",
        file=sys.stderr,
    )
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.parent / f".{cache.name}.tmp-{os.getpid()}"  # per process: no clashes
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "distorted").mkdir(parents=True)
    recon.write(str(tmp / "distorted"))
    pycolmap.undistort_images(
        output_path=str(tmp),
        input_path=str(tmp / "distorted"),
        image_path=str(image_dir),
        output_type="COLMAP",
    )
    if not is_model_dir(tmp / "sparse"):
        raise RuntimeError(f"undistorting {label} produced no model in {tmp}")
    # Keep only what the loader reads; the undistorter also writes stereo/ and scripts.
    for extra in tmp.iterdir():
        if extra.name not in ("images", "sparse"):
            shutil.rmtree(extra) if extra.is_dir() else extra.unlink()
    (tmp / "fingerprint").write_text(stamp)
    if cache.exists():
        shutil.rmtree(cache)
    tmp.rename(cache)
    return cache


def undistort_mask(mask_path: Path, distorted_cam, out_path: Path) -> Path:
    """Undistort a mask with the same warp as its image (bilinear, thresholded at 0.5).

    Args:
        mask_path: mask at the distorted camera's resolution.
        distorted_cam: the image's pycolmap camera before undistortion.
        out_path: PNG written atomically (255 on, 0 off).
    """
    import pycolmap

    from .io import read_mask

    mask = read_mask(mask_path, (distorted_cam.height, distorted_cam.width))
    rgb = np.repeat((mask.astype(np.uint8) * 255)[..., None], 3, axis=2)
    bitmap = pycolmap.Bitmap.from_array(np.ascontiguousarray(rgb))
    out, _ = pycolmap.undistort_image(pycolmap.UndistortCameraOptions(), bitmap, distorted_cam)
    arr = np.asarray(out.to_array())
    arr = arr[..., 0] if arr.ndim == 3 else arr
    on = ((arr >= 128) * 255).astype(np.uint8)

    atomic_save(out_path, lambda f: Image.fromarray(on, mode="L").save(f, format="PNG"))
    return out_path
