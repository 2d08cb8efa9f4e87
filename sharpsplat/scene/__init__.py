"""Input data: cameras and conventions, COLMAP and nerfstudio loading, SfM and triangulation,
the train/test split, the working resolution (and the procedural UAV town, in ``town``).

Heavy dependencies (pycolmap) are imported inside functions, so importing this is cheap.
"""

from .loader import camera_extent, default_cache_dir, load_image, load_mask, load_scene, split_views
from .types import Scene, View

__all__ = [
    "Scene",
    "View",
    "camera_extent",
    "default_cache_dir",
    "load_image",
    "load_mask",
    "load_scene",
    "split_views",
]
