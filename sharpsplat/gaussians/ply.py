"""PLY files in the standard 3DGS layout (Inria ``save_ply``), readable by SuperSplat & co.

Vertex properties, all float32, in this order:
``x y z nx ny nz f_dc_0..2 f_rest_0..(3K-1) opacity scale_0..2 rot_0..3`` where
- ``f_rest`` is channel-major as Inria writes it: ``f_rest_{c*K + k}`` = coefficient k (1-based
  degree order, DC excluded) of channel c, K = (degree + 1)^2 - 1;
- ``opacity`` is the logit, ``scale_*`` the natural log of the standard deviations (world units),
  ``rot`` the quaternion w x y z (not necessarily normalised); normals are written as 0.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

from sharpsplat.atomic import atomic_save

PRIMITIVE_COMMENT = "sharpsplat primitive"  # "comment sharpsplat primitive 2dgs" in a header


def write_gaussian_ply(
    path: str | os.PathLike,
    means: np.ndarray,
    sh_dc: np.ndarray,
    sh_rest: np.ndarray,
    opacity_logits: np.ndarray,
    log_scales: np.ndarray,
    quats: np.ndarray,
    primitive: str = "3dgs",
) -> None:
    """Write a 3DGS PLY atomically (temporary file + os.replace).

    Args:
        means: [N, 3]; sh_dc: [N, 1, 3] or [N, 3]; sh_rest: [N, K, 3] (K may be 0);
        opacity_logits: [N]; log_scales: [N, 3]; quats: [N, 4] w x y z.
        primitive: "2dgs" adds the header comment PRIMITIVE_COMMENT (other tools ignore
            comments and see flat Gaussians); "3dgs" writes none.
    """

    n = means.shape[0]
    sh_dc = sh_dc.reshape(n, 3)
    k = sh_rest.shape[1] if sh_rest.size else 0
    # Inria: features_rest [N, K, 3] -> transpose(1, 2) -> flatten = channel-major.
    rest = np.ascontiguousarray(sh_rest.reshape(n, k, 3).transpose(0, 2, 1)).reshape(n, 3 * k)
    names = (
        ["x", "y", "z", "nx", "ny", "nz"]
        + [f"f_dc_{i}" for i in range(3)]
        + [f"f_rest_{i}" for i in range(3 * k)]
        + ["opacity"]
        + [f"scale_{i}" for i in range(3)]
        + [f"rot_{i}" for i in range(4)]
    )
    columns = np.concatenate(
        [
            means.reshape(n, 3),
            np.zeros((n, 3), np.float32),
            sh_dc,
            rest,
            opacity_logits.reshape(n, 1),
            log_scales.reshape(n, 3),
            quats.reshape(n, 4),
        ],
        axis=1,
    ).astype(np.float32)
    vertex = np.empty(n, dtype=[(name, "f4") for name in names])
    for i, name in enumerate(names):
        vertex[name] = columns[:, i]
    comments = [f"{PRIMITIVE_COMMENT} {primitive}"] if primitive != "3dgs" else []
    ply = PlyData([PlyElement.describe(vertex, "vertex")], comments=comments)

    atomic_save(Path(path), ply.write)


def read_gaussian_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a 3DGS PLY (ours or another tool's).

    Returns:
        dict with means [N, 3], sh_dc [N, 1, 3], sh_rest [N, K, 3], opacity_logits [N],
        log_scales [N, 3], quats [N, 4] (w x y z), all float32 (the primitive: `ply_primitive`).
    Raises:
        FileNotFoundError: no such file. ValueError: not a 3DGS PLY (names the missing field).
    """

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no PLY file at {path}")
    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"]
    except Exception as exc:  # plyfile raises assorted errors on garbage input
        raise ValueError(f"{path}: not a readable PLY with a vertex element ({exc})") from exc
    present = {p.name for p in v.properties}
    required = (
        ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
        + [f"scale_{i}" for i in range(3)]
        + [f"rot_{i}" for i in range(4)]
    )
    missing = [name for name in required if name not in present]
    if missing:
        raise ValueError(f"{path}: not a 3DGS PLY, missing vertex properties {missing}")
    n_rest = sum(1 for name in present if name.startswith("f_rest_"))
    k = n_rest // 3
    if n_rest % 3 or math.isqrt(k + 1) ** 2 != k + 1 or math.isqrt(k + 1) - 1 > 3:
        raise ValueError(f"{path}: {n_rest} f_rest_* properties is not 3 x ((d+1)^2 - 1), d<=3")

    def cols(names: list[str]) -> np.ndarray:
        return np.stack([np.asarray(v[name], dtype=np.float32) for name in names], axis=1)

    n = len(v.data)
    rest = cols([f"f_rest_{i}" for i in range(n_rest)]) if n_rest else np.zeros((n, 0), np.float32)
    return {
        "means": cols(["x", "y", "z"]),
        "sh_dc": cols([f"f_dc_{i}" for i in range(3)]).reshape(n, 1, 3),
        "sh_rest": np.ascontiguousarray(rest.reshape(n, 3, k).transpose(0, 2, 1)),
        "opacity_logits": np.asarray(v["opacity"], dtype=np.float32),
        "log_scales": cols([f"scale_{i}" for i in range(3)]),
        "quats": cols([f"rot_{i}" for i in range(4)]),
    }


def ply_primitive(path: str | os.PathLike) -> str:
    """ "2dgs" when the PLY's header says so (a PRIMITIVE_COMMENT line), else "3dgs"."""
    with open(path, "rb") as f:
        header = f.read(65536).split(b"end_header", 1)[0].decode("ascii", "replace")
    for line in header.splitlines():
        words = line.split()
        if words[:3] == ["comment", *PRIMITIVE_COMMENT.split()] and len(words) == 4:
            return words[3]
    return "3dgs"


def find_run_ply(run: str | os.PathLike, iteration: int | None = None) -> tuple[Path, int | None]:
    """(PLY path, its iteration): ``run`` itself if a .ply file (iteration from its
    ``iteration_<N>`` folder, else None), else the run folder's
    ``point_cloud/iteration_<N>/point_cloud.ply`` with the largest N (or the given one).

    Raises:
        FileNotFoundError: no such file or folder, or no saved iteration in it.
        ValueError: ``run`` is a file that is not a .ply.
    """
    run = Path(run)
    if run.is_file():
        if run.suffix.lower() != ".ply":
            raise ValueError(f"{run} is not a .ply file nor a run folder")
        m = re.fullmatch(r"iteration_(\d+)", run.parent.name)
        return run, int(m.group(1)) if m else None
    if not run.exists():
        raise FileNotFoundError(f"no run folder or PLY file at {run}")
    found: dict[int, Path] = {}
    for p in (run / "point_cloud").glob("iteration_*/point_cloud.ply"):
        m = re.fullmatch(r"iteration_(\d+)", p.parent.name)
        if m and p.is_file():
            found[int(m.group(1))] = p
    if not found:
        raise FileNotFoundError(f"{run} holds no point_cloud/iteration_<N>/point_cloud.ply")
    if iteration is None:
        iteration = max(found)
    if iteration not in found:
        raise FileNotFoundError(
            f"{run} has no iteration {iteration} (saved: {', '.join(map(str, sorted(found)))})"
        )
    return found[iteration], iteration
