"""2D Gaussian surfels (Huang et al., "2D Gaussian Splatting for Geometrically Accurate Radiance
Fields", SIGGRAPH 2024): the geometry every backend shares, and the plain-PyTorch reference.

A surfel is a planar disk: centre p, tangent axes t_u, t_v (the first two columns of its
rotation) with scales s_u, s_v, normal t_w = t_u x t_v. In the camera frame (viewmat [R | t])
its points are X(u, v) = c + u a + v b with c = R p + t, a = s_u R t_u, b = s_v R t_v. The ray
through pixel (x, y) has direction d = ((x - cx) / fx, (y - cy) / fy, 1), so the ray meets the
plane at depth lambda = (c . n) / (d . n) with n = a x b, where

    u = lambda (d . U) - c . U,   v = lambda (d . V) - c . V,
    U = (b x n) / |n|^2,          V = (n x a) / |n|^2

(the dual basis of a, b in the plane). d . n, d . U and d . V are affine in the pixel, so each
surfel is fully described per image by GEOM_DIM numbers (`surfel_geometry`), and every backend
evaluates the same formulas per pixel:

    rho3 = u^2 + v^2                 (inf when the ray misses: d . n ~ 0 or lambda <= 0)
    rho2 = 2 |(x, y) - mu|^2         (the screen-space low-pass bound, sigma = sqrt(2) / 2,
                                      mu the projected centre: a surfel seen edge-on still
                                      covers a pixel, as in the paper)
    alpha = min(alpha_max, o exp(-min(rho3, rho2) / 2)), skipped below 1/255
    z = lambda where rho3 <= rho2, else the centre's depth c_z

Features (colour, the normal facing the camera) are composited front to back in the order of
the centres' depths, with the 3DGS rules for alpha_max, 1/255 and the stopping transmittance.
Outputs per pixel: the features, alpha, the expected depth sum(w z) / sum(w), and the median
depth (the z of the surfel at which transmittance first drops to 0.5 or below; 2DGS meshes from
it).
"""

from __future__ import annotations

import math

import torch

from sharpsplat.render.reference import ALPHA_MIN, T_MIN, quat_to_rotmat
from sharpsplat.render.types import TILE_SIZE

# Columns of the per-surfel geometry, [N, GEOM_DIM]: n (3), U (3), V (3), c.n, c.U, c.V,
# the projected centre mu (2), the centre's depth c_z.
GEOM_DIM = 15
N_, U_, V_, CN, CU, CV, MU, CZ = 0, 3, 6, 9, 10, 11, 12, 14
PARALLEL_EPS = 1e-10  # |d . n| below this: the ray runs along the plane (only rho2 counts)
MEDIAN_T = 0.5  # the median depth is where transmittance first falls to this or below
SURFEL_BACKENDS = ("cpu", "reference", "cuda")


def camera_frame(
    means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, viewmat: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The surfels in the camera frame (differentiable), computed once per render.

    Args: means [N, 3], quats [N, 4] (w, x, y, z), scales [N, 2] (s_u, s_v > 0), viewmat
        [4, 4] world-to-camera.
    Returns: centres c [N, 3], scaled tangent axes a = s_u R t_u and b = s_v R t_v [N, 3], and
        the unit normal R t_w [N, 3] (not yet turned towards the camera).
    """
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    rot = quat_to_rotmat(quats)  # [N, 3, 3], columns t_u, t_v, t_w
    c = means @ R.T + t
    a = (rot[:, :, 0] * scales[:, :1]) @ R.T
    b = (rot[:, :, 1] * scales[:, 1:2]) @ R.T
    return c, a, b, rot[:, :, 2] @ R.T


def project(c: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """[N, 2] pixel positions of camera-frame points c [N, 3] (z = 0 guarded, culled anyway)."""
    cz = c[:, 2]
    zs = torch.where(cz.abs() > 0, cz, torch.ones_like(cz))
    return torch.stack([K[0, 0] * c[:, 0] / zs + K[0, 2], K[1, 1] * c[:, 1] / zs + K[1, 2]], -1)


def surfel_geometry(
    c: torch.Tensor, a: torch.Tensor, b: torch.Tensor, w: torch.Tensor, K: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-surfel image-space geometry (differentiable) and the normal facing the camera.

    Args: the `camera_frame` of the surfels (c possibly shifted, see `rasterize_surfels`),
        K [3, 3].
    Returns: geom [N, GEOM_DIM] (columns above), normals [N, 3] unit, camera frame, turned
        towards the camera (c . normal <= 0).
    """
    n = torch.linalg.cross(a, b)
    nn = (n * n).sum(-1, keepdim=True)
    nn = torch.where(nn > 0, nn, torch.ones_like(nn))  # degenerate: culled by the footprint
    U = torch.linalg.cross(b, n) / nn
    V = torch.linalg.cross(n, a) / nn
    cz = c[:, 2]
    # `project` inline: one cz node for mu and the depth column keeps the gradients' summation
    # order, so training runs stay bit-identical to those already stored
    zs = torch.where(cz.abs() > 0, cz, torch.ones_like(cz))
    mu = torch.stack([K[0, 0] * c[:, 0] / zs + K[0, 2], K[1, 1] * c[:, 1] / zs + K[1, 2]], -1)
    geom = torch.cat(
        [n, U, V, (c * n).sum(-1, keepdim=True), (c * U).sum(-1, keepdim=True),
         (c * V).sum(-1, keepdim=True), mu, cz[:, None]],
        dim=-1,
    )  # fmt: skip
    flip = torch.where((w * c).sum(-1, keepdim=True) > 0, -1.0, 1.0)
    return geom, w * flip


@torch.no_grad()
def surfel_footprint(
    c: torch.Tensor,
    a: torch.Tensor,
    b: torch.Tensor,
    mu: torch.Tensor,
    opacities: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    near_plane: float,
    far_plane: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Screen radius and tile rectangle of each surfel: the bounding box of the projected
    square [-k, k]^2 of its plane, k = sqrt(2 ln(255 o)) (beyond it alpha < 1/255), united
    with the low-pass disk of radius sqrt(ln(255 o)) around its projected centre ``mu``; the
    whole image when a corner is behind the near plane (rare, conservative).

    Args: the `camera_frame` c, a, b, the projected centres mu [N, 2], opacities [N], K.
    Returns: radius [N] float (half the larger side of the box, 0 = culled), rect [N, 4] long
    (x0, x1, y0, y1 in tiles, half-open; zeros where culled), box [N, 4] float32 (x0, x1, y0,
    y1 in pixels: no pixel centre outside it gets alpha >= 1/255; the cpu kernel skips them).
    """
    lg = torch.log(255.0 * opacities.clamp_min(1e-30))
    k = torch.sqrt(2.0 * lg.clamp_min(0.0))
    corners = torch.stack(
        [c + k[:, None] * (sa * a + sb * b) for sa in (-1, 1) for sb in (-1, 1)], dim=1
    )  # [N, 4, 3]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z = corners[..., 2]
    behind = (z <= near_plane).any(dim=1)
    zs = torch.where(z > near_plane, z, torch.ones_like(z))
    px = fx * corners[..., 0] / zs + cx
    py = fy * corners[..., 1] / zs + cy
    cz = c[:, 2]
    r2 = torch.sqrt(lg.clamp_min(0.0))
    x0 = torch.minimum(px.min(1).values, mu[:, 0] - r2)
    x1 = torch.maximum(px.max(1).values, mu[:, 0] + r2)
    y0 = torch.minimum(py.min(1).values, mu[:, 1] - r2)
    y1 = torch.maximum(py.max(1).values, mu[:, 1] + r2)
    x0 = torch.where(behind, torch.zeros_like(x0), x0)
    y0 = torch.where(behind, torch.zeros_like(y0), y0)
    x1 = torch.where(behind, torch.full_like(x1, width), x1)
    y1 = torch.where(behind, torch.full_like(y1, height), y1)
    n = torch.linalg.cross(a, b)
    ok = (cz > near_plane) & (cz < far_plane) & (lg > 0) & ((n * n).sum(-1) > 0)
    tiles_x, tiles_y = math.ceil(width / TILE_SIZE), math.ceil(height / TILE_SIZE)
    tx0 = torch.floor(x0 / TILE_SIZE).clamp(0, tiles_x)
    tx1 = torch.ceil(x1 / TILE_SIZE).clamp(0, tiles_x)
    ty0 = torch.floor(y0 / TILE_SIZE).clamp(0, tiles_y)
    ty1 = torch.ceil(y1 / TILE_SIZE).clamp(0, tiles_y)
    hit = ok & (tx1 > tx0) & (ty1 > ty0)
    radius = torch.ceil(0.5 * torch.maximum(x1 - x0, y1 - y0)).clamp(1.0, 1e9)
    radius = torch.where(hit, radius, torch.zeros_like(radius))
    rect = torch.stack([tx0, tx1, ty0, ty1], dim=-1).long()
    rect[~hit] = 0
    box = torch.stack([x0, x1, y0, y1], dim=-1).float()  # pixels; a small margin for rounding
    return radius, rect, box + torch.tensor([-0.01, 0.01, -0.01, 0.01], device=box.device)


def distortion(alpha: torch.Tensor, depth: torch.Tensor, zz: torch.Tensor) -> torch.Tensor:
    """The 2DGS depth distortion per pixel, sum over pairs i < j of w_i w_j (z_i - z_j)^2,
    from three composited sums: A = sum w (alpha), Z = sum w z (= depth * A), Q = sum w z^2:
    the pair sum is A Q - Z^2 (both sides expand to the same sums), [H, W, 1]. Zero for one
    surfel; it grows as the weight spreads along the ray."""
    Z = depth * alpha
    return alpha * zz - Z * Z


def surfel_alpha_depth(
    geom: torch.Tensor,
    opacities: torch.Tensor,
    pix: torch.Tensor,
    K: torch.Tensor,
    alpha_max: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """alpha [P, n] and intersection depth z [P, n] of n surfels at P pixel centres [P, 2]."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    dx = ((pix[:, 0] - cx) / fx)[:, None]
    dy = ((pix[:, 1] - cy) / fy)[:, None]
    g = geom[None]  # [1, n, GEOM_DIM]

    def dot(col: int) -> torch.Tensor:  # d . (g[col], g[col+1], g[col+2]), [P, n]
        return dx * g[..., col] + dy * g[..., col + 1] + g[..., col + 2]

    dn = dot(N_)
    hit = dn.abs() > PARALLEL_EPS
    lam = g[..., CN] / torch.where(hit, dn, torch.ones_like(dn))
    hit = hit & (lam > 0)
    u = lam * dot(U_) - g[..., CU]
    v = lam * dot(V_) - g[..., CV]
    rho3 = torch.where(hit, u * u + v * v, torch.full_like(u, math.inf))
    ex = pix[:, None, 0] - g[..., MU]
    ey = pix[:, None, 1] - g[..., MU + 1]
    rho2 = 2.0 * (ex * ex + ey * ey)
    use3 = rho3 <= rho2
    rho = torch.where(use3, rho3, rho2)
    alpha = torch.clamp_max(opacities[None] * torch.exp(-0.5 * rho), alpha_max)
    alpha = torch.where(alpha >= ALPHA_MIN, alpha, torch.zeros_like(alpha))
    z = torch.where(use3, lam, g[..., CZ].expand_as(lam))
    return alpha, z


def composite_surfels(
    geom: torch.Tensor,
    feats: torch.Tensor,
    opacities: torch.Tensor,
    pix: torch.Tensor,
    K: torch.Tensor,
    alpha_max: float,
) -> tuple[torch.Tensor, ...]:
    """Front-to-back compositing of n depth-sorted surfels over P pixels (no background).

    Returns: feats [P, F], alpha [P], expected depth [P] (0 where nothing), median depth [P]
    (0 where transmittance never falls to MEDIAN_T; no gradient), sum(w z^2) [P].
    """
    alpha, z = surfel_alpha_depth(geom, opacities, pix, K, alpha_max)
    keep = torch.cumprod(1 - alpha.detach(), dim=1) >= T_MIN
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    trans = torch.cumprod(1 - alpha, dim=1)
    t_before = torch.cat([torch.ones_like(trans[:, :1]), trans[:, :-1]], dim=1)
    w = alpha * t_before
    t_final = trans[:, -1] if trans.shape[1] else torch.ones_like(pix[:, 0])
    acc = 1 - t_final
    acc_safe = torch.where(acc > 0, acc, torch.ones_like(acc))
    depth = torch.where(acc > 0, (w * z).sum(1) / acc_safe, torch.zeros_like(acc))
    with torch.no_grad():
        median = torch.zeros_like(acc)
        if trans.shape[1]:
            below = trans <= MEDIAN_T
            first = torch.where(below.any(1), below.float().argmax(1), -1)
            zm = z.gather(1, first.clamp_min(0)[:, None])[:, 0]
            median = torch.where(first >= 0, zm, median)
    return w @ feats, acc, depth, median, (w * z * z).sum(1)


def rasterize_surfels(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    feats: torch.Tensor,
    viewmat: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    *,
    backend: str = "cpu",
    background: torch.Tensor | None = None,
    alpha_max: float = 0.99,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
) -> dict[str, torch.Tensor]:
    """Surfels rendered by ``backend``: "cpu" (our C++ kernel, float32), "reference" (tile
    by tile with dense [pixels, surfels] matrices in plain PyTorch: slow, obvious, any float
    dtype; both composite the same geometry, `surfel_geometry`, one `camera_frame`) or "cuda"
    (gsplat's 2DGS kernels on CUDA tensors: render/surfel_cuda.py, where its semantics differ).

    Args: means [N, 3], quats [N, 4], scales [N, 2], opacities [N], feats [N, F] (composited
        as they are; the first three get ``background`` [3] behind them when given).
    Returns: {"feats": [H, W, F], "alpha": [H, W, 1], "depth": [H, W, 1] expected,
        "median_depth": [H, W, 1], "distortion": [H, W, 1] (`distortion`, camera-depth units
        squared), "normals": [H, W, 3] (camera frame, facing the camera),
        "radii": [N], "depths": [N] centre depths, "means2d": [N, 2] projected centres whose
        ``.grad`` after backward is the screen-space gradient, "n_intersections"}.
    """
    if backend not in SURFEL_BACKENDS:
        raise ValueError(
            f"surfels render on the {', '.join(map(repr, SURFEL_BACKENDS))} backend, not {backend!r}"
        )
    if backend == "cuda":
        from sharpsplat.render.surfel_cuda import rasterize_surfels_cuda

        out = rasterize_surfels_cuda(
            means, quats, scales, opacities, feats, viewmat, K, width, height,
            background=background, alpha_max=alpha_max, near_plane=near_plane,
            far_plane=far_plane,
        )  # fmt: skip
        out["distortion"] = distortion(out["alpha"], out["depth"], out.pop("zz"))
        return out
    # the camera frame in PyTorch for the reference; the cpu backend computes it in C++
    frame = None if backend == "cpu" else camera_frame(means, quats, scales, viewmat)
    with torch.no_grad():
        centres = means @ viewmat[:3, :3].T + viewmat[:3, 3] if frame is None else frame[0]
        mu = project(centres, K)
    # means2d: a leaf holding the projected centres; each surfel is moved parallel to the
    # image plane by (means2d - mu) = 0 pixels, so means2d.grad is the screen-space gradient
    # densification thresholds (as 3DGS's means2d).
    means2d = mu.clone().requires_grad_(means.requires_grad)
    if frame is None:  # the same geometry and footprints, in C++
        from sharpsplat.render.surfel_cpu import composite_surfels_cpu, surfel_setup_cpu

        geom, normals, radius, rect, box = surfel_setup_cpu(
            means, quats, scales, means2d, opacities, viewmat, K, width, height, near_plane,
            far_plane,
        )  # fmt: skip
    else:
        c, a, b, w = frame
        z = c[:, 2:].detach()
        shift = (means2d - mu) * z / torch.stack([K[0, 0], K[1, 1]])
        geom, normals = surfel_geometry(c + torch.cat([shift, torch.zeros_like(z)], -1), a, b, w, K)
        radius, rect, box = surfel_footprint(
            c.detach(), a.detach(), b.detach(), mu, opacities.detach(), K, width, height,
            near_plane, far_plane,
        )  # fmt: skip
    allf = torch.cat([feats, normals], dim=-1)
    if backend == "cpu":
        f, alpha, depth, median, zz = composite_surfels_cpu(
            geom, allf, opacities, rect, box, K, width, height, alpha_max
        )
    else:
        f, alpha, depth, median, zz = _composite_reference(
            geom, allf, opacities, radius, rect, K, width, height, alpha_max
        )
    alpha, depth = alpha[..., None], depth[..., None]
    out_feats = f[..., : feats.shape[1]]
    if background is not None:
        bg = torch.zeros(feats.shape[1], dtype=f.dtype, device=f.device)
        bg[:3] = background
        out_feats = out_feats + (1 - alpha) * bg
    return {
        "feats": out_feats,
        "alpha": alpha,
        "depth": depth,
        "median_depth": median[..., None],
        "distortion": distortion(alpha, depth, zz[..., None]),
        "normals": f[..., feats.shape[1] :],
        "radii": radius.to(torch.int32),
        "depths": geom[:, CZ].detach(),
        "means2d": means2d,
        "n_intersections": int(((rect[:, 1] - rect[:, 0]) * (rect[:, 3] - rect[:, 2])).sum()),
    }


def rasterize_surfels_reference(*args, **kwargs) -> dict[str, torch.Tensor]:
    """`rasterize_surfels` on the reference backend."""
    return rasterize_surfels(*args, backend="reference", **kwargs)


def _composite_reference(
    geom: torch.Tensor,
    allf: torch.Tensor,
    opacities: torch.Tensor,
    radius: torch.Tensor,
    rect: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    alpha_max: float,
) -> tuple[torch.Tensor, ...]:
    """The reference compositing, tile by tile: feats [H, W, F], alpha, expected depth,
    median depth and sum(w z^2), each [H, W] (the outputs of `composite_surfels_cpu`)."""
    order = torch.sort(geom[:, CZ].detach(), stable=True).indices
    order = order[radius[order] > 0]
    r = rect[order]
    dev, dt = geom.device, geom.dtype
    tiles_x, tiles_y = math.ceil(width / TILE_SIZE), math.ceil(height / TILE_SIZE)
    parts: list[tuple[torch.Tensor, ...]] = []
    index = []
    for ty in range(tiles_y):
        ys = torch.arange(ty * TILE_SIZE, min((ty + 1) * TILE_SIZE, height), device=dev)
        in_row = (r[:, 2] <= ty) & (ty < r[:, 3])
        for tx in range(tiles_x):
            xs = torch.arange(tx * TILE_SIZE, min((tx + 1) * TILE_SIZE, width), device=dev)
            ids = order[in_row & (r[:, 0] <= tx) & (tx < r[:, 1])]
            gy, gx = torch.meshgrid(ys, xs, indexing="ij")
            index.append((gy * width + gx).reshape(-1))
            pix = torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=-1).to(dt) + 0.5
            parts.append(composite_surfels(geom[ids], allf[ids], opacities[ids], pix, K, alpha_max))
    inv = torch.empty(height * width, dtype=torch.long, device=dev)
    inv[torch.cat(index)] = torch.arange(height * width, device=dev)
    f, *rest = (torch.cat([p[i] for p in parts])[inv] for i in range(5))
    return (f.reshape(height, width, -1), *(x.reshape(height, width) for x in rest))
