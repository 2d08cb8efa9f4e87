"""The edge cache: content keys, skip/recompute/resume, atomicity, check(), empty masks, previews."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from sharpsplat.edges.cache import EdgeCache, NoBuildingWarning, build_cache
from sharpsplat.edges.maps import EdgeParams, building_edges, image_edges
from sharpsplat.edges.masks import MaskSource, NoMasks, SceneMasks
from sharpsplat.scene.types import View


class CountingMasks(MaskSource):
    """A box mask per image; counts calls; can fail on a named image (simulated crash)."""

    name = "counting"

    def __init__(self, fail_on: str | None = None, empty: Sequence[str] = ()) -> None:
        self.calls: list[str] = []
        self.fail_on = fail_on
        self.empty = set(empty)

    def key(self):
        return {"source": "counting"}

    def masks(self, images, views):
        out = []
        for img, v in zip(images, views, strict=True):
            if v.name == self.fail_on:
                raise KeyboardInterrupt  # as if the user pressed Ctrl-C here
            self.calls.append(v.name)
            m = np.zeros((v.height, v.width), dtype=bool)
            if v.name not in self.empty:
                m[v.height // 4 :, v.width // 5 : 4 * v.width // 5] = True
            assert img.dtype == torch.float32 and img.shape == (v.height, v.width, 3)
            out.append(m)
        return out


def test_build_open_load_matches_direct_computation(make_views, tmp_path: Path) -> None:
    views = make_views(3, 64, 48, masks=True)
    out = tmp_path / "cache"
    report = build_cache(views, SceneMasks(), out, progress=False)
    assert sorted(report.computed) == [v.name for v in views] and report.total == 3
    cache = EdgeCache.open(out)
    assert cache.names == [v.name for v in views]
    assert cache.params == EdgeParams() and cache.mask_source["source"] == "scene"
    cache.check(views)
    for v in views:
        e = cache.load(v.name)
        m = cache.load_mask(v.name)
        assert e.dtype == torch.float32 and e.shape == (48, 64)
        assert m.dtype == torch.bool and m.shape == (48, 64)
        img = torch.from_numpy(np.array(Image.open(v.image_path))).permute(2, 0, 1)[None] / 255.0
        gt = np.array(Image.open(v.building_mask_path)) > 127
        np.testing.assert_array_equal(m.numpy(), gt)
        ref = building_edges(img.float(), torch.from_numpy(gt)[None, None])[0, 0]
        assert torch.allclose(e, ref, atol=1.0 / 65535)  # 16-bit quantisation only
        assert e.max().item() == pytest.approx(1.0) and not cache.is_empty(v.name)
        assert (out / "previews" / f"{v.name}.jpg").is_file()
    assert (out / "contact_sheet.png").is_file()


def test_rerun_skips_param_change_reuses_masks_image_edit_recomputes(
    make_views, tmp_path: Path
) -> None:
    views = make_views(4, 48, 32)
    out = tmp_path / "cache"
    src = CountingMasks()
    build_cache(views, src, out, progress=False)
    assert len(src.calls) == 4
    first = EdgeCache.open(out).load(views[0].name)

    src.calls.clear()
    r = build_cache(views, src, out, progress=False)
    assert src.calls == [] and len(r.up_to_date) == 4

    # A parameter change recomputes every edge map but not the masks.
    params = EdgeParams(normalize="percentile", percentile=95.0)
    r = build_cache(views, src, out, params, progress=False)
    assert src.calls == [] and len(r.edges_only) == 4
    cache = EdgeCache.open(out)
    assert cache.params == params
    assert not torch.equal(cache.load(views[0].name), first)

    # Editing one photo recomputes that one only (mask and edges).
    img = np.array(Image.open(views[2].image_path))
    img[0, 0] = 255 - img[0, 0]
    Image.fromarray(img).save(views[2].image_path)
    r = build_cache(views, src, out, params, progress=False)
    assert src.calls == [views[2].name] and r.computed == [views[2].name]

    # force recomputes everything.
    src.calls.clear()
    build_cache(views, src, out, params, progress=False, force=True)
    assert sorted(src.calls) == sorted(v.name for v in views)


def test_interrupted_run_is_not_finished_and_resumes(make_views, tmp_path: Path) -> None:
    views = make_views(5, 40, 30)
    out = tmp_path / "cache"
    params = EdgeParams(sigma_color=0.2)
    crashing = CountingMasks(fail_on=views[4].name)  # dies on the last image
    with pytest.raises(KeyboardInterrupt):
        build_cache(views, crashing, out, params, progress=False, workers=1)
    with pytest.raises(FileNotFoundError, match="not finished.*interrupted"):
        EdgeCache.open(out)
    # A left-over temp file and a half-written edge map without manifest are not "done".
    (out / "entries" / ".junk.tmp").write_bytes(b"partial")
    (out / "entries" / f"{views[4].name}.edges.png").write_bytes(b"\x89PNG half")
    src = CountingMasks()
    r = build_cache(views, src, out, params, progress=False)
    assert src.calls == [views[4].name]
    assert sorted(r.up_to_date) == sorted(v.name for v in views[:4])
    cache = EdgeCache.open(out)
    assert cache.params == params and cache.names == [v.name for v in views]
    assert cache.load(views[4].name).max().item() == pytest.approx(1.0)


def test_interrupted_param_change_keeps_masks(make_views, tmp_path: Path) -> None:
    views = make_views(3, 40, 30)
    out = tmp_path / "cache"
    build_cache(views, CountingMasks(), out, progress=False)
    with pytest.raises(KeyboardInterrupt):  # a forced rebuild dies on the last image
        build_cache(
            views, CountingMasks(fail_on=views[2].name), out, EdgeParams(sigma_color=0.2),
            progress=False, workers=1, force=True,
        )  # fmt: skip
    src = CountingMasks()
    r = build_cache(views, src, out, EdgeParams(sigma_color=0.2), progress=False)
    # Images 0 and 1 were redone by the forced run; 2 still holds the old edge map but its
    # mask is current: only its edges are recomputed, the (SAM-like) source is not called.
    assert r.up_to_date == [views[0].name, views[1].name] and r.edges_only == [views[2].name]
    assert src.calls == []


def test_damaged_manifest_recomputes(make_views, tmp_path: Path) -> None:
    views = make_views(2, 40, 30)
    out = tmp_path / "cache"
    build_cache(views, CountingMasks(), out, progress=False)
    (out / "entries" / f"{views[1].name}.json").write_text('{"edge_key": ')  # torn write
    src = CountingMasks()
    build_cache(views, src, out, progress=False)
    assert src.calls == [views[1].name]


def test_check_lists_missing_and_wrong_resolution(make_views, tmp_path: Path) -> None:
    views = make_views(3, 40, 30)
    out = tmp_path / "cache"
    build_cache(views[:2], NoMasks(), out, progress=False, previews=False)
    cache = EdgeCache.open(out)
    bigger = View(views[1].name, views[1].image_path, views[1].viewmat, views[1].K, 80, 60)
    with pytest.raises(ValueError) as info:
        cache.check([views[0], bigger, views[2]])
    msg = str(info.value)
    assert "1 image(s) missing: 0002.png" in msg
    assert "0001.png (cache 40x30, image 80x60)" in msg and "--downscale" in msg
    with pytest.raises(KeyError, match="not in the edge cache"):
        cache.load("nope.png")
    with pytest.raises(FileNotFoundError, match="edge cache not found"):
        EdgeCache.open(tmp_path / "nothing")


def test_check_refuses_another_datasets_photos_and_edited_ones(make_views, tmp_path) -> None:
    import os

    views = make_views(3, 40, 30)
    out = tmp_path / "cache"
    build_cache(views, NoMasks(), out, progress=False, previews=False)
    cache = EdgeCache.open(out)
    cache.check(views)  # the photos it was made from
    # Touched but unchanged (a copy, a checkout): size + mtime move, the hash does not.
    st = os.stat(views[0].image_path)
    os.utime(views[0].image_path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    cache.check(views)
    # The same names and sizes from another dataset: refused, by name.
    other = make_views(3, 40, 30, building=False, folder="other")
    with pytest.raises(ValueError, match=r"3 photo\(s\) differ from the ones the cache was made"):
        cache.check(other)
    # One photo edited in place (same size on disk is not needed: the hash decides).
    img = np.array(Image.open(views[2].image_path))
    img[:5] = 255 - img[:5]
    Image.fromarray(img).save(views[2].image_path)
    with pytest.raises(ValueError, match=r"1 photo\(s\) differ.*0002.png"):
        EdgeCache.open(out).check(views)


def test_image_of_wrong_size_or_unreadable_names_the_file(make_views, tmp_path: Path) -> None:
    views = make_views(2, 40, 30)
    views[1].width = 41
    with pytest.raises(ValueError, match=r"0001.png is 40x30 but the scene expects 41x30"):
        build_cache(views, NoMasks(), tmp_path / "c1", progress=False)
    views = make_views(2, 40, 30, folder="d2")
    views[0].image_path.write_bytes(b"not an image")
    with pytest.raises(ValueError, match=r"cannot read image .*0000.png"):
        build_cache(views, NoMasks(), tmp_path / "c2", progress=False)


def test_no_building_warns_gives_empty_map_and_loss_still_works(make_views, tmp_path) -> None:
    views = make_views(3, 40, 30)
    out = tmp_path / "cache"
    with pytest.warns(NoBuildingWarning, match=f"no building found in {views[1].name}"):
        r = build_cache(views, CountingMasks(empty=[views[1].name]), out, progress=False)
    assert r.empty == [views[1].name]
    cache = EdgeCache.open(out)
    assert cache.is_empty(views[1].name) and not cache.is_empty(views[0].name)
    target = cache.load(views[1].name)
    assert torch.all(target == 0)
    assert cache.info(views[1].name)["mask_fraction"] == 0.0
    # The training loss on this image: finite value and gradient.
    render = torch.rand(1, 3, 30, 40, requires_grad=True)
    loss = (image_edges(render, cache.params) - target[None, None]).abs().mean()
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(render.grad).all()
    # Re-running keeps reporting it (without recomputing).
    r = build_cache(views, CountingMasks(empty=[views[1].name]), out, progress=False)
    assert r.empty == [views[1].name] and len(r.up_to_date) == 3


def test_preview_shows_outline_and_edges(make_views, tmp_path: Path) -> None:
    from sharpsplat.edges.preview import mask_outline, overlay

    mask = np.zeros((30, 40), dtype=bool)
    mask[10:, 10:30] = True
    outline = mask_outline(mask)
    assert outline[10, 15] and outline[20, 10] and not outline[20, 20]
    assert not outline[29, 15]  # the image border is no outline
    img = np.full((30, 40, 3), 100, np.uint8)
    edges = np.zeros((30, 40), np.float32)
    edges[20, 20] = 1.0
    ov = overlay(img, mask, edges)
    assert tuple(ov[10, 15]) == (0, 230, 255)  # cyan outline
    assert tuple(ov[20, 20]) == (255, 220, 0)  # full-strength edge: yellow
    assert ov[25, 20, 0] == 50 and ov[2, 2, 0] == 20  # building dimmed less than background

    views = make_views(3, 40, 30)
    out = tmp_path / "cache"
    build_cache(views, CountingMasks(), out, progress=False)
    sheet = Image.open(out / "contact_sheet.png")
    assert sheet.width > 2 * 320 and sheet.height > 30
    index = json.loads((out / "cache.json").read_text())
    assert list(index["entries"]) == [v.name for v in views]


def test_run_failing_before_any_write_keeps_the_finished_cache(make_views, tmp_path) -> None:
    class Unloadable(CountingMasks):
        heavy = True  # masks are made before any write, like SAM 3

        def key(self):
            return {"source": "unloadable"}

        def masks(self, images, views):
            raise RuntimeError("cannot load SAM 3 weights (test)")

    views = make_views(2, 40, 30)
    out = tmp_path / "cache"
    build_cache(views, CountingMasks(), out, progress=False)
    with pytest.raises(RuntimeError, match="cannot load"):
        build_cache(views, Unloadable(), out, progress=False)
    cache = EdgeCache.open(out)  # still the finished cache of the first run
    assert cache.mask_source == {"source": "counting"} and len(cache.names) == 2
