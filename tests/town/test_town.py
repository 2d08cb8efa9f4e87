"""The procedural UAV town: determinism, dataset layout, COLMAP consistency, exact masks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sharpsplat.town import layout as tl
from sharpsplat.town.generate import generate_town

SMALL = dict(num_views=8, width=96, height=72)


@pytest.fixture(scope="module")
def town_dir(tmp_path_factory) -> Path:
    return generate_town(tmp_path_factory.mktemp("town") / "town", seed=0, workers=1, **SMALL)


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def _model(root: Path):
    import pycolmap

    return pycolmap.Reconstruction(str(root / "sparse" / "0"))


def _mask(root: Path, name: str) -> np.ndarray:
    return np.array(Image.open(root / "masks" / (Path(name).stem + ".png")))


def _project(rec, image_id: int, xyz: np.ndarray) -> np.ndarray:
    """[M, 3] world points -> [M, 3] (u, v, z) pixels through the saved COLMAP pose/camera."""
    im = rec.images[image_id]
    M = im.cam_from_world().matrix()
    K = rec.cameras[im.camera_id].calibration_matrix()
    pc = xyz @ M[:, :3].T + M[:, 3]
    uv = pc @ K.T
    return np.stack([uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2], pc[:, 2]], 1)


def _distance(town: tl.Town, xyz: np.ndarray, kinds) -> np.ndarray:
    """[M] approximate distance of points to the nearest solid of the given kinds: max plane
    distance for convex solids (<= 0 inside; a lower bound outside), scaled radial distance
    for ellipsoids."""
    best = np.full(len(xyz), np.inf)
    for s in town.solids:
        if s.kind in kinds:
            if s.planes is not None:
                d = (xyz @ s.planes[:, :3].T - s.planes[:, 3]).max(1)
            else:
                d = (np.linalg.norm((xyz - s.center) / s.radii, axis=1) - 1) * s.radii.min()
            best = np.minimum(best, d)
    return best


def _building_distance(town: tl.Town, xyz: np.ndarray) -> np.ndarray:
    return _distance(town, xyz, tl.BUILDING_KINDS)


# ----------------------------------------------------------------------------- layout
def test_layout_is_deterministic_and_varied():
    a, b, c = tl.build_town(0), tl.build_town(0), tl.build_town(1)
    assert a.summary() == b.summary()
    assert a.summary() != c.summary()
    kinds = {bd.kind for bd in a.buildings}
    assert {"house", "block", "tower", "hall"} <= kinds
    assert {bd.roof for bd in a.buildings} == {"gable", "flat"}
    assert len({round(bd.height) for bd in a.buildings}) >= 4  # different heights
    off_grid = [bd for bd in a.buildings if 0.2 < np.mod(bd.yaw, np.pi / 2) < np.pi / 2 - 0.2]
    assert off_grid, "expected at least one rotated footprint"
    assert len(a.buildings) >= 8 and len(a.trees) > 10 and len(a.cars) > 5


def test_layout_objects_do_not_overlap_and_cars_are_on_roads():
    town = tl.build_town(3)
    g = np.linspace(-45, 45, 451)
    gx, gy = np.meshgrid(g, g)
    count = np.zeros_like(gx)
    for bd in town.buildings:
        c, s = np.cos(bd.yaw), np.sin(bd.yaw)
        lx = c * (gx - bd.cx) + s * (gy - bd.cy)
        ly = -s * (gx - bd.cx) + c * (gy - bd.cy)
        inside = (np.abs(lx) <= bd.w / 2 + bd.overhang) & (np.abs(ly) <= bd.d / 2 + bd.overhang)
        # Not on a road or sidewalk.
        assert np.minimum(np.abs(gx[inside]), np.abs(gy[inside])).min() > tl.SIDEWALK_OUT
        count += inside
    assert count.max() == 1
    for t in town.trees:  # tree crowns keep clear of buildings
        pts = np.array([[t["x"], t["y"], t["trunk_h"] + t["crown_h"]]])
        assert _building_distance(town, pts)[0] > t["r"] * 0.9
    for car in town.cars:
        assert min(abs(car["x"]), abs(car["y"])) < tl.ROAD_HALF


# ----------------------------------------------------------------------------- dataset
def test_dataset_files_and_shapes(town_dir: Path):
    names = sorted(p.name for p in (town_dir / "images").iterdir())
    assert names == [f"{i:04d}.png" for i in range(8)]
    assert sorted(p.name for p in (town_dir / "masks").iterdir()) == names
    for n in names:
        im = Image.open(town_dir / "images" / n)
        assert im.mode == "RGB" and im.size == (96, 72)
        m = np.array(Image.open(town_dir / "masks" / n))
        assert m.shape == (72, 96) and m.dtype == np.uint8
        assert set(np.unique(m)) <= {0, 255}
    info = json.loads((town_dir / "town.json").read_text())
    assert info["params"]["seed"] == 0 and info["params"]["num_views"] == 8
    assert len(info["views"]) == 8 and len(info["town"]["buildings"]) >= 8
    assert not town_dir.with_name("town.tmp").exists()


def test_images_are_not_blank_and_have_edges(town_dir: Path):
    building_views = 0
    for p in sorted((town_dir / "images").iterdir()):
        img = np.asarray(Image.open(p), np.float32) / 255
        gray = img.mean(-1)
        assert img.std() > 0.05
        gx, gy = np.abs(np.diff(gray, axis=1)), np.abs(np.diff(gray, axis=0))
        assert (gx > 0.08).mean() + (gy > 0.08).mean() > 0.03
        m = _mask(town_dir, p.name) > 0
        if m.mean() > 0.03:
            building_views += 1
            # Facades and roofs are textured (windows, frames, tiles), not flat colour.
            assert np.concatenate([gx[m[:, 1:]], gy[m[1:]]]).mean() > 0.03
    assert building_views >= 6


def test_same_seed_is_byte_identical_any_workers_other_seed_differs(town_dir, tmp_path):
    again = generate_town(tmp_path / "again", seed=0, workers=2, **SMALL)
    assert _files(again) == _files(town_dir)
    other = generate_town(tmp_path / "other", seed=1, workers=1, **SMALL)
    a = np.asarray(Image.open(town_dir / "images" / "0003.png"), np.float32)
    b = np.asarray(Image.open(other / "images" / "0003.png"), np.float32)
    assert np.abs(a - b).mean() > 5


def test_colmap_model_is_a_plausible_sfm_result(town_dir: Path):
    import pycolmap

    rec = _model(town_dir)
    assert rec.num_cameras() == 1 and rec.num_reg_images() == 8
    cam = rec.cameras[1]
    assert cam.model == pycolmap.CameraModelId.PINHOLE and (cam.width, cam.height) == (96, 72)
    assert rec.num_points3D() > 500
    assert 0.05 < rec.compute_mean_reprojection_error() < 1.5
    assert min(len(p.track.elements) for p in rec.points3D.values()) >= 2
    # OpenCV convention: every camera looks down at the town centre (positive depth).
    centre = np.array([[0.0, 0.0, 0.0]])
    for iid, im in rec.images.items():
        u, v, z = _project(rec, iid, centre)[0]
        assert z > 0
        assert im.name.endswith(".png")


def _hidden_by_a_tree(town: tl.Town, eye: np.ndarray, target: np.ndarray) -> bool:
    """Does the segment eye -> target pass through a tree crown (ellipsoid, 0.3 m margin)?"""
    for s in town.solids:
        if s.kind == tl.CROWN:
            r = s.radii + 0.3
            o, d = (eye - s.center) / r, (target - eye) / r
            a, b, c = d @ d, o @ d, o @ o - 1
            disc = b * b - a * c
            if disc >= 0 and 0 < (-b - np.sqrt(disc)) / a < 1:
                return True
    return False


def test_roof_points_project_onto_the_building_mask(town_dir: Path):
    """Exact geometry through the saved COLMAP cameras: a point deep inside each building's
    roof volume projects onto mask = 255 in every view that has it in the image, unless a
    tree crown stands in the way (only buildings are otherwise tall enough to hide it)."""
    rec = _model(town_dir)
    town = tl.build_town(0)
    pts = np.array(
        [[b.cx, b.cy, b.height + 0.3 * b.ridge if b.roof == "gable" else b.height - 0.4]
         for b in town.buildings]
    )  # fmt: skip
    checked = 0
    for iid, im in rec.images.items():
        mask = _mask(town_dir, im.name)
        eye = im.projection_center()
        for p, (u, v, z) in zip(pts, _project(rec, iid, pts), strict=True):
            if z > 0 and 1 <= u < 95 and 1 <= v < 71 and not _hidden_by_a_tree(town, eye, p):
                assert mask[int(v), int(u)] == 255, (im.name, u, v)
                checked += 1
    assert checked >= 30


def test_sparse_points_agree_with_masks_and_exclude_trees_cars_roads(town_dir: Path):
    """Reproject every saved 3D point into the views of its track: points on building solids
    land on the mask; points on trees, cars, roads and other ground land off it."""
    rec = _model(town_dir)
    town = tl.build_town(0)
    ids = list(rec.points3D.keys())
    xyz = np.array([rec.points3D[i].xyz for i in ids])
    far_b = _building_distance(town, xyz) > 0.5
    ground = np.abs(xyz[:, 2]) < 0.1
    classes = {
        "building": _building_distance(town, xyz) < 0.12,
        "tree": far_b & (np.abs(_distance(town, xyz, (tl.CROWN, tl.TRUNK))) < 0.15),
        "car": far_b & (np.abs(_distance(town, xyz, (tl.CAR_BODY, tl.CAR_CABIN))) < 0.12),
        "road": far_b & ground & (np.abs(xyz[:, :2]).min(1) < tl.ROAD_HALF),
        "other ground": far_b & ground & (np.abs(xyz[:, :2]).min(1) > tl.SIDEWALK_OUT + 0.5),
    }
    masks = {iid: _mask(town_dir, im.name) > 0 for iid, im in rec.images.items()}
    for name, sel in classes.items():
        hits = []
        for k in np.nonzero(sel)[0]:
            for el in rec.points3D[ids[k]].track.elements:
                u, v, _ = _project(rec, el.image_id, xyz[k : k + 1])[0]
                hits.append(masks[el.image_id][int(np.clip(v, 0, 71)), int(np.clip(u, 0, 95))])
        assert len(hits) >= 40, (name, len(hits))
        if name == "building":
            assert np.mean(hits) > 0.9, name
        else:
            assert np.mean(hits) < 0.05, (name, np.mean(hits))


def test_town_without_buildings_has_empty_masks_but_edges(tmp_path: Path):
    root = generate_town(tmp_path / "empty", seed=2, num_buildings=0, num_views=4, width=64,
                         height=48, workers=1)  # fmt: skip
    for p in sorted((root / "masks").iterdir()):
        assert not np.array(Image.open(p)).any()
        img = np.asarray(Image.open(root / "images" / p.name), np.float32).mean(-1) / 255
        assert (np.abs(np.diff(img, axis=1)) > 0.08).mean() > 0.02  # roads, trees, cars


def test_loads_through_load_scene(town_dir: Path):
    from sharpsplat.scene import load_scene

    scene = load_scene(town_dir)
    assert len(scene.views) == 8 and [v.name for v in scene.test] == ["0000.png"]
    v = scene.train[0]
    assert (v.width, v.height) == (96, 72)
    assert v.building_mask_path is not None and v.building_mask_path.name == v.name
    assert len(scene.points) == _model(town_dir).num_points3D() and scene.extent > 10
    # The loader's pose is the generator's camera: the town centre is in front of it.
    pc = v.viewmat[:3, :3] @ np.zeros(3) + v.viewmat[:3, 3]
    assert pc[2] > 0


def test_crash_leaves_nothing_and_existing_output_is_kept(tmp_path: Path, monkeypatch):
    from sharpsplat.town import raycast

    out = generate_town(tmp_path / "t", seed=0, num_views=2, width=32, height=24, workers=1)
    before = _files(out)
    calls = {"n": 0}
    real = raycast.render_view

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("simulated crash")
        return real(*args, **kwargs)

    monkeypatch.setattr(raycast, "render_view", flaky)
    with pytest.raises(RuntimeError, match="simulated"):
        generate_town(out, seed=5, num_views=3, width=32, height=24, workers=1, overwrite=True)
    assert _files(out) == before
    assert not (tmp_path / "t.tmp").exists()
    with pytest.raises(ValueError, match="already exists"):
        generate_town(out, seed=0, num_views=2, width=32, height=24, workers=1)


def test_cli_town_verb(tmp_path: Path, capsys):
    from sharpsplat.cli import main

    out = tmp_path / "cli_town"
    args = ["town", str(out), "--views", "3", "--width", "40", "--height", "30", "--quiet"]
    assert main(args + ["--seed", "4", "--workers", "1", "--fov", "80"]) == 0
    cam = json.loads((out / "town.json").read_text())["camera"]
    assert abs(cam["fx"] - 20 / np.tan(np.radians(40))) < 1e-6
    assert len(list((out / "images").iterdir())) == 3
    assert json.loads((out / "town.json").read_text())["params"]["seed"] == 4
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "already exists" in err and len(err.strip().splitlines()) == 1
    assert main(args + ["--force", "--workers", "1"]) == 0
    assert json.loads((out / "town.json").read_text())["params"]["seed"] == 0
    assert main(["town", str(tmp_path / "x"), "--views", "0"]) == 1


def test_banded_rendering_is_identical(monkeypatch):
    """Large views are rendered in row bands to bound memory; banding must not change a bit."""
    from sharpsplat.town import raycast as tr
    from sharpsplat.town.generate import flight_plan, intrinsics

    town = tl.build_town(0)
    tb, sm = tr.Tables(town), tr.shadow_map(town)
    vm = flight_plan(8, town.half_size, np.random.default_rng(0))[3]["viewmat"]
    K = intrinsics(64, 48, 65.0)
    cam = tr.camera_dirs(K, 64, 48, 2, np.random.default_rng(0))
    whole = tr.render_view(town, tb, sm, vm, K, 64, 48, 2, cam)
    monkeypatch.setattr(tr, "BAND_RAYS", 64 * 4 * 7)  # 7 pixel rows per band
    banded = tr.render_view(town, tb, sm, vm, K, 64, 48, 2, cam)
    for f in tr._FIELDS:
        np.testing.assert_array_equal(getattr(whole, f), getattr(banded, f))
    assert whole.building_frac.max() == 1.0 and whole.building_frac.min() == 0.0


def test_flight_plan_is_an_oblique_survey():
    from sharpsplat.town.generate import flight_plan

    plan = flight_plan(48, 34.0, np.random.default_rng(0))
    legs = [p["leg"] for p in plan]
    assert len(plan) == 48 and legs.count("grid") == 16
    assert legs.count("orbit0") == legs.count("orbit1") == 16
    for p in plan:
        R = p["viewmat"][:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) > 0
        forward, down = R[2], R[1]  # camera z and y axes in world coordinates
        pitch = np.degrees(np.arcsin(-forward[2]))
        assert 20 < pitch < 70, pitch  # oblique: neither horizontal nor nadir
        assert down[2] < 0  # image "down" points towards the ground: no rolled cameras
        assert 25 < p["position"][2] < 60
    # Orbits circle the town: camera azimuths cover all directions.
    az = np.degrees(
        np.arctan2(*np.array([p["position"][:2] for p in plan if p["leg"] == "orbit0"]).T[::-1])
    )
    assert np.ptp(np.sort(az)) > 300
    assert len(flight_plan(1, 34.0, np.random.default_rng(0))) == 1


def test_bad_arguments_raise_one_line_errors(tmp_path: Path):
    with pytest.raises(ValueError, match="too small"):
        generate_town(tmp_path / "a", width=4, height=4, num_views=1)
    with pytest.raises(ValueError, match="num_views"):
        generate_town(tmp_path / "b", num_views=0)
    with pytest.raises(ValueError, match="samples"):
        generate_town(tmp_path / "c", samples=0)
    assert not any(tmp_path.iterdir())
