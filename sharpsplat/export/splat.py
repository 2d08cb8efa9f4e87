"""The ``.splat`` format of antimatter15's WebGL viewer (also read by SuperSplat and most web
viewers): a headerless array of 32-byte records, little-endian::

    float32 x, y, z            position
    float32 sx, sy, sz         linear scale, exp(log scale)
    uint8   r, g, b, a         colour 0.5 + SH_C0 * f_dc and alpha sigmoid(opacity), x 255
    uint8   qw, qx, qy, qz     unit quaternion, q * 128 + 128

Records are sorted by descending ``exp(sum log scales) * alpha`` like the usual converters, so a
viewer that loads progressively shows the big opaque Gaussians first. Only degree-0 colour
survives (no view-dependent SH).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from sharpsplat.atomic import atomic_write_bytes
from sharpsplat.export._common import SH_C0, as_gaussians, dc_to_rgb, normalized_quats, sigmoid

__all__ = ["SPLAT_DTYPE", "importance_order", "read_splat", "write_splat"]

SPLAT_DTYPE = np.dtype(
    [("position", "<f4", (3,)), ("scale", "<f4", (3,)), ("rgba", "u1", (4,)), ("rot", "u1", (4,))]
)


def importance_order(log_scales: np.ndarray, opacity_logits: np.ndarray) -> np.ndarray:
    """Indices [N] by descending volume-times-alpha, ties in input order.

    log_scales: [N, 3]; opacity_logits: [N].
    """
    # float64: exp of a summed log scale can overflow float32 for degenerate Gaussians.
    score = np.exp(log_scales.astype(np.float64).sum(axis=1)) * sigmoid(opacity_logits)
    return np.argsort(-score, kind="stable")


def _to_u8(x: np.ndarray) -> np.ndarray:
    # Round (not truncate, as some converters do): halves the error, same decoding.
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def encode_splat(gaussians: Mapping[str, np.ndarray]) -> bytes:
    """The ``.splat`` bytes (32 x N) of a Gaussian set (the keys of read_gaussian_ply)."""
    g = as_gaussians(gaussians)
    order = importance_order(g["log_scales"], g["opacity_logits"])
    rec = np.empty(len(order), SPLAT_DTYPE)
    rec["position"] = g["means"][order]
    rec["scale"] = np.exp(g["log_scales"][order].astype(np.float64)).astype(np.float32)
    rec["rgba"][:, :3] = _to_u8(dc_to_rgb(g["sh_dc"][order]) * 255.0)
    rec["rgba"][:, 3] = _to_u8(sigmoid(g["opacity_logits"][order]) * 255.0)
    rec["rot"] = _to_u8(normalized_quats(g["quats"][order]) * 128.0 + 128.0)
    return rec.tobytes()


def write_splat(gaussians: Mapping[str, np.ndarray], path: str | os.PathLike) -> Path:
    """Write a Gaussian set as ``.splat`` (atomically); returns the path.

    Args:
        gaussians: means [N, 3], sh_dc [N, 1, 3], opacity_logits [N], log_scales [N, 3],
            quats [N, 4] w x y z (sh_rest is ignored: the format has no view-dependent colour).
    """
    path = Path(path)
    atomic_write_bytes(path, encode_splat(gaussians))
    return path


def read_splat(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a ``.splat`` file back into the read_gaussian_ply layout (in file order).

    Returns:
        means [N, 3], sh_dc [N, 1, 3], sh_rest [N, 0, 3], opacity_logits [N], log_scales [N, 3],
        quats [N, 4] (w x y z, unit), all float32; plus rgba [N, 4] uint8, the stored bytes.
        Colours clipped at 0/255 and alpha 0/255 come back at the clip value (alpha 0 and 255 as
        logits of 0.5/255 and 254.5/255, to stay finite).
    Raises:
        FileNotFoundError: no such file. ValueError: size not a multiple of 32 bytes.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no .splat file at {path}")
    data = path.read_bytes()
    if len(data) % SPLAT_DTYPE.itemsize:
        raise ValueError(f"{path}: {len(data)} bytes is not a multiple of 32: not a .splat file")
    rec = np.frombuffer(data, SPLAT_DTYPE)
    n = len(rec)
    rgba = rec["rgba"].copy()
    alpha = np.clip(rgba[:, 3].astype(np.float64), 0.5, 254.5) / 255.0
    quats = normalized_quats((rec["rot"].astype(np.float32) - 128.0) / 128.0)
    # A zero scale (a flattened Gaussian) has no finite log; keep it very small instead.
    log_scales = np.log(np.maximum(rec["scale"].astype(np.float64), 1e-30))
    return {
        "means": rec["position"].astype(np.float32),
        "sh_dc": ((rgba[:, :3] / 255.0 - 0.5) / SH_C0).astype(np.float32).reshape(n, 1, 3),
        "sh_rest": np.zeros((n, 0, 3), np.float32),
        "opacity_logits": np.log(alpha / (1.0 - alpha)).astype(np.float32),
        "log_scales": log_scales.astype(np.float32),
        "quats": quats,
        "rgba": rgba,
    }
