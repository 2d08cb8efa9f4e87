"""Small file helpers of the edges stage: 16-bit edge maps, mask PNGs, hashing, atomic writes.

Photos and masks are decoded by the one reader of every stage, `sharpsplat.scene.io`
(`read_rgb_u8`, `read_mask`, `resize_mask`, `mask_fits`), not here. Every reader raises a
one-line ValueError/FileNotFoundError naming the file.
"""

from __future__ import annotations

import hashlib
import struct
import zlib
from pathlib import Path

import numpy as np
from PIL import Image

from sharpsplat.atomic import atomic_save, atomic_write_bytes

# How many names an error lists before it says "and N more".
MAX_LISTED = 10


def list_names(names: list[str], limit: int = MAX_LISTED) -> str:
    """'a, b, c and 7 more' for error messages."""
    shown = ", ".join(names[:limit])
    return shown if len(names) <= limit else f"{shown} and {len(names) - limit} more"


def read_bytes(path: Path, what: str = "image") -> bytes:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    return path.read_bytes()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    """Content hash of a file (streamed, for large weight files)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def encode_png16(values: np.ndarray) -> bytes:
    """[H, W] uint16 -> bytes of a 16-bit grayscale PNG (no row filter, zlib level 1, RLE).

    Written here rather than with Pillow because Pillow always runs PNG's adaptive row
    filtering, which costs more than the compression itself (measured in docs/edges.md);
    unfiltered rows with zlib's run-length strategy suit masked edge maps, which are mostly
    runs of zeros. The output is a plain PNG (any viewer, Pillow, `read_png16` read it).
    """
    if values.ndim != 2 or values.dtype != np.uint16:
        raise ValueError(f"expected a [H, W] uint16 array, got {values.dtype} {values.shape}")
    h, w = values.shape
    if h == 0 or w == 0:
        raise ValueError("a PNG needs at least one pixel")
    rows = np.zeros((h, 1 + 2 * w), dtype=np.uint8)  # column 0: filter type 0 (None) per row
    rows[:, 1:] = values.astype(">u2").view(np.uint8).reshape(h, 2 * w)  # PNG is big-endian
    deflate = zlib.compressobj(1, zlib.DEFLATED, 15, 9, zlib.Z_RLE)
    idat = deflate.compress(rows) + deflate.flush()

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    # IHDR: width, height, bit depth 16, colour type 0 (grayscale), deflate, filter set 0, no
    # interlace.
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)
    return _PNG_SIGNATURE + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def write_png16(dst: Path, values: np.ndarray) -> None:
    """[H, W] float in [0, 1] -> 16-bit grayscale PNG (value * 65535, rounded), atomically."""
    q = np.clip(np.rint(values * 65535.0), 0, 65535).astype(np.uint16)
    atomic_write_bytes(dst, encode_png16(q))


def read_png16_raw(path: Path) -> tuple[np.ndarray, float]:
    """The stored integers of a `write_png16` file and their full scale: ([H, W] uint16,
    65535.0), or (uint8, 255.0) for an 8-bit file (hand-made). Value = integer / scale."""

    with Image.open(path) as im:
        im.load()
        arr = np.asarray(im)
    if arr.dtype == np.uint8:
        return arr, 255.0
    if arr.dtype != np.uint16:  # Pillow gives 16-bit grayscale as uint16 (mode I;16)
        arr = arr.astype(np.uint16)
    return arr, 65535.0


def read_png16(path: Path) -> np.ndarray:
    """Inverse of `write_png16`: [H, W] float32 in [0, 1]."""
    arr, scale = read_png16_raw(path)
    return arr.astype(np.float32) / scale


def write_mask_png(dst: Path, mask: np.ndarray) -> None:
    """[H, W] bool -> 8-bit PNG, 255 = building, atomically."""

    im = Image.fromarray(mask.astype(np.uint8) * 255)
    atomic_save(dst, lambda f: im.save(f, format="PNG", compress_level=1))
