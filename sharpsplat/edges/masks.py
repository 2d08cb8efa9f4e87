"""Building-mask sources behind one interface: sam3, folder, scene, none.

A source turns training views (and their decoded photos) into bool [H, W] building masks at
the view's working resolution. `validate(views)` checks everything it can before the long loop
and raises ONE error listing every problem, so a user fixes them all in one go.

Mask files (folder, scene) are read by the one mask reader of every stage,
`sharpsplat.scene.io.read_mask` (docs/data.md, "Reading rules"): grey, colour (brightest channel)
or alpha PNG/JPEG/...; on where >= 128 (8-bit), or where nonzero in a mask that stays below 128.
Size rule: a mask of the image's exact size is used as is; a mask with the same aspect ratio
(within 1 %, or one pixel of rounding) is resized by the reader's box rule (masks made at the
original resolution of a downscaled dataset); any other size is an error naming the image, the
mask and both sizes.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sharpsplat.edges.io import list_names, read_bytes, sha256_bytes
from sharpsplat.scene.io import mask_fits, read_mask, resize_mask
from sharpsplat.scene.types import View

MASK_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
# Version of the mask reader's rules in file sources' cache keys: rule 2 (one reader: brightest
# channel, box resize) redoes masks cached under rule 1 (luminance, nearest resize).
MASK_RULE = 2


class MaskSource(ABC):
    """Produces building masks for views.

    Subclasses set `name`, and implement `key` and `masks`; sources that read files also
    override `mask_key` (so an edited mask file invalidates the cache) and `validate`.
    """

    name: str = ""
    #: how many images `masks` wants at once (SAM 3 batches its vision encoder).
    batch_size: int = 1
    #: True when `masks` is expensive and multi-threaded itself (SAM 3): the cache builder then
    #: calls it in its own thread with torch's full thread pool.
    heavy: bool = False

    @abstractmethod
    def key(self) -> dict[str, Any]:
        """JSON-able settings that determine this source's output (part of the cache key)."""

    def mask_key(self, view: View) -> str:
        """Per-image identity of the mask input beyond the photo itself (e.g. a file hash)."""
        return ""

    def validate(self, views: Sequence[View]) -> None:  # noqa: B027 (optional hook)
        """Raise one ValueError/FileNotFoundError listing every view this source cannot serve."""

    @abstractmethod
    def masks(self, images: Sequence[Any], views: Sequence[View]) -> list[np.ndarray]:
        """Masks for a batch.

        Args:
            images: per view a torch float32 [H, W, 3] photo in [0, 1] at working resolution.
            views: the matching views.
        Returns:
            per view a bool [H, W] numpy array, True = building.
        """

    def info(self, view: View) -> dict[str, Any]:
        """Diagnostics of the last mask made for `view` (stored in the cache manifest)."""
        return {}

    def empty_message(self, view: View) -> str:
        """Says that `view`'s mask came out empty (the start of the cache's warning)."""
        return f"no building found in {view.name}: its mask is empty"

    def __call__(self, image: Any, view: View) -> np.ndarray:
        """One image: float32 [H, W, 3] in [0, 1] -> bool [H, W]."""
        return self.masks([image], [view])[0]


class NoMasks(MaskSource):
    """`none`: the whole image is building (all-building scenes; isolates the masks' effect)."""

    name = "none"

    def key(self) -> dict[str, Any]:
        return {"source": "none"}

    def masks(self, images: Sequence[Any], views: Sequence[View]) -> list[np.ndarray]:
        return [np.ones((v.height, v.width), dtype=bool) for v in views]


class _FileMasks(MaskSource):
    """Masks read from one file per view; subclasses say where the file is."""

    @abstractmethod
    def path_for(self, view: View) -> Path | None:
        """The mask file for `view`, or None when there is none."""

    def mask_key(self, view: View) -> str:
        path = self.path_for(view)
        if path is None:
            raise FileNotFoundError(f"no {self.name} mask for image {view.name}")
        return f"rule{MASK_RULE}:" + sha256_bytes(read_bytes(path, "mask"))

    def empty_message(self, view: View) -> str:
        # Name the file, so the user looks at the mask rather than the photo. By the mask rule
        # an empty mask is a file of zeros, unless the resize to the working size emptied it.
        path = self.path_for(view)
        try:
            on_in_file = path is not None and bool(read_mask(path).any())
        except (OSError, ValueError):
            on_in_file = False
        if on_in_file:
            return (
                f"no building found in {view.name}: its mask {path} has no pixel left at "
                f"{view.width}x{view.height} (a working pixel is on when at least half of it is)"
            )
        return f"no building found in {view.name}: its mask {path} is all zero"

    def validate(self, views: Sequence[View]) -> None:
        missing: list[str] = []
        unreadable: list[str] = []
        wrong_size: list[str] = []
        for view in views:
            path = self.path_for(view)
            if path is None or not path.is_file():
                missing.append(view.name)
                continue
            try:
                mask = read_mask(path)
            except (OSError, ValueError):
                unreadable.append(str(path.name))
                continue
            h, w = mask.shape
            if not mask_fits((w, h), (view.width, view.height)):
                wrong_size.append(
                    f"{path.name} is {w}x{h}, image {view.name} is {view.width}x{view.height}"
                )
        problems = []
        if missing:
            problems.append(f"missing for {len(missing)} image(s): {list_names(missing)}")
        if unreadable:
            problems.append(f"unreadable: {list_names(unreadable)}")
        if wrong_size:
            problems.append(
                "wrong size (not the image's size nor the same aspect ratio): "
                + list_names(wrong_size, 5)
            )
        if problems:
            where = self._where()
            raise ValueError(f"{self.name} masks {where}: " + "; ".join(problems))

    def _where(self) -> str:
        return ""

    def masks(self, images: Sequence[Any], views: Sequence[View]) -> list[np.ndarray]:
        out = []
        for view in views:
            path = self.path_for(view)
            if path is None:
                raise FileNotFoundError(f"no {self.name} mask for image {view.name}")
            mask = read_mask(path, data=read_bytes(path, "mask"))
            h, w = mask.shape
            if not mask_fits((w, h), (view.width, view.height)):
                raise ValueError(
                    f"mask {path} is {w}x{h} but image {view.name} is "
                    f"{view.width}x{view.height} (different aspect ratio)"
                )
            out.append(resize_mask(mask, (view.height, view.width)))
        return out


class FolderMasks(_FileMasks):
    """`folder`: PNGs a user made with any tool, matched by image name.

    For image "sub/0001.jpg" the first file found among DIR/sub/0001.<ext> and DIR/0001.<ext>
    (ext in .png, .jpg, ...; .png first), then COLMAP's DIR/sub/0001.jpg.png and
    DIR/0001.jpg.png, is its mask.
    """

    name = "folder"

    def __init__(self, mask_dir: Path | str) -> None:
        self.mask_dir = Path(mask_dir)
        if not self.mask_dir.is_dir():
            raise FileNotFoundError(f"mask folder not found: {self.mask_dir}")

    def key(self) -> dict[str, Any]:
        # The folder's location is not part of the key: the mask file's hash is (mask_key).
        return {"source": "folder"}

    def _where(self) -> str:
        return f"in {self.mask_dir}"

    def path_for(self, view: View) -> Path | None:
        rel = Path(view.name).with_suffix("")
        for base in dict.fromkeys([rel, Path(rel.name)]):
            for ext in MASK_EXTENSIONS:
                candidate = self.mask_dir / base.parent / (base.name + ext)
                if candidate.is_file():
                    return candidate
        # COLMAP's convention: the mask of "0001.jpg" is "0001.jpg.png".
        for name in dict.fromkeys([view.name, Path(view.name).name]):
            candidate = self.mask_dir / (name + ".png")
            if candidate.is_file():
                return candidate
        return None


class SceneMasks(_FileMasks):
    """`scene`: ground-truth building masks shipped with the dataset (View.building_mask_path)."""

    name = "scene"

    def key(self) -> dict[str, Any]:
        return {"source": "scene"}

    def _where(self) -> str:
        return "of the dataset (masks/<image stem>.png)"

    def path_for(self, view: View) -> Path | None:
        return None if view.building_mask_path is None else Path(view.building_mask_path)
