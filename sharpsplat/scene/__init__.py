"""Input data: cameras and conventions, COLMAP and nerfstudio loading, SfM and triangulation,
the train/test split, the working resolution (the procedural town is `sharpsplat.town`).

Heavy dependencies (pycolmap) are imported inside functions, so importing this is cheap.
"""

from .loader import camera_extent, default_cache_dir, load_image, load_mask, load_scene, split_views
from .sfm import random_points_in_view_volume
from .types import Scene, View

__all__ = [
    "Scene",
    "View",
    "camera_extent",
    "default_cache_dir",
    "load_image",
    "load_mask",
    "load_scene",
    "random_points_in_view_volume",
    "split_views",
]
