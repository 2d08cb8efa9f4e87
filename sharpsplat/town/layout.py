"""Layout of the procedural UAV town: roads, buildings, trees and cars, as simple solids.

World frame: metres, z up, ground plane z = 0, town centred on the origin. Two roads cross at
the origin (one along x, one along y); buildings stand in the four quadrants between them.

Every solid is convex (an oriented box, a gabled-roof prism) or an ellipsoid (tree crowns), so
a ray hits it at most once from outside; the renderer (``raycast``) casts rays against them.
All randomness comes from one ``numpy.random.Generator`` seeded by the town seed, so a seed fixes
the whole layout.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

# Solid kinds. Building parts come first so `kind <= ROOF_UNIT` means "is building".
WALLS = 1  # box: faces 0..3 walls (+x, -x, +y, -y), 4 top (flat roof), 5 bottom
GABLE = 2  # prism: faces 0, 1 gable ends (+x, -x), 2, 3 roof slopes (+y, -y), 4 soffit
CHIMNEY = 3  # box
ROOF_UNIT = 4  # box (air handler / stair house on flat roofs)
CAR_BODY = 5  # box
CAR_CABIN = 6  # box
TRUNK = 7  # box
CROWN = 8  # ellipsoid
BUILDING_KINDS = (WALLS, GABLE, CHIMNEY, ROOF_UNIT)

# Road geometry (metres): asphalt half-width, sidewalk outer edge.
ROAD_HALF = 4.0
SIDEWALK_OUT = 6.0

# Building styles (facade patterns).
STYLE_PUNCHED = 0  # plaster/brick wall with a grid of framed windows
STYLE_CURTAIN = 1  # glass curtain wall with mullions and spandrel bands
STYLE_RIBBON = 2  # continuous window bands per floor (commercial hall)

_PLASTER = np.array(
    [
        [0.93, 0.89, 0.80],  # cream
        [0.86, 0.80, 0.68],  # beige
        [0.95, 0.90, 0.70],  # light yellow
        [0.90, 0.75, 0.66],  # salmon
        [0.82, 0.82, 0.80],  # light grey
        [0.96, 0.96, 0.94],  # white
        [0.66, 0.38, 0.30],  # brick red
        [0.74, 0.72, 0.68],  # concrete
    ]
)
_TILES = np.array([[0.62, 0.25, 0.16], [0.45, 0.22, 0.15], [0.30, 0.30, 0.32], [0.55, 0.33, 0.22]])
_FLAT_ROOF = np.array([[0.52, 0.52, 0.50], [0.36, 0.36, 0.37], [0.60, 0.58, 0.54]])
_CAR = np.array(
    [
        [0.75, 0.08, 0.07],
        [0.92, 0.92, 0.92],
        [0.08, 0.08, 0.09],
        [0.62, 0.64, 0.66],
        [0.10, 0.22, 0.55],
        [0.85, 0.70, 0.10],
        [0.20, 0.35, 0.25],
    ]
)


@dataclass
class Building:
    """One building: footprint rectangle (w along its local x, d along local y) rotated by yaw."""

    index: int
    kind: str  # "house" | "block" | "tower" | "hall"
    cx: float
    cy: float
    yaw: float  # radians, rotation of the local frame about +z
    w: float
    d: float
    height: float  # wall (eave) height in metres
    floors: int
    floor_h: float
    roof: str  # "gable" | "flat"
    ridge: float  # ridge height above the eaves (gable roofs), 0 for flat
    overhang: float
    style: int
    door_face: int  # 0..3 (+x, -x, +y, -y), the wall facing the nearest road
    wall_rgb: tuple[float, float, float]
    band_rgb: tuple[float, float, float]
    frame_rgb: tuple[float, float, float]
    glass_rgb: tuple[float, float, float]
    roof_rgb: tuple[float, float, float]
    win_spacing: float
    win_w: float
    win_h: float
    sill: float

    @property
    def top(self) -> float:
        return self.height + self.ridge

    def to_world(self, local: np.ndarray) -> np.ndarray:
        """[M, 3] building-local points (origin at the footprint centre on the ground) -> world."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        x, y = local[:, 0], local[:, 1]
        return np.stack([self.cx + c * x - s * y, self.cy + s * x + c * y, local[:, 2]], 1)


@dataclass
class Solid:
    """A convex solid (``planes``: inside where n.x <= c, rows (nx, ny, nz, c)) or an ellipsoid.

    ``corners`` ([8, 3]) bound the solid; the renderer projects them to cull rays cheaply.
    ``owner`` is the building index for building parts, else -1.
    """

    kind: int
    corners: np.ndarray
    owner: int = -1
    planes: np.ndarray | None = None  # [P, 4]
    center: np.ndarray | None = None  # ellipsoid centre [3]
    radii: np.ndarray | None = None  # ellipsoid radii [3]
    # Local frame for texturing: origin, yaw, and a size vector (meaning depends on kind).
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float = 0.0
    size: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rgb: tuple[float, float, float] = (0.5, 0.5, 0.5)


@dataclass
class Town:
    """The full layout. ``solids`` is what the renderer intersects."""

    seed: int
    buildings: list[Building]
    trees: list[dict]
    cars: list[dict]
    solids: list[Solid]
    half_size: float
    sun: np.ndarray  # [3] unit vector towards the sun

    def summary(self) -> dict:
        """JSON-ready description (seed, buildings, trees, cars) for town.json."""

        def r(v: float) -> float:
            return round(float(v), 4)

        return {
            "half_size_m": r(self.half_size),
            "sun_direction": [r(v) for v in self.sun],
            "buildings": [
                {
                    "index": b.index,
                    "kind": b.kind,
                    "roof": b.roof,
                    "center_xy": [r(b.cx), r(b.cy)],
                    "yaw_deg": r(np.degrees(b.yaw)),
                    "size_wd": [r(b.w), r(b.d)],
                    "eave_height": r(b.height),
                    "ridge_height": r(b.ridge),
                    "floors": b.floors,
                }
                for b in self.buildings
            ],
            "trees": [{k: r(v) for k, v in t.items()} for t in self.trees],
            "cars": [{k: r(v) for k, v in c.items()} for c in self.cars],
        }


def _box_planes(center: np.ndarray, half: np.ndarray, yaw: float) -> np.ndarray:
    """[6, 4] planes of a box rotated by yaw about z, ordered +x, -x, +y, -y, +z, -z (local)."""
    c, s = np.cos(yaw), np.sin(yaw)
    ex, ey, ez = np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])
    rows = []
    for axis, h in ((ex, half[0]), (ey, half[1]), (ez, half[2])):
        rows.append([*axis, axis @ center + h])
        rows.append([*(-axis), -(axis @ center) + h])
    return np.array(rows)


def _box_corners(center: np.ndarray, half: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    signs = np.array([[a, b, e] for a in (-1, 1) for b in (-1, 1) for e in (-1, 1)], float)
    loc = signs * half
    return np.stack(
        [center[0] + c * loc[:, 0] - s * loc[:, 1], center[1] + s * loc[:, 0] + c * loc[:, 1],
         center[2] + loc[:, 2]],
        1,
    )  # fmt: skip


def box_solid(
    kind: int,
    center: tuple[float, float, float],
    size: tuple[float, float, float],
    yaw: float,
    owner: int = -1,
    rgb: tuple[float, float, float] = (0.5, 0.5, 0.5),
) -> Solid:
    """An oriented box; ``size`` = full extents (x, y, z) in its local frame, metres."""
    ctr, half = np.asarray(center, float), np.asarray(size, float) / 2
    return Solid(
        kind=kind,
        corners=_box_corners(ctr, half, yaw),
        owner=owner,
        planes=_box_planes(ctr, half, yaw),
        origin=ctr,
        yaw=yaw,
        size=np.asarray(size, float),
        rgb=rgb,
    )


def gable_solid(b: Building) -> Solid:
    """The gabled roof prism of building ``b``: ridge along local x at height top, eaves at
    height (with overhang beyond the walls on all sides)."""
    o = b.overhang
    hw, hd = b.w / 2 + o, b.d / 2 + o
    # Eaves drop with the slope beyond the wall line so the overhang continues the roof plane.
    slope = b.ridge / (b.d / 2)
    z0 = b.height - slope * o
    z1 = b.top
    c, s = np.cos(b.yaw), np.sin(b.yaw)
    ex, ey = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
    ctr = np.array([b.cx, b.cy, 0.0])
    rise = z1 - z0
    # Slope planes: local (y, z) with z <= z1 - rise * |y| / hd  ->  (rise/hd) y + z <= z1.
    k = rise / hd
    n_py = ey * k + np.array([0, 0, 1.0])
    n_my = -ey * k + np.array([0, 0, 1.0])
    planes = np.array(
        [
            [*ex, ex @ ctr + hw],
            [*(-ex), -(ex @ ctr) + hw],
            [*n_py, n_py @ ctr + z1],
            [*n_my, n_my @ ctr + z1],
            [0.0, 0.0, -1.0, -z0],
        ]
    )
    norms = np.linalg.norm(planes[:, :3], axis=1, keepdims=True)
    planes = planes / norms
    corners = _box_corners(
        np.array([b.cx, b.cy, (z0 + z1) / 2]), np.array([hw, hd, rise / 2]), b.yaw
    )
    return Solid(
        kind=GABLE,
        corners=corners,
        owner=b.index,
        planes=planes,
        origin=ctr,
        yaw=b.yaw,
        size=np.array([b.w, b.d, b.height]),
        rgb=b.roof_rgb,
    )


def ellipsoid_solid(kind: int, center: np.ndarray, radii: np.ndarray, rgb) -> Solid:
    ctr, rad = np.asarray(center, float), np.asarray(radii, float)
    return Solid(
        kind=kind,
        corners=_box_corners(ctr, rad, 0.0),
        center=ctr,
        radii=rad,
        origin=ctr,
        size=rad,
        rgb=rgb,
    )


class _Occupancy:
    """A 0.5 m ground grid marking taken footprints, for non-overlapping placement."""

    def __init__(self, half: float, cell: float = 0.5):
        self.half, self.cell = half, cell
        n = int(np.ceil(2 * half / cell))
        self.grid = np.zeros((n, n), bool)
        c = (np.arange(n) + 0.5) * cell - half
        self.gx, self.gy = np.meshgrid(c, c, indexing="xy")

    def _rect(self, cx, cy, yaw, hw, hd):
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = self.gx - cx, self.gy - cy
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        return (np.abs(lx) <= hw) & (np.abs(ly) <= hd)

    def rect_free(self, cx, cy, yaw, hw, hd) -> bool:
        return not (self.grid & self._rect(cx, cy, yaw, hw, hd)).any()

    def add_rect(self, cx, cy, yaw, hw, hd) -> None:
        self.grid |= self._rect(cx, cy, yaw, hw, hd)

    def disc_free(self, cx, cy, r) -> bool:
        return not (self.grid & ((self.gx - cx) ** 2 + (self.gy - cy) ** 2 <= r * r)).any()

    def add_disc(self, cx, cy, r) -> None:
        self.grid |= (self.gx - cx) ** 2 + (self.gy - cy) ** 2 <= r * r


def _rect_corners_xy(cx, cy, yaw, hw, hd) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    loc = np.array([[hw, hd], [hw, -hd], [-hw, hd], [-hw, -hd]])
    return np.stack([cx + c * loc[:, 0] - s * loc[:, 1], cy + s * loc[:, 0] + c * loc[:, 1]], 1)


def _pick(rng: np.random.Generator, table: np.ndarray) -> tuple[float, float, float]:
    v = table[rng.integers(len(table))] * rng.uniform(0.93, 1.05)
    return tuple(float(x) for x in np.clip(v, 0, 1))


def _door_face(cx: float, cy: float, yaw: float) -> int:
    """The wall (0..3 = +x, -x, +y, -y local) facing the nearest road (x = 0 or y = 0)."""
    to_road = np.array([-np.sign(cx), 0.0]) if abs(cx) < abs(cy) else np.array([0.0, -np.sign(cy)])
    c, s = np.cos(yaw), np.sin(yaw)
    normals = np.array([[c, s], [-c, -s], [-s, c], [s, -c]])
    return int(np.argmax(normals @ to_road))


def _make_building(rng: np.random.Generator, index: int, kind: str, cx, cy, yaw) -> Building:
    floor_h = 3.0
    if kind == "house":
        w, d = rng.uniform(8, 11), rng.uniform(7, 9)
        floors, roof, ridge = int(rng.integers(2, 4)), "gable", rng.uniform(2.6, 4.0)
        style, spacing, win_w, win_h, sill = STYLE_PUNCHED, rng.uniform(2.2, 2.8), 1.1, 1.4, 0.9
        wall = _pick(rng, _PLASTER)
        roof_rgb = _pick(rng, _TILES)
    elif kind == "block":
        w, d = rng.uniform(13, 18), rng.uniform(9, 12)
        floors, roof, ridge = int(rng.integers(3, 6)), "flat", 0.0
        style, spacing, win_w, win_h, sill = STYLE_PUNCHED, rng.uniform(2.4, 3.0), 1.4, 1.6, 0.8
        wall = _pick(rng, _PLASTER)
        roof_rgb = _pick(rng, _FLAT_ROOF)
    elif kind == "tower":
        w, d = rng.uniform(9, 12), rng.uniform(9, 12)
        floors, roof, ridge = int(rng.integers(6, 10)), "flat", 0.0
        style, spacing, win_w, win_h, sill = STYLE_CURTAIN, 1.5, 1.4, 2.1, 0.45
        wall = _pick(rng, np.array([[0.80, 0.82, 0.84], [0.55, 0.57, 0.60], [0.88, 0.86, 0.80]]))
        roof_rgb = _pick(rng, _FLAT_ROOF)
    else:  # hall
        w, d = rng.uniform(16, 22), rng.uniform(10, 14)
        floors, roof, ridge = int(rng.integers(1, 3)), "flat", 0.0
        style, spacing, win_w, win_h, sill = STYLE_RIBBON, 1.8, 1.65, 1.3, 1.0
        wall = _pick(rng, np.array([[0.78, 0.80, 0.82], [0.70, 0.16, 0.14], [0.35, 0.45, 0.55]]))
        roof_rgb = _pick(rng, _FLAT_ROOF)
    height = floors * floor_h + (0.0 if roof == "gable" else rng.uniform(0.4, 0.9))
    wall_a = np.array(wall)
    band = tuple(float(x) for x in np.clip(wall_a * rng.choice([0.78, 1.12]), 0, 1))
    frame = (0.95, 0.95, 0.93) if rng.random() < 0.6 else (0.22, 0.22, 0.24)
    if style == STYLE_CURTAIN:
        frame = (0.25, 0.27, 0.30)
        glass = tuple(rng.uniform([0.20, 0.32, 0.40], [0.30, 0.42, 0.52]))
    else:
        glass = tuple(rng.uniform([0.10, 0.13, 0.17], [0.20, 0.24, 0.30]))
    # Door on the wall facing the nearest road (roads along x = 0 and y = 0).
    door_face = _door_face(cx, cy, yaw)
    return Building(
        index=index, kind=kind, cx=float(cx), cy=float(cy), yaw=float(yaw), w=float(w),
        d=float(d), height=float(height), floors=floors, floor_h=floor_h, roof=roof,
        ridge=float(ridge), overhang=0.45 if roof == "gable" else 0.0, style=style,
        door_face=door_face, wall_rgb=wall, band_rgb=band, frame_rgb=frame,
        glass_rgb=tuple(float(x) for x in glass), roof_rgb=roof_rgb,
        win_spacing=float(spacing), win_w=win_w, win_h=win_h, sill=sill,
    )  # fmt: skip


def build_town(
    seed: int = 0,
    *,
    num_buildings: int = 10,
    num_trees: int = 26,
    num_cars: int = 10,
    half_size: float = 34.0,
) -> Town:
    """Lay out a town deterministically from ``seed``.

    Args:
        seed: random seed; the same seed and counts give the same town.
        num_buildings: buildings to place (fewer if the quadrants run out of room).
        num_trees, num_cars: non-building objects (street trees, park trees; cars on the roads).
        half_size: the town occupies [-half_size, half_size]^2 metres around the origin.

    Returns:
        A ``Town`` whose ``solids`` list holds every solid the renderer intersects.
    """
    if num_buildings < 0 or num_trees < 0 or num_cars < 0:
        raise ValueError("town: object counts must be >= 0")
    rng = np.random.default_rng(seed)
    occ = _Occupancy(half_size + 8)
    # Roads and sidewalks are taken ground: nothing stands on them except cars.
    big = half_size + 8
    occ.add_rect(0, 0, 0, big, SIDEWALK_OUT + 0.5)
    occ.add_rect(0, 0, 0, SIDEWALK_OUT + 0.5, big)

    # Big buildings first (they need the room), then houses; a kind that finds no room after
    # many tries degrades to a smaller one, and the town stops growing when even a house fails.
    first = ["tower", "hall", "block", "block"]
    plan = [first[i] if i < len(first) else ("block" if i % 6 == 5 else "house")
            for i in range(num_buildings)]  # fmt: skip
    smaller = {"tower": "block", "hall": "block", "block": "house", "house": None}
    buildings: list[Building] = []
    quad0 = int(rng.integers(4))
    for n, want in enumerate(plan):
        kind, placed = want, None
        while kind is not None and placed is None:
            for attempt in range(200):
                quad = (quad0 + n + attempt // 50) % 4  # spread over all four quadrants
                sx, sy = (1 if quad in (0, 3) else -1), (1 if quad in (0, 1) else -1)
                b = _make_building(rng, len(buildings), kind, sx * 20.0, sy * 20.0, 0.0)
                ex, ey = b.w / 2 + b.overhang, b.d / 2 + b.overhang
                # The first house is always turned off the street grid (rotated footprint).
                free = kind == "house" and (n == len(first) or rng.random() < 0.4)
                if not free:
                    # Street front: aligned with a road, set back a little behind the sidewalk;
                    # big buildings always (they would block a quadrant's middle otherwise).
                    turn = bool(rng.random() < 0.5)
                    yaw = (np.pi / 2 if turn else 0.0) + rng.normal(0, 0.03)
                    wx, wy = (ey, ex) if turn else (ex, ey)  # world-axis half extents
                    back = SIDEWALK_OUT + 2.0 + rng.uniform(0, 1.0 if kind != "house" else 3.0)
                    if rng.random() < 0.5:  # fronting the road along x
                        cy = sy * (back + wy)
                        cx = sx * rng.uniform(SIDEWALK_OUT + 2 + wx, half_size + 2 - wx)
                    else:
                        cx = sx * (back + wx)
                        cy = sy * rng.uniform(SIDEWALK_OUT + 2 + wy, half_size + 2 - wy)
                else:  # free placement, any rotation
                    cx = sx * rng.uniform(SIDEWALK_OUT + 4, half_size - 3)
                    cy = sy * rng.uniform(SIDEWALK_OUT + 4, half_size - 3)
                    yaw = rng.choice([0, np.pi / 2]) + rng.choice([-1, 1]) * rng.uniform(0.26, 0.7)
                b = replace(b, cx=float(cx), cy=float(cy), yaw=float(yaw),
                            door_face=_door_face(cx, cy, yaw))  # fmt: skip
                hw, hd = b.w / 2 + b.overhang, b.d / 2 + b.overhang
                if np.abs(_rect_corners_xy(cx, cy, yaw, hw, hd)).max() > half_size + 2:
                    continue
                # 1.2 m clearance between buildings and from the sidewalks.
                if occ.rect_free(cx, cy, yaw, hw + 1.2, hd + 1.2):
                    occ.add_rect(cx, cy, yaw, hw, hd)
                    placed = b
                    break
            else:
                kind = smaller[kind]
        if placed is None:
            break
        buildings.append(placed)

    solids: list[Solid] = []
    for b in buildings:
        solids.append(
            box_solid(WALLS, (b.cx, b.cy, b.height / 2), (b.w, b.d, b.height), b.yaw, b.index,
                      b.wall_rgb)
        )  # fmt: skip
        c, s = np.cos(b.yaw), np.sin(b.yaw)
        if b.roof == "gable":
            solids.append(gable_solid(b))
            if rng.random() < 0.7:  # a chimney through one slope
                lx, ly = rng.uniform(-0.3, 0.3) * b.w, rng.choice([-1, 1]) * b.d * 0.22
                top = b.top + 0.6
                ch = (b.cx + c * lx - s * ly, b.cy + s * lx + c * ly, (b.height + top) / 2)
                solids.append(
                    box_solid(CHIMNEY, ch, (0.6, 0.6, top - b.height), b.yaw, b.index,
                              (0.55, 0.30, 0.24))
                )  # fmt: skip
        else:
            for _ in range(int(rng.integers(1, 4))):  # rooftop units / stair houses
                uw, ud = rng.uniform(1.5, 3.5), rng.uniform(1.5, 3.0)
                uh = rng.uniform(0.8, 2.6)
                lx = rng.uniform(-1, 1) * max(0.0, b.w / 2 - uw / 2 - 1.0)
                ly = rng.uniform(-1, 1) * max(0.0, b.d / 2 - ud / 2 - 1.0)
                u = (b.cx + c * lx - s * ly, b.cy + s * lx + c * ly, b.height + uh / 2)
                solids.append(
                    box_solid(ROOF_UNIT, u, (uw, ud, uh), b.yaw, b.index, (0.72, 0.73, 0.74))
                )

    # Street trees along the sidewalks, then park trees in free space.
    trees: list[dict] = []
    attempts = 0
    while len(trees) < num_trees and attempts < 200 * max(1, num_trees):
        attempts += 1
        r = float(rng.uniform(1.6, 2.8))
        if len(trees) % 2 == 0:  # street tree at the sidewalk's outer edge
            along = rng.uniform(SIDEWALK_OUT + 3, half_size + 4) * rng.choice([-1, 1])
            off = (SIDEWALK_OUT - 0.6) * rng.choice([-1, 1])
            x, y = (along, off) if rng.random() < 0.5 else (off, along)
            ok = all((t["x"] - x) ** 2 + (t["y"] - y) ** 2 > (t["r"] + r) ** 2 * 0.8 for t in trees)
            # Street trees only need the crown clear of buildings.
            ok = ok and _clear_of_buildings(x, y, r + 0.5, buildings)
        else:
            x, y = rng.uniform(-half_size, half_size, 2)
            ok = occ.disc_free(x, y, r + 0.5)
        if not ok:
            continue
        occ.add_disc(x, y, r)
        trunk_h = float(rng.uniform(1.8, 3.2))
        trees.append({"x": float(x), "y": float(y), "r": r, "trunk_h": trunk_h,
                      "crown_h": float(r * rng.uniform(1.0, 1.35))})  # fmt: skip
    for t in trees:
        solids.append(
            box_solid(TRUNK, (t["x"], t["y"], t["trunk_h"] / 2 + 0.3), (0.35, 0.35, t["trunk_h"] + 0.6),
                      0.0, -1, (0.33, 0.24, 0.16))
        )  # fmt: skip
        green = np.array([0.20, 0.36, 0.13]) * rng.uniform(0.8, 1.2, 3)
        solids.append(
            ellipsoid_solid(CROWN, np.array([t["x"], t["y"], t["trunk_h"] + t["crown_h"]]),
                            np.array([t["r"], t["r"], t["crown_h"]]),
                            tuple(float(v) for v in np.clip(green, 0, 1)))
        )  # fmt: skip

    # Cars on the lanes (x-road lanes at y = -+2, y-road lanes at x = +-2), kept off the crossing.
    cars: list[dict] = []
    attempts = 0
    while len(cars) < num_cars and attempts < 100 * max(1, num_cars):
        attempts += 1
        along = float(rng.uniform(SIDEWALK_OUT + 2, half_size + 6) * rng.choice([-1, 1]))
        lane = float(rng.choice([-2.0, 2.0]))
        on_x = bool(rng.random() < 0.5)
        x, y = (along, lane) if on_x else (lane, along)
        if any((c["x"] - x) ** 2 + (c["y"] - y) ** 2 < 6.5**2 for c in cars):
            continue
        yaw = (0.0 if on_x else np.pi / 2) + (np.pi if lane > 0 else 0.0) + rng.normal(0, 0.03)
        cars.append({"x": x, "y": y, "yaw_deg": float(np.degrees(yaw))})
    for car in cars:
        yaw = np.radians(car["yaw_deg"])
        rgb = _pick(rng, _CAR)
        length, width = rng.uniform(4.0, 4.7), rng.uniform(1.7, 1.9)
        solids.append(
            box_solid(CAR_BODY, (car["x"], car["y"], 0.45), (length, width, 0.8), yaw, -1, rgb)
        )
        c, s = np.cos(yaw), np.sin(yaw)
        off = -0.25  # cabin sits a little towards the back
        solids.append(
            box_solid(CAR_CABIN, (car["x"] + c * off, car["y"] + s * off, 1.13),
                      (length * 0.5, width * 0.88, 0.56), yaw, -1, rgb)
        )  # fmt: skip

    az, el = np.radians(rng.uniform(110, 160)), np.radians(rng.uniform(45, 58))
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return Town(seed, buildings, trees, cars, solids, half_size, sun)


def _clear_of_buildings(x: float, y: float, r: float, buildings: list[Building]) -> bool:
    for b in buildings:
        c, s = np.cos(b.yaw), np.sin(b.yaw)
        dx, dy = x - b.cx, y - b.cy
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        qx = max(abs(lx) - b.w / 2 - b.overhang, 0.0)
        qy = max(abs(ly) - b.d / 2 - b.overhang, 0.0)
        if qx * qx + qy * qy < r * r:
            return False
    return True
