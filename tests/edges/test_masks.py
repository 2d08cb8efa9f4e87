"""Mask sources from files: matching, size rule, and one error listing every bad mask."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sharpsplat.edges.masks import FolderMasks, NoMasks, SceneMasks
from sharpsplat.edges.sources import make_mask_source


def _save(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr).save(path)


def test_folder_masks_matched_by_stem_in_any_encoding(make_views, tmp_path: Path) -> None:
    views = make_views(4, 40, 30)
    d = tmp_path / "mymasks"
    target = np.zeros((30, 40), dtype=bool)
    target[10:, 5:25] = True
    _save(d / "0000.png", target.astype(np.uint8) * 255)  # 0/255
    _save(d / "0001.png", target.astype(np.uint8))  # 0/1 straight from numpy
    rgb = np.repeat((target.astype(np.uint8) * 255)[..., None], 3, axis=2)
    _save(d / "0002.jpg", rgb)  # lossy JPEG: thresholded at 128
    _save(d / "0003.png.png", target.astype(np.uint8) * 255)  # COLMAP's "<image name>.png"
    src = FolderMasks(d)
    src.validate(views)
    got = src.masks([None] * 4, views)
    for m in (got[0], got[1], got[3]):
        np.testing.assert_array_equal(m, target)
    assert (got[2] != target).mean() < 0.01
    # Editing a mask file changes its key (the cache then recomputes that image).
    k0 = src.mask_key(views[0])
    _save(d / "0000.png", np.zeros((30, 40), np.uint8))
    assert src.mask_key(views[0]) != k0


def test_same_aspect_masks_are_resized_by_the_box_rule(make_views, tmp_path: Path) -> None:
    views = make_views(1, 40, 30)
    big = np.zeros((60, 80), dtype=np.uint8)
    big[20:, 10:50] = 255  # the same region at twice the resolution
    _save(tmp_path / "m" / "0000.png", big)
    src = FolderMasks(tmp_path / "m")
    src.validate(views)
    (m,) = src.masks([None], views)
    expected = np.zeros((30, 40), dtype=bool)
    expected[10:, 5:25] = True
    np.testing.assert_array_equal(m, expected)


def test_all_problems_reported_in_one_error(make_views, tmp_path: Path) -> None:
    views = make_views(5, 40, 30)
    d = tmp_path / "m"
    _save(d / "0000.png", np.zeros((30, 40), np.uint8))  # fine
    _save(d / "0001.png", np.zeros((30, 50), np.uint8))  # other aspect ratio
    (d / "0002.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")  # unreadable
    good = d / "0000.png"
    (d / "0003.png").write_bytes(good.read_bytes()[:40])  # truncated
    # 0004 missing
    with pytest.raises(ValueError) as info:
        FolderMasks(d).validate(views)
    msg = str(info.value)
    assert "\n" not in msg
    assert "missing for 1 image(s): 0004.png" in msg
    assert "unreadable: 0002.png, 0003.png" in msg
    assert "0001.png is 50x30, image 0001.png is 40x30" in msg


def test_scene_masks_missing_for_some_images(make_views) -> None:
    views = make_views(3, 32, 24, masks=True)
    src = SceneMasks()
    src.validate(views)
    assert src.masks([None], views[:1])[0].any()
    views[1].building_mask_path = None
    views[2].building_mask_path = Path("/nonexistent/0002.png")
    with pytest.raises(ValueError, match=r"missing for 2 image\(s\): 0001.png, 0002.png"):
        src.validate(views)


def test_none_source_and_factory(make_views, tmp_path: Path) -> None:
    views = make_views(1, 20, 10)
    assert NoMasks()(None, views[0]).all()
    with pytest.raises(ValueError, match="--mask-dir"):
        make_mask_source("folder")
    with pytest.raises(FileNotFoundError, match="mask folder not found"):
        make_mask_source("folder", mask_dir=tmp_path / "nope")
    with pytest.raises(ValueError, match="unknown mask source"):
        make_mask_source("magic")
    assert make_mask_source("sam3", sam3_model="x/y").name == "sam3"
    with pytest.raises(ValueError, match="no SAM 3 prompts"):
        make_mask_source("sam3", prompts=[])
