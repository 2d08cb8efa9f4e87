"""Georeferencing: the similarity from a model's frame to a metric CRS, and its file.

An SfM model lives in an arbitrary frame (origin, rotation and scale are whatever the mapper
chose). Photos with GPS in their EXIF, or ground control points (GCPs) in the common
``gcp_list.txt`` layout, tie it to the Earth: ``x_crs = s R x_model + t`` with one scale s, one
rotation R and one translation t, estimated by least squares (Umeyama) with outliers trimmed.
The CRS is a projected, metric one with z up: the UTM zone of the photos' GPS (WGS 84,
EPSG 326xx north / 327xx south), or the CRS named on the GCP file's first line.

Two ways to fit (``source``):

- ``gps``: camera centres against the photos' GPS positions (projected to the CRS).
  Consumer GPS is metres-accurate, and drones often record a wrong absolute altitude (the
  Sheffield Cross photos say 5.5 m *below* sea level), so heights can be off by tens of metres
  while the horizontal fit is good; GCPs, if given, are then independent check points.
- ``gcp``: GCPs are triangulated from the model's cameras into model points; they fix the
  absolute position (translation), while scale and rotation come from GCPs and GPS cameras
  together, the GPS positions allowed one common 3D bias (relative GPS is good, absolute GPS is
  not). Works with a single GCP when GPS is there, or with three or more GCPs alone.

The result is stored as ``DATA/georef.json`` (see :meth:`Georef.to_json`); training copies it
into the run folder, and exports (LAS) and ``sharpsplat ortho`` read it.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sharpsplat.atomic import atomic_write_text

GEOREF_FILE = "georef.json"
FORMAT_VERSION = 1
SIGMA_GPS_M = 1.0  # assumed relative accuracy of GPS camera positions (weights of the gcp fit)
SIGMA_GCP_M = 0.1  # assumed accuracy of a triangulated GCP against its surveyed position
MIN_TRIM_M = 0.5  # the outlier threshold never drops below this (metres)

__all__ = [
    "GEOREF_FILE",
    "GcpObservation",
    "Georef",
    "find_georef",
    "georeference_dataset",
    "gps_to_crs",
    "read_exif_gps",
    "read_gcp_file",
    "robust_similarity",
    "triangulate",
    "umeyama",
    "utm_crs",
]


# ----------------------------------------------------------------------------- the estimator
def umeyama(
    src: np.ndarray,
    dst: np.ndarray,
    weights: np.ndarray | None = None,
    groups: np.ndarray | None = None,
) -> tuple[float, np.ndarray, np.ndarray]:
    """Weighted least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991).

    Args:
        src: [N, 3] points in the model frame.
        dst: [N, 3] the same points in the target frame.
        weights: [N] non-negative weights (default all 1).
        groups: [N] int group labels; each group gets its own translation (its points are
            centred on their own weighted centroid), while s and R are shared. Default: one
            group.

    Returns:
        (s, R [3, 3] proper rotation, t [G, 3]) with one row of t per group, in the order of
        ``np.unique(groups)`` (t[0] is the translation with a single group).

    Raises:
        ValueError: fewer than 3 points or points that span no plane (collinear).
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    n = len(src)
    w = np.ones(n) if weights is None else np.asarray(weights, np.float64)
    g = np.zeros(n, np.int64) if groups is None else np.asarray(groups)
    labels = np.unique(g)
    src_c = np.empty_like(src)
    dst_c = np.empty_like(dst)
    cents = []
    for lab in labels:
        sel = g == lab
        ws = w[sel].sum()
        if ws <= 0:
            raise ValueError("a group of points has zero total weight")
        ms = (w[sel, None] * src[sel]).sum(0) / ws
        md = (w[sel, None] * dst[sel]).sum(0) / ws
        src_c[sel] = src[sel] - ms
        dst_c[sel] = dst[sel] - md
        cents.append((ms, md))
    var = float((w * (src_c**2).sum(1)).sum())
    cov = (w[:, None, None] * dst_c[:, :, None] * src_c[:, None, :]).sum(0)  # sum w d s^T
    if n < 3 or var <= 0:
        raise ValueError(
            f"a similarity needs at least 3 points that are not all one point (got {n})"
        )
    U, D, Vt = np.linalg.svd(cov)
    if D[1] <= 1e-12 * max(D[0], 1e-300):
        raise ValueError("the points are collinear: the rotation about their line is unknown")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float((D * np.diag(S)).sum() / var)
    t = np.stack([md - s * R @ ms for ms, md in cents])
    return s, R, t


def _apply(s: float, R: np.ndarray, t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return s * pts @ R.T + t


def robust_similarity(
    src: np.ndarray,
    dst: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    groups: np.ndarray | None = None,
    trim: np.ndarray | None = None,
    seed: int = 0,
    samples: int = 300,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`umeyama` that ignores gross outliers (a GPS fix off by tens of metres).

    A least-median-of-squares start over random minimal triples (no threshold to tune; robust
    to up to half outliers), then inliers are the points whose residual is under
    max(3 * 1.4826 * median residual, 0.5 m), refitted until the set stops changing. Only the
    points where ``trim`` is True may be rejected (default: all); the others (GCPs) always stay.

    Returns:
        (s, R, t [G, 3], inlier mask [N]).
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    n = len(src)
    w = np.ones(n) if weights is None else np.asarray(weights, np.float64)
    g = np.zeros(n, np.int64) if groups is None else np.asarray(groups)
    labels = list(np.unique(g))
    can_trim = np.ones(n, bool) if trim is None else np.asarray(trim, bool)

    def residuals(s, R, t):
        tt = t[np.searchsorted(labels, g)]
        return np.linalg.norm(s * src @ R.T + tt - dst, axis=1)

    s, R, t = umeyama(src, dst, w, g)
    best = (float(np.median(residuals(s, R, t)[can_trim])) if can_trim.any() else 0.0, s, R, t)
    pool = np.flatnonzero(can_trim)
    if len(pool) >= 6 and len(labels) == 1:  # the LMedS start (minimal samples: one group)
        rng = np.random.default_rng(seed)
        for _ in range(samples):
            pick = rng.choice(pool, 3, replace=False)
            try:
                cand = umeyama(src[pick], dst[pick])
            except ValueError:
                continue
            med = float(np.median(residuals(*cand)[can_trim]))
            if med < best[0]:
                best = (med, *cand)
    _, s, R, t = best
    inl = np.ones(n, bool)
    for _ in range(20):
        r = residuals(s, R, t)
        med = float(np.median(r[can_trim])) if can_trim.any() else 0.0
        new = ~can_trim | (r <= max(3.0 * 1.4826 * med, MIN_TRIM_M))
        try:
            s, R, t = umeyama(src[new], dst[new], w[new], g[new])
        except ValueError:
            break
        if np.array_equal(new, inl):
            break
        inl = new
    return s, R, t, inl


# ----------------------------------------------------------------------------- GPS and CRS
def _rational(v: Any) -> float:
    try:
        return float(v)
    except TypeError:  # (numerator, denominator) pairs of old Pillow versions
        return float(v[0]) / float(v[1])


def read_exif_gps(path: str | Path) -> tuple[float, float, float | None] | None:
    """(latitude, longitude, altitude or None) in degrees / metres from a photo's EXIF GPS IFD.

    South latitudes and west longitudes are negative (the ``GPSLatitudeRef`` /
    ``GPSLongitudeRef`` letters); ``GPSAltitudeRef`` 1 means below sea level (negative).
    None when the photo has no GPS position.
    """
    from PIL import ExifTags, Image

    try:
        with Image.open(path) as im:
            gps = im.getexif().get_ifd(ExifTags.IFD.GPSInfo)
    except OSError:
        return None
    tags = {ExifTags.GPSTAGS.get(k, k): v for k, v in gps.items()}
    try:
        lat = tags["GPSLatitude"]
        lon = tags["GPSLongitude"]
        lat = sum(_rational(x) / 60.0**i for i, x in enumerate(lat))
        lon = sum(_rational(x) / 60.0**i for i, x in enumerate(lon))
    except (KeyError, TypeError, ValueError, ZeroDivisionError, IndexError):
        return None
    if str(tags.get("GPSLatitudeRef", "N")).strip().upper().startswith("S"):
        lat = -lat
    if str(tags.get("GPSLongitudeRef", "E")).strip().upper().startswith("W"):
        lon = -lon
    if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0 and lon == 0):
        return None
    alt = None
    if "GPSAltitude" in tags:
        try:
            alt = _rational(tags["GPSAltitude"])
        except (TypeError, ValueError, ZeroDivisionError):
            alt = None
        ref = tags.get("GPSAltitudeRef", 0)
        ref = ref[0] if isinstance(ref, bytes | bytearray) and ref else ref
        if alt is not None and int(ref or 0) == 1:
            alt = -alt
        if alt is not None and not math.isfinite(alt):
            alt = None
    return float(lat), float(lon), alt


def utm_crs(lat: float, lon: float) -> str:
    """ "EPSG:326zz" (north) or "EPSG:327zz" (south): the WGS 84 UTM zone holding (lat, lon)."""
    try:
        from pyproj.aoi import AreaOfInterest
        from pyproj.database import query_utm_crs_info

        found = query_utm_crs_info(
            datum_name="WGS 84",
            area_of_interest=AreaOfInterest(lon, lat, lon, lat),
        )
        codes = [f"{c.auth_name}:{c.code}" for c in found if c.code.startswith(("326", "327"))]
        if codes:
            return sorted(codes)[0]
    except Exception:  # an old pyproj or a database without the query: the plain rule
        pass
    zone = int((lon + 180.0) // 6.0) % 60 + 1
    return f"EPSG:{(32600 if lat >= 0 else 32700) + zone}"


def _crs(crs: str):
    import pyproj

    return pyproj.CRS.from_user_input(crs)


def crs_name(crs) -> str:
    """ "EPSG:32617" when pyproj knows an EPSG code for the CRS, else its PROJ string."""
    epsg = crs.to_epsg()
    return f"EPSG:{epsg}" if epsg else crs.to_proj4()


def gps_to_crs(latlonalt: np.ndarray, crs: str) -> np.ndarray:
    """[N, 3] (lat, lon, alt) WGS 84 -> [N, 3] (easting, northing, alt) in ``crs``."""
    import pyproj

    a = np.asarray(latlonalt, np.float64)
    tr = pyproj.Transformer.from_crs("EPSG:4326", _crs(crs), always_xy=True)
    e, n = tr.transform(a[:, 1], a[:, 0])
    return np.stack([np.asarray(e), np.asarray(n), a[:, 2]], axis=1)


# ----------------------------------------------------------------------------- GCPs
@dataclass
class GcpObservation:
    """One line of a gcp_list.txt: a surveyed point seen at a pixel of one photo."""

    crs_xyz: np.ndarray  # [3] easting, northing, height in the file's CRS
    pixel: np.ndarray  # [2] pixel (x right, y down) in the photo, after --gcp-pixel-scale
    image: str
    label: str  # the GCP's name (7th column), or its coordinates when the file has none


def read_gcp_file(path: str | Path, pixel_scale: float = 1.0) -> tuple[str, list[GcpObservation]]:
    """Read a gcp_list.txt: first line the CRS (a PROJ string, ``EPSG:XXXX`` or WKT), then
    ``x y z pixel_x pixel_y image [gcp_name ...]`` per line (blank lines and ``#`` comments
    skipped).

    Returns:
        (CRS name, "EPSG:XXXX" when pyproj knows one, else the file's string; observations).
    Raises:
        ValueError: an unreadable CRS or a line that is not six or more fields.
    """
    import pyproj

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"GCP file not found: {path}")
    lines = path.read_text().splitlines()
    body = [(i + 1, ln.split("#", 1)[0].strip()) for i, ln in enumerate(lines)]
    body = [(i, ln) for i, ln in body if ln]
    if not body:
        raise ValueError(f"{path}: empty GCP file")
    head = body[0][1]
    try:
        crs = crs_name(pyproj.CRS.from_user_input(head))
    except pyproj.exceptions.CRSError as exc:
        raise ValueError(
            f"{path}:{body[0][0]}: not a coordinate reference system: {head!r}"
        ) from exc
    obs = []
    for lineno, ln in body[1:]:
        f = ln.split()
        try:
            x, y, z, px, py = (float(v) for v in f[:5])
            image = f[5]
        except (ValueError, IndexError) as exc:
            raise ValueError(
                f"{path}:{lineno}: want 'x y z pixel_x pixel_y image [name]', got {ln!r}"
            ) from exc
        label = f[6] if len(f) > 6 else f"{x:.3f},{y:.3f},{z:.3f}"
        obs.append(
            GcpObservation(np.array([x, y, z]), np.array([px, py]) * pixel_scale, image, label)
        )
    if not obs:
        raise ValueError(f"{path}: no GCP observations after the CRS line")
    return crs, obs


def triangulate(cam_from_world: list[np.ndarray], rays: list[np.ndarray]) -> np.ndarray:
    """Linear (DLT) triangulation of one point from K >= 2 views.

    Args:
        cam_from_world: K [3, 4] world-to-camera matrices.
        rays: K [2] normalised image coordinates (x / z, y / z; distortion removed).
    Returns:
        [3] the point in world coordinates.
    """
    A = []
    for P, (u, v) in zip(cam_from_world, rays, strict=True):
        A.append(u * P[2] - P[0])
        A.append(v * P[2] - P[1])
    _, _, Vt = np.linalg.svd(np.asarray(A))
    X = Vt[-1]
    return X[:3] / X[3]


# ----------------------------------------------------------------------------- the record
@dataclass
class Georef:
    """A model-to-CRS similarity ``x_crs = scale * rotation @ x_model + translation``.

    The CRS is metric with z up (UTM, or a GCP file's projected CRS); heights are in the
    datum of the GPS altitudes (EXIF: above sea level) or of the GCP file's heights.
    ``report`` holds the fit's residuals (see :func:`georeference_dataset`).
    """

    crs: str
    scale: float
    rotation: np.ndarray  # [3, 3]
    translation: np.ndarray  # [3]
    source: str = "gps"
    crs_wkt: str = ""
    report: dict[str, Any] = field(default_factory=dict)

    @property
    def matrix(self) -> np.ndarray:
        """[4, 4] float64 model-to-CRS matrix (homogeneous)."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def apply(self, pts: np.ndarray) -> np.ndarray:
        """[N, 3] model points -> [N, 3] float64 CRS coordinates."""
        return _apply(self.scale, self.rotation, self.translation, np.asarray(pts, np.float64))

    def to_json(self) -> dict[str, Any]:
        return {
            "version": FORMAT_VERSION,
            "crs": self.crs,
            "crs_wkt": self.crs_wkt,
            "source": self.source,
            "model_to_crs": self.matrix.tolist(),
            "scale": self.scale,
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
            "up": [0.0, 0.0, 1.0],
            **self.report,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any], label: str = "georef.json") -> Georef:
        try:
            rot = np.asarray(d["rotation"], np.float64).reshape(3, 3)
            tr = np.asarray(d["translation"], np.float64).reshape(3)
            s = float(d["scale"])
            crs = str(d["crs"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{label}: not a georeference file ({exc})") from exc
        if not (s > 0 and np.isfinite(rot).all() and np.isfinite(tr).all()):
            raise ValueError(f"{label}: scale, rotation or translation is not finite/positive")
        if np.abs(rot @ rot.T - np.eye(3)).max() > 1e-6 or np.linalg.det(rot) < 0:
            raise ValueError(f"{label}: rotation is not a proper rotation matrix")
        keys = ("version", "crs", "crs_wkt", "source", "model_to_crs", "scale", "rotation")
        keys += ("translation", "up")
        report = {k: v for k, v in d.items() if k not in keys}
        return cls(crs, s, rot, tr, str(d.get("source", "gps")), str(d.get("crs_wkt", "")), report)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        atomic_write_text(path, json.dumps(self.to_json(), indent=1) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> Georef:
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not JSON ({exc})") from exc
        return cls.from_json(d, str(path))

    def summary(self) -> str:
        """A few lines a person reads: the CRS, the fit, its residuals."""
        r = self.report
        out = [f"georeference: {self.crs}, from {self.source}, scale {self.scale:.6g} m/unit"]
        c = r.get("cameras")
        if c:
            out.append(
                f"  camera centres vs GPS: RMS {c['rms_m']:.3f} m (horizontal "
                f"{c['rms_horizontal_m']:.3f}, vertical {c['rms_vertical_m']:.3f}) over "
                f"{c['used']} cameras"
                + (f", {len(c['outliers'])} outliers" if c["outliers"] else "")
            )
            if c.get("gps_bias_m") is not None:
                b = c["gps_bias_m"]
                out.append(
                    f"  GPS bias (GPS minus fit): E {b[0]:+.2f} N {b[1]:+.2f} up {b[2]:+.2f} m"
                )
        g = r.get("gcps")
        if g:
            role = "fitted" if self.source == "gcp" else "check points"
            out.append(
                f"  GCPs ({role}): RMS {g['rms_m']:.3f} m (horizontal {g['rms_horizontal_m']:.3f},"
                f" vertical {g['rms_vertical_m']:.3f}) over {g['used']} points"
            )
            if g.get("loo_rms_m") is not None:
                out.append(f"  GCPs, each left out of the fit: RMS {g['loo_rms_m']:.3f} m")
            if g.get("skipped"):
                out.append(f"  GCPs not used: {', '.join(g['skipped'])}")
        chk = r.get("gps_only_fit")
        if chk and chk.get("gcp_rms_m") is not None:
            out.append(
                f"  (the GPS-only fit would put the GCPs off by RMS {chk['gcp_rms_m']:.3f} m: "
                f"horizontal {chk['gcp_rms_horizontal_m']:.3f}, vertical "
                f"{chk['gcp_rms_vertical_m']:.3f})"
            )
        return "\n".join(out)


def _rms_parts(res: np.ndarray) -> dict[str, float]:
    res = np.asarray(res, np.float64).reshape(-1, 3)
    if not len(res):
        return {"rms_m": 0.0, "rms_horizontal_m": 0.0, "rms_vertical_m": 0.0, "max_m": 0.0}
    return {
        "rms_m": float(np.sqrt((res**2).sum(1).mean())),
        "rms_horizontal_m": float(np.sqrt((res[:, :2] ** 2).sum(1).mean())),
        "rms_vertical_m": float(np.sqrt((res[:, 2] ** 2).mean())),
        "max_m": float(np.linalg.norm(res, axis=1).max()),
    }


def find_georef(path: str | Path) -> Path | None:
    """The georef.json that belongs to a dataset, a run folder or a run's PLY.

    Looks in ``path`` (a folder), then for a PLY ``RUN/point_cloud/iteration_N/x.ply`` in
    RUN, then in the dataset a run's ``config.json`` names (``data``): so a run trained before
    its dataset was georeferenced finds the dataset's file. None when there is none.
    """
    path = Path(path)
    folders = [path] if path.is_dir() else []
    if path.is_file():
        folders += [path.parent] + [p for p in path.parents[1:3]]
    for folder in list(folders):
        if (folder / GEOREF_FILE).is_file():
            return folder / GEOREF_FILE
    for folder in folders:
        cfg = folder / "config.json"
        if cfg.is_file():
            try:
                data = json.loads(cfg.read_text()).get("data")
            except (json.JSONDecodeError, AttributeError):
                continue
            if data:
                d = Path(data)
                d = d if d.is_dir() else d.parent
                if (d / GEOREF_FILE).is_file():
                    return d / GEOREF_FILE
    return None


def copy_into_run(data_root: str | Path | None, run_dir: str | Path) -> Path | None:
    """Copy ``DATA/georef.json`` (if any) into the run folder; returns the copy or None."""
    if data_root is None:
        return None
    src = Path(data_root) / GEOREF_FILE
    if not src.is_file():
        return None
    dst = Path(run_dir) / GEOREF_FILE
    atomic_write_text(dst, src.read_text())
    return dst


# ----------------------------------------------------------------------------- the driver
def _say(msg: str) -> None:
    import sys

    print(f"sharpsplat georef: {msg}", file=sys.stderr, flush=True)


def _gps_of_images(
    names: list[str], photos: Path | None, database: Path | None
) -> dict[str, tuple[float, float, float | None]]:
    """GPS per image name: EXIF of the photos, else COLMAP's pose priors in the database."""
    out: dict[str, tuple[float, float, float | None]] = {}
    if photos is not None:
        for n in names:
            for cand in (photos / n, photos / Path(n).name):
                if cand.is_file():
                    g = read_exif_gps(cand)
                    if g is not None:
                        out[n] = g
                    break
    if out or database is None or not database.is_file():
        return out
    try:  # the prepared dataset's database: COLMAP stored the EXIF GPS as pose priors
        import pycolmap

        db = pycolmap.Database.open(str(database))
        try:
            by_id = {im.image_id: im.name for im in db.read_all_images()}
            wanted = set(names)
            for p in db.read_all_pose_priors():  # pycolmap 4: priors belong to frames' data
                name = by_id.get(int(p.corr_data_id.id))
                wgs84 = p.coordinate_system == pycolmap.PosePriorCoordinateSystem.WGS84
                if name in wanted and wgs84 and p.has_position():
                    lat, lon, alt = (float(v) for v in np.asarray(p.position))
                    out[name] = (lat, lon, alt)
        finally:
            db.close()
    except Exception:  # an old database or pycolmap API: no priors
        return {}
    return out


def _model_images(model_dir: Path):
    from . import colmap

    recon = colmap.read_model(model_dir)
    return recon, colmap.registered_images(recon)


def _triangulate_gcps(
    obs: list[GcpObservation], recon, images: list
) -> tuple[list[dict[str, Any]], list[str]]:
    """GCPs seen in >= 2 registered images -> model points, with their reprojection errors."""
    by_base = {Path(im.name).name: im for im in images}
    groups: dict[str, list[GcpObservation]] = {}
    for o in obs:
        groups.setdefault(o.label, []).append(o)
    points, skipped = [], []
    for label, group in groups.items():
        Ps, rays, seen = [], [], []
        for o in group:
            im = by_base.get(Path(o.image).name)
            if im is None:
                continue
            cam = recon.cameras[im.camera_id]
            if not (0 <= o.pixel[0] <= cam.width and 0 <= o.pixel[1] <= cam.height):
                raise ValueError(
                    f"GCP {label}: pixel ({o.pixel[0]:.1f}, {o.pixel[1]:.1f}) lies outside "
                    f"{o.image} ({cam.width}x{cam.height}); if the GCP file is for larger "
                    "originals, pass --gcp-pixel-scale (e.g. 0.2 for 4000x3000 -> 800x600)"
                )
            ray = np.asarray(cam.cam_from_img(o.pixel.astype(np.float64)), np.float64).reshape(-1)
            Ps.append(np.asarray(im.cam_from_world().matrix(), np.float64))
            rays.append(ray[:2])
            seen.append((im, cam, o.pixel))
        if len(Ps) < 2:
            skipped.append(f"{label} ({len(Ps)} registered view{'s' if len(Ps) != 1 else ''})")
            continue
        X = triangulate(Ps, rays)
        errs = []
        for P, (_im, cam, px) in zip(Ps, seen, strict=True):
            pc = P[:, :3] @ X + P[:, 3]
            if pc[2] <= 0:
                errs.append(float("inf"))
                continue
            proj = np.asarray(cam.img_from_cam(pc), np.float64).reshape(-1)[:2]
            errs.append(float(np.linalg.norm(proj - px)))
        points.append(
            {
                "id": label,
                "crs": group[0].crs_xyz.tolist(),
                "model": X.tolist(),
                "observations": len(Ps),
                "reprojection_px": float(np.sqrt(np.mean(np.square(errs)))),
            }
        )
    return points, skipped


def georeference_dataset(
    data: str | Path,
    *,
    photos: str | Path | None = None,
    gcp_file: str | Path | None = None,
    gcp_pixel_scale: float = 1.0,
    source: str = "auto",
    model_dir: str | Path | None = None,
    write: bool = True,
) -> Georef:
    """Estimate DATA's model-to-CRS similarity and write ``DATA/georef.json``.

    Args:
        data: a prepared dataset (``sparse/0``; ``distorted/`` from ``prepare`` is used for
            GCP pixels and GPS pose priors when present).
        photos: folder of the original photos with EXIF GPS, names as in the model (default:
            ``DATA/images``; then the pose priors of ``DATA/distorted/database.db``).
        gcp_file: gcp_list.txt (CRS line, then ``x y z px py image [name]``); pixels are in the
            original photos (the distorted model's camera removes the lens distortion).
        gcp_pixel_scale: multiplies the file's pixels (0.2: a 4000x3000 file, 800x600 photos).
        source: ``auto`` (gcp when GCPs triangulate, else gps), ``gps`` or ``gcp``.
        model_dir: the model whose frame is georeferenced (default DATA's sparse/0).
        write: save ``DATA/georef.json``.

    Returns:
        The Georef; its ``report`` holds the residuals: ``cameras`` (RMS of camera centres vs
        GPS, 3D / horizontal / vertical, cameras used, outliers), ``gcps`` (RMS, per point,
        leave-one-out RMS for a gcp fit), ``gps_only_fit`` (with GCPs: where the GPS-only fit
        puts them).

    Raises:
        ValueError: no GPS and no usable GCPs, or too few of them.
    """
    from . import colmap

    data = Path(data)
    if source not in ("auto", "gps", "gcp"):
        raise ValueError(f"unknown georeference source {source!r} (auto, gps, gcp)")
    if model_dir is None:
        found = colmap.find_model_dir(data)
        if found is None:
            raise FileNotFoundError(f"no COLMAP model (sparse/0) in {data}")
        model_dir = found
    recon, images = _model_images(Path(model_dir))
    if not images:
        raise ValueError(f"{model_dir}: no registered images to georeference")
    names = [im.name for im in images]
    centers = np.stack([np.asarray(im.projection_center(), np.float64) for im in images])

    photos = Path(photos) if photos is not None else data / "images"
    gps = _gps_of_images(
        names, photos if photos.is_dir() else None, data / "distorted" / "database.db"
    )

    crs = None
    gcp_obs: list[GcpObservation] = []
    if gcp_file is not None:
        crs, gcp_obs = read_gcp_file(gcp_file, gcp_pixel_scale)
    if crs is None:
        if not gps:
            raise ValueError(
                f"{data}: no photo has a GPS position in its EXIF ({photos}) and no GCP file "
                "was given (--gcp FILE): nothing ties the model to the Earth"
            )
        lat = float(np.median([g[0] for g in gps.values()]))
        lon = float(np.median([g[1] for g in gps.values()]))
        crs = utm_crs(lat, lon)

    # Camera centres with GPS (a photo without altitude: its height is not compared).
    have = [i for i, n in enumerate(names) if n in gps and gps[n][2] is not None]
    cam_src = centers[have]
    cam_dst = gps_to_crs(np.array([gps[names[i]] for i in have], np.float64), crs) if have else None
    cam_names = [names[i] for i in have]

    gcp_points: list[dict[str, Any]] = []
    gcp_skipped: list[str] = []
    if gcp_obs:
        gcp_model = data / "distorted" / "sparse" / "0"
        if colmap.is_model_dir(gcp_model):  # pixels of the original (distorted) photos
            grecon, gimages = _model_images(gcp_model)
        else:
            grecon, gimages = recon, images
        gcp_points, gcp_skipped = _triangulate_gcps(gcp_obs, grecon, gimages)
    g_src = np.array([p["model"] for p in gcp_points], np.float64).reshape(-1, 3)
    g_dst = np.array([p["crs"] for p in gcp_points], np.float64).reshape(-1, 3)

    if source == "auto":
        source = "gcp" if len(gcp_points) >= (1 if len(cam_src) >= 3 else 3) else "gps"
    report: dict[str, Any] = {}

    gps_fit = None
    if len(cam_src) >= 3:
        gps_fit = robust_similarity(cam_src, cam_dst)
    elif source == "gps":
        raise ValueError(
            f"{data}: only {len(cam_src)} registered photos have GPS with altitude; a GPS "
            "georeference needs at least 3 (or give GCPs with --gcp FILE)"
        )

    if source == "gps":
        s, R, t, inl = gps_fit
        t = t[0]
        res = _apply(s, R, t, cam_src) - cam_dst
        report["cameras"] = {
            "used": int(inl.sum()),
            **_rms_parts(res[inl]),
            "outliers": [cam_names[i] for i in np.flatnonzero(~inl)],
            "gps_bias_m": None,
        }
        if gcp_points:
            gres = _apply(s, R, t, g_src) - g_dst
            report["gcps"] = {"used": len(gcp_points), **_rms_parts(gres), "loo_rms_m": None}
    else:
        if len(gcp_points) < 1 or (len(gcp_points) < 3 and len(cam_src) < 3):
            raise ValueError(
                f"{len(gcp_points)} GCPs triangulated ({len(gcp_skipped)} seen in fewer than "
                f"two registered photos) and {len(cam_src)} photos with GPS: a GCP "
                "georeference needs 3 GCPs, or 1 GCP and 3 photos with GPS"
            )
        s, R, t, inl, bias = _gcp_fit(cam_src, cam_dst, g_src, g_dst)
        res_c = _apply(s, R, t, cam_src) - bias - cam_dst if len(cam_src) else np.zeros((0, 3))
        if len(cam_src):
            report["cameras"] = {
                "used": int(inl.sum()),
                **_rms_parts(res_c[inl]),
                "outliers": [cam_names[i] for i in np.flatnonzero(~inl)],
                "gps_bias_m": (-bias).tolist() if len(cam_src) >= 3 else None,
            }
        gres = _apply(s, R, t, g_src) - g_dst
        loo = []
        for k in range(len(g_src)):
            keep = np.arange(len(g_src)) != k
            if keep.sum() < (1 if len(cam_src) >= 3 else 3):
                break
            try:
                sk, Rk, tk, _, _ = _gcp_fit(cam_src, cam_dst, g_src[keep], g_dst[keep])
            except ValueError:
                break
            loo.append(_apply(sk, Rk, tk, g_src[k : k + 1])[0] - g_dst[k])
        report["gcps"] = {
            "used": len(gcp_points),
            **_rms_parts(gres),
            "loo_rms_m": _rms_parts(np.array(loo))["rms_m"] if len(loo) == len(g_src) else None,
        }
        if gps_fit is not None:
            gs, gR, gt, ginl = gps_fit
            chk = _rms_parts(_apply(gs, gR, gt[0], g_src) - g_dst)
            report["gps_only_fit"] = {
                "cameras_rms_m": _rms_parts(_apply(gs, gR, gt[0], cam_src[ginl]) - cam_dst[ginl])[
                    "rms_m"
                ],
                "gcp_rms_m": chk["rms_m"],
                "gcp_rms_horizontal_m": chk["rms_horizontal_m"],
                "gcp_rms_vertical_m": chk["rms_vertical_m"],
            }
    if "gcps" in report:
        per = []
        for p, r in zip(gcp_points, _apply(s, R, t, g_src) - g_dst, strict=True):
            per.append({**p, "residual_m": r.tolist()})
        report["gcps"].update(
            {"file": str(gcp_file), "pixel_scale": gcp_pixel_scale, "points": per,
             "skipped": gcp_skipped}
        )  # fmt: skip
    elif gcp_obs:
        report["gcps"] = {"file": str(gcp_file), "used": 0, "skipped": gcp_skipped}
    heights = _apply(s, R, t, centers)[:, 2]  # every registered camera, in the CRS
    report["camera_heights_m"] = [
        float(heights.min()),
        float(np.median(heights)),
        float(heights.max()),
    ]
    report["model"] = str(model_dir)
    report["gps_photos"] = len(gps)
    report["camera_axis_down_deg"] = _down_angle(images, R)

    geo = Georef(crs, float(s), R, np.asarray(t, np.float64), source, _crs(crs).to_wkt(), report)
    if write:
        geo.save(data / GEOREF_FILE)
    return geo


def _gcp_fit(cam_src, cam_dst, g_src, g_dst):
    """GCPs fix the translation; GCPs and GPS cameras (with a common GPS bias) fix s and R.

    Returns (s, R, t [3], camera inlier mask, bias [3] = t_gcp - t_cam, the GPS offset)."""
    nc, ng = len(cam_src), len(g_src)
    if nc >= 3:
        src = np.concatenate([cam_src, g_src])
        dst = np.concatenate([cam_dst, g_dst])
        w = np.concatenate([np.full(nc, SIGMA_GPS_M**-2), np.full(ng, SIGMA_GCP_M**-2)])
        grp = np.concatenate([np.zeros(nc, np.int64), np.ones(ng, np.int64)])
        trim = np.concatenate([np.ones(nc, bool), np.zeros(ng, bool)])
        s, R, t, inl = robust_similarity(src, dst, weights=w, groups=grp, trim=trim)
        return s, R, t[1], inl[:nc], t[1] - t[0]
    s, R, t = umeyama(g_src, g_dst)
    return s, R, t[0], np.ones(nc, bool), np.zeros(3)


def _down_angle(images: list, R: np.ndarray) -> float:
    """Median angle (degrees) between the cameras' optical axes, in the CRS, and straight down:
    near 0 for a nadir flight (a check that "up" came out up)."""
    dirs = np.stack([np.asarray(im.viewing_direction(), np.float64) for im in images]) @ R.T
    cosang = np.clip(-dirs[:, 2] / np.linalg.norm(dirs, axis=1), -1.0, 1.0)
    return float(np.degrees(np.median(np.arccos(cosang))))


def parse_crs_name(text: str) -> str:
    """Normalise a CRS spelling to "EPSG:XXXX" where possible (for comparing --crs)."""
    m = re.fullmatch(r"(?i)\s*epsg:(\d+)\s*", text)
    if m:
        return f"EPSG:{int(m.group(1))}"
    if text.strip().isdigit():
        return f"EPSG:{int(text)}"
    return crs_name(_crs(text))
