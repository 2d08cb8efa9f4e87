"""The town's ground-truth building surface: exact triangles of every building's visible skin.

Every building part (walls box, gabled roof prism, chimney, rooftop unit) is a convex solid given
as planes (``layout.Solid.planes``). Each solid's faces are convex polygons; a face keeps only
what lies outside the building's other parts (the wall tops under a gabled roof, the roof under
a rooftop unit and the unit's bottom, the part of a chimney inside the roof are hidden), cut
exactly as a union of convex pieces, and faces on the ground (z = 0) are dropped. The result is
the outer surface of each building, in the world frame of the cameras (metres, z up).

``write_gt_mesh(town, path)`` writes it as a binary little-endian PLY (float32 vertices, one
outward-wound triangle list); ``building_surface(town)`` returns the arrays. No randomness: the
town's other outputs do not change.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from sharpsplat.town import layout

GT_MESH_FILE = "gt_mesh.ply"
_EPS = 1e-7  # metres: a point this close to a plane counts as on it


def _face_polygons(planes: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Faces of the convex solid ``{x : n.x <= c}``: [(vertices [k, 3] counter-clockwise seen
    from outside, outward unit normal [3])] for every plane that bounds a face of positive area."""
    n, c = planes[:, :3], planes[:, 3]
    pts = []
    m = len(planes)
    for i in range(m):
        for j in range(i + 1, m):
            for k in range(j + 1, m):
                A = n[[i, j, k]]
                if abs(np.linalg.det(A)) < 1e-9:
                    continue
                x = np.linalg.solve(A, c[[i, j, k]])
                if (n @ x - c <= 1e-6).all():
                    pts.append(x)
    if not pts:
        return []
    verts = np.unique(np.round(np.array(pts), 9), axis=0)
    faces = []
    for i in range(m):
        on = verts[np.abs(verts @ n[i] - c[i]) < 1e-6]
        if len(on) < 3:
            continue
        poly = _sort_ccw(on, n[i])
        if _area(poly) > 1e-9:
            faces.append((poly, n[i] / np.linalg.norm(n[i])))
    return faces


def _basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(normal, a)
    u /= np.linalg.norm(u)
    return u, np.cross(normal, u)


def _sort_ccw(points: np.ndarray, normal: np.ndarray) -> np.ndarray:
    u, v = _basis(normal / np.linalg.norm(normal))
    d = points - points.mean(0)
    return points[np.argsort(np.arctan2(d @ v, d @ u))]


def _area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    cr = np.cross(poly[1:-1] - poly[0], poly[2:] - poly[0])
    return float(np.linalg.norm(cr.sum(0)) / 2)


def _clip(poly: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """The part of convex polygon ``poly`` [k, 3] where ``normal . x <= offset`` (Sutherland-
    Hodgman against one plane); points within _EPS of the plane count as inside."""
    if len(poly) == 0:
        return poly
    d = poly @ normal - offset
    inside = d <= _EPS
    if inside.all():
        return poly
    if not inside.any():
        return poly[:0]
    out = []
    k = len(poly)
    for a in range(k):
        b = (a + 1) % k
        if inside[a]:
            out.append(poly[a])
        if inside[a] != inside[b]:
            t = d[a] / (d[a] - d[b])
            out.append(poly[a] + t * (poly[b] - poly[a]))
    return np.array(out) if len(out) >= 3 else poly[:0]


def _subtract(poly: np.ndarray, planes: np.ndarray) -> list[np.ndarray]:
    """Convex pieces of ``poly`` minus the closed convex solid ``{n.x <= c}`` (exact: piece k is
    outside plane k and inside planes 0..k-1)."""
    pieces = []
    rest = poly
    for row in planes:
        n, c = row[:3], row[3]
        if len(rest) == 0:
            break
        outside = _clip(rest, -n, -c - 2 * _EPS)  # n.x >= c + 2 eps: strictly outside
        if len(outside) and _area(outside) > 1e-9:
            pieces.append(outside)
        rest = _clip(rest, n, c)
    return pieces


def _bounds_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    return bool((a.min(0) <= b.max(0) + 1e-6).all() and (b.min(0) <= a.max(0) + 1e-6).all())


def building_surface(town: layout.Town) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The visible outer surface of every building.

    Returns:
        vertices [V, 3] float64 (world metres), triangles [T, 3] int64 (counter-clockwise seen
        from outside, so the right-hand normal points out of the building) and the building
        index of each triangle [T].
    """
    parts = [s for s in town.solids if s.kind in layout.BUILDING_KINDS and s.planes is not None]
    verts: list[np.ndarray] = []
    tris: list[np.ndarray] = []
    owner: list[np.ndarray] = []
    count = 0
    for i, solid in enumerate(parts):
        others = [
            o
            for j, o in enumerate(parts)
            if j != i and o.owner == solid.owner and _bounds_overlap(o.corners, solid.corners)
        ]
        for poly, normal in _face_polygons(solid.planes):
            if normal[2] < -0.999 and np.abs(poly[:, 2]).max() < 1e-6:
                continue  # standing on the ground
            pieces = [poly]
            for o in others:
                pieces = [q for p in pieces for q in _subtract(p, o.planes)]
            for p in pieces:
                k = len(p)
                verts.append(p)
                fan = np.stack([np.zeros(k - 2, int), np.arange(1, k - 1), np.arange(2, k)], 1)
                tris.append(fan + count)
                owner.append(np.full(k - 2, solid.owner))
                count += k
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    return np.concatenate(verts), np.concatenate(tris).astype(np.int64), np.concatenate(owner)


def write_gt_mesh(town: layout.Town, path: str | os.PathLike) -> Path:
    """Writes :func:`building_surface` as a binary PLY (vertex x, y, z float32; face
    vertex_indices uchar/int; face building int) that Open3D, MeshLab and Blender read."""
    v, t, owner = building_surface(town)
    path = Path(path)
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        "comment sharpsplat town ground-truth building surface (world metres, z up)\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(t)}\nproperty list uchar int vertex_indices\n"
        "property int building\nend_header\n"
    )
    face = np.zeros(len(t), dtype=[("n", "u1"), ("i", "<i4", (3,)), ("b", "<i4")])
    face["n"], face["i"], face["b"] = 3, t, owner
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(v.astype("<f4").tobytes())
        f.write(face.tobytes())
    return path
