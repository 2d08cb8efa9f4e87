"""The mask-source factory: a source by name, with the defaults of `config.MaskConfig`.

Kept apart from the sources themselves (masks.py, sam3.py, clipseg.py) so that no source
module imports another to be built, and the model-backed ones load only when asked for.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from sharpsplat.config import MaskConfig
from sharpsplat.edges.masks import FolderMasks, MaskSource, NoMasks, SceneMasks

MASK_SOURCES = ("sam3", "clipseg", "folder", "scene", "none")


def make_mask_source(kind: str, config: MaskConfig | None = None, **settings) -> MaskSource:
    """Build a mask source by name ("sam3", "clipseg", "folder", "scene", "none").

    Args:
        kind: the source's name.
        config: its settings (default MaskConfig()); ``settings`` override single fields,
            e.g. ``mask_dir="masks/"`` or ``device="cpu"``.

    Models are loaded lazily, on the first image that needs a mask, so an up-to-date cache never
    loads them.
    """
    cfg = dataclasses.replace(config or MaskConfig(), **settings)
    if kind == "none":
        return NoMasks()
    if kind == "scene":
        return SceneMasks()
    if kind == "folder":
        if cfg.mask_dir is None:
            raise ValueError("--masks folder needs --mask-dir DIR")
        return FolderMasks(Path(cfg.mask_dir))
    if kind == "sam3":
        from sharpsplat.edges.sam3 import Sam3Masks  # transformers: only for this source

        return Sam3Masks(
            cfg.sam3_model,
            prompts=cfg.prompts,
            score_threshold=cfg.score_threshold,
            mask_threshold=cfg.mask_threshold,
            device=cfg.device,
            dtype=cfg.sam3_dtype,
            batch_size=cfg.batch_size,
        )
    if kind == "clipseg":
        from sharpsplat.edges.clipseg import ClipSegMasks  # transformers: only for this source

        return ClipSegMasks(
            cfg.clipseg_model,
            prompts=cfg.prompts,
            threshold=cfg.clipseg_threshold,
            device=cfg.device,
            batch_size=cfg.batch_size,
        )
    raise ValueError(f"unknown mask source {kind!r}; choose one of {', '.join(MASK_SOURCES)}")
