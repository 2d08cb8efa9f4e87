"""The one reader of photos and masks (sharpsplat/scene/io.py): its rules, and every call site
(loader + downscale cache, training loop, edge cache and mask sources, evaluation) agreeing."""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch
from PIL import Image

from sharpsplat.edges.cache import EdgeCache, _decode_checked, build_cache
from sharpsplat.edges.io import sha256_bytes
from sharpsplat.edges.masks import FolderMasks, NoMasks, SceneMasks
from sharpsplat.scene import load_image, load_mask, load_scene
from sharpsplat.scene.colmap import CAMERA_PARAMS, read_model
from sharpsplat.scene.io import (
    image_info,
    mask_fits,
    read_mask,
    read_rgb,
    read_rgb_u8,
    resize_image_file,
    resize_mask,
)
from sharpsplat.scene.sfm import resolve_photos_dir
from sharpsplat.scene.types import Scene, View
from sharpsplat.train.loop import _load_mask, _load_rgb_u8

from ..train.conftest import look_at, write_colmap_text

W, H = 40, 30


def png16(values: np.ndarray) -> bytes:
    """A 16-bit PNG of [H, W] (grey) or [H, W, 3] / [H, W, 4] (RGB / RGBA) uint16 values."""
    h, w = values.shape[:2]
    c = 1 if values.ndim == 2 else values.shape[2]
    rows = np.zeros((h, 1 + 2 * w * c), np.uint8)
    rows[:, 1:] = values.astype(">u2").view(np.uint8).reshape(h, 2 * w * c)

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    ctype = {1: 0, 3: 2, 4: 6}[c]
    ihdr = struct.pack(">IIBBBBB", w, h, 16, ctype, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(rows.tobytes()))
        + chunk(b"IEND", b"")
    )


def grey16() -> np.ndarray:
    """[H, W] uint16 gradient over the whole 16-bit range (0 .. 65535)."""
    return np.linspace(0, 65535, W * H).round().astype(np.uint16).reshape(H, W)


def write_dataset(root: Path, images: dict[str, bytes]) -> Path:
    """A COLMAP text dataset: root/images/<name> from the given bytes, one PINHOLE camera per
    image (W x H), cameras on a circle, a few points."""
    (root / "images").mkdir(parents=True, exist_ok=True)
    K = np.array([[45.0, 0, W / 2], [0, 45.0, H / 2], [0, 0, 1]])
    views = []
    for i, (name, data) in enumerate(sorted(images.items())):
        (root / "images" / name).write_bytes(data)
        a = 2 * np.pi * i / len(images)
        eye = np.array([3 * np.cos(a), 3 * np.sin(a), 1.0])
        views.append(View(name, root / "images" / name, look_at(eye, np.zeros(3)), K, W, H))
    pts = np.random.default_rng(0).normal(0, 0.3, (20, 3)).astype(np.float32)
    write_colmap_text(Scene(root=root, train=views, test=[], points=pts), root)
    return root


def encode(arr: np.ndarray, fmt: str = "PNG", **kw) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format=fmt, **kw)
    return buf.getvalue()


def photo(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


# --- photos ----------------------------------------------------------------------------------


def test_16bit_grey_photo_is_quantised_not_clipped(tmp_path: Path) -> None:
    p = tmp_path / "g.png"
    p.write_bytes(png16(grey16()))
    assert image_info(p).wide
    rgb = read_rgb_u8(p)
    expected = np.rint(grey16() / 257.0).astype(np.uint8)
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
    for c in range(3):
        np.testing.assert_array_equal(rgb[..., c], expected)
    assert rgb.min() == 0 and rgb.max() == 255 and 100 < rgb.mean() < 155  # not white
    np.testing.assert_array_equal(read_rgb(p), rgb.astype(np.float32) / 255)


def test_16bit_rgb_photo_keeps_the_high_byte(tmp_path: Path) -> None:
    v = np.array([[[0, 1000, 65535], [30000, 40000, 2000]]], np.uint16)
    p = tmp_path / "c.png"
    p.write_bytes(png16(v))
    np.testing.assert_array_equal(read_rgb_u8(p), (v >> 8).astype(np.uint8))


def test_rgba_grey_and_palette_photos(tmp_path: Path) -> None:
    rgb = photo(0)
    rgba = np.concatenate([rgb, np.full((H, W, 1), 7, np.uint8)], axis=2)
    (tmp_path / "a.png").write_bytes(encode(rgba))
    info = image_info(tmp_path / "a.png")
    assert info.has_alpha and not info.wide
    np.testing.assert_array_equal(read_rgb_u8(tmp_path / "a.png"), rgb)  # alpha dropped
    grey = rgb[..., 0]
    (tmp_path / "g.png").write_bytes(encode(grey))
    np.testing.assert_array_equal(read_rgb_u8(tmp_path / "g.png"), np.stack([grey] * 3, 2))
    pal = Image.fromarray(rgb).quantize(16)
    pal.save(tmp_path / "p.png")
    np.testing.assert_array_equal(read_rgb_u8(tmp_path / "p.png"), np.asarray(pal.convert("RGB")))


def test_float_and_out_of_range_photos_are_refused(tmp_path: Path) -> None:
    Image.fromarray(np.full((H, W), 0.5, np.float32)).save(tmp_path / "f.tif")
    with pytest.raises(ValueError, match=r"f\.tif: 32-bit float pixels are not supported"):
        read_rgb_u8(tmp_path / "f.tif")
    Image.fromarray(np.full((H, W), 70000, np.int32)).save(tmp_path / "i.tif")
    with pytest.raises(ValueError, match=r"i\.tif: integer pixels outside 0\.\.65535"):
        read_rgb_u8(tmp_path / "i.tif")


def test_truncated_jpeg_names_the_file(tmp_path: Path) -> None:
    data = encode(photo(1), "JPEG")
    (tmp_path / "t.jpg").write_bytes(data[: len(data) // 2])
    assert image_info(tmp_path / "t.jpg").width == W  # the header still reads
    with pytest.raises(ValueError, match=r"cannot read image .*t\.jpg: image file is truncated"):
        read_rgb_u8(tmp_path / "t.jpg")
    with pytest.raises(ValueError, match=r"t\.jpg"):
        _load_rgb_u8(tmp_path / "t.jpg", W, H)
    with pytest.raises(FileNotFoundError, match=r"image not found: .*nope\.jpg"):
        read_rgb_u8(tmp_path / "nope.jpg")


def test_resized_copy_of_16bit_photo_is_not_white(tmp_path: Path) -> None:
    src = tmp_path / "g.png"
    src.write_bytes(png16(grey16()))
    resize_image_file(src, tmp_path / "small.png", (20, 15))
    q = Image.fromarray(np.rint(grey16() / 257.0).astype(np.uint8), mode="L")
    expected = np.asarray(q.resize((20, 15), Image.Resampling.LANCZOS))
    got = read_rgb_u8(tmp_path / "small.png")
    np.testing.assert_array_equal(got[..., 1], expected)
    assert got.mean() < 200


# --- masks -----------------------------------------------------------------------------------


def target() -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[8:, 6:26] = True
    return m


@pytest.mark.parametrize(
    "kind",
    [
        "0/255", "0/1", "0/7 labels", "red on black", "rgb white", "alpha", "16-bit 0/65535",
        "16-bit 0/255",
    ],
)  # fmt: skip
def test_mask_encodings_give_the_same_mask(tmp_path: Path, kind: str) -> None:
    t = target()
    p = tmp_path / "m.png"
    if kind == "0/255":
        p.write_bytes(encode(t.astype(np.uint8) * 255))
    elif kind == "0/1":
        p.write_bytes(encode(t.astype(np.uint8)))
    elif kind == "0/7 labels":  # stays below 128: on where nonzero (was empty in the edge cache)
        p.write_bytes(encode(t.astype(np.uint8) * 7))
    elif kind == "red on black":  # luminance 76: was empty in the edge cache (>= 128 on grey)
        rgb = np.zeros((H, W, 3), np.uint8)
        rgb[t, 0] = 255
        p.write_bytes(encode(rgb))
    elif kind == "rgb white":
        p.write_bytes(encode(np.repeat((t.astype(np.uint8) * 255)[..., None], 3, 2)))
    elif kind == "alpha":  # one colour, the mask in the alpha
        rgba = np.zeros((H, W, 4), np.uint8)
        rgba[..., 3] = t * 255
        p.write_bytes(encode(rgba))
    elif kind == "16-bit 0/65535":
        p.write_bytes(png16(t.astype(np.uint16) * 65535))
    else:
        p.write_bytes(png16(t.astype(np.uint16) * 255))
    np.testing.assert_array_equal(read_mask(p), t)


def test_jpeg_and_antialiased_masks_threshold_at_128(tmp_path: Path) -> None:
    t = target()
    (tmp_path / "m.jpg").write_bytes(encode(t.astype(np.uint8) * 255, "JPEG", quality=60))
    noisy = np.asarray(Image.open(tmp_path / "m.jpg"))
    assert ((noisy > 0) & ~t).any()  # JPEG ringing outside the building...
    m = read_mask(tmp_path / "m.jpg")
    assert (m != t).mean() < 0.01  # ...is not taken for building
    soft = np.array([[0, 40, 127, 128, 200, 255]], np.uint8)  # an anti-aliased outline
    (tmp_path / "s.png").write_bytes(encode(soft))
    np.testing.assert_array_equal(read_mask(tmp_path / "s.png"), soft >= 128)
    dim = np.array([[0, 40, 127, 0]], np.uint8)  # never reaches 128: nonzero counts
    (tmp_path / "d.png").write_bytes(encode(dim))
    np.testing.assert_array_equal(read_mask(tmp_path / "d.png"), dim > 0)


def test_box_resize_rule_and_sizes(tmp_path: Path) -> None:
    m = np.zeros((4, 4), bool)
    m[0, 0:2] = True  # top-left block: 2 of 4 on -> on
    m[0, 2] = True  # top-right block: 1 of 4 -> off
    m[2:, 2:] = True  # bottom-right block: all on
    np.testing.assert_array_equal(resize_mask(m, (2, 2)), [[True, False], [False, True]])
    assert resize_mask(m, (4, 4)) is m
    assert mask_fits((768, 512), (384, 256)) and mask_fits((25, 16), (12, 8))
    assert not mask_fits((40, 30), (50, 30))
    (tmp_path / "m.png").write_bytes(encode(target().astype(np.uint8) * 255))
    with pytest.raises(ValueError, match=r"m\.png is 40x30, which cannot be resized to .* 50x30"):
        read_mask(tmp_path / "m.png", (30, 50))
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(ValueError, match=r"cannot read mask .*bad\.png"):
        read_mask(tmp_path / "bad.png")


# --- every call site agrees ------------------------------------------------------------------


@pytest.mark.parametrize("downscale", [1, 2])
def test_all_readers_agree_on_photos_and_masks(tmp_path: Path, downscale: int) -> None:
    """The same dataset read by the loader, training, the edge cache and evaluation."""
    t = target()
    red = np.zeros((H, W, 3), np.uint8)
    red[t, 0] = 255
    soft = (t * 255).astype(np.uint8)
    soft[t & (np.arange(W)[None, :] == 6)] = 100  # an anti-aliased left edge (off)
    data = write_dataset(
        tmp_path / "data",
        {"000.png": png16(grey16()), "001.png": encode(photo(1)), "002.jpg": encode(photo(2))},
    )
    (data / "masks").mkdir()
    (data / "loss_masks").mkdir()
    for stem, m in (("000", red), ("001", soft), ("002", soft)):
        (data / "masks" / f"{stem}.png").write_bytes(encode(m))
        (data / "loss_masks" / f"{stem}.png").write_bytes(encode(m))
    scene = load_scene(data, downscale=downscale, test_every=0, cache_dir=tmp_path / "cache")
    views = scene.train
    w, h = views[0].width, views[0].height
    assert (w, h) == (round(W / downscale), round(H / downscale))
    out = tmp_path / "edges"
    build_cache(views, SceneMasks(), out, previews=False, progress=False, workers=1)
    cache = EdgeCache.open(out)
    folder = FolderMasks(data / "loss_masks").masks([None] * len(views), views)
    for v, from_folder in zip(views, folder, strict=True):
        ref = read_mask(v.building_mask_path, (h, w))
        assert ref.any() and ref.shape == (h, w)
        np.testing.assert_array_equal(load_mask(v.building_mask_path, (h, w)), ref)  # eval
        np.testing.assert_array_equal(cache.load_mask(v.name).numpy(), ref)  # edge cache
        np.testing.assert_array_equal(from_folder, ref)  # folder source
        np.testing.assert_array_equal(_load_mask(v.loss_mask_path, w, h)[0, 0].numpy(), ref)
        rgb = read_rgb_u8(v.image_path)
        sha = sha256_bytes(Path(v.image_path).read_bytes())
        np.testing.assert_array_equal(_decode_checked(v, sha), rgb)  # edge cache
        train = _load_rgb_u8(v.image_path, w, h)[0].permute(1, 2, 0).numpy()
        np.testing.assert_array_equal(train, rgb)  # training
        np.testing.assert_array_equal(load_image(v), rgb.astype(np.float32) / 255)  # eval
    grey = read_rgb_u8(views[0].image_path)
    assert grey.mean() < 200  # the 16-bit photo is not clipped to white at either scale
    if downscale == 1:
        np.testing.assert_array_equal(grey[..., 0], np.rint(grey16() / 257.0).astype(np.uint8))


def plain_views(root: Path, n: int, masks: bool = False) -> list[View]:
    """n views of random photos in root/images (and masks/ of `target()` when asked)."""
    (root / "images").mkdir(parents=True, exist_ok=True)
    K = np.array([[45.0, 0, W / 2], [0, 45.0, H / 2], [0, 0, 1]])
    views = []
    for i in range(n):
        path = root / "images" / f"{i:04d}.png"
        path.write_bytes(encode(photo(i)))
        mask = None
        if masks:
            mask = root / "masks" / f"{i:04d}.png"
            mask.parent.mkdir(exist_ok=True)
            mask.write_bytes(encode(target().astype(np.uint8) * 255))
        views.append(View(path.name, path, np.eye(4), K, W, H, None, mask))
    return views


def test_file_mask_keys_carry_the_rule_version(tmp_path: Path) -> None:
    # Masks cached under the old rules (luminance, nearest resize) are redone on the next run.
    views = plain_views(tmp_path, 1, masks=True)
    assert SceneMasks().mask_key(views[0]).startswith("rule2:")
    assert NoMasks().mask_key(views[0]) == ""  # no file: nothing to redo


def test_coloured_dim_and_empty_masks_in_the_edge_cache(tmp_path: Path) -> None:
    views = plain_views(tmp_path / "data", 3)
    d = tmp_path / "m"
    d.mkdir()
    red = np.zeros((H, W, 3), np.uint8)
    red[target(), 0] = 255
    (d / "0000.png").write_bytes(encode(red))
    (d / "0001.png").write_bytes(encode(target().astype(np.uint8) * 100))  # all below 128
    (d / "0002.png").write_bytes(encode(np.zeros((H, W, 3), np.uint8)))
    with pytest.warns(UserWarning) as caught:
        report = build_cache(views, FolderMasks(d), tmp_path / "e", previews=False, progress=False)
    assert report.empty == ["0002.png"]
    (msg,) = [str(w.message) for w in caught]
    assert msg.startswith(f"no building found in 0002.png: its mask {d / '0002.png'} is all zero")
    cache = EdgeCache.open(tmp_path / "e")
    np.testing.assert_array_equal(cache.load_mask("0000.png"), target())
    np.testing.assert_array_equal(cache.load_mask("0001.png"), target())
    # A full-size mask whose one on pixel vanishes in the 2x box resize: said so.
    dot = np.zeros((2 * H, 2 * W), np.uint8)
    dot[5, 5] = 255
    (d / "0002.png").write_bytes(encode(dot))
    with pytest.warns(UserWarning, match=r"0002\.png has no pixel left at 40x30"):
        build_cache(views, FolderMasks(d), tmp_path / "e", previews=False, progress=False)


# --- cameras.txt and prepare's photos folder --------------------------------------------------


def test_camera_parameter_table_matches_pycolmap() -> None:
    names = set(pycolmap.CameraModelId.__members__) - {"INVALID"}
    assert names == set(CAMERA_PARAMS)
    for name in names:
        model = getattr(pycolmap.CameraModelId, name)
        cam = pycolmap.Camera.create_from_model_id(1, model, 100.0, 40, 30)
        assert len(cam.params) == len(CAMERA_PARAMS[name]), name
        info = [p.strip() for p in cam.params_info.split(",")]
        if len(info) == len(CAMERA_PARAMS[name]):  # EQUIRECTANGULAR's info reads "w,h<string>"
            assert tuple(info) == CAMERA_PARAMS[name], name


@pytest.mark.parametrize(
    "line, message",
    [
        ("1 PINHOLE 40 30 45 45 20", r"cameras\.txt:2: camera 1 is PINHOLE, which takes 4 "
         r"parameters \(fx, fy, cx, cy\), but the line has 3"),
        ("1 SIMPLE_RADIAL 40 30 45 20 15", r"camera 1 is SIMPLE_RADIAL, which takes 4"),
        ("1 PINHOLE 40 30 45 45 20 15 0.1", r"but the line has 5"),
        ("1 PINHOLE 40.5 30 45 45 20 15", r"cameras\.txt:2: expected 'CAMERA_ID MODEL WIDTH"),
        ("1 PINHOLE 40 30 45 45 x 15", r"camera 1 has a non-numeric parameter 'x'"),
        ("1 PINHOL 40 30 45 45 20 15", r"cameras\.txt:2: unknown camera model 'PINHOL'"),
    ],
)  # fmt: skip
def test_bad_camera_lines_name_line_and_camera(tmp_path: Path, line: str, message: str) -> None:
    (tmp_path / "cameras.txt").write_text(f"# a comment\n{line}\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    (tmp_path / "points3D.txt").write_text("")
    with pytest.raises(ValueError, match=message) as info:
        read_model(tmp_path)
    assert "\n" not in str(info.value)


def test_photos_dir_of_a_dataset_with_top_level_files(tmp_path: Path) -> None:
    data = tmp_path / "data"
    (data / "images").mkdir(parents=True)
    (data / "masks").mkdir()
    (data / "town.json").write_text("{}")  # a top-level file made prepare use DATA itself
    assert resolve_photos_dir(data) == data / "images"
    (data / "preview.jpg").write_bytes(encode(photo(0), "JPEG"))
    assert resolve_photos_dir(data) == data  # photos of its own, no model: a photos folder
    (data / "sparse").mkdir()
    assert resolve_photos_dir(data) == data / "images"  # a dataset after all
    assert resolve_photos_dir(data / "images") == data / "images"


def test_loss_mask_follows_the_working_resolution(tmp_path: Path) -> None:
    data = write_dataset(tmp_path / "data", {f"{i:03d}.png": encode(photo(i)) for i in range(3)})
    (data / "loss_masks").mkdir()
    full = np.zeros((H, W), np.uint8)
    full[:, :21] = 255  # 21 of 40 columns: the box rule keeps column 10 (half on)
    (data / "loss_masks" / "001.png").write_bytes(encode(full))
    scene = load_scene(data, downscale=2, test_every=0, cache_dir=tmp_path / "c")
    v = next(v for v in scene.train if v.name == "001.png")
    m = _load_mask(v.loss_mask_path, v.width, v.height)
    assert m.shape == (1, 1, 15, 20) and m.dtype == torch.bool
    assert m[0, 0, :, :11].all() and not m[0, 0, :, 11:].any()


def test_stale_white_copy_of_a_16bit_photo_is_redone(tmp_path: Path) -> None:
    import json

    data = write_dataset(
        tmp_path / "data", {"000.png": png16(grey16()), "001.png": encode(photo(1))}
    )
    cache = tmp_path / "c"
    load_scene(data, downscale=2, test_every=0, cache_dir=cache)
    folder = cache / "images_2"
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["000.png"][-1] == "grey16" and len(manifest["001.png"]) == 4
    # What the cache held before the one reader: a white copy under an untagged entry.
    Image.fromarray(np.full((15, 20), 255, np.uint8)).save(folder / "000.png")
    manifest["000.png"] = manifest["000.png"][:4]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    kept = (folder / "001.png").stat().st_mtime_ns
    load_scene(data, downscale=2, test_every=0, cache_dir=cache)
    assert read_rgb_u8(folder / "000.png").mean() < 200  # redone
    assert (folder / "001.png").stat().st_mtime_ns == kept  # 8-bit copies are kept
