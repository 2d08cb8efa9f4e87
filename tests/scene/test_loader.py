"""load_scene on the real Strecha facades and on variants of it built in tmp_path."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image

from sharpsplat.scene import load_image, load_mask, load_scene
from sharpsplat.scene.nerfstudio import OPENGL_TO_OPENCV

ENTRY = "entry-P10"


def quat_to_R(qw, qx, qy, qz) -> np.ndarray:
    """Hamilton quaternion (COLMAP order w, x, y, z) -> [3, 3] rotation."""
    q = np.array([qw, qx, qy, qz]) / np.linalg.norm([qw, qx, qy, qz])
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def parse_text_model(model: Path) -> tuple[dict, dict]:
    """Independent reader of the Strecha text files: cameras {id: (w, h, params)}, images."""
    cams = {}
    for line in (model / "cameras.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        p = line.split()
        cams[int(p[0])] = (int(p[2]), int(p[3]), [float(v) for v in p[4:]])
    images = {}
    for line in (model / "images.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        p = line.split()
        w2c = np.eye(4)
        w2c[:3, :3] = quat_to_R(*map(float, p[1:5]))
        w2c[:3, 3] = [float(v) for v in p[5:8]]
        images[p[9]] = (int(p[8]), w2c)
    return cams, images


def copy_dataset(src: Path, dst: Path) -> Path:
    """A writable copy of a dataset (images copied, so tests may break them)."""
    shutil.copytree(src / "images", dst / "images")
    shutil.copytree(src / "sparse", dst / "sparse")
    return dst


@pytest.fixture()
def entry(strecha_root: Path) -> Path:
    return strecha_root / ENTRY


def test_loads_strecha_text_model(entry: Path) -> None:
    with pytest.warns(UserWarning, match="no 3D points.*--known-poses"):
        scene = load_scene(entry)
    cams, images = parse_text_model(entry / "sparse" / "0")
    assert len(scene.views) == 10
    # 3DGS llffhold convention: sorted index 0, 8 -> test.
    assert [v.name for v in scene.test] == ["0000.jpg", "0008.jpg"]
    assert [v.name for v in scene.train] == sorted(set(images) - {"0000.jpg", "0008.jpg"})
    for v in scene.views:
        cam_id, w2c = images[v.name]
        w, h, (fx, fy, cx, cy) = cams[cam_id]
        assert (v.width, v.height) == (w, h) == (768, 512)
        np.testing.assert_allclose(v.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], atol=1e-9)
        np.testing.assert_allclose(v.viewmat, w2c, atol=1e-9)
        assert v.image_path == entry.absolute() / "images" / v.name
        assert v.building_mask_path is None and v.loss_mask_path is None
    centers = np.stack([v.camera_center for v in scene.train])
    expected = 1.1 * np.linalg.norm(centers - centers.mean(0), axis=1).max()
    assert scene.extent == pytest.approx(expected)
    assert scene.points.shape == (0, 3) and scene.colors.shape == (0, 3)
    img = load_image(scene.train[0])
    assert img.shape == (512, 768, 3) and img.dtype == np.float32
    assert 0.0 <= img.min() and img.max() <= 1.0 and img.std() > 0.05


@pytest.mark.parametrize("generation", ["binary-rigs-frames", "binary-old", "text-written"])
def test_model_generations_give_same_views(entry: Path, tmp_path: Path, generation) -> None:
    rec = pycolmap.Reconstruction(str(entry / "sparse" / "0"))
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    if generation == "text-written":
        rec.write_text(str(model))
    else:
        rec.write_binary(str(model))
    if generation == "binary-old":
        # Models written before COLMAP 3.12 have no rigs.bin / frames.bin.
        (model / "rigs.bin").unlink()
        (model / "frames.bin").unlink()
    os.symlink(entry.absolute() / "images", tmp_path / "images")
    with pytest.warns(UserWarning):
        ref = load_scene(entry)
        got = load_scene(tmp_path)
    assert [v.name for v in got.views] == [v.name for v in ref.views]
    for a, b in zip(got.views, ref.views, strict=True):
        np.testing.assert_allclose(a.viewmat, b.viewmat, atol=1e-9)
        np.testing.assert_allclose(a.K, b.K, atol=1e-9)


def test_downscale_scales_K_and_caches_images(entry: Path, tmp_path: Path, capsys) -> None:
    with pytest.warns(UserWarning):
        full = load_scene(entry)
        half = load_scene(entry, downscale=2, cache_dir=tmp_path / "cache")
    assert "caching 10 images downscaled by 2" in capsys.readouterr().err
    for a, b in zip(full.views, half.views, strict=True):
        assert (b.width, b.height) == (384, 256)
        # Pixel-corner origin: x' = x * W'/W, so fx, cx and fy, cy scale with no 0.5 shift.
        np.testing.assert_allclose(b.K[0], a.K[0] * 0.5)
        np.testing.assert_allclose(b.K[1], a.K[1] * 0.5)
        np.testing.assert_allclose(b.viewmat, a.viewmat)
        assert b.image_path.parent == tmp_path / "cache" / "images_2"
    # The cached copy is the image, resized: compare with a box-downscaled original.
    img = load_image(half.train[0])
    ref = np.asarray(Image.open(full.train[0].image_path).convert("RGB"), np.float32) / 255
    ref = ref.reshape(256, 2, 384, 2, 3).mean((1, 3))
    assert img.shape == (256, 384, 3)
    assert np.abs(img - ref).mean() < 0.02
    # Second load reuses the cache: nothing rewritten.
    stamp = half.train[0].image_path.stat().st_mtime_ns
    with pytest.warns(UserWarning):
        again = load_scene(entry, downscale=2, cache_dir=tmp_path / "cache")
    assert "caching" not in capsys.readouterr().err
    assert again.train[0].image_path.stat().st_mtime_ns == stamp


def test_cache_defaults_beside_a_writable_dataset(entry: Path, tmp_path: Path) -> None:
    data = copy_dataset(entry, tmp_path / "data")
    with pytest.warns(UserWarning):
        scene = load_scene(data, downscale=4, test_every=0)
    assert scene.test == []
    assert all(v.image_path.parent == data / ".sharpsplat" / "images_4" for v in scene.views)
    assert all((v.width, v.height) == (192, 128) for v in scene.views)


def test_predownscaled_folder_is_used(entry: Path, tmp_path: Path) -> None:
    data = copy_dataset(entry, tmp_path / "data")
    (data / "images_2").mkdir()
    for p in (data / "images").iterdir():
        Image.open(p).resize((384, 256)).save(data / "images_2" / p.name)
    with pytest.warns(UserWarning):
        scene = load_scene(data, downscale=2)
    assert all(v.image_path.parent == data / "images_2" for v in scene.views)
    assert not (data / ".sharpsplat").exists()


def test_explicit_test_names(entry: Path) -> None:
    with pytest.warns(UserWarning):
        scene = load_scene(entry, test_names=["0003.jpg", "0005.jpg"])
    assert [v.name for v in scene.test] == ["0003.jpg", "0005.jpg"]
    assert len(scene.train) == 8
    with pytest.raises(ValueError, match="not in the model: nope.jpg"):
        load_scene(entry, test_names=["nope.jpg"])


def test_masks_are_found_and_resized(entry: Path, tmp_path: Path) -> None:
    data = copy_dataset(entry, tmp_path / "data")
    (data / "masks").mkdir()
    (data / "loss_masks").mkdir()
    mask = np.zeros((512, 768), np.uint8)
    mask[100:300, 200:600] = 255
    Image.fromarray(mask).save(data / "masks" / "0001.png")
    Image.fromarray(255 - mask).save(data / "loss_masks" / "0001.png")
    with pytest.warns(UserWarning):
        scene = load_scene(data, downscale=2, cache_dir=tmp_path / "cache")
    v = next(v for v in scene.views if v.name == "0001.jpg")
    assert v.building_mask_path == data / "masks" / "0001.png"
    assert v.loss_mask_path == data / "loss_masks" / "0001.png"
    m = load_mask(v.building_mask_path, (v.height, v.width))
    assert m.shape == (256, 384) and m.dtype == np.float32
    assert m.sum() == 100 * 200  # the rectangle, halved in both directions
    assert m[50:150, 100:300].all()
    others = [w for w in scene.views if w.name != "0001.jpg"]
    assert all(w.building_mask_path is None for w in others)
    assert load_mask(None, (4, 5)).sum() == 20


def test_mask_of_wrong_size_is_named(entry: Path, tmp_path: Path) -> None:
    data = copy_dataset(entry, tmp_path / "data")
    (data / "masks").mkdir()
    Image.fromarray(np.zeros((10, 10), np.uint8)).save(data / "masks" / "0002.png")
    with pytest.raises(ValueError, match=r"masks/0002.png is 10x10 but its image 0002.jpg"):
        load_scene(data)


def test_points_and_colors_from_model(entry: Path, tmp_path: Path) -> None:
    rec = pycolmap.Reconstruction(str(entry / "sparse" / "0"))
    xyz = np.array([[0.0, 1.0, 2.0], [3.0, -4.0, 5.0]])
    rgb = np.array([[255, 0, 10], [0, 128, 255]], np.uint8)
    for p, c in zip(xyz, rgb, strict=True):
        rec.add_point3D(p, pycolmap.Track(), c)
    (tmp_path / "sparse" / "0").mkdir(parents=True)
    rec.write(str(tmp_path / "sparse" / "0"))
    os.symlink(entry.absolute() / "images", tmp_path / "images")
    scene = load_scene(tmp_path)
    order = np.argsort(scene.points[:, 0])
    np.testing.assert_allclose(scene.points[order], xyz, atol=1e-6)
    np.testing.assert_allclose(scene.colors[order], rgb / 255.0, atol=1e-6)
    assert scene.points.dtype == np.float32 and scene.colors.dtype == np.float32


def test_model_folder_itself_is_accepted(entry: Path) -> None:
    with pytest.warns(UserWarning):
        scene = load_scene(entry / "sparse" / "0")
    assert scene.root == entry.absolute() and len(scene.views) == 10


# --- distorted cameras ---------------------------------------------------------------------


def _distorted_dataset(entry: Path, dst: Path) -> tuple[Path, pycolmap.Camera]:
    """The Strecha scene with an OPENCV camera: poses as given, images re-used as the
    'distorted' photos (their content need not be physically distorted for these checks)."""
    rec = pycolmap.Reconstruction(str(entry / "sparse" / "0"))
    for cam in rec.cameras.values():
        fx, fy, cx, cy = cam.params
        cam.model = pycolmap.CameraModelId.OPENCV
        cam.params = [fx, fy, cx, cy, -0.08, 0.02, 0.001, -0.0005]
    (dst / "sparse" / "0").mkdir(parents=True)
    rec.write(str(dst / "sparse" / "0"))
    shutil.copytree(entry / "images", dst / "images")
    return dst, next(iter(rec.cameras.values()))


def test_distorted_model_is_undistorted_once(entry: Path, tmp_path: Path, capsys) -> None:
    data, dcam = _distorted_dataset(entry, tmp_path / "data")
    with pytest.warns(UserWarning):
        scene = load_scene(data, cache_dir=tmp_path / "cache")
    err = capsys.readouterr().err
    assert "distorted cameras; undistorting 10 images once" in err
    v = next(v for v in scene.views if v.name == "0003.jpg")
    assert v.image_path.parent == tmp_path / "cache" / "undistorted" / "images"
    assert v.K[0, 1] == 0 and v.K[2, 2] == 1
    img = load_image(v)
    assert img.shape == (v.height, v.width, 3)

    # Geometry: the undistorted pixel (u, v) shows what the distorted camera saw along the
    # same ray. Sample pixels on a grid and compare colours.
    src = np.asarray(Image.open(data / "images" / "0003.jpg").convert("RGB"), np.float32) / 255
    us, vs = np.meshgrid(np.arange(20, v.width - 20, 37.0), np.arange(20, v.height - 20, 29.0))
    pix = np.stack([us.ravel() + 0.5, vs.ravel() + 0.5, np.ones(us.size)], 1)
    rays = pix @ np.linalg.inv(v.K).T
    dist = np.asarray(dcam.img_from_cam(np.ascontiguousarray(rays / rays[:, 2:])))
    inside = (dist[:, 0] >= 1) & (dist[:, 0] < 767) & (dist[:, 1] >= 1) & (dist[:, 1] < 511)
    got = img[vs.ravel().astype(int)[inside], us.ravel().astype(int)[inside]]
    want = src[dist[inside, 1].astype(int), dist[inside, 0].astype(int)]
    shifted = src[dist[inside, 1].astype(int), np.clip(dist[inside, 0].astype(int) + 6, 0, 767)]
    err_ok = np.abs(got - want).mean()
    assert err_ok < 0.06, err_ok
    assert err_ok < 0.5 * np.abs(got - shifted).mean()

    # Reused next time, no second message.
    with pytest.warns(UserWarning):
        load_scene(data, cache_dir=tmp_path / "cache", downscale=2)
    assert "undistorting" not in capsys.readouterr().err


def test_distorted_model_masks_are_undistorted(entry: Path, tmp_path: Path) -> None:
    data, _ = _distorted_dataset(entry, tmp_path / "data")
    (data / "masks").mkdir()
    mask = np.zeros((512, 768), np.uint8)
    mask[:, 384:] = 255
    Image.fromarray(mask).save(data / "masks" / "0004.png")
    with pytest.warns(UserWarning):
        scene = load_scene(data, cache_dir=tmp_path / "cache")
    v = next(v for v in scene.views if v.name == "0004.jpg")
    assert v.building_mask_path.is_relative_to(tmp_path / "cache" / "undistorted")
    m = load_mask(v.building_mask_path, (v.height, v.width))
    # The mask's edge x = 384 in the distorted image lands near the undistorted column where
    # the ray through (384, row) goes.
    row = v.height // 2
    cols = np.flatnonzero(m[row])
    assert 0 < cols.min() < v.width and cols.max() == v.width - 1
    assert abs(cols.min() - v.K[0, 2] - (384 - 379.7975)) < 15


# --- nerfstudio ------------------------------------------------------------------------------


def _write_transforms(entry: Path, dst: Path, *, per_frame: bool, drop_intrinsics=False) -> Path:
    cams, images = parse_text_model(entry / "sparse" / "0")
    shutil.copytree(entry / "images", dst / "images")
    frames = []
    for name, (cam_id, w2c) in sorted(images.items()):
        c2w_gl = np.linalg.inv(w2c) @ OPENGL_TO_OPENCV  # OpenCV -> OpenGL camera axes
        frame = {"file_path": f"images/{name}", "transform_matrix": c2w_gl.tolist()}
        w, h, (fx, fy, cx, cy) = cams[cam_id]
        if per_frame:
            frame.update(fl_x=fx, fl_y=fy, cx=cx, cy=cy, w=w, h=h)
        frames.append(frame)
    meta: dict = {"camera_model": "OPENCV", "frames": frames}
    if not per_frame and not drop_intrinsics:
        w, h, (fx, fy, cx, cy) = cams[1]
        meta.update(fl_x=fx, fl_y=fy, cx=cx, cy=cy, w=w, h=h, k1=0.0, k2=0.0, p1=0.0, p2=0.0)
    path = dst / "transforms.json"
    path.write_text(json.dumps(meta))
    return path


@pytest.mark.parametrize("per_frame", [False, True])
def test_nerfstudio_matches_colmap(entry: Path, tmp_path: Path, per_frame: bool) -> None:
    path = _write_transforms(entry, tmp_path, per_frame=per_frame)
    with pytest.warns(UserWarning):
        ref = load_scene(entry)
        got = load_scene(path)
    assert [v.name for v in got.views] == [f"images/{v.name}" for v in ref.views]
    for a, b in zip(got.views, ref.views, strict=True):
        np.testing.assert_allclose(a.viewmat, b.viewmat, atol=1e-9)
        np.testing.assert_allclose(a.K, b.K, atol=1e-9)
    assert got.extent == pytest.approx(ref.extent)


def test_nerfstudio_camera_angle_x(tmp_path: Path, entry: Path) -> None:
    path = _write_transforms(entry, tmp_path, per_frame=False, drop_intrinsics=True)
    meta = json.loads(path.read_text())
    meta["camera_angle_x"] = 2 * np.arctan(0.5 * 768 / 700.0)
    path.write_text(json.dumps(meta))
    with pytest.warns(UserWarning):
        scene = load_scene(tmp_path)  # the folder holding transforms.json
    np.testing.assert_allclose(scene.views[0].K, [[700, 0, 384], [0, 700, 256], [0, 0, 1]])


# --- bad input: one line naming the file -----------------------------------------------------


def _one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_missing_dataset_and_model(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="dataset not found") as e:
        load_scene(tmp_path / "nothing")
    assert str(tmp_path / "nothing") in _one_line(e)
    with pytest.raises(FileNotFoundError, match="no COLMAP model .* or transforms.json"):
        load_scene(tmp_path)


def test_missing_images_folder(entry: Path, tmp_path: Path) -> None:
    shutil.copytree(entry / "sparse", tmp_path / "sparse")
    with pytest.raises(FileNotFoundError, match="images folder not found") as e:
        load_scene(tmp_path)
    assert str(tmp_path / "images") in _one_line(e)


def test_listed_image_absent(entry: Path, tmp_path: Path) -> None:
    data = copy_dataset(entry, tmp_path / "data")
    (data / "images" / "0004.jpg").unlink()
    with pytest.raises(FileNotFoundError) as e:
        load_scene(data)
    assert "images/0004.jpg" in _one_line(e)


def test_corrupt_image(entry: Path, tmp_path: Path) -> None:
    data = copy_dataset(entry, tmp_path / "data")
    (data / "images" / "0005.jpg").write_bytes(b"not a jpeg at all")
    with pytest.raises(ValueError, match="cannot read image") as e:
        load_scene(data)
    assert "images/0005.jpg" in _one_line(e)


def test_truncated_image_fails_on_decode(entry: Path, tmp_path: Path) -> None:
    data = copy_dataset(entry, tmp_path / "data")
    p = data / "images" / "0006.jpg"
    p.write_bytes(p.read_bytes()[:2000])  # header intact, pixels cut
    with pytest.raises(ValueError, match="cannot read image .*0006.jpg"):
        load_scene(data, downscale=2, cache_dir=tmp_path / "c")
    assert not list((tmp_path / "c").rglob("0006*"))  # nothing half-written


def test_image_size_mismatch(entry: Path, tmp_path: Path) -> None:
    data = copy_dataset(entry, tmp_path / "data")
    p = data / "images" / "0007.jpg"
    Image.open(p).resize((384, 256)).save(p)
    with pytest.raises(ValueError, match="is 384x256 but its camera 8 .* is 768x512") as e:
        load_scene(data)
    assert "0007.jpg" in _one_line(e) and "downscaled by 2" in str(e.value)
    # Pre-downscaled folder with a wrong size, checked after the resolution factor.
    data2 = copy_dataset(entry, tmp_path / "data2")
    (data2 / "images_2").mkdir()
    for q in (data2 / "images").iterdir():
        Image.open(q).resize((300, 200)).save(data2 / "images_2" / q.name)
    with pytest.raises(ValueError, match=r"is 300x200, expected about 384x256"):
        load_scene(data2, downscale=2)


def test_empty_model(entry: Path, tmp_path: Path) -> None:
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text("# none\n")
    (model / "images.txt").write_text("# none\n")
    (model / "points3D.txt").write_text("# none\n")
    os.symlink(entry.absolute() / "images", tmp_path / "images")
    with pytest.raises(ValueError, match="empty model") as e:
        load_scene(tmp_path)
    assert str(model) in _one_line(e)


def test_camera_that_cannot_be_undistorted(entry: Path, tmp_path: Path) -> None:
    data = copy_dataset(entry, tmp_path / "data")
    cams = data / "sparse" / "0" / "cameras.txt"
    lines = [
        f"{ln.split()[0]} EQUIRECTANGULAR 768 512 768 512" if not ln.startswith("#") else ln
        for ln in cams.read_text().splitlines()
        if ln.strip()
    ]
    cams.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match="EQUIRECTANGULAR, which cannot be undistorted") as e:
        load_scene(data)
    assert str(cams) in _one_line(e)


def test_unknown_camera_model_name(entry: Path, tmp_path: Path) -> None:
    data = copy_dataset(entry, tmp_path / "data")
    cams = data / "sparse" / "0" / "cameras.txt"
    cams.write_text(cams.read_text().replace("PINHOLE", "WEIRD_LENS", 1))
    with pytest.raises(ValueError, match="cameras.txt:2: unknown camera model 'WEIRD_LENS'"):
        load_scene(data)


def test_transforms_without_intrinsics(entry: Path, tmp_path: Path) -> None:
    path = _write_transforms(entry, tmp_path, per_frame=False, drop_intrinsics=True)
    with pytest.raises(ValueError, match="has no intrinsics") as e:
        load_scene(path)
    assert str(path) in _one_line(e)


def test_transforms_bad_json(tmp_path: Path) -> None:
    (tmp_path / "transforms.json").write_text("{not json")
    with pytest.raises(ValueError, match="cannot read .*transforms.json"):
        load_scene(tmp_path)


def test_multi_camera_rig_poses_are_composed(tmp_path: Path) -> None:
    """A two-camera rig (COLMAP >= 3.12 model): image pose = sensor_from_rig * rig_from_world."""
    from scipy.spatial.transform import Rotation

    def rigid(rotvec, t) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
        m[:3, 3] = t
        return m

    cam_t = pycolmap.SensorType.CAMERA
    rec = pycolmap.Reconstruction()
    for cid, f in ((1, 60.0), (2, 50.0)):
        rec.add_camera(
            pycolmap.Camera(
                model="PINHOLE", width=64, height=48, params=[f, f, 32, 24], camera_id=cid
            )
        )
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(pycolmap.sensor_t(type=cam_t, id=1))
    s2 = ([0.0, 0.3, 0.0], [-0.5, 0.0, 0.0])
    rig.add_sensor(
        pycolmap.sensor_t(type=cam_t, id=2),
        pycolmap.Rigid3d(pycolmap.Rotation3d(np.array(s2[0])), np.array(s2[1])),
    )
    rec.add_rig(rig)
    rig_from_world = {}
    for f in range(3):
        rw = ([0.1 * f, -0.05 * f, 0.0], [float(f), 0.0, 2.0])
        rig_from_world[f] = rigid(*rw)
        frame = pycolmap.Frame(frame_id=f + 1, rig_id=1)
        for k, cid in ((2 * f + 1, 1), (2 * f + 2, 2)):
            frame.add_data_id(
                pycolmap.data_t(sensor_id=pycolmap.sensor_t(type=cam_t, id=cid), id=k)
            )
        frame.rig_from_world = pycolmap.Rigid3d(
            pycolmap.Rotation3d(np.array(rw[0])), np.array(rw[1])
        )
        rec.add_frame(frame)
        for k, cid in ((2 * f + 1, 1), (2 * f + 2, 2)):
            image = pycolmap.Image(name=f"cam{cid}/{f:03d}.png", camera_id=cid, image_id=k)
            image.frame_id = f + 1
            rec.add_image(image)
            (tmp_path / "images" / f"cam{cid}").mkdir(parents=True, exist_ok=True)
            Image.new("RGB", (64, 48), (10 * k, 0, 0)).save(tmp_path / "images" / image.name)
    (tmp_path / "sparse" / "0").mkdir(parents=True)
    rec.write(str(tmp_path / "sparse" / "0"))
    (tmp_path / "masks" / "cam2").mkdir(parents=True)
    Image.new("L", (64, 48), 255).save(tmp_path / "masks" / "cam2" / "001.png")

    with pytest.warns(UserWarning):
        scene = load_scene(tmp_path, test_every=0)
    assert [v.name for v in scene.views] == sorted(im.name for im in rec.images.values())
    for v in scene.views:
        f = int(v.name[-7:-4])
        expected = (
            rig_from_world[f] if v.name.startswith("cam1") else rigid(*s2) @ rig_from_world[f]
        )
        np.testing.assert_allclose(v.viewmat, expected, atol=1e-9)
        assert v.K[0, 0] == (60.0 if v.name.startswith("cam1") else 50.0)
        has_mask = v.name == "cam2/001.png"
        assert (v.building_mask_path is not None) == has_mask


def test_nerfstudio_distorted_is_undistorted(entry: Path, tmp_path: Path, capsys) -> None:
    path = _write_transforms(entry, tmp_path / "ns", per_frame=False)
    meta = json.loads(path.read_text())
    meta.update(k1=-0.05, k2=0.01)
    path.write_text(json.dumps(meta))
    with pytest.warns(UserWarning):
        scene = load_scene(path, cache_dir=tmp_path / "cache", downscale=2)
    assert "distorted cameras; undistorting 10 images once" in capsys.readouterr().err
    v = scene.views[0]
    assert v.image_path.is_relative_to(tmp_path / "cache")
    assert load_image(v).shape == (v.height, v.width, 3)
    assert 0.45 < v.width / 768 < 0.55 and v.K[0, 1] == 0
