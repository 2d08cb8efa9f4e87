"""Previews a person can check at a glance: mask outline + edges over the photo, a contact sheet.

Colours: the photo is dimmed (to 50 % inside the mask, 20 % outside); the mask outline is cyan;
edges are blended in as yellow with opacity sqrt(edge) (opaque where the edge map is 1; the
square root makes the many mid-strength facade edges visible in a thumbnail).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image, ImageDraw

from sharpsplat.atomic import atomic_save

_EDGE_RGB = np.array([255.0, 220.0, 0.0], dtype=np.float32)
_OUTLINE_RGB = np.array([0, 230, 255], dtype=np.uint8)


def mask_outline(mask: np.ndarray, width: int = 2) -> np.ndarray:
    """Inner boundary of a bool [H, W] mask, `width` pixels thick (bool [H, W]).

    The mask minus its erosion by a (2 width + 1) square, done separably with boolean ANDs of
    shifted slices (much faster than a float max-pool). Outside the image counts as
    building, so a building cut by the image border gets no outline along that border.
    """
    h, w = mask.shape
    k = 2 * width + 1
    p = np.pad(mask.astype(bool), width, constant_values=True)
    rows = p[:, 0:w].copy()
    for i in range(1, k):
        rows &= p[:, i : i + w]
    eroded = rows[0:h].copy()
    for i in range(1, k):
        eroded &= rows[i : i + h]
    return mask & ~eroded


def overlay(image: np.ndarray, mask: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Compose the preview.

    Args:
        image: [H, W, 3] uint8 photo.
        mask: [H, W] bool building mask.
        edges: [H, W] float in [0, 1] edge map.
    Returns:
        [H, W, 3] uint8.
    """

    img = torch.from_numpy(np.ascontiguousarray(image)).to(torch.float32)
    m = torch.from_numpy(np.ascontiguousarray(mask))
    e = torch.from_numpy(np.ascontiguousarray(edges, dtype=np.float32))
    a = e.clamp(0, 1).sqrt()[..., None]
    dim = torch.where(m, 0.5, 0.2)[..., None]
    base = img * dim
    out = torch.lerp(base, torch.from_numpy(_EDGE_RGB), a).round_().clamp_(0, 255)
    out = out.to(torch.uint8).numpy()
    # About 2 px at 960 wide, 1 px on small images, thicker on large ones (visible in thumbnails).
    out[mask_outline(mask, max(1, round(mask.shape[1] / 480)))] = _OUTLINE_RGB
    return out


THUMB_WIDTH = 320
MAX_SHEET_ITEMS = 120


def write_preview(
    dst: Path, image: np.ndarray, mask: np.ndarray, edges: np.ndarray, thumb: bool = False
) -> Any:
    """Write the overlay as JPEG (quality 90), atomically.

    Returns:
        With `thumb`, a THUMB_WIDTH-wide PIL thumbnail of it for the contact sheet, else None.
    """

    im = Image.fromarray(overlay(image, mask, edges))
    atomic_save(dst, lambda f: im.save(f, format="JPEG", quality=90))
    return _thumbnail(im) if thumb else None


def _thumbnail(im: Any, width: int = THUMB_WIDTH) -> Any:

    h = max(1, round(im.height * width / im.width))
    # reducing_gap: box-reduce by an integer factor first, then a cheap final resample.
    return im.resize((width, h), Image.Resampling.BILINEAR, reducing_gap=2.0)


def sheet_sample(n: int, max_items: int = MAX_SHEET_ITEMS) -> list[int]:
    """Indices of the items a contact sheet of n items shows (all, or evenly sampled)."""
    if n <= max_items:
        return list(range(n))
    return sorted(set(np.linspace(0, n - 1, max_items).round().astype(int).tolist()))


def contact_sheet(
    items: Sequence[tuple[str, Any]],
    dst: Path,
    *,
    max_items: int = MAX_SHEET_ITEMS,
    title: str = "",
) -> None:
    """One PNG grid of preview thumbnails with their names.

    Args:
        items: (label, preview) pairs in display order; a preview is a THUMB_WIDTH-wide PIL
            image or the path of a preview file (decoded at reduced size).
        dst: PNG to write (atomically).
        max_items: more previews than this are sampled evenly (`sheet_sample`; the title says so).
        title: heading line.
    """

    if not items:
        return
    total = len(items)
    keep = sheet_sample(total, max_items)
    if len(keep) < total:
        items = [items[i] for i in keep]
        title = f"{title}  (showing {len(items)} of {total}, evenly sampled)"
    thumb_width = THUMB_WIDTH
    thumbs = []
    for label, preview in items:
        if isinstance(preview, (str, Path)):
            with Image.open(preview) as im:
                im.draft("RGB", (thumb_width, thumb_width))  # JPEG: decode at reduced size
                preview = _thumbnail(im.convert("RGB"))
        thumbs.append((label, preview))
    cols = min(len(thumbs), max(1, math.ceil(math.sqrt(len(thumbs) * 1.5))), 8)
    rows = math.ceil(len(thumbs) / cols)
    label_h, pad, head = 16, 6, 24
    cell_h = max(t.height for _, t in thumbs) + label_h
    sheet = Image.new(
        "RGB",
        (cols * (thumb_width + pad) + pad, head + rows * (cell_h + pad) + pad),
        (24, 24, 24),
    )
    draw = ImageDraw.Draw(sheet)
    draw.text((pad, 5), title, fill=(235, 235, 235))
    for i, (label, t) in enumerate(thumbs):
        x = pad + (i % cols) * (thumb_width + pad)
        y = head + (i // cols) * (cell_h + pad)
        sheet.paste(t, (x, y))
        draw.text((x + 2, y + t.height + 2), label[:48], fill=(235, 235, 235))
    atomic_save(dst, lambda f: sheet.save(f, format="PNG", compress_level=1))
