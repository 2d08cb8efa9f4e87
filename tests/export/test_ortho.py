"""`sharpsplat ortho`: a georeferenced run rendered top-down into an RGBA orthophoto and a DSM
GeoTIFF; a synthetic model built in the CRS (a ground plane, a raised roof, a green marker)
and carried into an arbitrary model frame checks position, orientation, heights and nodata."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sharpsplat.cli import main
from sharpsplat.export._common import SH_C0
from sharpsplat.gaussians.ply import write_gaussian_ply
from sharpsplat.scene.georef import GEOREF_FILE, Georef

rasterio = pytest.importorskip("rasterio")

CRS = "EPSG:32617"
S = 8.0  # metres per model unit
AX = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
ANG = 1.1
_K = np.array([[0, -AX[2], AX[1]], [AX[2], 0, -AX[0]], [-AX[1], AX[0], 0]])
R = np.eye(3) + math.sin(ANG) * _K + (1 - math.cos(ANG)) * _K @ _K
T = np.array([333150.0, 3102900.0, 4.0])
E0, N0 = 333100.0, 3102950.0  # the synthetic site's north-west corner
GROUND, ROOF = 3.0, 9.5


def _quat(Rm):
    w = math.sqrt(max(0.0, 1 + np.trace(Rm))) / 2
    return np.array(
        [w, (Rm[2, 1] - Rm[1, 2]) / (4 * w), (Rm[0, 2] - Rm[2, 0]) / (4 * w),
         (Rm[1, 0] - Rm[0, 1]) / (4 * w)]
    )  # fmt: skip


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b.T
    return np.stack(
        [aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
         aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1
    )  # fmt: skip


def make_run(root: Path, *, georef=True, junk=False) -> Path:
    """A run folder whose PLY, mapped through georef.json, is: a 20 m x 16 m grey ground at
    GROUND m, a red roof (x 5..9 m east, 4..8 m south of the corner) at ROOF m, and a green
    marker at (E0 + 15, N0 - 12) just above the ground."""
    pts, cols = [], []
    step = 0.25
    for e in np.arange(step / 2, 20, step):
        for n in np.arange(step / 2, 16, step):
            pts.append([E0 + e, N0 - n, GROUND])
            cols.append([0.5, 0.5, 0.5])
            if 5 <= e <= 9 and 4 <= n <= 8:
                pts.append([E0 + e, N0 - n, ROOF])
                cols.append([0.9, 0.1, 0.1])
    for de in np.arange(-0.5, 0.51, 0.25):
        for dn in np.arange(-0.5, 0.51, 0.25):
            pts.append([E0 + 15 + de, N0 - 12 + dn, GROUND + 0.2])
            cols.append([0.1, 0.9, 0.1])
    sig = [[0.2, 0.2, 0.01]] * len(pts)
    if junk:  # what an SfM-initialised model grows: a plate under the ground, a veil above
        pts += [[E0 + 10, N0 - 8, GROUND - 40], [E0 + 10, N0 - 8, 80.0]]
        cols += [[0.2, 0.3, 0.9], [1.0, 1.0, 1.0]]
        sig += [[30.0, 30.0, 20.0], [50.0, 50.0, 50.0]]
    pts, cols = np.array(pts), np.array(cols)
    n = len(pts)
    model = (pts - T) @ R / S  # R^T (p - t) / s, row-wise
    q_crs = np.tile([1.0, 0, 0, 0], (n, 1))  # flat discs in the CRS
    quats = _qmul(_quat(R.T), q_crs)
    log_scales = np.log(np.array(sig) / S)
    ply = root / "point_cloud" / "iteration_7" / "point_cloud.ply"
    write_gaussian_ply(
        ply, model.astype(np.float32), ((cols - 0.5) / SH_C0).reshape(n, 1, 3).astype(np.float32),
        np.zeros((n, 0, 3), np.float32), np.full(n, 5.0, np.float32),
        log_scales.astype(np.float32), quats.astype(np.float32),
    )  # fmt: skip
    if georef:
        report = {"camera_heights_m": [60.0, 61.0, 62.0]}
        Georef(CRS, S, R, T, "gps", "", report).save(root / GEOREF_FILE)
    return root


def test_ortho_geotiffs_are_in_place_with_heights_and_nodata(tmp_path, capsys):
    run = make_run(tmp_path / "run")
    out = tmp_path / "ortho"
    gsd = 0.25
    bounds = [E0 - 2, N0 - 18, E0 + 22, N0 + 2]  # 2 m of empty margin around the site
    rc = main(["ortho", str(run), "--gsd", str(gsd), "--out", str(out), "--bounds",
               *map(str, bounds)])  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    assert "96x80 px at 0.25 m/px in EPSG:32617" in text
    with rasterio.open(out / "orthophoto.tif") as ds:
        assert ds.crs.to_epsg() == 32617 and ds.count == 4 and ds.dtypes[0] == "uint8"
        assert [c.name for c in ds.colorinterp] == ["red", "green", "blue", "alpha"]
        assert (ds.width, ds.height) == (96, 80)
        assert ds.transform.a == gsd and ds.transform.e == -gsd
        assert (ds.transform.c, ds.transform.f) == (E0 - 2, N0 + 2)
        rgba = ds.read()
        row, col = ds.index(E0 + 15, N0 - 12)  # the marker: green, where the CRS says
        assert rgba[:3, row, col].tolist() == pytest.approx([26, 230, 26], abs=3)
        row, col = ds.index(E0 + 7, N0 - 6)  # the roof: red
        assert rgba[:3, row, col].tolist() == pytest.approx([230, 26, 26], abs=3)
        row, col = ds.index(E0 + 2, N0 - 14)  # the ground: grey
        assert rgba[:, row, col].tolist() == pytest.approx([128, 128, 128, 255], abs=2)
        row, col = ds.index(E0 - 1, N0 + 1)  # the margin: transparent
        assert rgba[3, row, col] == 0
    with rasterio.open(out / "dsm.tif") as ds:
        assert ds.crs.to_epsg() == 32617 and ds.dtypes[0] == "float32"
        assert ds.nodata == -9999.0
        dsm = ds.read(1)
        assert dsm[ds.index(E0 + 7, N0 - 6)] == pytest.approx(ROOF, abs=0.05)
        assert dsm[ds.index(E0 + 2, N0 - 14)] == pytest.approx(GROUND, abs=0.05)
        assert dsm[ds.index(E0 - 1, N0 + 1)] == -9999.0
        # Flat ground: away from the roof and marker edges the DSM is GROUND everywhere.
        r0, c0 = ds.index(E0 + 0.5, N0 - 9)
        r1, c1 = ds.index(E0 + 4.5, N0 - 15.5)
        ground = dsm[r0 : r1 + 1, c0 : c1 + 1]
        assert ground.size > 200 and np.abs(ground - GROUND).max() < 0.05
    assert (out / "preview.png").is_file()


def test_ortho_default_bounds_and_blocks_give_the_same_map(tmp_path, capsys):
    run = make_run(tmp_path / "run")
    assert main(["ortho", str(run), "--gsd", "0.5", "--out", str(tmp_path / "a")]) == 0
    assert main(["ortho", str(run), "--gsd", "0.5", "--out", str(tmp_path / "b"),
                 "--block", "16"]) == 0  # fmt: skip
    capsys.readouterr()
    with (
        rasterio.open(tmp_path / "a" / "dsm.tif") as a,
        rasterio.open(tmp_path / "b" / "dsm.tif") as b,
    ):
        assert a.transform == b.transform and a.shape == b.shape
        w, s, e, n = a.bounds
        assert w <= E0 and e >= E0 + 20 and n >= N0 and s <= N0 - 16  # the site inside
        assert e - w < 24 and n - s < 20  # and not much more
        assert np.abs(a.read(1) - b.read(1)).max() < 1e-4


def test_ortho_refuses_a_run_without_georeference(tmp_path, capsys):
    run = make_run(tmp_path / "run", georef=False)
    assert main(["ortho", str(run), "--gsd", "0.5", "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not georeferenced" in err[0] and "sharpsplat georef" in err[0]
    assert not (tmp_path / "o").exists()
    make_run(tmp_path / "run2")
    assert main(["ortho", str(tmp_path / "run2"), "--gsd", "0", "--out", str(tmp_path)]) == 1
    assert "--gsd must be a positive" in capsys.readouterr().err


def test_the_veil_above_the_flight_and_the_plate_under_the_ground_are_left_out(tmp_path, capsys):
    run = make_run(tmp_path / "run", junk=True)
    bounds = ["--bounds", str(E0 - 2), str(N0 - 18), str(E0 + 22), str(N0 + 2)]
    assert main(["ortho", str(run), "--gsd", "0.5", "--out", str(tmp_path / "a"), *bounds]) == 0
    text = capsys.readouterr().out
    assert "1 left out, above 60.0 m; 1 more not in the DSM, sigma > 10 m" in text
    with (
        rasterio.open(tmp_path / "a" / "dsm.tif") as ds,
        rasterio.open(tmp_path / "a" / "orthophoto.tif") as ortho,
    ):
        dsm, rgba = ds.read(1), ortho.read()
        at = ds.index(E0 + 2, N0 - 14)
        assert dsm[at] == pytest.approx(GROUND, abs=0.05)  # the plate does not drag it down
        assert rgba[:3, at[0], at[1]].tolist() == pytest.approx([128, 128, 128], abs=3)  # no veil
        margin = ds.index(E0 - 1, N0 + 1)
        assert dsm[margin] == -9999.0  # the plate alone makes no surface...
        assert rgba[3, margin[0], margin[1]] == 255  # ...but is part of the colour
    assert main(["ortho", str(run), "--gsd", "0.5", "--out", str(tmp_path / "b"), *bounds,
                 "--keep-all"]) == 0  # fmt: skip
    with rasterio.open(tmp_path / "b" / "orthophoto.tif") as ortho:
        veiled = ortho.read()[:3, at[0], at[1]]
        assert veiled.min() > 160  # the white veil over the grey ground
