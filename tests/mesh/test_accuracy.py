"""Mesh metrics on analytic cases, and the town's ground-truth building surface."""

from __future__ import annotations

import numpy as np
import pytest

from sharpsplat.mesh.accuracy import (
    Crop,
    Footprint,
    canonical_mesh,
    mesh_metrics,
    read_labelled_ply,
    sample_surface,
)
from sharpsplat.town import layout
from sharpsplat.town.surface import building_surface, write_gt_mesh

SQUARE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
SQUARE_T = np.array([[0, 1, 2], [0, 2, 3]])
TAUS = (0.01, 0.05, 0.2)


def _grid(n: int, x0=0.0, x1=1.0) -> tuple[np.ndarray, np.ndarray]:
    """The square [x0, x1] x [0, 1] at z = 0 as 2 n^2 triangles."""
    xs, ys = np.linspace(x0, x1, n + 1), np.linspace(0, 1, n + 1)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    i = np.arange(n)[:, None] * (n + 1) + np.arange(n)[None]
    a, b, c, d = i, i + n + 1, i + n + 2, i + 1
    t = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    return v, t


def test_sampling_is_uniform_by_area_and_seeded():
    v = np.array([[0, 0, 0], [3, 0, 0], [3, 1, 0], [0, 1, 0], [0, 0, 1], [0, 1, 1]], float)
    t = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 5]])  # areas 1.5, 1.5, 0.5 (the last upright)
    p, n = sample_surface(v, t, 20000, seed=3)
    assert np.allclose(p, sample_surface(v, t, 20000, seed=3)[0])
    upright = np.abs(n[:, 0]) > 0.5
    assert upright.mean() == pytest.approx(0.5 / 3.5, abs=0.01)
    assert p[~upright, 0].mean() == pytest.approx(1.5, abs=0.03)  # uniform over the 3 x 1 face


def test_canonical_order_merges_duplicates_and_keeps_each_winding():
    # the square with its second triangle's corner duplicated, in a shuffled order
    v = np.array([[1, 1, 0], [0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0]], float)
    t = np.array([[3, 4, 0], [1, 2, 0]])  # both counter-clockwise seen from +z
    cv, ct = canonical_mesh(v, t)
    assert cv.tolist() == [[0, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0]]
    assert ct.tolist() == [[0, 2, 3], [0, 3, 1]]  # each starts at its lowest vertex
    normals = np.cross(cv[ct[:, 1]] - cv[ct[:, 0]], cv[ct[:, 2]] - cv[ct[:, 0]])
    assert (normals[:, 2] > 0).all()  # orientation kept
    e_v, e_t = canonical_mesh(np.zeros((0, 3)), np.zeros((0, 3), int))
    assert e_v.shape == (0, 3) and e_t.shape == (0, 3)


def test_the_scores_do_not_depend_on_the_order_a_mesh_is_stored_in():
    v, t = _grid(6)
    pred = (v + [0.0, 0.0, 0.02] + 0.01 * np.sin(7 * v[:, :1]), t)
    rng = np.random.default_rng(1)
    pv = rng.permutation(len(v))
    inv = np.empty_like(pv)
    inv[pv] = np.arange(len(v))
    shuffled = (pred[0][pv], np.roll(inv[t], 1, axis=1)[rng.permutation(len(t))])
    a = mesh_metrics(pred, (v, t), thresholds=TAUS, samples=3000)
    b = mesh_metrics(shuffled, (v[pv], inv[t]), thresholds=TAUS, samples=3000)
    assert a["accuracy_mean"] > 0.01  # not a trivially perfect score
    assert {k: a[k] for k in a if k != "crop"} == {k: b[k] for k in b if k != "crop"}


def test_a_mesh_against_itself_is_perfect():
    v, t = _grid(4)
    m = mesh_metrics((v, t), (v, t), thresholds=TAUS, samples=5000)
    assert m["accuracy_mean"] < 1e-5 and m["completeness_mean"] < 1e-5 and m["chamfer"] < 1e-5
    assert all(m[f"fscore@{tau:.4g}"] == 1.0 for tau in TAUS)
    assert m["normal_consistency"] == pytest.approx(1.0)


@pytest.mark.parametrize("d", [0.03, 0.1])
def test_a_square_shifted_by_d_is_off_by_d(d):
    shifted = SQUARE_V + [0, 0, d]
    m = mesh_metrics((shifted, SQUARE_T), (SQUARE_V, SQUARE_T), thresholds=TAUS, samples=5000)
    assert m["accuracy_mean"] == pytest.approx(d, abs=1e-5)
    assert m["accuracy_median"] == pytest.approx(d, abs=1e-5)
    assert m["completeness_mean"] == pytest.approx(d, abs=1e-5)
    assert m["chamfer"] == pytest.approx(d, abs=1e-5)
    assert m["fscore@0.01"] == 0.0 and m["fscore@0.2"] == 1.0
    assert m["fscore@0.05"] == (1.0 if d < 0.05 else 0.0)


def test_a_partial_mesh_loses_completeness_not_accuracy():
    gt = _grid(8)
    half = _grid(4, 0.0, 0.5)  # the left half of the square only
    m = mesh_metrics(half, gt, thresholds=(0.1, 0.2), samples=40000)
    assert m["accuracy_mean"] < 1e-5
    # GT points at x in (0.5, 1] are x - 0.5 from the half: mean 0.5 * 0.25 = 0.125
    assert m["completeness_mean"] == pytest.approx(0.125, abs=0.005)
    # half the GT samples lie on the covered half (0.5 +- 0.0025 of 40000) and the median moves
    # one for one with that share (the uncovered half's distances are uniform on [0, 0.5])
    assert m["completeness_median"] == pytest.approx(0.0, abs=0.01)
    assert m["precision@0.1"] == 1.0
    assert m["recall@0.1"] == pytest.approx(0.6, abs=0.01)  # 0.5 + 0.1
    assert m["recall@0.2"] == pytest.approx(0.7, abs=0.01)
    assert m["fscore@0.1"] == pytest.approx(2 * 0.6 / 1.6, abs=0.01)


def test_an_empty_prediction_and_the_crop():
    gt = _grid(4)
    far = (SQUARE_V + [5, 0, 0], SQUARE_T)
    crop = Crop([Footprint(np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float), top=1.0)],
                margin=0.1, z_min=-1.0)  # fmt: skip
    m = mesh_metrics(far, gt, thresholds=(0.1,), crop=crop, samples=2000)
    assert m["samples_pred"] == 0 and m["fscore@0.1"] == 0.0
    assert np.isinf(m["completeness_mean"])
    inside = crop.mask(np.array([[0.5, 0.5, 0], [1.05, 0.5, 0], [1.2, 0.5, 0], [0.5, 0.5, 1.2]]))
    assert inside.tolist() == [True, True, False, False]


def _mask_every_point(crop: Crop, pts: np.ndarray) -> np.ndarray:
    """The crop's definition, tested on every point against every footprint."""
    keep = np.zeros(len(pts), bool)
    for fp in crop.footprints:
        edge = np.roll(fp.hull, -1, axis=0) - fp.hull
        n = np.stack([edge[:, 1], -edge[:, 0]], 1)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        signed = np.einsum("pkj,kj->pk", pts[:, None, :2] - fp.hull[None], n)
        z_ok = (pts[:, 2] >= crop.z_min) & (pts[:, 2] <= fp.top + crop.margin)
        keep |= (signed.max(1) <= crop.margin) & z_ok
    return keep


def test_the_crop_keeps_what_testing_every_point_keeps():
    # The crop tests only candidates near each footprint; near sharp corners the grown
    # half-planes reach far beyond the footprint's box (margin / cos(turn / 2)), so the
    # candidates must reach as far. Thin triangles and random hulls, points dense at corners.
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(3)
    fps = [Footprint(np.array([[0, 0], [10, 0], [10, 0.3]], float), top=5.0)]  # a 1.7 deg corner
    for _ in range(6):
        p = rng.normal(size=(8, 2)) * rng.uniform(0.5, 4, 2) + rng.uniform(-20, 20, 2)
        fps.append(Footprint(p[ConvexHull(p).vertices], top=float(rng.uniform(1, 8))))
    crop = Crop(fps, margin=1.0, z_min=0.5)
    corners = np.concatenate([fp.hull for fp in fps])
    near = corners[rng.integers(0, len(corners), 40_000)] + rng.normal(size=(40_000, 2)) * 8
    pts = np.concatenate([near, rng.uniform(-30, 30, (20_000, 2))])
    pts = np.concatenate([pts, rng.uniform(0, 9, (len(pts), 1))], 1)
    got, want = crop.mask(pts), _mask_every_point(crop, pts)
    assert want.sum() > 1000 and (~want).sum() > 1000
    np.testing.assert_array_equal(got, want)


def test_the_town_surface_is_the_outside_of_every_building(tmp_path):
    town = layout.build_town(0)
    v, t, owner = building_surface(town)
    assert set(owner.tolist()) == {b.index for b in town.buildings}
    tri = v[t]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) / 2
    assert (area > 0).all()
    # Samples lie on the surface of some part and strictly inside none (hidden faces are cut)
    pts, nrm = sample_surface(v, t, 20000, seed=1)
    parts = [s for s in town.solids if s.kind in layout.BUILDING_KINDS]
    d = np.stack([(pts @ s.planes[:, :3].T - s.planes[:, 3]).max(1) for s in parts], 1)
    assert (d.min(1) > -1e-6).all() and (np.abs(d).min(1) < 1e-5).all()
    # Outward normals: a step outwards leaves every part, a step inwards enters one
    out_d = np.stack(
        [((pts + 1e-3 * nrm) @ s.planes[:, :3].T - s.planes[:, 3]).max(1) for s in parts], 1
    )
    in_d = np.stack(
        [((pts - 1e-3 * nrm) @ s.planes[:, :3].T - s.planes[:, 3]).max(1) for s in parts], 1
    )
    assert (out_d.min(1) > 0).mean() > 0.999 and (in_d.min(1) < 0).mean() > 0.999
    # No floor on the ground: the only downward faces are the eaves' soffits, up high
    down = np.abs(nrm[:, 2] + 1) < 1e-6
    assert down.any() and pts[down, 2].min() > 2.0
    path = write_gt_mesh(town, tmp_path / "gt_mesh.ply")
    v2, t2, o2 = read_labelled_ply(path)
    assert np.allclose(v2, v, atol=1e-5) and (t2 == t).all() and (o2 == owner).all()
    import open3d as o3d

    assert len(o3d.io.read_triangle_mesh(str(path)).triangles) == len(t)
