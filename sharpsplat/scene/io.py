"""Image and mask files: reading sizes, decoding, resizing, atomic writes.

Every function that reads a user file raises a one-line ``ValueError`` / ``FileNotFoundError``
naming that file, so the CLI can print it as is.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sharpsplat.atomic import atomic_save

# Extensions COLMAP and PIL both read; compared lower-case.
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")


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


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file, read from its header only.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not a readable image.
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    try:
        with Image.open(path) as im:
            return int(im.width), int(im.height)
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise ValueError(f"cannot read image {path}: {exc}") from None


def _decode(path: Path):
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    try:
        im = Image.open(path)
        im.load()  # decode now so a truncated file fails here, naming the file
        return im
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise ValueError(f"cannot read image {path}: {exc}") from None


def read_rgb(path: Path) -> np.ndarray:
    """Decode an image file to RGB.

    Greyscale is replicated to 3 channels; an alpha channel is dropped (not composited);
    16-bit images are scaled by 1/65535. EXIF orientation is NOT applied, as in COLMAP, so
    pixels stay consistent with the camera model's width and height.

    Returns:
        [H, W, 3] float32 in [0, 1].
    """
    im = _decode(path)
    if im.mode in ("I;16", "I;16B", "I;16L", "I"):
        arr = np.asarray(im, dtype=np.float32) / 65535.0
        return np.repeat(np.clip(arr, 0.0, 1.0)[..., None], 3, axis=2)
    arr = np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0
    return np.ascontiguousarray(arr)


def read_mask(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """Read a single-channel mask (nonzero = on), optionally resized to ``size``.

    Args:
        path: PNG (or any PIL-readable) mask; colour masks are converted to luminance.
        size: target (height, width) in pixels, or None for the file's own size. Resizing
            averages over the source pixels (box filter) and thresholds at 0.5, so a mask
            downscaled by 2 keeps the pixels that are mostly on.

    Returns:
        [H, W] float32 with values in {0, 1}.
    """
    from PIL import Image

    im = _decode(path)
    grey = np.asarray(im.convert("L"), dtype=np.float32)
    on = (grey > 0).astype(np.float32)
    if size is not None and (on.shape[0], on.shape[1]) != tuple(size):
        h, w = size
        resized = Image.fromarray(on, mode="F").resize((w, h), Image.Resampling.BOX)
        on = (np.asarray(resized, dtype=np.float32) >= 0.5).astype(np.float32)
    return on


def resize_image_file(src: Path, dst: Path, size: tuple[int, int]) -> None:
    """Resize an image to (width, height) with Lanczos filtering and write it atomically.

    The destination is written as PNG whatever its extension would suggest (lossless, so the
    cached copy adds no second JPEG compression).
    """
    from PIL import Image

    im = _decode(src)
    if im.mode not in ("RGB", "L"):
        im = im.convert("RGB")
    out = im.resize(size, Image.Resampling.LANCZOS)
    atomic_save(dst, lambda f: out.save(f, format="PNG"))
