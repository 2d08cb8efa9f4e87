"""Numpy ray caster for the procedural town: supersampled images, exact masks, depth.

Every pixel is split into ``s x s`` strata with one jittered ray each (stratified sampling, so
edges are anti-aliased). A ray is tested only against the solids whose projected bounding box
covers it (each solid touches a small rectangle of the sample grid), which keeps a 320x240 view
at 3x3 samples well under a second. Textures are procedural functions of the hit point in the
surface's own coordinates (a facade's (u, v) in metres, a roof's ridge/slope coordinates), so
they are consistent across views like real surfaces. Sun shadows come from a shadow map cast
once per town along the sun direction with the same ray caster.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sharpsplat.town import layout as tl

_HORIZON = np.array([0.80, 0.86, 0.93], np.float32)
_ZENITH = np.array([0.36, 0.56, 0.86], np.float32)
_HAZE_M = 700.0  # atmospheric extinction distance (metres): distant ground fades to horizon


# --------------------------------------------------------------------------- hashing / noise
def _hash(seed: int, *ints: np.ndarray) -> np.ndarray:
    """Deterministic per-lattice-point random numbers in [0, 1), shape of the broadcast ints."""
    h = np.uint32((seed * 0x9E3779B1 + 0x7F4A7C15) & 0xFFFFFFFF)
    with np.errstate(over="ignore"):
        for k, v in enumerate(ints):
            v = np.asarray(v).astype(np.int64).astype(np.uint32)
            h = h ^ (v * np.uint32(0x85EBCA6B + 0x3C6EF372 * k & 0xFFFFFFFF))
            h = (h ^ (h >> np.uint32(13))) * np.uint32(0xC2B2AE35)
            h = h ^ (h >> np.uint32(16))
    return (h >> np.uint32(8)).astype(np.float32) / np.float32(1 << 24)


def _smooth(f: np.ndarray) -> np.ndarray:
    return f * f * (3 - 2 * f)


def value_noise2(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1) on a unit lattice; x, y: [M] float."""
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = _smooth(x - ix), _smooth(y - iy)
    a, b = _hash(seed, ix, iy), _hash(seed, ix + 1, iy)
    c, d = _hash(seed, ix, iy + 1), _hash(seed, ix + 1, iy + 1)
    return (a + (b - a) * fx) * (1 - fy) + (c + (d - c) * fx) * fy


def value_noise3(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1) on a unit lattice; p: [M, 3] float."""
    i = np.floor(p)
    f = _smooth(p - i)
    out = np.zeros(len(p), np.float32)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = (
                    (f[:, 0] if dx else 1 - f[:, 0])
                    * (f[:, 1] if dy else 1 - f[:, 1])
                    * (f[:, 2] if dz else 1 - f[:, 2])
                )
                out += w * _hash(seed, i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz)
    return out


def fbm2(x: np.ndarray, y: np.ndarray, seed: int, octaves: int = 3) -> np.ndarray:
    """Fractal value noise in about [0, 1)."""
    acc, amp, tot = np.zeros_like(x, np.float32), 1.0, 0.0
    for o in range(octaves):
        acc += amp * value_noise2(x * 2**o, y * 2**o, seed + 17 * o)
        tot += amp
        amp *= 0.5
    return acc / tot


# --------------------------------------------------------------------------- ray casting
def _dot3(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """a [..., 3] . v [3] -> [...]; written out because BLAS matvec on [M, 3] is slow and
    spawns threads for no gain."""
    return a[..., 0] * v[0] + a[..., 1] * v[1] + a[..., 2] * v[2]


@dataclass
class RayGrid:
    """Rays on an [Hs, Ws] sample grid.

    origins: [3] (pinhole) or [Hs, Ws, 3] (orthographic); dirs: [Hs, Ws, 3] float32, scaled so
    the ray parameter t is the camera z-depth (pinhole) or the distance (orthographic).
    ``project(points [M, 3]) -> (cols, rows)`` maps world points to sample-grid coordinates, or
    returns None when some point lies behind the camera (then the whole grid is tested).
    """

    origins: np.ndarray
    dirs: np.ndarray
    project: object


def camera_dirs(
    K: np.ndarray, width: int, height: int, s: int, rng: np.random.Generator
) -> np.ndarray:
    """[H*s, W*s, 3] float32 camera-space ray directions (z = 1), stratified and jittered:
    sample (r, c) sits at pixel coordinates ((c + jx) / s, (r + jy) / s), jx, jy ~ U[0, 1),
    pixel centres at (i + 0.5) as in COLMAP. Computed once and shared by all views."""
    hs, ws = height * s, width * s
    jit = rng.random((2, hs, ws), dtype=np.float32)
    xs = (np.arange(ws, dtype=np.float32)[None, :] + jit[0]) / s
    ys = (np.arange(hs, dtype=np.float32)[:, None] + jit[1]) / s
    return np.stack(
        [(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1
    ).astype(np.float32)


def pinhole_rays(
    viewmat: np.ndarray, K: np.ndarray, cam: np.ndarray, s: int, row0: int = 0
) -> RayGrid:
    """World rays of a pinhole view from camera-space directions ``cam`` ([Hs, Ws, 3]), a band
    of the full sample grid that starts at sample row ``row0``."""
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    center = -R.T @ t
    hs, ws = cam.shape[:2]
    Rf = R.astype(np.float32)
    # world dir = R^T cam, written out (numpy's matmul with a 3-wide inner dim is slow here).
    dirs = cam[..., 0:1] * Rf[0] + cam[..., 1:2] * Rf[1] + cam[..., 2:3] * Rf[2]

    def project(pts: np.ndarray):
        pc = pts @ R.T + t
        if (pc[:, 2] <= 0.05).any():
            return None
        return (K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]) * s, (
            K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
        ) * s - row0

    return RayGrid(center.astype(np.float32), dirs, project)


def _intersect_convex(o: np.ndarray, d: np.ndarray, planes: np.ndarray):
    """Ray / convex polyhedron. o: [3] or [h, w, 3], d: [h, w, 3], planes: [P, 4] (n.x <= c).
    Returns t_enter [h, w] (inf on miss) and the entry face index [h, w]."""
    n, c = planes[:, :3].astype(np.float32), planes[:, 3].astype(np.float32)
    denom = np.stack([_dot3(d, nk) for nk in n], -1)
    num = c - (o @ n.T if o.ndim == 1 else np.stack([_dot3(o, nk) for nk in n], -1))
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = num / denom
    t_in_all = np.where(denom < 0, tt, -np.inf)
    face = t_in_all.argmax(-1)
    t_in = np.take_along_axis(t_in_all, face[..., None], -1)[..., 0]
    t_out = np.where(denom > 0, tt, np.inf).min(-1)
    outside_parallel = ((denom == 0) & (num < 0)).any(-1)
    hit = (t_in <= t_out) & (t_in > 1e-4) & ~outside_parallel
    return np.where(hit, t_in, np.inf), face


def _intersect_ellipsoid(o: np.ndarray, d: np.ndarray, center: np.ndarray, radii: np.ndarray):
    inv = (1.0 / radii).astype(np.float32)
    oo = (o - center.astype(np.float32)) * inv
    dd = d * inv
    a = (dd * dd).sum(-1)
    b = (oo * dd).sum(-1)
    c = (oo * oo).sum(-1) - 1.0
    disc = b * b - a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(np.maximum(disc, 0))) / a
    return np.where((disc >= 0) & (t > 1e-4), t, np.inf)


def cast(solids: list[tl.Solid], rays: RayGrid, ground: bool = True):
    """Nearest hit per ray.

    Returns:
        t: [Hs, Ws] float32 ray parameter (inf = sky / nothing),
        oid: [Hs, Ws] int32: -1 nothing, 0 ground, i + 1 = solids[i],
        face: [Hs, Ws] int8 entry face of convex solids.
    """
    hs, ws = rays.dirs.shape[:2]
    d = rays.dirs
    t = np.full((hs, ws), np.inf, np.float32)
    oid = np.full((hs, ws), -1, np.int32)
    face = np.zeros((hs, ws), np.int8)
    if ground:
        oz = rays.origins[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            tg = -oz / d[..., 2]
        g = (d[..., 2] < 0) & (tg > 0)
        t[g] = tg[g] if np.ndim(tg) == 2 else tg
        oid[g] = 0
    for i, sd in enumerate(solids):
        proj = rays.project(sd.corners)
        if proj is None:
            r0, r1, c0, c1 = 0, hs, 0, ws
        else:
            cols, rows = proj
            c0, c1 = max(int(np.floor(cols.min())) - 1, 0), min(int(np.ceil(cols.max())) + 1, ws)
            r0, r1 = max(int(np.floor(rows.min())) - 1, 0), min(int(np.ceil(rows.max())) + 1, hs)
            if c0 >= c1 or r0 >= r1:
                continue
        dd = d[r0:r1, c0:c1]
        oo = rays.origins if rays.origins.ndim == 1 else rays.origins[r0:r1, c0:c1]
        if sd.planes is not None:
            ti, fi = _intersect_convex(oo, dd, sd.planes)
        else:
            ti, fi = _intersect_ellipsoid(oo, dd, sd.center, sd.radii), 0
        sub_t = t[r0:r1, c0:c1]
        closer = ti < sub_t
        if not closer.any():
            continue
        sub_t[closer] = ti[closer]
        oid[r0:r1, c0:c1][closer] = i + 1
        if sd.planes is not None:
            face[r0:r1, c0:c1][closer] = fi[closer]
    return t, oid, face


# --------------------------------------------------------------------------- shadow map
@dataclass
class ShadowMap:
    """Orthographic depth map along the sun direction: ``depth[r, c]`` = distance from the map
    plane (at ``dist`` along the sun from the origin) to the first occluder."""

    sun: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    a0: float
    b0: float
    texel: float
    dist: float
    depth: np.ndarray

    def visibility(self, p: np.ndarray, n_dot_l: np.ndarray) -> np.ndarray:
        """[M] float32 sun visibility (0 or 1) for points p [M, 3]; nearest texel (the
        supersampling of the views already softens shadow edges)."""
        c = ((_dot3(p, self.e1) - self.a0) / self.texel).astype(np.int64)
        r = ((_dot3(p, self.e2) - self.b0) / self.texel).astype(np.int64)
        dp = self.dist - _dot3(p, self.sun)
        # Slope-scaled bias against self-shadowing on lit faces.
        bias = 0.06 + 0.05 / np.maximum(n_dot_l, 0.15)
        h, w = self.depth.shape
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        occ = self.depth[np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)]
        return ((occ >= dp - bias) | ~inside).astype(np.float32)


def shadow_map(town: tl.Town, texel: float = 0.08) -> ShadowMap:
    sun = town.sun.astype(np.float64)
    e1 = np.cross(sun, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(sun, e1)
    pts = np.concatenate([s.corners for s in town.solids]) if town.solids else np.zeros((1, 3))
    a, b = pts @ e1, pts @ e2
    a0, b0 = a.min() - 1, b.min() - 1
    ws = int(np.ceil((a.max() + 1 - a0) / texel))
    hs = int(np.ceil((b.max() + 1 - b0) / texel))
    dist = 1000.0
    ca = a0 + (np.arange(ws) + 0.5) * texel
    cb = b0 + (np.arange(hs) + 0.5) * texel
    origins = (ca[None, :, None] * e1 + cb[:, None, None] * e2 + dist * sun).astype(np.float32)
    dirs = np.broadcast_to(-sun.astype(np.float32), (hs, ws, 3))

    def project(p: np.ndarray):
        return (p @ e1 - a0) / texel, (p @ e2 - b0) / texel

    t, _, _ = cast(town.solids, RayGrid(origins, dirs, project), ground=False)
    f32 = np.float32
    return ShadowMap(sun.astype(f32), e1.astype(f32), e2.astype(f32), float(a0), float(b0), texel,
                     dist, t)  # fmt: skip


# --------------------------------------------------------------------------- object tables
class Tables:
    """Per-solid and per-building parameters as arrays, so shading gathers them per sample."""

    def __init__(self, town: tl.Town):
        ss = town.solids
        n = len(ss) + 1  # index 0 = ground
        self.kind = np.zeros(n, np.int32)
        self.owner = np.full(n, -1, np.int32)
        self.origin = np.zeros((n, 3), np.float32)
        self.cos = np.ones(n, np.float32)
        self.sin = np.zeros(n, np.float32)
        self.size = np.zeros((n, 3), np.float32)
        self.rgb = np.zeros((n, 3), np.float32)
        self.normals = np.zeros((n, 6, 3), np.float32)
        for i, s in enumerate(ss, start=1):
            self.kind[i], self.owner[i] = s.kind, s.owner
            self.origin[i], self.size[i], self.rgb[i] = s.origin, s.size, s.rgb
            self.cos[i], self.sin[i] = np.cos(s.yaw), np.sin(s.yaw)
            if s.planes is not None:
                self.normals[i, : len(s.planes)] = s.planes[:, :3]
        bs = town.buildings
        nb = max(len(bs), 1)

        def col(attr, dtype=np.float32):
            out = np.zeros((nb,) + np.shape(getattr(bs[0], attr)) if bs else (nb,), dtype)
            for b in bs:
                out[b.index] = getattr(b, attr)
            return out

        if bs:
            self.b = {
                a: col(a)
                for a in (
                    "w", "d", "height", "floor_h", "ridge", "overhang", "win_spacing", "win_w",
                    "win_h", "sill", "wall_rgb", "band_rgb", "frame_rgb", "glass_rgb", "roof_rgb",
                )
            }  # fmt: skip
            self.b["floors"] = col("floors", np.int32)
            self.b["style"] = col("style", np.int32)
            self.b["door_face"] = col("door_face", np.int32)
        else:
            self.b = {}
        self.is_building = np.isin(self.kind, tl.BUILDING_KINDS)
        self.is_building[0] = False


def _local(tb: Tables, oid: np.ndarray, p: np.ndarray) -> np.ndarray:
    """World points [M, 3] -> local frame of their solid (rotation about z by -yaw)."""
    q = p - tb.origin[oid]
    c, s = tb.cos[oid], tb.sin[oid]
    return np.stack([c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1], q[:, 2]], 1)


def _lerp(a: np.ndarray, b: np.ndarray, m: np.ndarray) -> np.ndarray:
    return np.where(m[:, None], b, a)


# --------------------------------------------------------------------------- materials
def _facade(tb: Tables, bi: np.ndarray, face: np.ndarray, lx, ly, z, seed: int) -> np.ndarray:
    """Facade colour [M, 3] of building ``bi`` on wall ``face`` (0..3) at local (lx, ly, z);
    each facade style is evaluated only on its own samples."""
    out = np.empty((len(bi), 3), np.float32)
    style = tb.b["style"][bi]
    for k, fn in (
        (tl.STYLE_PUNCHED, _punched),
        (tl.STYLE_CURTAIN, _curtain),
        (tl.STYLE_RIBBON, _ribbon),
    ):
        m = style == k
        if m.any():
            out[m] = fn(_FacadeCoords(tb, bi[m], face[m], lx[m], ly[m], z[m], seed))
    return out


class _FacadeCoords:
    """Per-sample facade coordinates and the building's parameters, gathered once.

    u runs along the wall (metres from its left corner seen from outside), v = height (m);
    (col, fl) index the window grid cell, (fu, fv) the offset inside it."""

    def __init__(self, tb: Tables, bi, face, lx, ly, z, seed: int):
        B = tb.b
        w, d = B["w"][bi], B["d"][bi]
        self.u = np.select(
            [face == 0, face == 1, face == 2], [ly + d / 2, d / 2 - ly, w / 2 - lx], lx + w / 2
        )
        self.L = np.where(face < 2, d, w)
        self.v = z
        self.bi, self.face, self.seed = bi, face, seed
        self.door = face == B["door_face"][bi]
        for k in ("win_spacing", "win_w", "win_h", "sill", "floor_h", "floors", "height"):
            setattr(self, k, B[k][bi])
        for k in ("wall_rgb", "band_rgb", "frame_rgb", "glass_rgb"):
            setattr(self, k[:-4], B[k][bi])
        sp = self.win_spacing
        self.ncol = np.maximum(np.floor((self.L - 0.8) / sp), 1)
        uu = self.u - (self.L - self.ncol * sp) / 2
        self.col = np.floor(uu / sp)
        self.fu = uu - (self.col + 0.5) * sp
        self.fl = np.floor(self.v / self.floor_h)
        self.fv = self.v - self.fl * self.floor_h
        self.rnd = _hash(seed + 101, bi, face, self.col, self.fl)
        noise = value_noise2(self.u * 0.7, self.v * 0.7, seed + 3)
        self.base = self.wall * (0.93 + 0.07 * noise)[:, None]
        self.base[self.v < 0.45] = self.wall[self.v < 0.45] * 0.62  # plinth


_FRAME_W = 0.09  # window frame width, metres


def _punched(c: _FacadeCoords) -> np.ndarray:
    """Plaster/brick wall with framed windows (mullion + transom, sill ledge), floor bands, a
    cornice, a plinth and a door in the middle bay of the street side."""
    fw, fu, fv, v = _FRAME_W, c.fu, c.fv, c.v
    ww, wh, sill = c.win_w, c.win_h, c.sill
    in_grid = (c.col >= 0) & (c.col < c.ncol) & (c.fl < c.floors) & (v < c.height - 0.25)
    door_cell = c.door & (c.fl == 0) & (c.col == np.floor(c.ncol / 2))
    cell = in_grid & ~door_cell
    afu = np.abs(fu)
    win = cell & (afu < ww / 2) & (fv > sill) & (fv < sill + wh)
    frm = cell & (afu < ww / 2 + fw) & (fv > sill - fw) & (fv < sill + wh + fw)
    ledge = cell & (afu < ww / 2 + 0.16) & (fv > sill - 0.2) & (fv <= sill - fw)
    mull = win & ((afu < 0.035) | (np.abs(fv - sill - 0.64 * wh) < 0.035))
    g = c.glass * (0.75 + 0.5 * c.rnd)[:, None]
    curtain = win & (c.rnd > 0.78) & (fv > sill + 0.45 * wh)
    g[curtain] = np.array([0.78, 0.74, 0.64], np.float32) * 0.8
    door = door_cell & (afu < 0.6) & (v < 2.25)
    door_frm = door_cell & (afu < 0.6 + fw) & (v < 2.25 + fw) & ~door
    fh = c.floor_h
    bands = ((np.abs(v - np.round(v / fh) * fh) < 0.12) & (v > 1) & (v < c.height - 0.4)) | (
        v > c.height - 0.35
    )
    out = c.base
    out[bands] = c.band[bands]
    out[ledge] = c.band[ledge] * 0.95
    out[frm] = c.frame[frm]
    pane = win & ~mull
    out[pane] = g[pane]
    out[win & mull] = c.frame[win & mull]
    out[door_frm] = c.frame[door_frm] * 0.9
    if door.any():
        grain = 0.9 + 0.2 * value_noise2(c.u[door] * 8, v[door], c.seed)
        out[door] = np.array([0.36, 0.22, 0.12], np.float32) * grain[:, None]
    return out


def _curtain(c: _FacadeCoords) -> np.ndarray:
    """Glass curtain wall (towers): panels, mullions, spandrel bands, a lobby entrance."""
    sp, v, fv = c.win_spacing, c.v, c.fv
    fu2 = np.mod(c.u, sp) - sp / 2
    panel = (c.fl < c.floors) & (v < c.height - 0.5)
    spandrel = panel & (fv < 0.75)
    mullion = panel & ((np.abs(fu2) > sp / 2 - 0.07) | (np.abs(fv - 0.75) < 0.06))
    tint = 0.85 + 0.3 * _hash(c.seed + 7, c.bi, c.face, np.floor(c.u / sp), c.fl)
    lobby = c.door & (np.abs(c.u - c.L / 2) < 2.2) & (v < 2.8)
    out = c.base
    out[panel] = (c.glass * tint[:, None])[panel]
    out[spandrel] = c.wall[spandrel] * 0.8
    out[mullion] = c.frame[mullion]
    out[lobby] = (0.10, 0.12, 0.14)
    lf = lobby & (np.abs(fu2) > sp / 2 - 0.08)
    out[lf] = c.frame[lf]
    top = v > c.height - 0.5
    out[top] = c.wall[top]
    return out


def _ribbon(c: _FacadeCoords) -> np.ndarray:
    """Commercial hall: ribbon windows per floor over cladding with vertical grooves, a roller
    door on the street side."""
    fw, sp, u, v, fv, L = _FRAME_W, c.win_spacing, c.u, c.v, c.fv, c.L
    wh, sill = c.win_h, c.sill
    out = c.base
    out[np.mod(u, 0.5) < 0.06] *= 0.88  # cladding grooves
    storey = c.fl < c.floors
    ribbon = storey & (fv > sill) & (fv < sill + wh) & (u > 0.8) & (u < L - 0.8)
    rframe = storey & (fv > sill - fw) & (fv < sill + wh + fw) & (u > 0.7) & (u < L - 0.7)
    rmull = ribbon & (np.abs(np.mod(u, sp) - sp / 2) < 0.05)
    roller = c.door & (np.abs(u - L / 2) < 2.2) & (v < 3.6)
    out[rframe] = c.frame[rframe]
    pane = ribbon & ~rmull
    out[pane] = (c.glass * (0.8 + 0.4 * c.rnd)[:, None])[pane]
    out[rmull] = c.frame[rmull]
    slats = 0.86 + 0.14 * (np.mod(v[roller], 0.18) > 0.03)
    out[roller] = np.array([0.64, 0.65, 0.66], np.float32) * slats[:, None]
    top = v > c.height - 0.4
    out[top] = c.band[top]
    return out


def _flat_roof(tb: Tables, bi, lx, ly, seed) -> np.ndarray:
    B = tb.b
    w, d = B["w"][bi], B["d"][bi]
    edge = np.minimum(w / 2 - np.abs(lx), d / 2 - np.abs(ly))
    n = fbm2(lx * 1.5, ly * 1.5, seed + 11, 2)
    out = B["roof_rgb"][bi] * (0.85 + 0.3 * n)[:, None]
    seams = np.mod(lx, 2.0) < 0.06
    out = np.where(seams[:, None], out * 0.85, out)
    out = np.where((edge < 0.35)[:, None], np.array([0.80, 0.79, 0.76], np.float32), out)
    out = np.where(((edge >= 0.35) & (edge < 0.45))[:, None], out * 0.6, out)
    return out


def _gable_roof(tb: Tables, bi, face, lx, ly, z, seed) -> np.ndarray:
    B = tb.b
    w, d, o = B["w"][bi], B["d"][bi], B["overhang"][bi]
    roof = B["roof_rgb"][bi]
    ay = np.abs(ly)
    row = np.floor(ay / 0.42)
    fr = ay / 0.42 - row
    colf = (lx + 0.5 * np.mod(row, 2) * 0.32) / 0.32
    cidx = np.floor(colf)
    tile = 0.84 + 0.3 * _hash(seed + 23, bi, row, cidx, face)
    shade = np.where(fr > 0.82, 0.62, 1.0) * np.where(colf - cidx < 0.08, 0.85, 1.0)
    out = roof * (tile * shade)[:, None]
    out = np.where((ay < 0.2)[:, None], roof * 0.62, out)  # ridge cap
    out = np.where((ay > d / 2 + o - 0.12)[:, None], np.array([0.58, 0.58, 0.6], np.float32), out)
    out = np.where((np.abs(lx) > w / 2 + o - 0.12)[:, None], roof * 0.55, out)  # verge board
    # Gable ends (faces 0, 1) carry the facade material; the soffit (4) is shaded wall.
    ends = face < 2
    if ends.any():
        fac = _facade(tb, bi[ends], face[ends], lx[ends], ly[ends], z[ends], seed)
        out[ends] = fac
    out = np.where((face == 4)[:, None], B["wall_rgb"][bi] * 0.55, out)
    return out


def _ground(x: np.ndarray, y: np.ndarray, seed: int, half: float) -> np.ndarray:
    """Ground albedo [M, 3] at world (x, y) [M]: grass, fields, asphalt with markings,
    sidewalks. Each texture is evaluated only where it applies (the ground is most samples)."""
    ax, ay = np.abs(x), np.abs(y)
    out = np.empty((len(x), 3), np.float32)
    dist = np.minimum(ax, ay)  # distance to the nearest road centre line
    road = dist < tl.ROAD_HALF
    side = ~road & (dist < tl.SIDEWALK_OUT)
    green = ~road & ~side
    if green.any():
        gx, gy = x[green], y[green]
        n = fbm2(gx * 0.35, gy * 0.35, seed + 1, 2)
        grass = np.array([0.30, 0.44, 0.17], np.float32) * (0.78 + 0.45 * n)[:, None]
        # Fields outside the town: 25 m parcels of different crops.
        far = (np.abs(gx) > half + 10) | (np.abs(gy) > half + 10)
        pid = _hash(seed + 5, np.floor(gx / 25), np.floor(gy / 25))
        crops = np.array(
            [[0.36, 0.48, 0.18], [0.55, 0.50, 0.28], [0.28, 0.38, 0.16], [0.46, 0.42, 0.26]],
            np.float32,
        )
        field = crops[np.minimum((pid * 4).astype(np.int64), 3)] * (0.85 + 0.3 * n)[:, None]
        out[green] = np.where(far[:, None], field, grass)
    if side.any():
        sx, sy, sd = x[side], y[side], dist[side]
        slab = _hash(seed + 13, np.floor(sx), np.floor(sy))  # 1 m paving slabs
        pave = np.array([0.66, 0.65, 0.62], np.float32) * (0.93 + 0.1 * slab)[:, None]
        joints = (np.mod(sx, 1.0) < 0.05) | (np.mod(sy, 1.0) < 0.05)
        pave = np.where(joints[:, None], pave * 0.85, pave)
        curb = sd < tl.ROAD_HALF + 0.18
        out[side] = np.where(curb[:, None], np.array([0.80, 0.80, 0.78], np.float32), pave)
    if road.any():
        rx, ry = x[road], y[road]
        arx, ary = np.abs(rx), np.abs(ry)
        asph = np.array([0.24, 0.24, 0.25], np.float32)
        col = asph * (0.85 + 0.3 * value_noise2(rx * 2, ry * 2, seed + 9))[:, None]
        # Markings. on_x: on the road along x (|y| small), outside the crossing.
        on_x = arx > tl.SIDEWALK_OUT
        on_y = ary > tl.SIDEWALK_OUT
        dash_x = on_x & (ary < 0.08) & (np.mod(rx, 6.0) < 3.0) & (arx > 11)
        dash_y = on_y & (arx < 0.08) & (np.mod(ry, 6.0) < 3.0) & (ary > 11)
        edge_x = on_x & (np.abs(ary - 3.6) < 0.08)
        edge_y = on_y & (np.abs(arx - 3.6) < 0.08)
        zebra_x = on_x & (arx > 7) & (arx < 10) & (np.mod(ry + 0.25, 1.0) < 0.5) & (ary < 3.4)
        zebra_y = on_y & (ary > 7) & (ary < 10) & (np.mod(rx + 0.25, 1.0) < 0.5) & (arx < 3.4)
        stop_x = on_x & (np.abs(arx - 10.6) < 0.2) & (ry * np.sign(rx) < 0) & (ary < 3.6)
        stop_y = on_y & (np.abs(ary - 10.6) < 0.2) & (rx * np.sign(ry) > 0) & (arx < 3.6)
        marks = dash_x | dash_y | edge_x | edge_y | zebra_x | zebra_y | stop_x | stop_y
        out[road] = np.where(marks[:, None], np.array([0.92, 0.92, 0.90], np.float32), col)
    return out


def _objects_albedo(tb: Tables, seed: int, p: np.ndarray, ob: np.ndarray, fc: np.ndarray):
    """Albedo [M, 3] and normal [M, 3] of M hits on solids (ob = solid index + 1)."""
    kind = tb.kind[ob]
    albedo = np.zeros((len(ob), 3), np.float32)
    normal = tb.normals[ob, np.minimum(fc, 5)]
    loc = _local(tb, ob, p)
    bi = np.maximum(tb.owner[ob], 0)
    m = kind == tl.WALLS
    if m.any():
        walls = m & (fc < 4)
        if walls.any():
            albedo[walls] = _facade(
                tb, bi[walls], fc[walls], loc[walls, 0], loc[walls, 1], p[walls, 2], seed
            )
        top = m & (fc >= 4)
        if top.any():
            albedo[top] = _flat_roof(tb, bi[top], loc[top, 0], loc[top, 1], seed)
    m = kind == tl.GABLE
    if m.any():
        albedo[m] = _gable_roof(tb, bi[m], fc[m], loc[m, 0], loc[m, 1], p[m, 2], seed)
    m = kind == tl.CHIMNEY
    if m.any():
        mortar = (np.mod(p[m, 2], 0.25) < 0.04)[:, None]
        c = tb.rgb[ob[m]]
        albedo[m] = np.where(mortar, c * 0.7 + 0.2, c)
        albedo[m & (fc == 4)] = (0.12, 0.11, 0.1)
    m = kind == tl.ROOF_UNIT
    if m.any():
        c = tb.rgb[ob[m]]
        lx, ly = loc[m, 0], loc[m, 1]
        grooves = (np.mod(lx + ly, 0.3) < 0.05) & (fc[m] < 4)
        sz = tb.size[ob[m]]
        fan = (fc[m] == 4) & (lx**2 + ly**2 < (0.3 * np.minimum(sz[:, 0], sz[:, 1])) ** 2)
        c = np.where(grooves[:, None], c * 0.85, c)
        albedo[m] = np.where(fan[:, None], np.array([0.2, 0.2, 0.22], np.float32), c)
    m = kind == tl.CAR_BODY
    if m.any():
        c = tb.rgb[ob[m]]
        low = (p[m, 2] < 0.3)[:, None]
        grille = ((fc[m] < 2) & (np.abs(p[m, 2] - 0.55) < 0.12))[:, None]
        albedo[m] = np.where(low, np.float32(0.08), np.where(grille, c * 0.35, c))
    m = kind == tl.CAR_CABIN
    if m.any():
        c = tb.rgb[ob[m]]
        side = (fc[m] < 4)[:, None]
        albedo[m] = np.where(side, np.array([0.07, 0.09, 0.12], np.float32), c)
    m = kind == tl.TRUNK
    if m.any():
        albedo[m] = (
            tb.rgb[ob[m]] * (0.85 + 0.3 * value_noise2(p[m, 2] * 4, p[m, 0] * 9, seed))[:, None]
        )
    m = kind == tl.CROWN
    if m.any():
        sz = tb.size[ob[m]]
        q = (p[m] - tb.origin[ob[m]]) / sz
        nrm = q / (sz + 1e-6)
        normal[m] = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
        leaf = 0.5 * value_noise3(p[m] * 1.6, seed + 31) + 0.5 * value_noise3(p[m] * 4.0, seed + 37)
        albedo[m] = tb.rgb[ob[m]] * (0.55 + 0.9 * leaf)[:, None]

    return albedo, normal


def _light(sun, smap, albedo, normal, p) -> np.ndarray:
    """Sky-dome ambient (brighter for up-facing surfaces) plus sun with shadows."""
    ndl = _dot3(normal, sun)
    vis = smap.visibility(p, ndl) if smap is not None else np.ones(len(p), np.float32)
    light = 0.30 + 0.16 * (0.5 + 0.5 * normal[:, 2]) + 0.78 * np.maximum(ndl, 0) * vis
    return albedo * light[:, None]


def shade(
    town: tl.Town,
    tb: Tables,
    smap: ShadowMap | None,
    origin: np.ndarray,
    dirs: np.ndarray,
    t: np.ndarray,
    oid: np.ndarray,
    face: np.ndarray,
) -> np.ndarray:
    """Colour [M, 3] float32 in [0, 1] of M samples: origin [3], dirs [M, 3], and the hits
    t [M], oid [M], face [M] from ``cast`` (flattened)."""
    seed = town.seed
    sun = town.sun.astype(np.float32)
    rgb = np.empty((len(t), 3), np.float32)
    dn = np.linalg.norm(dirs, axis=1)
    sky = oid < 0
    e = np.clip(dirs[sky, 2] / dn[sky], 0, 1)[:, None] ** 0.6
    rgb[sky] = _HORIZON * (1 - e) + _ZENITH * e
    for ground in (True, False):
        idx = np.nonzero(oid == 0 if ground else oid > 0)[0]
        if len(idx) == 0:
            continue
        ti = t[idx]
        p = origin + ti[:, None] * dirs[idx]
        if ground:
            albedo = _ground(p[:, 0], p[:, 1], seed, town.half_size)
            normal = np.broadcast_to(np.array([0, 0, 1], np.float32), p.shape)
        else:
            albedo, normal = _objects_albedo(tb, seed, p, oid[idx], face[idx].astype(np.int64))
        col = _light(sun, smap, albedo, normal, p)
        f = np.exp(-ti * dn[idx] / _HAZE_M)[:, None]  # haze over the ray length in metres
        rgb[idx] = col * f + _HORIZON * (1 - f)
    return np.clip(rgb, 0, 1, out=rgb)


@dataclass
class ViewRender:
    """One rendered view.

    image: [H, W, 3] float32 in [0, 1]; building_frac: [H, W] float32, fraction of a pixel's
    samples that hit a building; zmin: [H, W] float32 nearest camera z-depth among a pixel's
    samples (inf = sky); centre_p: [H, W, 3] world hit point of each pixel's central sample;
    centre_oid: [H, W] int32 solid index of that sample (-1 sky, 0 ground, i + 1 solid i).
    """

    image: np.ndarray
    building_frac: np.ndarray
    zmin: np.ndarray
    centre_p: np.ndarray
    centre_oid: np.ndarray


def render_view(
    town: tl.Town,
    tb: Tables,
    smap: ShadowMap | None,
    viewmat: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    samples: int,
    cam: np.ndarray,
) -> ViewRender:
    """Render one pinhole view with ``samples x samples`` stratified rays per pixel;
    ``cam`` = ``camera_dirs(K, width, height, samples, rng)``. Large views are rendered in
    bands of rows so memory stays bounded (about 1M rays at a time)."""
    s = samples
    band = max(1, BAND_RAYS // (width * s * s))
    parts = [_render_band(town, tb, smap, viewmat, K, width, r0, min(r0 + band, height), s, cam)
             for r0 in range(0, height, band)]  # fmt: skip
    return ViewRender(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))


BAND_RAYS = 1_000_000
_FIELDS = ("image", "building_frac", "zmin", "centre_p", "centre_oid")


def _render_band(town, tb, smap, viewmat, K, width, r0, r1, s, cam) -> ViewRender:
    """Pixel rows [r0, r1) of a view."""
    height = r1 - r0
    rays = pinhole_rays(viewmat, K, cam[r0 * s : r1 * s], s, row0=r0 * s)
    t, oid, face = cast(town.solids, rays)
    flat_d = rays.dirs.reshape(-1, 3)
    rgb = shade(town, tb, smap, rays.origins, flat_d, t.ravel(), oid.ravel(), face.ravel())
    image = rgb.reshape(height, s, width, s, 3).mean((1, 3))
    is_b = tb.is_building[np.maximum(oid, 0)] & (oid > 0)  # sky (-1) and ground (0) are not
    bfrac = is_b.reshape(height, s, width, s).mean((1, 3))
    zmin = t.reshape(height, s, width, s).min((1, 3))
    c = s // 2
    tc = t.reshape(height, s, width, s)[:, c, :, c]
    dc = rays.dirs.reshape(height, s, width, s, 3)[:, c, :, c]
    centre_p = rays.origins + np.where(np.isfinite(tc), tc, 0)[..., None] * dc
    centre_oid = oid.reshape(height, s, width, s)[:, c, :, c]
    return ViewRender(
        image.astype(np.float32), bfrac.astype(np.float32), zmin, centre_p.astype(np.float32),
        centre_oid.astype(np.int32),
    )  # fmt: skip
