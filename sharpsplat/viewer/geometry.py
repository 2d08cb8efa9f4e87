"""numpy-only conversions between our data and what viser's viewer takes.

- Gaussians: the arrays of ``read_gaussian_ply`` -> viser's ``add_gaussian_splats`` inputs:
  centres, 3x3 covariances ``R diag(s^2) R^T``, degree-0 colour ``0.5 + SH_C0 * f_dc`` and alpha
  ``sigmoid(opacity)`` as rounded uint8 (the conversion of ``sharpsplat.export.splat``, whose
  bytes a test compares with these). View-dependent colour (SH degree >= 1) is dropped: viser's
  renderer has none.
- Cameras: our views are world-to-camera in the OpenCV axes (x right, y down, z forward); viser
  takes camera-to-world poses in the same OpenCV axes, so only the inverse is needed. Its camera
  has a vertical field of view and the principal point at the centre: a view's ``fy`` and height
  give the fov, and an off-centre principal point or ``fx != fy`` is not represented.

Nothing here imports torch or viser (``sharpsplat.gaussians.sh`` imports torch: SH_C0 is
repeated below, and a test checks it is the same number).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from sharpsplat.scene.types import View

__all__ = [
    "SH_C0",
    "CameraJump",
    "SplatArrays",
    "camera_to_world",
    "estimate_up",
    "jump_for_view",
    "overview_jump",
    "quat_to_rotmat",
    "rotmat_to_wxyz",
    "splat_arrays",
    "vertical_fov",
    "viewer_intrinsics",
]

SH_C0 = 0.28209479177387814  # the degree-0 SH basis, as sharpsplat.gaussians.sh.SH_C0

# viser stores covariances as float16 (largest finite value 65504): the model is scaled by a
# power of two k so that its largest variance lands below this, and the scene node is given
# scale 1 / k, which the renderer applies to centres and covariances alike (exactly, k = 2^e).
_F16_VARIANCE_MAX = 3.0e4


@dataclass
class SplatArrays:
    """What ``viser.SceneApi.add_gaussian_splats`` takes, for one model.

    Attributes:
        centers: [N, 3] float32, multiplied by ``1 / scale`` (see ``scale``).
        covariances: [N, 3, 3] float32, multiplied by ``1 / scale**2``.
        rgbs: [N, 3] uint8, degree-0 colour.
        opacities: [N, 1] uint8, alpha.
        scale: the scene node's scale, a power of two that undoes the factor above (it keeps
            the covariances inside float16's range at their full precision).
    """

    centers: np.ndarray
    covariances: np.ndarray
    rgbs: np.ndarray
    opacities: np.ndarray
    scale: float = 1.0

    def __len__(self) -> int:
        return int(self.centers.shape[0])


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, np.float64)))


def _to_u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def quat_to_rotmat(quats: np.ndarray) -> np.ndarray:
    """[N, 4] quaternions w x y z (any length; zero = identity) -> [N, 3, 3] float32 rotations."""
    q = np.asarray(quats, np.float64).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(norm > 0, q / np.where(norm > 0, norm, 1.0), np.array([1.0, 0.0, 0.0, 0.0]))
    w, x, y, z = q.T
    R = np.empty((len(q), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R.astype(np.float32)


def rotmat_to_wxyz(R: np.ndarray) -> np.ndarray:
    """[3, 3] rotation -> [4] unit quaternion w x y z with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def splat_arrays(gaussians: Mapping[str, np.ndarray]) -> SplatArrays:
    """viser's splat inputs from a Gaussian set.

    Args:
        gaussians: means [N, 3], sh_dc [N, 1, 3], opacity_logits [N], log_scales [N, 3],
            quats [N, 4] w x y z (the keys of ``read_gaussian_ply``; sh_rest is not used).
    Raises:
        ValueError: a missing key, mismatched lengths or non-finite values.
    """
    missing = [
        k for k in ("means", "sh_dc", "opacity_logits", "log_scales", "quats") if k not in gaussians
    ]
    if missing:
        raise ValueError(f"Gaussian set lacks {missing} (want the keys of read_gaussian_ply)")
    means = np.asarray(gaussians["means"], np.float32).reshape(-1, 3)
    n = len(means)
    dc = np.asarray(gaussians["sh_dc"], np.float32).reshape(-1, 3)
    logit = np.asarray(gaussians["opacity_logits"], np.float32).reshape(-1)
    log_s = np.asarray(gaussians["log_scales"], np.float32).reshape(-1, 3)
    quats = np.asarray(gaussians["quats"], np.float32).reshape(-1, 4)
    if not all(len(a) == n for a in (dc, logit, log_s, quats)):
        raise ValueError(f"Gaussian arrays of different lengths (means has {n})")
    for name, a in (("means", means), ("log_scales", log_s), ("quats", quats), ("sh_dc", dc)):
        if not np.isfinite(a).all():
            raise ValueError(f"{name} holds non-finite values")
    R = quat_to_rotmat(quats)
    var = np.exp(2.0 * log_s.astype(np.float64)).astype(np.float32)  # s^2 per axis
    cov = np.einsum("nij,nj,nkj->nik", R, var, R, optimize=True)
    biggest = float(var.max()) if n else 1.0
    e = np.floor(0.5 * np.log2(_F16_VARIANCE_MAX / max(biggest, 1e-30)))
    k = float(2.0 ** np.clip(e, -40, 40))
    return SplatArrays(
        centers=np.ascontiguousarray(means * np.float32(k)),
        covariances=np.ascontiguousarray(cov * np.float32(k * k), dtype=np.float32),
        rgbs=_to_u8((0.5 + SH_C0 * dc.astype(np.float64)) * 255.0),
        opacities=_to_u8(_sigmoid(logit) * 255.0).reshape(n, 1),
        scale=1.0 / k,
    )


def camera_to_world(view: View) -> tuple[np.ndarray, np.ndarray]:
    """(R [3, 3], c [3]): a view's camera-to-world rotation (OpenCV axes) and centre."""
    M = np.asarray(view.viewmat, np.float64)
    R = M[:3, :3].T
    return R, -R @ M[:3, 3]


def vertical_fov(view: View) -> float:
    """The view's vertical field of view in radians, from fy and the height."""
    return float(2.0 * np.arctan(0.5 * view.height / float(view.K[1, 1])))


def viewer_intrinsics(fov_y: float, width: int, height: int) -> np.ndarray:
    """[3, 3] K of viser's camera on a ``width`` x ``height`` canvas: square pixels, the
    principal point at the centre, ``fy`` from the vertical field of view (what a screenshot of
    the viewer shows, to render the same camera with ``rasterize``)."""
    f = 0.5 * height / np.tan(0.5 * fov_y)
    return np.array([[f, 0.0, 0.5 * width], [0.0, f, 0.5 * height], [0.0, 0.0, 1.0]])


def estimate_up(views: Sequence[View], snap_deg: float = 10.0) -> np.ndarray:
    """[3] the scene's up direction: the mean of the cameras' up vectors (-y), snapped to a
    coordinate axis within ``snap_deg`` (photos are taken upright more or less; +z for an empty
    list)."""
    ups = [-camera_to_world(v)[0][:, 1] for v in views]
    up = np.mean(ups, axis=0) if ups else np.array([0.0, 0.0, 1.0])
    norm = np.linalg.norm(up)
    if norm < 1e-6:
        return np.array([0.0, 0.0, 1.0])
    up = up / norm
    axis = np.zeros(3)
    i = int(np.argmax(np.abs(up)))
    axis[i] = np.sign(up[i])
    if float(up @ axis) >= np.cos(np.radians(snap_deg)):
        return axis
    return up


@dataclass(frozen=True)
class CameraJump:
    """A pose for viser's client camera (orbit controls: position, look-at point, up vector).

    ``up`` is the vector closest to the scene's up that gives the view's own roll: the orbit
    controls keep the camera's up in the plane of ``up`` and the viewing direction, so any
    vector of the plane spanned by the camera's up and forward axes gives the same image.
    """

    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    fov_y: float


def jump_for_view(
    view: View, scene_up: np.ndarray, centers: np.ndarray | None = None, fallback: float = 1.0
) -> CameraJump:
    """The client camera that shows ``view``.

    Args:
        view: the camera (its roll, position and vertical fov are kept exactly).
        scene_up: [3] the scene's up direction (the orbit axis).
        centers: [M, 3] a sample of Gaussian centres: the look-at point (the orbit centre after
            the jump) is at their median depth in front of the camera; None = ``fallback``.
        fallback: look-at distance when no centre lies in front of the camera.
    """
    R, c = camera_to_world(view)
    forward, cam_up = R[:, 2], -R[:, 1]
    w = np.asarray(scene_up, np.float64)
    up = float(w @ cam_up) * cam_up + float(w @ forward) * forward
    if float(w @ cam_up) < 0.05 or np.linalg.norm(up) < 1e-6:  # upside down / rolled past 87°
        up = cam_up
    up = up / np.linalg.norm(up)
    dist = fallback
    if centers is not None and len(centers):
        z = (np.asarray(centers, np.float64) - c) @ forward
        z = z[z > 0]
        if len(z):
            dist = float(np.median(z))
    dist = max(dist, 1e-6)
    return CameraJump(position=c, look_at=c + dist * forward, up=up, fov_y=vertical_fov(view))


def overview_jump(centers: np.ndarray, scene_up: np.ndarray) -> CameraJump:
    """A camera looking at the middle of ``centers`` ([M, 3]) from above and aside (used when
    there are no cameras to start from)."""
    up = np.asarray(scene_up, np.float64)
    up = up / np.linalg.norm(up)
    if len(centers):
        mid = np.median(centers, axis=0).astype(np.float64)
        radius = float(np.percentile(np.linalg.norm(centers - mid, axis=1), 90))
    else:
        mid, radius = np.zeros(3), 1.0
    radius = max(radius, 1e-3)
    side = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    position = mid + 2.0 * radius * (side + up) / np.sqrt(2.0)
    return CameraJump(position=position, look_at=mid, up=up, fov_y=np.radians(50.0))
