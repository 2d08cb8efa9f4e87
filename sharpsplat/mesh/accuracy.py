"""Mesh accuracy against a ground-truth surface: accuracy, completeness, Chamfer, F-score,
normal consistency, inside the buildings' footprints.

Distances are exact point-to-triangle distances (Open3D ``RaycastingScene``) from points
sampled uniformly by area (fixed seed) on one mesh to the other mesh:

- accuracy: predicted samples -> ground truth (mean, median);
- completeness: ground-truth samples -> prediction (mean, median);
- Chamfer: the mean of the two means;
- F-score at a threshold tau: 2 P R / (P + R) with precision P = share of predicted samples
  within tau of the ground truth and recall R = share of ground-truth samples within tau of
  the prediction;
- normal consistency: mean |n_sample . n_nearest triangle| over both directions.

Cropping (:class:`Crop`): a point counts only when its (x, y) lies inside a footprint polygon
grown by ``margin`` and its z between ``z_min`` and that footprint's top + ``margin``. Both the
predicted triangles (by centroid, before sampling) and both sample sets are cropped.

Both meshes are first put in a canonical order (`canonical_mesh`), so the samples, and so every
number, depend on the surfaces alone, not on the order a mesher stored them in (Open3D's
hashed TSDF fusion gives the same mesh in another order from run to run: accuracy moved by
~0.001-0.002 m with the triangles shuffled).

For the town (``town_ground_truth``) the footprints are the convex hulls of each building's
ground-truth triangles (walls, roof overhangs), ``z_min`` = 0.5 m keeps the ground out, and
the F-score thresholds are fractions (2, 5, 10 %) of the median building height.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sharpsplat.mesh.o3d import open3d

DEFAULT_SAMPLES = 200_000
DEFAULT_SEED = 0
THRESHOLD_FRACTIONS = (0.02, 0.05, 0.1)  # of the median building height
MARGIN_M = 1.0
Z_MIN_M = 0.5


def triangle_normals(v: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit normals [T, 3], areas [T]) of triangles ``t`` over vertices ``v``."""
    cr = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    norm = np.linalg.norm(cr, axis=1)
    return cr / np.maximum(norm, 1e-30)[:, None], norm / 2


def canonical_mesh(v: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same surface in an order that depends on it alone: vertices [V', 3] sorted
    lexicographically with duplicates merged, each triangle [T, 3] turned (keeping its
    orientation) to start at its lowest vertex, triangles sorted."""
    if len(v) == 0 or len(t) == 0:
        return np.asarray(v, np.float64).reshape(-1, 3), np.asarray(t, np.int64).reshape(-1, 3)
    uv, inv = np.unique(np.asarray(v, np.float64), axis=0, return_inverse=True)
    tt = inv.reshape(-1)[np.asarray(t, np.int64)]
    first = tt.argmin(1)[:, None]  # a cyclic turn keeps the winding (the normal's sign)
    tt = np.take_along_axis(tt, (first + np.arange(3)[None, :]) % 3, axis=1)
    return uv, tt[np.lexsort((tt[:, 2], tt[:, 1], tt[:, 0]))]


def sample_surface(
    v: np.ndarray, t: np.ndarray, n: int, seed: int = DEFAULT_SEED
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform by area on the triangles, and their triangle normals ([n, 3] each)."""
    normals, area = triangle_normals(v, t)
    if len(t) == 0 or area.sum() <= 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    rng = np.random.default_rng(seed)
    face = rng.choice(len(t), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    a, b, c = v[t[face, 0]], v[t[face, 1]], v[t[face, 2]]
    pts = (1 - s)[:, None] * a + (s * (1 - r2))[:, None] * b + (s * r2)[:, None] * c
    return pts, normals[face]


@dataclass
class Footprint:
    """A convex footprint: ``hull`` [k, 2] counter-clockwise (x, y), and its top z."""

    hull: np.ndarray
    top: float


@dataclass
class Crop:
    """Points kept by the metrics: inside a footprint grown by ``margin``, z in
    [z_min, footprint top + margin]."""

    footprints: list[Footprint]
    margin: float = MARGIN_M
    z_min: float = Z_MIN_M

    def mask(self, pts: np.ndarray) -> np.ndarray:
        """``pts`` [P, 3] -> [P] bool, inside some footprint's crop."""
        keep = np.zeros(len(pts), bool)
        x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
        for fp in self.footprints:
            h = fp.hull
            edge = np.roll(h, -1, axis=0) - h
            out_n = np.stack([edge[:, 1], -edge[:, 0]], 1)  # outward for counter-clockwise
            out_n /= np.linalg.norm(out_n, axis=1, keepdims=True)
            # The half-plane test runs only on points it could keep (the full test on every
            # point cost ~1 s per call for a 64x48 town): not kept yet, in the z range, and in
            # the hull's box grown by how far the grown half-planes reach past a corner.
            cand = ~keep & (z >= self.z_min) & (z <= fp.top + self.margin)
            reach = _corner_reach(out_n, self.margin)
            if reach is not None:
                lo, hi = h.min(0) - reach, h.max(0) + reach
                cand &= (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])
            idx = np.flatnonzero(cand)
            signed = np.einsum("pkj,kj->pk", pts[idx, None, :2] - h[None], out_n)
            keep[idx[signed.max(1) <= self.margin]] = True
        return keep

    def to_json(self) -> dict[str, Any]:
        return {"margin": self.margin, "z_min": self.z_min, "footprints": len(self.footprints)}


def _corner_reach(out_n: np.ndarray, margin: float) -> float | None:
    """How far beyond its convex polygon (unit outward edge normals ``out_n`` [k, 2]) the
    region {p : n_k . (p - h_k) <= margin for all k} reaches: a corner whose normals turn by
    phi moves out by margin / cos(phi / 2). None when that is unbounded or not finite."""
    if margin <= 0:
        return 0.0  # the region lies inside the polygon
    cos_turn = np.sum(out_n * np.roll(out_n, 1, axis=0), axis=1)
    cos_half = np.sqrt(np.clip((1.0 + cos_turn) / 2.0, 0.0, 1.0))
    c = float(cos_half.min()) if len(cos_half) else 0.0
    if not (math.isfinite(c) and c > 1e-6):
        return None
    return margin / c * (1 + 1e-6) + 1e-9  # slack for rounding: a candidate too many is fine


def footprints_from_groups(v: np.ndarray, t: np.ndarray, group: np.ndarray) -> list[Footprint]:
    """One convex footprint per triangle group (a building): the hull of its vertices' (x, y)."""
    from scipy.spatial import ConvexHull

    out = []
    for g in np.unique(group):
        pts = v[np.unique(t[group == g])]
        hull = ConvexHull(pts[:, :2])
        out.append(Footprint(pts[hull.vertices, :2], float(pts[:, 2].max())))
    return out


class _Closest:
    """Exact closest points on a triangle mesh (Open3D RaycastingScene, float32)."""

    def __init__(self, v: np.ndarray, t: np.ndarray):
        o3d = open3d()

        self.origin = v.mean(0) if len(v) else np.zeros(3)  # float32 precision near the data
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor((v - self.origin).astype(np.float32)),
            o3d.core.Tensor(t.astype(np.uint32)),
        )
        self.normals = triangle_normals(v, t)[0]

    def query(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance [N], normal of the nearest triangle [N, 3])."""
        o3d = open3d()

        if len(pts) == 0:
            return np.zeros(0), np.zeros((0, 3))
        q = o3d.core.Tensor((pts - self.origin).astype(np.float32))
        ans = self.scene.compute_closest_points(q)
        cp = ans["points"].numpy().astype(np.float64)
        ids = ans["primitive_ids"].numpy().astype(np.int64)
        return np.linalg.norm(cp - (pts - self.origin), axis=1), self.normals[ids]


def _stats(d: np.ndarray) -> tuple[float, float]:
    if len(d) == 0:
        return math.nan, math.nan
    return float(d.mean()), float(np.median(d))


def mesh_metrics(
    pred: tuple[np.ndarray, np.ndarray],
    gt: tuple[np.ndarray, np.ndarray],
    *,
    thresholds: tuple[float, ...],
    crop: Crop | None = None,
    samples: int = DEFAULT_SAMPLES,
    seed: int = DEFAULT_SEED,
) -> dict[str, Any]:
    """Accuracy, completeness, Chamfer, F-scores and normal consistency of ``pred`` against
    ``gt`` (each ``(vertices [V, 3], triangles [T, 3])``), optionally inside ``crop``.

    Returns a dict: accuracy_mean/median, completeness_mean/median, chamfer, normal_consistency
    (+ _accuracy / _completeness), fscore/precision/recall per threshold (keys by tau, e.g.
    ``"fscore@0.25"``), thresholds, samples_pred/samples_gt (after cropping) and the crop.
    """
    pv, pt = canonical_mesh(*pred)
    gv, gtri = canonical_mesh(*gt)
    if crop is not None and len(pt):
        pt = pt[crop.mask(pv[pt].mean(1))]
    g_pts, g_nrm = sample_surface(gv, gtri, samples, seed)
    if crop is not None:
        k = crop.mask(g_pts)
        g_pts, g_nrm = g_pts[k], g_nrm[k]
    if len(g_pts) == 0:
        raise ValueError("no ground-truth surface inside the crop")
    out: dict[str, Any] = {}
    if len(pt) == 0:
        p_pts, p_nrm = np.zeros((0, 3)), np.zeros((0, 3))
        d_acc, n_acc = np.zeros(0), np.zeros((0, 3))
        d_comp, n_comp = np.full(len(g_pts), math.inf), np.zeros((len(g_pts), 3))
    else:
        p_pts, p_nrm = sample_surface(pv, pt, samples, seed + 1)
        if crop is not None:
            k = crop.mask(p_pts)
            p_pts, p_nrm = p_pts[k], p_nrm[k]
        d_acc, n_acc = _Closest(gv, gtri).query(p_pts)
        d_comp, n_comp = _Closest(pv, pt).query(g_pts)
    out["accuracy_mean"], out["accuracy_median"] = _stats(d_acc)
    out["completeness_mean"], out["completeness_median"] = _stats(d_comp)
    out["chamfer"] = 0.5 * (out["accuracy_mean"] + out["completeness_mean"])
    nc_a = np.abs((p_nrm * n_acc).sum(1))
    nc_c = np.abs((g_nrm * n_comp).sum(1))
    out["normal_consistency_accuracy"] = float(nc_a.mean()) if len(nc_a) else math.nan
    out["normal_consistency_completeness"] = float(nc_c.mean()) if len(p_pts) else math.nan
    out["normal_consistency"] = 0.5 * (
        out["normal_consistency_accuracy"] + out["normal_consistency_completeness"]
    )
    for tau in thresholds:
        p = float((d_acc < tau).mean()) if len(d_acc) else 0.0
        r = float((d_comp < tau).mean())
        key = f"{tau:.4g}"
        out[f"precision@{key}"], out[f"recall@{key}"] = p, r
        out[f"fscore@{key}"] = 2 * p * r / (p + r) if p + r > 0 else 0.0
    out["thresholds"] = list(map(float, thresholds))
    out["samples_pred"], out["samples_gt"] = int(len(p_pts)), int(len(g_pts))
    out["crop"] = crop.to_json() if crop is not None else None
    return out


# --------------------------------------------------------------------------- the town's truth


@dataclass
class GroundTruth:
    """A ground-truth surface with its crop and F-score thresholds."""

    vertices: np.ndarray
    triangles: np.ndarray
    crop: Crop
    thresholds: tuple[float, ...]
    height_scale: float
    source: str
    info: dict[str, Any] = field(default_factory=dict)


def read_labelled_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, triangles, building per triangle) of a town ``gt_mesh.ply``."""
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header\n")
    header = raw[:end].decode("ascii").splitlines()
    nv = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
    nf = int(next(h for h in header if h.startswith("element face")).split()[-1])
    if "property int building" not in header or "property float x" not in header:
        raise ValueError(f"{path} is not a town ground-truth mesh (sharpsplat town)")
    body = raw[end + len(b"end_header\n") :]
    v = np.frombuffer(body, "<f4", nv * 3).reshape(nv, 3).astype(np.float64)
    face = np.frombuffer(body, [("n", "u1"), ("i", "<i4", (3,)), ("b", "<i4")], nf, offset=nv * 12)
    return v, face["i"].astype(np.int64), face["b"].astype(np.int64)


def town_ground_truth(data: str | os.PathLike) -> GroundTruth:
    """The building surfaces of a town dataset: ``DATA/gt_mesh.ply``, or (a town generated
    before that file existed) rebuilt from ``DATA/town.json``'s parameters.

    Raises FileNotFoundError when ``data`` is no town dataset.
    """
    data = Path(data)
    gt_path = data / "gt_mesh.ply"
    if gt_path.is_file():
        v, t, group = read_labelled_ply(gt_path)
        source = str(gt_path)
    elif (data / "town.json").is_file():
        from sharpsplat.town.layout import build_town
        from sharpsplat.town.surface import building_surface

        p = json.loads((data / "town.json").read_text())["params"]
        town = build_town(
            int(p["seed"]),
            num_buildings=int(p["num_buildings"]),
            num_trees=int(p["num_trees"]),
            num_cars=int(p["num_cars"]),
        )
        v, t, group = building_surface(town)
        source = f"{data / 'town.json'} (rebuilt)"
    else:
        raise FileNotFoundError(
            f"{data} has no ground-truth surface (gt_mesh.ply, written by `sharpsplat town`)"
        )
    if len(t) == 0:
        raise ValueError(f"{source}: the town has no buildings to compare against")
    fps = footprints_from_groups(v, t, group)
    h = float(np.median([fp.top for fp in fps]))
    taus = tuple(round(f * h, 3) for f in THRESHOLD_FRACTIONS)
    info = {"height_scale": h, "threshold_fractions": list(THRESHOLD_FRACTIONS)}
    return GroundTruth(v, t, Crop(fps), taus, h, source, info)


def evaluate_mesh(
    mesh: str | os.PathLike,
    data: str | os.PathLike,
    *,
    samples: int = DEFAULT_SAMPLES,
    seed: int = DEFAULT_SEED,
    out: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Scores a mesh file against the town dataset ``data``'s building surfaces.

    A mesh georeferenced by ``sharpsplat mesh`` (its ``.json`` sidecar holds ``model_to_crs``)
    is brought back to the dataset's frame first. Writes ``out`` (JSON) when given.
    """
    from sharpsplat.atomic import atomic_write_text
    from sharpsplat.mesh.io import read_mesh

    v, t = read_mesh(mesh)
    side = Path(mesh).with_suffix(".json")
    georef = None
    if side.is_file():
        try:
            georef = (json.loads(side.read_text()).get("georeference") or {}).get("model_to_crs")
        except (json.JSONDecodeError, AttributeError):
            georef = None
    if georef is not None:
        M = np.asarray(georef, np.float64)
        v = (v - M[:3, 3]) @ np.linalg.inv(M[:3, :3]).T
    gt = town_ground_truth(data)
    res = mesh_metrics((v, t), (gt.vertices, gt.triangles), thresholds=gt.thresholds,
                       crop=gt.crop, samples=samples, seed=seed)  # fmt: skip
    res["ground_truth"] = gt.source
    res["mesh"] = str(mesh)
    res.update(gt.info)
    res["undid_georeference"] = georef is not None
    if out is not None:
        safe = {k: (None if isinstance(x, float) and not math.isfinite(x) else x)
                for k, x in res.items()}  # fmt: skip
        atomic_write_text(Path(out), json.dumps(safe, indent=1) + "\n")
    return res
