"""Georeferencing (scene/georef.py): the similarity estimator, EXIF GPS, GCP files, exact
recovery on a synthetic dataset whose GPS and GCPs come from a known similarity, the run-folder
hooks and the LAS export in CRS coordinates."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import ExifTags, Image

from sharpsplat.cli import main
from sharpsplat.scene.georef import (
    GEOREF_FILE,
    Georef,
    copy_into_run,
    find_georef,
    georeference_dataset,
    gps_to_crs,
    read_exif_gps,
    read_gcp_file,
    robust_similarity,
    umeyama,
    utm_crs,
)

CRS = "EPSG:32617"


def rotation(angle: float, axis) -> np.ndarray:
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


# Model frame -> UTM 17N: 12.5 m per model unit, turned, and put near Sheffield Cross (Florida).
S_TRUE = 12.5
R_TRUE = rotation(2.2, (0.02, -0.03, 1.0))  # mostly about the vertical
T_TRUE = np.array([333180.0, 3102930.0, 60.0])


def test_umeyama_recovers_a_similarity_exactly():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    dst = S_TRUE * src @ R_TRUE.T + T_TRUE
    s, R, t = umeyama(src, dst)
    assert s == pytest.approx(S_TRUE, rel=1e-12)
    assert np.allclose(R, R_TRUE, atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(t[0], T_TRUE, atol=1e-8)


def test_umeyama_on_a_plane_and_with_a_translation_per_group():
    rng = np.random.default_rng(1)
    src = np.c_[rng.normal(size=(30, 2)), np.zeros(30)]  # coplanar (a nadir flight)
    dst = S_TRUE * src @ R_TRUE.T + T_TRUE
    groups = np.r_[np.zeros(20, int), np.ones(10, int)]
    dst[groups == 0] += [3.0, -1.0, -70.0]  # a biased GPS: its own translation
    s, R, t = umeyama(src, dst, groups=groups)
    assert s == pytest.approx(S_TRUE) and np.allclose(R, R_TRUE, atol=1e-10)
    assert np.allclose(t[1], T_TRUE, atol=1e-7)
    assert np.allclose(t[0] - t[1], [3.0, -1.0, -70.0], atol=1e-7)
    with pytest.raises(ValueError, match="collinear"):
        umeyama(np.c_[np.arange(5.0), np.zeros((5, 2))], np.c_[np.arange(5.0), np.zeros((5, 2))])


def test_robust_similarity_ignores_gross_outliers():
    rng = np.random.default_rng(2)
    src = np.c_[rng.uniform(-10, 10, (60, 2)), rng.normal(0, 0.2, 60)]
    dst = S_TRUE * src @ R_TRUE.T + T_TRUE + rng.normal(0, 0.5, (60, 3))
    bad = [3, 17, 40, 41]
    dst[bad] += rng.normal(0, 60.0, (4, 3))
    s, R, t, inl = robust_similarity(src, dst)
    assert set(np.flatnonzero(~inl)) >= set(bad) and inl.sum() >= 52
    assert s == pytest.approx(S_TRUE, rel=5e-3)
    ang = math.degrees(math.acos(np.clip((np.trace(R.T @ R_TRUE) - 1) / 2, -1, 1)))
    assert ang < 0.3
    s_plain, *_ = umeyama(src, dst)
    assert abs(s_plain - S_TRUE) > 5 * abs(s - S_TRUE)  # plain least squares is pulled away


def _dms(v: float):
    v = abs(v)
    d = int(v)
    m = int((v - d) * 60)
    return (float(d), float(m), round(((v - d) * 60 - m) * 60, 6))


def write_gps_jpeg(path: Path, lat: float, lon: float, alt: float | None, size=(64, 48)) -> None:
    exif = Image.Exif()
    gps = {
        ExifTags.GPS.GPSLatitudeRef: "N" if lat >= 0 else "S",
        ExifTags.GPS.GPSLatitude: _dms(lat),
        ExifTags.GPS.GPSLongitudeRef: "E" if lon >= 0 else "W",
        ExifTags.GPS.GPSLongitude: _dms(lon),
    }
    if alt is not None:
        gps[ExifTags.GPS.GPSAltitudeRef] = b"\x01" if alt < 0 else b"\x00"
        gps[ExifTags.GPS.GPSAltitude] = round(abs(alt), 4)
    exif[ExifTags.IFD.GPSInfo] = gps
    rng = np.random.default_rng(abs(hash(path.name)) % 2**32)
    pix = rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
    Image.fromarray(pix).save(path, exif=exif.tobytes(), quality=90)


def test_exif_gps_is_read_with_its_hemisphere_and_altitude_signs(tmp_path):
    write_gps_jpeg(tmp_path / "a.jpg", -33.8568, 151.2153, -5.577)
    lat, lon, alt = read_exif_gps(tmp_path / "a.jpg")
    assert lat == pytest.approx(-33.8568, abs=1e-7) and lon == pytest.approx(151.2153, abs=1e-7)
    assert alt == pytest.approx(-5.577)
    write_gps_jpeg(tmp_path / "b.jpg", 28.04, -82.69, None)
    assert read_exif_gps(tmp_path / "b.jpg")[2] is None
    Image.new("RGB", (8, 8)).save(tmp_path / "c.jpg")
    assert read_exif_gps(tmp_path / "c.jpg") is None


def test_utm_zone_from_gps():
    assert utm_crs(28.04, -82.70) == "EPSG:32617"  # Florida
    assert utm_crs(-33.86, 151.21) == "EPSG:32756"  # Sydney
    assert utm_crs(51.5, -0.1) == "EPSG:32630"  # London


# ----------------------------------------------------------------------------- synthetic data
W, H, F = 64, 48, 50.0


def _camera_poses():
    """A 4 x 3 grid of cameras 4 units above the ground plane z = 0 of the model, looking
    down (+z of the camera = -z of the model), with some height variation."""
    Rc = np.diag([1.0, -1.0, -1.0])  # camera x = model x, camera y = -model y, z = down
    poses = []
    for i in range(4):
        for j in range(3):
            c = np.array([1.2 * i, 1.0 * j, 4.0 + 0.15 * ((i + 2 * j) % 3)])
            tilt = rotation(0.04 * (i - j), (1.0, 0.5, 0.0))
            R = tilt @ Rc
            poses.append((R, -R @ c, c))
    return poses


def _rot_to_quat(R):
    w = math.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return w, x, y, z


def _to_latlon(crs_xyz: np.ndarray) -> np.ndarray:
    import pyproj

    tr = pyproj.Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
    lon, lat = tr.transform(crs_xyz[:, 0], crs_xyz[:, 1])
    return np.c_[lat, lon, crs_xyz[:, 2]]


GCP_MODEL = np.array([[0.6, 0.4, 0.0], [2.9, 0.7, 0.1], [1.6, 1.8, -0.1], [3.3, 1.6, 0.05]])


def make_dataset(root: Path, *, gps_noise=0.0, gps_bias=(0.0, 0.0, 0.0), outlier=None):
    """DATA with sparse/0 (text) + images/ whose EXIF GPS is the similarity of the centres."""
    poses = _camera_poses()
    model = root / "sparse" / "0"
    model.mkdir(parents=True)
    (root / "images").mkdir()
    (model / "cameras.txt").write_text(f"1 PINHOLE {W} {H} {F} {F} {W / 2} {H / 2}\n")
    lines = []
    for k, (R, t, _c) in enumerate(poses):
        q = _rot_to_quat(R)
        lines.append(f"{k + 1} {' '.join(map(str, q))} {t[0]} {t[1]} {t[2]} 1 img{k:02d}.jpg\n\n")
    (model / "images.txt").write_text("".join(lines))
    (model / "points3D.txt").write_text("")
    centres = np.stack([c for _, _, c in poses])
    crs = S_TRUE * centres @ R_TRUE.T + T_TRUE + np.asarray(gps_bias)
    crs += np.random.default_rng(5).normal(0, gps_noise, crs.shape) if gps_noise else 0.0
    if outlier is not None:
        crs[outlier] += [40.0, -25.0, 10.0]
    for k, (lat, lon, alt) in enumerate(_to_latlon(crs)):
        write_gps_jpeg(root / "images" / f"img{k:02d}.jpg", lat, lon, alt, (W, H))
    return poses


def write_gcps(path: Path, poses, *, pixel_scale=1.0, header="+proj=utm +zone=17 +datum=WGS84"):
    """gcp_list.txt of GCP_MODEL seen by every camera it projects into (pixels / scale)."""
    gcp_crs = S_TRUE * GCP_MODEL @ R_TRUE.T + T_TRUE
    rows = [header]
    for p, g in zip(GCP_MODEL, gcp_crs, strict=True):
        for k, (R, t, _c) in enumerate(poses):
            x = R @ p + t
            u, v = F * x[0] / x[2] + W / 2, F * x[1] / x[2] + H / 2
            if 0 < u < W and 0 < v < H:
                rows.append(
                    f"{g[0]:.4f}\t{g[1]:.4f}\t{g[2]:.4f}\t{u / pixel_scale:.4f}\t"
                    f"{v / pixel_scale:.4f}\timg{k:02d}.jpg"
                )
    path.write_text("\n".join(rows) + "\n")


def test_gps_georeference_recovers_the_similarity(tmp_path):
    make_dataset(tmp_path)
    geo = georeference_dataset(tmp_path)
    assert geo.crs == CRS and geo.source == "gps"
    assert geo.scale == pytest.approx(S_TRUE, rel=1e-6)
    assert np.allclose(geo.rotation, R_TRUE, atol=1e-6)
    assert np.allclose(geo.translation, T_TRUE, atol=1e-3)
    cams = geo.report["cameras"]
    assert cams["used"] == 12 and cams["rms_m"] < 1e-3 and cams["outliers"] == []
    saved = json.loads((tmp_path / GEOREF_FILE).read_text())
    assert saved["crs"] == CRS and "UTM zone 17N" in saved["crs_wkt"]
    assert np.allclose(saved["model_to_crs"], Georef.load(tmp_path / GEOREF_FILE).matrix)
    assert saved["cameras"]["rms_m"] == cams["rms_m"]
    # The model's "down" (camera axes) comes out down in the CRS.
    assert geo.report["camera_axis_down_deg"] < 10


def test_a_gps_outlier_is_named_and_left_out(tmp_path):
    make_dataset(tmp_path, gps_noise=0.05, outlier=7)
    geo = georeference_dataset(tmp_path, write=False)
    assert geo.report["cameras"]["outliers"] == ["img07.jpg"]
    assert geo.report["cameras"]["rms_m"] < 0.15
    assert geo.scale == pytest.approx(S_TRUE, rel=2e-3)


def test_gcps_fix_the_position_of_a_biased_gps(tmp_path):
    poses = make_dataset(tmp_path, gps_bias=(2.0, -1.5, -70.0))  # DJI-style altitudes
    write_gcps(tmp_path / "gcp.txt", poses, pixel_scale=0.25)  # a file for 4x larger photos
    geo = georeference_dataset(tmp_path, gcp_file=tmp_path / "gcp.txt", gcp_pixel_scale=0.25)
    assert geo.source == "gcp" and geo.crs == CRS
    assert np.allclose(geo.translation, T_TRUE, atol=1e-3)
    assert geo.scale == pytest.approx(S_TRUE, rel=1e-6)
    g, c = geo.report["gcps"], geo.report["cameras"]
    assert g["used"] == 4 and g["rms_m"] < 1e-3 and g["loo_rms_m"] < 1e-3
    assert all(p["reprojection_px"] < 1e-3 for p in g["points"])
    assert c["rms_m"] < 1e-3 and np.allclose(c["gps_bias_m"], [2.0, -1.5, -70.0], atol=1e-3)
    # The GPS-only fit carries the bias into the GCPs: the check that exposes it.
    assert geo.report["gps_only_fit"]["gcp_rms_vertical_m"] == pytest.approx(70.0, abs=0.01)
    text = geo.summary()
    assert "GCPs (fitted)" in text and "GPS bias" in text


def test_gcp_pixels_outside_the_photo_ask_for_a_scale(tmp_path):
    poses = make_dataset(tmp_path)
    write_gcps(tmp_path / "gcp.txt", poses, pixel_scale=0.25)
    with pytest.raises(ValueError, match="--gcp-pixel-scale"):
        georeference_dataset(tmp_path, gcp_file=tmp_path / "gcp.txt")


def test_gcp_file_reading(tmp_path):
    f = tmp_path / "gcp.txt"
    f.write_text("EPSG:32617\n# a comment\n1 2 3 40 50 a.jpg gcp1\n\n1 2 3 41 51 b.jpg gcp1\n")
    crs, obs = read_gcp_file(f, 0.5)
    assert crs == CRS and [o.label for o in obs] == ["gcp1", "gcp1"]
    assert obs[1].pixel.tolist() == [20.5, 25.5] and obs[0].image == "a.jpg"
    assert read_gcp_file_crs("+proj=utm +zone=17 +ellps=WGS84 +datum=WGS84 +units=m +no_defs", f)
    f.write_text("not a crs at all\n1 2 3 4 5 a.jpg\n")
    with pytest.raises(ValueError, match="not a coordinate reference system"):
        read_gcp_file(f)
    f.write_text("EPSG:32617\n1 2 3 4 a.jpg\n")
    with pytest.raises(ValueError, match="gcp.txt:2"):
        read_gcp_file(f)


def read_gcp_file_crs(header: str, f: Path) -> bool:
    f.write_text(header + "\n1 2 3 4 5 a.jpg\n")
    return read_gcp_file(f)[0] == CRS


def test_run_folder_hooks(tmp_path):
    data, run = tmp_path / "data", tmp_path / "run"
    data.mkdir()
    run.mkdir()
    assert copy_into_run(data, run) is None and find_georef(run) is None
    geo = Georef(CRS, S_TRUE, R_TRUE, T_TRUE, "gps", "", {"cameras": {"rms_m": 0.1}})
    geo.save(data / GEOREF_FILE)
    (run / "config.json").write_text(json.dumps({"data": str(data)}))
    assert find_georef(run) == data / GEOREF_FILE  # trained before georef: the dataset's
    assert copy_into_run(data, run) == run / GEOREF_FILE
    ply = run / "point_cloud" / "iteration_5" / "point_cloud.ply"
    ply.parent.mkdir(parents=True)
    ply.write_bytes(b"")
    assert find_georef(run) == run / GEOREF_FILE == find_georef(ply)
    back = Georef.load(run / GEOREF_FILE)
    assert np.allclose(back.apply([[1.0, 2.0, 3.0]]), S_TRUE * R_TRUE @ [1, 2, 3] + T_TRUE)
    assert back.report["cameras"]["rms_m"] == 0.1
    bad = dict(geo.to_json(), rotation=np.diag([1.0, 1.0, -1.0]).tolist())
    (data / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="proper rotation"):
        Georef.load(data / "bad.json")


def test_cli_georef_and_its_errors(tmp_path, capsys):
    make_dataset(tmp_path / "d")
    assert main(["georef", str(tmp_path / "d")]) == 0
    out = capsys.readouterr().out
    assert "EPSG:32617" in out and "camera centres vs GPS: RMS 0.00" in out
    empty = tmp_path / "e"
    (empty / "sparse" / "0").mkdir(parents=True)
    for name in ("cameras", "images"):
        (tmp_path / "d" / "sparse" / "0" / f"{name}.txt").rename(
            empty / "sparse" / "0" / f"{name}.txt"
        )
    (empty / "sparse" / "0" / "points3D.txt").write_text("")
    (empty / "images").mkdir()
    for k in range(12):  # the same poses, photos without GPS
        Image.new("RGB", (W, H)).save(empty / "images" / f"img{k:02d}.jpg")
    assert main(["georef", str(empty)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no photo has a GPS position" in err[0]
    assert main(["georef", str(empty), "--gcp", str(tmp_path / "missing.txt")]) == 1
    assert "GCP file not found" in capsys.readouterr().err


def test_las_export_of_a_georeferenced_run_is_in_the_crs(tmp_path, capsys):
    laspy = pytest.importorskip("laspy")
    from sharpsplat.gaussians.ply import write_gaussian_ply

    run = tmp_path / "run"
    ply = run / "point_cloud" / "iteration_10" / "point_cloud.ply"
    rng = np.random.default_rng(3)
    n = 50
    means = rng.uniform(-3, 3, (n, 3)).astype(np.float32)
    write_gaussian_ply(
        ply, means, np.zeros((n, 1, 3), np.float32), np.zeros((n, 0, 3), np.float32),
        np.zeros(n, np.float32), np.full((n, 3), -3.0, np.float32),
        np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
    )  # fmt: skip
    Georef(CRS, S_TRUE, R_TRUE, T_TRUE).save(run / GEOREF_FILE)
    out = tmp_path / "out.las"
    assert main(["export", str(run), "--format", "las", "--out", str(out)]) == 0
    assert "georeferenced by" in capsys.readouterr().out
    las = laspy.read(out)
    assert las.header.parse_crs().to_epsg() == 32617
    got = np.c_[las.x, las.y, las.z]
    want = S_TRUE * means.astype(np.float64) @ R_TRUE.T + T_TRUE
    assert np.abs(got - want).max() < 1e-4  # UTM metres at sub-mm resolution, not float32's
    assert las.header.scales[0] <= 1e-4
    # --no-georef keeps model coordinates; a different --crs is refused.
    assert main(["export", str(run), "--format", "las", "--out", str(out), "--no-georef"]) == 0
    assert np.abs(np.c_[laspy.read(out).x, laspy.read(out).y] - means[:, :2]).max() < 1e-5
    assert main(["export", str(run), "--format", "las", "--out", str(out), "--crs", "4326"]) == 1
    assert "differs from the run's georeference" in capsys.readouterr().err


def test_gps_to_crs_matches_pyproj_round_trip():
    pts = np.array([[333180.0, 3102930.0, 5.0], [333300.0, 3103000.0, -2.0]])
    assert np.allclose(gps_to_crs(_to_latlon(pts), CRS), pts, atol=1e-6)


@pytest.mark.filterwarnings("ignore")
def test_train_carries_the_georeference_into_the_run(tmp_path, capsys):
    make_dataset(tmp_path / "d")
    georeference_dataset(tmp_path / "d")
    run = tmp_path / "run"
    argv = ["train", str(tmp_path / "d"), "--out", str(run), "--iterations", "2", "--eval-at",
            "2", "--lambda-edge", "0", "--init-random-points", "200", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    assert (run / GEOREF_FILE).read_text() == (tmp_path / "d" / GEOREF_FILE).read_text()
    assert main(["ortho", str(run), "--gsd", "1.0", "--out", str(tmp_path / "o")]) == 0
    assert "in EPSG:32617" in capsys.readouterr().out
