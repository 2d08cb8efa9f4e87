"""The data model every stage shares: a scene is a set of posed views plus initial points.

Conventions (see docs/conventions.md):
- ``viewmat`` is world-to-camera, 4x4, COLMAP/OpenCV axes (x right, y down, z forward).
- ``K`` is 3x3 in pixels of the image actually used (after any downscale); pixel centres
  sit at (i + 0.5, j + 0.5) in those coordinates, as in COLMAP.
- Images are float32 [H, W, 3] in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class View:
    """One posed image at the working resolution.

    Attributes:
        name: image name as listed in the model (relative to the images folder), e.g. "0001.jpg".
        image_path: file holding the image at the working resolution (a cached resized copy when
            downscaled).
        viewmat: [4, 4] float64 world-to-camera.
        K: [3, 3] float64 intrinsics in pixels of the working resolution.
        width, height: working resolution in pixels.
        loss_mask_path: optional mask file, on = pixel used by the photometric loss (sky,
            moving cars excluded). None = all pixels.
        building_mask_path: optional mask file of ground-truth building masks shipped with the
            dataset (the procedural town writes them), on = building.
            Both may be at the original (or undistorted) resolution: readers resize them to
            width x height with the one mask reader, `sharpsplat.scene.io.read_mask` (on =
            >= 128, or nonzero in a mask that stays below 128; box resize).
    """

    name: str
    image_path: Path
    viewmat: np.ndarray
    K: np.ndarray
    width: int
    height: int
    loss_mask_path: Path | None = None
    building_mask_path: Path | None = None

    @property
    def camera_center(self) -> np.ndarray:
        """[3] camera centre in world coordinates."""
        R, t = self.viewmat[:3, :3], self.viewmat[:3, 3]
        return -R.T @ t


@dataclass
class Scene:
    """A loaded dataset.

    Attributes:
        root: dataset folder.
        train, test: views of each split (every 8th image held out by default).
        points: [P, 3] float32 initial points (world); may be empty (P = 0).
        colors: [P, 3] float32 point colours in [0, 1].
        extent: scene scale, the radius of the camera centres around their mean times 1.1
            (the standard 3DGS "cameras_extent"), used to scale learning rates and thresholds.
    """

    root: Path
    train: list[View]
    test: list[View]
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    extent: float = 1.0

    @property
    def views(self) -> list[View]:
        return self.train + self.test
