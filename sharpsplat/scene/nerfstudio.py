"""nerfstudio / instant-ngp ``transforms.json``, converted once into a pycolmap model.

The file gives camera-to-world matrices in the OpenGL convention (x right, y up, z backwards).
They are turned here, and only here, into COLMAP/OpenCV world-to-camera poses:
``c2w_cv = c2w_gl @ diag(1, -1, -1, 1)`` and ``w2c = inverse(c2w_cv)``. Intrinsics come from
``fl_x``/``fl_y``/``cx``/``cy``/``w``/``h`` (shared at the top level or per frame, per-frame
values win) or from ``camera_angle_x`` (Blender/instant-ngp files). Distortion ``k1 k2 k3 p1
p2`` (OPENCV) or ``k1..k4`` (OPENCV_FISHEYE) makes a distorted camera that the loader
undistorts like any COLMAP model.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from plyfile import PlyData

from .io import IMAGE_EXTENSIONS, image_size

OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y")
_DIST_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


@dataclass
class TransformsModel:
    """A transforms.json read into COLMAP terms.

    Attributes:
        recon: pycolmap.Reconstruction with one camera (trivial rig) and frame per image,
            points from ``ply_file_path`` if given (empty tracks).
        image_dir: folder the image names resolve in (the json's folder).
        loss_masks: image name -> mask file from the frames' ``mask_path`` (0 = ignored pixel).
    """

    recon: object
    image_dir: Path
    loss_masks: dict[str, Path] = field(default_factory=dict)


def c2w_opengl_to_w2c_opencv(c2w: np.ndarray) -> np.ndarray:
    """[4, 4] OpenGL camera-to-world -> [4, 4] OpenCV world-to-camera (float64)."""
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.shape == (3, 4):
        c2w = np.vstack([c2w, [0.0, 0.0, 0.0, 1.0]])
    return np.linalg.inv(c2w @ OPENGL_TO_OPENCV)


def _resolve_image(root: Path, file_path: str) -> tuple[str, Path]:
    rel = Path(file_path)
    path = rel if rel.is_absolute() else root / rel
    if not path.suffix and not path.exists():
        # Blender-style paths ("./train/r_0") leave the extension out.
        for ext in IMAGE_EXTENSIONS:
            if path.with_suffix(ext).is_file():
                path = path.with_suffix(ext)
                break
    try:
        name = path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        name = path.as_posix()  # outside the dataset folder: keep the absolute path
    return name, path


def _camera_for(meta: dict, frame: dict, image_path: Path, label: Path, idx: int):
    import pycolmap

    def get(key):
        return frame.get(key, meta.get(key))

    if not any(get(k) is not None for k in ("fl_x", "fl_y", "camera_angle_x", "camera_angle_y")):
        raise ValueError(
            f"{label}: frame {idx} ({frame.get('file_path')}) has no intrinsics "
            "(need fl_x/fl_y or camera_angle_x, shared or per frame)"
        )
    w, h = get("w"), get("h")
    if w is None or h is None:
        w, h = image_size(image_path)
    w, h = int(w), int(h)
    fx, fy = get("fl_x"), get("fl_y")
    if fx is None and get("camera_angle_x") is not None:
        fx = 0.5 * w / math.tan(0.5 * float(get("camera_angle_x")))
    if fy is None and get("camera_angle_y") is not None:
        fy = 0.5 * h / math.tan(0.5 * float(get("camera_angle_y")))
    fx = float(fx if fx is not None else fy)
    fy = float(fy if fy is not None else fx)
    cx = float(get("cx")) if get("cx") is not None else w / 2.0
    cy = float(get("cy")) if get("cy") is not None else h / 2.0
    dist = {k: float(get(k) or 0.0) for k in _DIST_KEYS}
    model_name = str(get("camera_model") or "OPENCV").upper()
    if model_name == "OPENCV_FISHEYE":
        model = "OPENCV_FISHEYE"
        params = [fx, fy, cx, cy, dist["k1"], dist["k2"], dist["k3"], dist["k4"]]
    elif model_name in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "PERSPECTIVE"):
        if not any(dist.values()):
            model, params = "PINHOLE", [fx, fy, cx, cy]
        elif dist["k4"]:
            raise ValueError(
                f"{label}: frame {idx} uses k4 with a perspective camera, which has no "
                "COLMAP equivalent"
            )
        elif dist["k3"]:
            model = "FULL_OPENCV"
            params = [fx, fy, cx, cy, dist["k1"], dist["k2"], dist["p1"], dist["p2"]]
            params += [dist["k3"], 0.0, 0.0, 0.0]
        else:
            model = "OPENCV"
            params = [fx, fy, cx, cy, dist["k1"], dist["k2"], dist["p1"], dist["p2"]]
    else:
        raise ValueError(
            f"{label}: camera_model {model_name} cannot be undistorted to a pinhole camera"
        )
    return pycolmap.Camera(model=model, width=w, height=h, params=params)


def read_transforms(path: Path) -> TransformsModel:
    """Read a nerfstudio ``transforms.json`` into a pycolmap model in OpenCV conventions.

    Cameras with identical intrinsics are shared. Raises ValueError naming the file for
    invalid JSON, no frames, missing intrinsics or a bad ``transform_matrix``.
    """
    import pycolmap

    path = Path(path)
    root = path.parent
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read {path}: {exc}") from None
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not frames:
        raise ValueError(f"{path}: no frames")

    recon = pycolmap.Reconstruction()
    cams: dict[tuple, int] = {}
    loss_masks: dict[str, Path] = {}
    for idx, frame in enumerate(frames):
        if "file_path" not in frame or "transform_matrix" not in frame:
            raise ValueError(f"{path}: frame {idx} lacks file_path or transform_matrix")
        name, image_path = _resolve_image(root, frame["file_path"])
        cam = _camera_for(meta, frame, image_path, path, idx)
        key = (cam.model.name, cam.width, cam.height, tuple(np.round(cam.params, 9)))
        if key not in cams:
            cam.camera_id = len(cams) + 1
            recon.add_camera_with_trivial_rig(cam)
            cams[key] = cam.camera_id
        try:
            w2c = c2w_opengl_to_w2c_opencv(np.asarray(frame["transform_matrix"], np.float64))
        except (ValueError, np.linalg.LinAlgError):
            raise ValueError(f"{path}: frame {idx} has an invalid transform_matrix") from None
        R = w2c[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
            # Scaled or sheared matrices cannot be camera poses.
            raise ValueError(f"{path}: frame {idx} transform_matrix is not a rigid transform")
        image = pycolmap.Image(name=name, camera_id=cams[key], image_id=idx + 1)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R), w2c[:3, 3])
        recon.add_image_with_trivial_frame(image, pose)
        if frame.get("mask_path"):
            loss_masks[name] = root / frame["mask_path"]

    ply = meta.get("ply_file_path")
    if ply:
        xyz, rgb = _read_ply_points(root / ply)
        for p, c in zip(xyz, rgb, strict=True):
            recon.add_point3D(p.astype(np.float64), pycolmap.Track(), c)
    return TransformsModel(recon=recon, image_dir=root, loss_masks=loss_masks)


def _read_ply_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices of a point-cloud PLY: ([P, 3] float64, [P, 3] uint8 colours, grey if absent)."""

    if not path.is_file():
        raise FileNotFoundError(f"point cloud not found: {path}")
    try:
        v = PlyData.read(str(path))["vertex"]
        xyz = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
    except Exception as exc:
        raise ValueError(f"cannot read point cloud {path}: {exc}") from None
    names = v.data.dtype.names
    if all(k in names for k in ("red", "green", "blue")):
        rgb = np.stack([v["red"], v["green"], v["blue"]], axis=1).astype(np.uint8)
    else:
        rgb = np.full((len(xyz), 3), 128, np.uint8)
    return xyz, rgb
