"""Previews a person can check at a glance: mask outline + edges over the photo, a contact sheet.

Colours: the photo is dimmed (to 50 % inside the mask, 20 % outside); the mask outline is cyan;
edges are blended in as yellow with opacity sqrt(edge) (opaque where the edge map is 1; the
square root makes the many mid-strength facade edges visible in a thumbnail).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sharpsplat.edges.io import atomic_save

_EDGE_RGB = np.array([255.0, 220.0, 0.0], dtype=np.float32)
_OUTLINE_RGB = np.array([0, 230, 255], dtype=np.uint8)


def mask_outline(mask: np.ndarray, width: int = 2) -> np.ndarray:
    """Inner boundary of a bool [H, W] mask, `width` pixels thick (bool [H, W])."""
    import torch
    import torch.nn.functional as F

    m = torch.from_numpy(mask.astype(np.float32))[None, None]
    k = 2 * width + 1
    # Erosion = 1 - dilation of the complement, padded with 0 (outside counts as building)
    # so a building cut by the image border gets no outline along that border.
    eroded = 1.0 - F.max_pool2d(F.pad(1.0 - m, (width,) * 4, value=0.0), k, stride=1)
    return (m - eroded)[0, 0].numpy() > 0.5


def overlay(image: np.ndarray, mask: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Compose the preview.

    Args:
        image: [H, W, 3] uint8 photo.
        mask: [H, W] bool building mask.
        edges: [H, W] float in [0, 1] edge map.
    Returns:
        [H, W, 3] uint8.
    """
    import torch

    img = torch.from_numpy(np.ascontiguousarray(image)).to(torch.float32)
    m = torch.from_numpy(np.ascontiguousarray(mask))
    e = torch.from_numpy(np.ascontiguousarray(edges, dtype=np.float32))
    a = e.clamp(0, 1).sqrt()[..., None]
    dim = torch.where(m, 0.5, 0.2)[..., None]
    base = img * dim
    out = torch.lerp(base, torch.from_numpy(_EDGE_RGB), a).round_().clamp_(0, 255)
    out = out.to(torch.uint8).numpy()
    out[mask_outline(mask)] = _OUTLINE_RGB
    return out


def write_preview(dst: Path, image: np.ndarray, mask: np.ndarray, edges: np.ndarray) -> None:
    """Write the overlay as JPEG (quality 90), atomically."""
    from PIL import Image

    im = Image.fromarray(overlay(image, mask, edges))
    atomic_save(dst, lambda f: im.save(f, format="JPEG", quality=90))


def contact_sheet(
    items: Sequence[tuple[str, Path]],
    dst: Path,
    *,
    thumb_width: int = 320,
    max_items: int = 120,
    title: str = "",
) -> None:
    """One PNG grid of preview thumbnails with their names.

    Args:
        items: (label, preview file) pairs, in display order.
        dst: PNG to write (atomically).
        thumb_width: thumbnail width in pixels.
        max_items: more previews than this are sampled evenly (the title says so).
        title: heading line.
    """
    from PIL import Image, ImageDraw

    if not items:
        return
    total = len(items)
    if total > max_items:
        idx = np.linspace(0, total - 1, max_items).round().astype(int)
        items = [items[i] for i in idx]
        title = f"{title}  (showing {len(items)} of {total}, evenly sampled)"
    thumbs = []
    for label, path in items:
        with Image.open(path) as im:
            im.draft("RGB", (thumb_width, thumb_width))  # JPEG: decode at reduced size
            im = im.convert("RGB")
            h = max(1, round(im.height * thumb_width / im.width))
            thumbs.append((label, im.resize((thumb_width, h), Image.Resampling.BILINEAR)))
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
    atomic_save(dst, lambda f: sheet.save(f, format="PNG", compress_level=3))
