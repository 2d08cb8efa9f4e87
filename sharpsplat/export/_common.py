"""Shared checks for the exporters: one dict of float32 arrays in the 3DGS PLY convention."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from sharpsplat.gaussians.sh import SH_C0

__all__ = ["KEYS", "SH_C0", "as_gaussians", "dc_to_rgb", "normalized_quats", "sigmoid"]

# The keys read_gaussian_ply returns; every exporter takes (and every reader gives back) these.
KEYS = ("means", "sh_dc", "sh_rest", "opacity_logits", "log_scales", "quats")


def as_gaussians(g: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Validated float32 copy of a Gaussian set, shapes normalised.

    Args:
        g: means [N, 3], sh_dc [N, 1, 3] or [N, 3], sh_rest [N, K, 3] (optional, K may be 0),
            opacity_logits [N] (or [N, 1]), log_scales [N, 3], quats [N, 4] (w x y z).
    Returns:
        the same keys with sh_dc [N, 1, 3], sh_rest [N, K, 3], opacity_logits [N].
    Raises:
        ValueError: a missing key, a shape that does not fit N, or a non-finite value.
    """
    missing = [k for k in KEYS if k not in g and k != "sh_rest"]
    if missing:
        raise ValueError(f"Gaussian set lacks {missing} (want the keys of read_gaussian_ply)")
    means = np.asarray(g["means"], dtype=np.float32)
    if means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f"means must be [N, 3], got {list(means.shape)}")
    n = means.shape[0]
    sh_rest = np.asarray(g.get("sh_rest", np.zeros((n, 0, 3))), dtype=np.float32)
    if sh_rest.ndim != 3 or sh_rest.shape[0] != n or sh_rest.shape[2] != 3:
        raise ValueError(f"sh_rest must be [N, K, 3] with N={n}, got {list(sh_rest.shape)}")
    want = {
        "sh_dc": (n, 1, 3),
        "opacity_logits": (n,),
        "log_scales": (n, 3),
        "quats": (n, 4),
    }
    out = {"means": means}
    for key, shape in want.items():
        a = np.asarray(g[key], dtype=np.float32)
        if a.size != int(np.prod(shape)):
            raise ValueError(f"{key} must hold {list(shape)} values, got shape {list(a.shape)}")
        out[key] = a.reshape(shape)
    out["sh_rest"] = sh_rest
    for key, a in out.items():
        if not np.isfinite(a).all():
            bad = int((~np.isfinite(a)).reshape(n, -1).any(axis=1).sum())
            raise ValueError(f"{key} holds non-finite values ({bad} of {n} Gaussians)")
    return {k: out[k] for k in KEYS}


def sigmoid(x: np.ndarray) -> np.ndarray:
    """Logistic function, overflow-free for large |x|."""
    return (0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, np.float64)))).astype(np.float32)


def dc_to_rgb(sh_dc: np.ndarray) -> np.ndarray:
    """Base colour in [0, 1] of the degree-0 SH coefficient. sh_dc: [N, 1, 3] -> [N, 3]."""
    return np.clip(0.5 + SH_C0 * sh_dc.reshape(-1, 3), 0.0, 1.0)


def normalized_quats(quats: np.ndarray) -> np.ndarray:
    """Unit quaternions [N, 4] w x y z; a zero quaternion becomes the identity."""
    q = np.asarray(quats, np.float32).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    # Zero-length rotations cannot be normalised; the identity is the renderer's own fallback.
    zero = norm[:, 0] == 0
    q = q / np.where(norm == 0, 1.0, norm)
    q[zero] = np.array([1.0, 0.0, 0.0, 0.0], np.float32)
    return q
