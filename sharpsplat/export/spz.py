"""Niantic's SPZ format (nianticlabs/spz), version 3, written and read in pure numpy.

No PyPI package for SPZ installs here (``spz`` is a Rust source build, ``alspz`` a CMake one), so
this follows the reference implementation (``src/cc/load-spz.cc``) field for field. A v2/v3 file
is one gzip stream of a 16-byte little-endian header::

    uint32 magic 0x5053474e ("NGSP"), uint32 version, uint32 numPoints,
    uint8 shDegree, uint8 fractionalBits, uint8 flags (1 = antialiased), uint8 reserved (0)

followed by the attributes, each for all points in turn:

- positions: 3 x int24 fixed point (``round(v * 2^fractionalBits)``), 9 bytes a point;
- alphas: ``uint8 round(sigmoid(opacity) * 255)``;
- colours: ``uint8 round(f_dc * 0.15 * 255 + 127.5)`` (SH DC, not RGB);
- scales: ``uint8 round((log scale + 10) * 16)``;
- rotations: v3 "smallest three", a uint32 LE of the largest component's index (2 bits) and the
  other three as sign + 9-bit magnitude over 1/sqrt(2); v2 three bytes of x y z (w >= 0);
- SH: [N, K, 3] (coefficient-major, RGB inner), ``uint8 round(x * 128) + 128`` snapped to
  buckets of 2^(8 - bits): 5 bits for degree 1, 4 above.

SPZ stores RUB axes (x right, y up, z back); a 3DGS PLY is RDF (x right, y down, z forward). By
default the writer converts RDF -> RUB as the format asks (flip y and z of positions, of the
quaternion's vector part and of the odd SH coefficients) and the reader converts back, so a
round trip returns the PLY's frame. ``from_rdf=False`` / ``to_rdf=False`` skip that, which is
what Niantic's ``ply_to_spz`` tool does with its default (UNSPECIFIED) options.

Version 4 (zstd streams) is not written nor read: it would need a zstd package.
"""

from __future__ import annotations

import gzip
import math
import os
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from sharpsplat.atomic import atomic_write_bytes
from sharpsplat.export._common import as_gaussians

__all__ = ["SPZ_MAGIC", "decode_spz", "encode_spz", "read_spz", "write_spz"]

SPZ_MAGIC = 0x5053474E
HEADER = struct.Struct("<IIIBBBB")  # 16 bytes
COLOR_SCALE = 0.15
FLAG_ANTIALIASED = 0x1
SQRT1_2 = np.float32(0.707106781186547524401)
DIM_FOR_DEGREE = (0, 3, 8, 15, 24)  # SH coefficients per channel, DC excluded
MAX_INT24 = (1 << 23) - 1

_F32 = np.float32


def _sh_flips(x: float, y: float, z: float) -> np.ndarray:
    """Sign of each of the 24 non-DC SH coefficients under the axis flips (x, y, z) in {+-1}.

    The reference table (splat-types.h ``coordinateConverter``), in degree order.
    """
    return np.array(
        [y, z, x]  # degree 1
        + [x * y, y * z, 1, x * z, 1]  # degree 2
        + [y, x * y * z, y, z, x, z, x]  # degree 3
        + [x * y, y * z, x * y, y * z, 1, x * z, 1, x * z, y],  # degree 4
        np.float32,
    )


# RDF <-> RUB: y and z flip; the map is its own inverse.
_FLIP_P = np.array([1, -1, -1], np.float32)
_FLIP_Q = np.array([1, -1, -1], np.float32)  # x y z of the quaternion: (y*z, x*z, x*y)
_FLIP_SH = _sh_flips(1, -1, -1)


def _round(x: np.ndarray) -> np.ndarray:
    """std::round of float32 values: halves away from zero (np.rint rounds them to even)."""
    x = np.asarray(x, np.float64)
    return np.copysign(np.floor(np.abs(x) + 0.5), x)


def _to_u8(x: np.ndarray) -> np.ndarray:
    return np.clip(_round(x), 0, 255).astype(np.uint8)


def _fractional_bits(means: np.ndarray) -> int:
    """12 bits (~0.24 mm per unit of metres) as the reference, fewer if the scene needs range."""
    peak = float(np.abs(means).max()) if means.size else 0.0
    if peak * (1 << 12) <= MAX_INT24:
        return 12
    bits = math.floor(math.log2(MAX_INT24 / peak)) if peak > 0 else 12
    while bits >= 0 and peak * (1 << bits) > MAX_INT24:  # guard log2's rounding
        bits -= 1
    if bits < 0:
        raise ValueError(
            f"a position of magnitude {peak:.3g} does not fit SPZ's 24-bit fixed point "
            f"(|x| <= {MAX_INT24}); recentre the scene first"
        )
    return bits


def _pack_quats_smallest_three(q: np.ndarray) -> np.ndarray:
    """q: [N, 4] unit x y z w float32 -> [N, 4] uint8 (a little-endian uint32 each)."""
    n = q.shape[0]
    largest = np.argmax(np.abs(q), axis=1)  # first of equals, as the reference's strict '>'
    negate = q[np.arange(n), largest] < 0
    # |q_i| <= 1/sqrt(2) for every non-largest component; the clip only guards float noise.
    mag = np.minimum((_F32(511.0) * (np.abs(q) / SQRT1_2) + _F32(0.5)).astype(np.uint32), 511)
    negbit = ((q < 0) ^ negate[:, None]).astype(np.uint32)
    comp = largest.astype(np.uint32)
    for i in range(4):
        keep = largest != i
        comp = np.where(keep, (comp << 10) | (negbit[:, i] << 9) | mag[:, i], comp)
    return comp.astype("<u4").view(np.uint8).reshape(n, 4)


def _unpack_quats_smallest_three(r: np.ndarray) -> np.ndarray:
    """r: [N, 4] uint8 -> [N, 4] x y z w float32 (the reference decoder)."""
    n = r.shape[0]
    comp = np.ascontiguousarray(r).view("<u4").reshape(n).astype(np.uint32)
    largest = (comp >> 30).astype(np.int64)
    q = np.zeros((n, 4), np.float32)
    for i in (3, 2, 1, 0):  # the last packed component sits in the low bits
        take = largest != i
        mag = (comp & 511).astype(np.float32)
        val = SQRT1_2 * mag / _F32(511.0)
        val = np.where(((comp >> 9) & 1) == 1, -val, val)
        q[:, i] = np.where(take, val, 0.0)
        comp = np.where(take, comp >> 10, comp)
    rest = (q * q).sum(axis=1)
    q[np.arange(n), largest] = np.sqrt(np.maximum(_F32(1.0) - rest, 0.0))
    return q


def _quantize_sh(x: np.ndarray, bits: int) -> np.ndarray:
    bucket = 1 << (8 - bits)
    q = _round(x.astype(np.float32) * _F32(128.0)).astype(np.int64) + 128
    # Snapped to bucket centres so gzip sees fewer distinct values; 0 stays exact.
    q = (q + bucket // 2) // bucket * bucket
    return np.clip(q, 0, 255).astype(np.uint8)


def encode_spz(
    gaussians: Mapping[str, np.ndarray],
    *,
    from_rdf: bool = True,
    version: int = 3,
    antialiased: bool = False,
    fractional_bits: int | None = None,
    sh1_bits: int = 5,
    sh_rest_bits: int = 4,
) -> bytes:
    """The gzip-compressed SPZ bytes of a Gaussian set.

    Args:
        gaussians: means [N, 3], sh_dc [N, 1, 3], sh_rest [N, K, 3] (K in 0, 3, 8, 15, 24),
            opacity_logits [N], log_scales [N, 3], quats [N, 4] w x y z (read_gaussian_ply's).
        from_rdf: the arrays are in the PLY's RDF axes: convert to SPZ's RUB.
        version: 3 (smallest-three quaternions) or 2 (older readers).
        antialiased: set the header's mip-splatting flag.
        fractional_bits: fixed-point bits of positions; default 12, fewer if |x| >= 2048.
        sh1_bits, sh_rest_bits: SH precision of degree 1 and of degrees 2+ (1..8).
    Raises:
        ValueError: bad shapes or values, an unsupported SH degree or version, or positions that
        do not fit 24 bits.
    """
    if version not in (2, 3):
        raise ValueError(f"SPZ version {version} is not supported for writing (2 or 3)")
    if not (1 <= sh1_bits <= 8 and 1 <= sh_rest_bits <= 8):
        raise ValueError(f"SH bits must be in 1..8, got {sh1_bits}, {sh_rest_bits}")
    g = as_gaussians(gaussians)
    n, k = g["sh_rest"].shape[:2]
    if k not in DIM_FOR_DEGREE:
        raise ValueError(f"{k} SH coefficients per channel is not (d+1)^2 - 1 for d <= 4")
    degree = DIM_FOR_DEGREE.index(k)
    if version == 2 and degree > 3:
        raise ValueError("SPZ version 2 holds SH up to degree 3")

    means, sh = g["means"], g["sh_rest"]
    q = g["quats"][:, [1, 2, 3, 0]]  # the format's order is x y z w
    q = q / np.linalg.norm(q, axis=1, keepdims=True).clip(min=np.finfo(np.float32).tiny)
    q[~np.isfinite(q).all(axis=1) | (np.abs(q).sum(axis=1) == 0)] = (0, 0, 0, 1)
    if from_rdf:
        means = means * _FLIP_P
        q = q * np.append(_FLIP_Q, 1)
        sh = sh * _FLIP_SH[:k, None]
    q = q.astype(np.float32)

    if fractional_bits is None:
        fractional_bits = _fractional_bits(means)
    elif not 0 <= fractional_bits <= 23:
        raise ValueError(f"fractional_bits must be in 0..23, got {fractional_bits}")
    elif float(np.abs(means).max(initial=0)) * (1 << fractional_bits) > MAX_INT24:
        raise ValueError(f"positions do not fit 24 bits with {fractional_bits} fractional bits")
    fixed = _round(means * _F32(1 << fractional_bits)).astype("<i4")
    positions = fixed.view(np.uint8).reshape(n, 3, 4)[:, :, :3]  # low 3 bytes, two's complement

    with np.errstate(over="ignore"):  # exp overflow -> alpha 0, as in float32 C++
        alpha = _F32(1.0) / (_F32(1.0) + np.exp(-g["opacity_logits"]))
    alphas = _to_u8(alpha * _F32(255.0))
    colors = _to_u8(g["sh_dc"].reshape(n, 3) * _F32(COLOR_SCALE * 255.0) + _F32(127.5))
    scales = _to_u8((g["log_scales"] + _F32(10.0)) * _F32(16.0))
    if version >= 3:
        rotations = _pack_quats_smallest_three(q)
    else:
        # v2: x y z of the quaternion with w >= 0; w is rebuilt from the unit norm.
        sign = np.where(q[:, 3:4] < 0, _F32(-127.5), _F32(127.5))
        rotations = _to_u8(q[:, :3] * sign + _F32(127.5))
    sh_bytes = np.empty((n, k, 3), np.uint8)
    if k:
        sh_bytes[:, :3] = _quantize_sh(sh[:, :3], sh1_bits)
        sh_bytes[:, 3:] = _quantize_sh(sh[:, 3:], sh_rest_bits)

    flags = FLAG_ANTIALIASED if antialiased else 0
    header = HEADER.pack(SPZ_MAGIC, version, n, degree, fractional_bits, flags, 0)
    payload = b"".join(
        np.ascontiguousarray(a).tobytes()
        for a in (positions, alphas, colors, scales, rotations, sh_bytes)
    )
    # mtime=0: the same model always gives the same bytes.
    return gzip.compress(header + payload, compresslevel=9, mtime=0)


def write_spz(gaussians: Mapping[str, np.ndarray], path: str | os.PathLike, **options: Any) -> Path:
    """Write a Gaussian set as SPZ (atomically); returns the path. Options: see encode_spz."""
    path = Path(path)
    atomic_write_bytes(path, encode_spz(gaussians, **options))
    return path


def decode_spz(
    data: bytes, *, to_rdf: bool = True, name: str = "SPZ data"
) -> dict[str, np.ndarray]:
    """Decode SPZ v2/v3 bytes (gzip-compressed or not) into read_gaussian_ply's layout.

    Args:
        to_rdf: convert SPZ's RUB axes to the PLY's RDF (undoes ``from_rdf`` of the writer).
    Returns:
        means [N, 3], sh_dc [N, 1, 3], sh_rest [N, K, 3], opacity_logits [N], log_scales [N, 3],
        quats [N, 4] w x y z, all float32. Alpha bytes 0 and 255 come back as the logits of
        0.5/255 and 254.5/255 so that every value stays finite.
    Raises:
        ValueError: not SPZ, an unsupported version, or truncated data.
    """
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as exc:
            raise ValueError(f"{name}: broken gzip stream ({exc})") from exc
    if len(data) < HEADER.size:
        raise ValueError(f"{name}: {len(data)} bytes is too short for an SPZ header")
    magic, version, n, degree, frac, _flags, _ = HEADER.unpack_from(data)
    if magic != SPZ_MAGIC:
        raise ValueError(f"{name}: not SPZ (magic {magic:#010x}, want {SPZ_MAGIC:#010x})")
    if version not in (2, 3):
        why = " (zstd streams need a zstd package)" if version >= 4 else ""
        raise ValueError(f"{name}: SPZ version {version} is not supported, only 2 and 3{why}")
    if degree > 4:
        raise ValueError(f"{name}: SH degree {degree} > 4")
    k = DIM_FOR_DEGREE[degree]
    rot_bytes = 4 if version >= 3 else 3
    sizes = [9, 1, 3, 3, rot_bytes, 3 * k]
    need = HEADER.size + n * sum(sizes)
    if len(data) < need:  # extensions may follow, never less
        raise ValueError(f"{name}: truncated, {len(data)} bytes for {n} points needs {need}")
    parts, at = [], HEADER.size
    for size in sizes:
        parts.append(np.frombuffer(data, np.uint8, n * size, at).reshape(n, size))
        at += n * size
    pos_b, alpha_b, color_b, scale_b, rot_b, sh_b = parts

    p = pos_b.reshape(n, 3, 3).astype(np.int32)
    fixed = p[..., 0] | (p[..., 1] << 8) | (p[..., 2] << 16)
    fixed = (fixed ^ 0x800000) - 0x800000  # sign-extend 24 -> 32 bits
    means = fixed.astype(np.float32) * _F32(1.0 / (1 << frac))
    if version >= 3:
        q = _unpack_quats_smallest_three(rot_b)
    else:
        xyz = rot_b.astype(np.float32) / _F32(127.5) - _F32(1.0)
        w = np.sqrt(np.maximum(_F32(1.0) - (xyz * xyz).sum(axis=1), 0.0))
        q = np.concatenate([xyz, w[:, None]], axis=1)
    sh = (sh_b.reshape(n, k, 3).astype(np.float32) - _F32(128.0)) / _F32(128.0)
    if to_rdf:
        means = means * _FLIP_P
        q = q * np.append(_FLIP_Q, 1)
        sh = sh * _FLIP_SH[:k, None]
    alpha = np.clip(alpha_b[:, 0].astype(np.float64), 0.5, 254.5) / 255.0
    return {
        "means": means.astype(np.float32),
        "sh_dc": ((color_b / 255.0 - 0.5) / COLOR_SCALE).astype(np.float32).reshape(n, 1, 3),
        "sh_rest": sh.astype(np.float32),
        "opacity_logits": np.log(alpha / (1.0 - alpha)).astype(np.float32),
        "log_scales": (scale_b / 16.0 - 10.0).astype(np.float32),
        "quats": np.ascontiguousarray(q[:, [3, 0, 1, 2]], dtype=np.float32),
    }


def read_spz(path: str | os.PathLike, *, to_rdf: bool = True) -> dict[str, np.ndarray]:
    """Read an SPZ v2/v3 file; see decode_spz. Raises FileNotFoundError for a missing file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no SPZ file at {path}")
    return decode_spz(path.read_bytes(), to_rdf=to_rdf, name=str(path))
