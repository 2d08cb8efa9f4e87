"""Image and mask files: the one reader of photos and masks, resizing, atomic writes.

Every stage reads photos and masks through these functions (the loader and its downscale
cache, the training loop, the edge cache and its mask sources, evaluation), so a file gives
the same pixels everywhere. The rules (docs/data.md, "Reading rules"):

- **Photos** become 8-bit RGB: greyscale is replicated; palette images are expanded; an alpha
  channel is dropped (not composited: COLMAP ignores it too, and the loader warns once per
  dataset); 16-bit greyscale is quantised deliberately to 8 bits, ``round(v / 257)`` (16-bit
  RGB is reduced by Pillow, which keeps the high byte); 32-bit float images are refused. EXIF
  orientation is NOT applied, as in COLMAP, so pixels match the camera's width and height.
- **Masks**: a pixel's value is its brightest colour channel (a single-colour mask with alpha:
  its alpha). A mask reaching half its full scale (128 of 255, 32768 of 65535) is on where
  value >= that half (robust to JPEG ringing and anti-aliased outlines); a mask that stays
  below it (0/1 from numpy, 0/7 labels) is on where nonzero. Resizing averages the on/off
  pixels over each target pixel (box filter) and keeps those at least half on.

Every function that reads a user file raises a one-line ``ValueError`` / ``FileNotFoundError``
naming that file, so the CLI can print it as is.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sharpsplat.atomic import atomic_save

# Extensions COLMAP and PIL both read; compared lower-case.
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")

# Pillow modes of one channel with more than 8 bits ("I" is how some versions give 16-bit PNGs).
_WIDE_MODES = frozenset({"I;16", "I;16B", "I;16L", "I;16N", "I"})
_ALPHA_MODES = frozenset({"RGBA", "RGBa", "LA", "La", "PA"})
# A mask may be off by this much in aspect ratio (relative) and still be resized to its image.
MASK_ASPECT_TOLERANCE = 0.01


def list_images(folder: Path) -> list[str]:
    """Image files under ``folder`` (recursively), as sorted POSIX paths relative to it."""
    folder = Path(folder)
    names = [
        p.relative_to(folder).as_posix()
        for p in folder.rglob("*")
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS and not _hidden(p, folder)
    ]
    return sorted(names)


def _hidden(path: Path, root: Path) -> bool:
    # Skip our own cache folders (".sharpsplat") and other dot-folders.
    return any(part.startswith(".") for part in path.relative_to(root).parts)


@dataclass(frozen=True)
class ImageInfo:
    """What an image file's header says: size, Pillow mode, alpha, more than 8 bits."""

    width: int
    height: int
    mode: str
    has_alpha: bool
    wide: bool  # a 16-bit (or 32-bit integer) greyscale file


def image_info(path: Path, what: str = "image") -> ImageInfo:
    """Read an image file's header only (no pixels are decoded); ``what`` names it in errors.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not a readable image.
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        with Image.open(path) as im:
            return ImageInfo(
                int(im.width), int(im.height), im.mode, _has_alpha(im), im.mode in _WIDE_MODES
            )
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise ValueError(f"cannot read {what} {path}: {exc}") from None


def image_size(path: Path, what: str = "image") -> tuple[int, int]:
    """(width, height) of an image file, read from its header only (errors: `image_info`)."""
    info = image_info(path, what)
    return info.width, info.height


def _has_alpha(im) -> bool:
    return im.mode in _ALPHA_MODES or (im.mode in ("P", "L", "RGB") and "transparency" in im.info)


def _decode(path: Path, data: bytes | None = None, what: str = "image"):
    """Open and fully decode ``path`` (or ``data``, its bytes already read), naming the file in
    every error; decoding now makes a truncated file fail here rather than later."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if data is None:
        if not path.is_file():
            raise FileNotFoundError(f"{what} not found: {path}")
        data = path.read_bytes()  # decoded from memory: no file handle left open on errors
    try:
        im = Image.open(io.BytesIO(data))
        im.load()
        return im
    except (
        UnidentifiedImageError,
        OSError,
        SyntaxError,
        ValueError,
        Image.DecompressionBombError,
    ) as exc:
        raise ValueError(f"cannot read {what} {path}: {exc}") from None


def _photo(path: Path, data: bytes | None = None):
    """The decoded photo as an 8-bit PIL image of mode "L" or "RGB" (the photo rule above)."""
    from PIL import Image

    im = _decode(path, data)
    if im.mode in _WIDE_MODES:
        v = np.asarray(im)
        if v.size and (int(v.min()) < 0 or int(v.max()) > 65535):
            raise ValueError(
                f"cannot read image {Path(path)}: integer pixels outside 0..65535 "
                f"({int(v.min())}..{int(v.max())}); save it as an 8- or 16-bit image"
            )
        q = np.rint(v.astype(np.float32) / 257.0).astype(np.uint8)  # 65535 -> 255 exactly
        return Image.fromarray(q, mode="L")
    if im.mode == "F":
        raise ValueError(
            f"cannot read image {Path(path)}: 32-bit float pixels are not supported; save it "
            "as an 8- or 16-bit image"
        )
    if im.mode in ("L", "RGB"):
        return im
    return im.convert("RGB")  # palette, alpha (dropped), CMYK, YCbCr, 1-bit


def read_rgb_u8(path: Path, data: bytes | None = None) -> np.ndarray:
    """Decode a photo by the photo rule (module docstring).

    Args:
        path: the file (named in errors).
        data: its bytes when the caller has read them already (the edge cache hashes them).

    Returns:
        [H, W, 3] uint8 RGB, a writable array.

    Raises:
        FileNotFoundError: no such file. ValueError: unreadable, truncated or unsupported.
    """
    im = _photo(path, data)
    return np.array(im.convert("RGB") if im.mode != "RGB" else im, dtype=np.uint8)


def read_rgb(path: Path, data: bytes | None = None) -> np.ndarray:
    """`read_rgb_u8` as [H, W, 3] float32 in [0, 1] (value = integer / 255)."""
    return read_rgb_u8(path, data).astype(np.float32) / np.float32(255.0)


def _mask_values(path: Path, data: bytes | None = None) -> tuple[np.ndarray, float]:
    """The per-pixel values the mask rule thresholds, and the half of their full scale.

    Returns:
        ([H, W] array, half): the brightest colour channel of each pixel (a mask with alpha and
        one colour: its alpha); half = 128 (8-bit), 32768 (16-bit), 0.5 (float in [0, 1]).
    """
    im = _decode(path, data, "mask")
    if im.mode in _WIDE_MODES:
        return np.asarray(im), 32768.0
    if im.mode == "F":  # float masks: probabilities in [0, 1], or 8-bit values held as float
        v = np.asarray(im)
        return v, 0.5 if v.max(initial=0.0) <= 1.0 else 128.0
    if _has_alpha(im):
        rgba = np.asarray(im.convert("RGBA"))
        if np.ptp(rgba[..., :3]) == 0:  # one colour everywhere: the alpha is the mask
            return rgba[..., 3], 128.0
        return rgba[..., :3].max(axis=2), 128.0
    if im.mode == "L":
        return np.asarray(im), 128.0
    return np.asarray(im.convert("RGB")).max(axis=2), 128.0


def threshold_mask(values: np.ndarray, half: float = 128.0) -> np.ndarray:
    """The mask rule: [H, W] values -> [H, W] bool, True = on.

    A mask reaching ``half`` (half its full scale) is on where value >= half; one that stays
    below it (0/1 masks, 0/k label masks) is on where nonzero. So 0/255 and 0/1 masks read
    exactly, JPEG ringing and the faint side of an anti-aliased outline stay off, and no mask
    with a nonzero pixel comes out empty.
    """
    if values.size == 0 or values.max() < half:
        return values > 0
    return values >= half


def mask_fits(src: tuple[int, int], dst: tuple[int, int]) -> bool:
    """True when a (width, height) mask can be resized to (width, height) ``dst``: the same size,
    or the same aspect ratio within 1 % or within one pixel of rounding (a downscaled image's
    size is rounded, e.g. 25x16 -> 12x8)."""
    (w0, h0), (w1, h1) = src, dst
    if (w0, h0) == (w1, h1):
        return True
    if min(w0, h0, w1, h1) <= 0:
        return False
    if abs((w0 / h0) / (w1 / h1) - 1.0) <= MASK_ASPECT_TOLERANCE:
        return True
    # Each side within one pixel of the other side's scale, either way round.
    return abs(w0 * h1 / h0 - w1) <= 1.0 and abs(h0 * w1 / w0 - h1) <= 1.0


def resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize a bool mask by the box rule: each target pixel is on when at least half the source
    area it covers is on.

    Args:
        mask: [H, W] bool.
        size: target (height, width).

    Returns:
        [height, width] bool (``mask`` itself when the size is already right).
    """
    from PIL import Image

    h, w = size
    if mask.shape == (h, w):
        return mask
    im = Image.fromarray(mask.astype(np.float32), mode="F")
    return np.asarray(im.resize((w, h), Image.Resampling.BOX), dtype=np.float32) >= 0.5


def read_mask(
    path: Path, size: tuple[int, int] | None = None, data: bytes | None = None
) -> np.ndarray:
    """Read a mask by the mask rule (module docstring), optionally resized by the box rule.

    Args:
        path: mask file (PNG, JPEG, ...; grey, colour, with alpha, 8 or 16 bits).
        size: target (height, width), or None for the file's own size. The file must have that
            size or the same aspect ratio (`mask_fits`).
        data: the file's bytes when the caller has read them already.

    Returns:
        [H, W] bool, True = on (building; for loss masks: pixel used).

    Raises:
        FileNotFoundError: no such file. ValueError: unreadable, or a size that does not fit.
    """
    mask = threshold_mask(*_mask_values(path, data))
    if size is None or mask.shape == tuple(size):
        return mask
    h, w = size
    if not mask_fits((mask.shape[1], mask.shape[0]), (w, h)):
        raise ValueError(
            f"mask {path} is {mask.shape[1]}x{mask.shape[0]}, which cannot be resized to its "
            f"image's {w}x{h} (another aspect ratio)"
        )
    return resize_mask(mask, (h, w))


def resize_image_file(src: Path, dst: Path, size: tuple[int, int]) -> None:
    """Read a photo by the photo rule, resize it to (width, height) with Lanczos filtering and
    write it atomically.

    The destination is written as an 8-bit PNG whatever its extension would suggest (lossless,
    so the cached copy adds no second JPEG compression); greyscale stays one channel.
    """
    from PIL import Image

    out = _photo(src).resize(size, Image.Resampling.LANCZOS)
    atomic_save(dst, lambda f: out.save(f, format="PNG"))
