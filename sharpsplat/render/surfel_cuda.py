"""The ``cuda`` backend for 2DGS surfels: gsplat's ``rasterization_2dgs`` (gsplat 1.5.x) behind
`rasterize_surfels`' outputs.

Imported only when this backend is used. Where gsplat's surfels differ from the ``cpu`` and
``reference`` semantics (render/surfel.py), all inside its kernels:

- alpha is clamped at 0.999 (as its 3DGS kernels; warned once per other ``alpha_max``);
- depth: gsplat composites each surfel's *centre* depth, ours the depth where the pixel's ray
  meets the disk (or the centre's where the screen-space low-pass bound wins). Expected depth,
  median depth and the distortion (from this module's sum of w z^2, composited as a fourth
  feature channel: the same formula, `surfel.distortion`) all use the centre depth here. On
  a disk facing the camera the two agree; they part with the disk's tilt and size;
- the median depth: where the transmittance never falls to 0.5, gsplat keeps the last surfel's
  depth, ours 0;
- footprints: gsplat's 3.33-sigma box of the disk (at least a pixel), ours the box where alpha
  can reach 1/255 (opacity-aware) united with the low-pass disk; sub-pixel surfels may lose a
  few low-pass pixels here;
- a ray behind the camera that meets the disk's plane is kept by gsplat, skipped by ours.

Images and alpha agree with the reference where none of these applies (a GPU check:
``scripts/check_cuda.py``, ``tests/render/test_cuda.py``); nothing here has run on a GPU yet.
``normals`` come back in the camera frame (gsplat turns them into the world frame; undone
here), ``means2d.grad`` is gsplat's screen-space densification gradient (``gradient_2dgs``),
filled by a hook as the 3DGS cuda backend does (render/cuda.py). gsplat's kernel forms it
from the ray transform's translation gradient times the depth (the derivative of a screen
shift, as ours) but reads that gradient while its threads are still adding to it, so it may
differ from the exact sum; the GPU check's "grad means2d" will say by how much.
"""

from __future__ import annotations

import weakref

import torch

from sharpsplat.render.cuda import gsplat_function, warn_alpha_max


def rasterize_surfels_cuda(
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
    background: torch.Tensor | None,
    alpha_max: float,
    near_plane: float,
    far_plane: float,
) -> dict[str, torch.Tensor]:
    """`rasterize_surfels` on CUDA tensors through gsplat (arguments and outputs as there:
    means [N, 3], quats [N, 4], scales [N, 2], opacities [N], feats [N, F]), except that
    "zz" [H, W, 1], the composited sum(w z^2), stands for the distortion."""
    rasterization_2dgs = gsplat_function("rasterization_2dgs")
    warn_alpha_max(alpha_max, stacklevel=4)
    n, nf = means.shape[0], feats.shape[1]
    if n == 0:  # gsplat does not accept empty inputs: nothing in front of the background
        return _empty(feats, width, height, background)
    cz = (means @ viewmat[2, :3] + viewmat[2, 3])[:, None]  # the centre depth gsplat composites
    colors = torch.cat([feats, cz * cz], dim=-1)  # + sum(w z^2) for the distortion
    bg = torch.zeros(1, nf + 1, dtype=feats.dtype, device=feats.device)
    if background is not None:
        bg[0, :3] = background
    scales3 = torch.cat([scales, torch.ones_like(scales[:, :1])], dim=-1)  # gsplat ignores the 3rd
    # colours per camera, [1, N, F + 1]: gsplat appends its [1, N] depths to them
    render, alphas, normals_world, _, _, median, meta = rasterization_2dgs(
        means, quats, scales3, opacities, colors[None], viewmat[None], K[None], width, height,
        near_plane=near_plane, far_plane=far_plane, sh_degree=None, packed=False,
        tile_size=16, backgrounds=bg, render_mode="RGB+ED", distloss=False,
    )  # fmt: skip
    render, alpha = render[0], alphas[0]  # [H, W, F + 2]: feats, z^2 sum, expected depth
    depth = render[..., -1:]
    zz = render[..., nf : nf + 1]  # the background adds 0 to this channel
    rgb = render[..., :nf]
    # gsplat's densification gradient: the leaf means2d's .grad, as the cpu backend's
    means2d = meta["means2d"][0].detach().clone().requires_grad_(means.requires_grad)
    dens = meta.get("gradient_2dgs")
    if means2d.requires_grad and dens is not None and dens.requires_grad:
        view = weakref.ref(means2d)

        def _fill_grad(g: torch.Tensor) -> None:
            m2 = view()
            if m2 is not None:
                m2.grad = g[0].clone() if m2.grad is None else m2.grad + g[0]

        dens.register_hook(_fill_grad)
    radii = meta["radii"][0]
    if radii.dim() == 2:  # per-axis radii
        radii = radii.max(dim=-1).values
    isect = meta.get("isect_ids")
    return {
        "feats": rgb,
        "alpha": alpha,
        "depth": depth,
        "median_depth": median[0],
        "zz": zz,  # sum(w z^2): `rasterize_surfels` makes the distortion of it
        "normals": normals_world[0] @ viewmat[:3, :3].T,  # gsplat returns R^T n_camera
        "radii": radii.to(torch.int32),
        "depths": meta["depths"][0].detach(),
        "means2d": means2d,
        "n_intersections": int(isect.numel()) if isect is not None else -1,
    }


def _empty(
    feats: torch.Tensor, width: int, height: int, background: torch.Tensor | None
) -> dict[str, torch.Tensor]:
    """The outputs for no surfels: the background, zero alpha, depth and normals."""
    z = feats.new_zeros
    out = z(height, width, feats.shape[1])
    if background is not None:
        out[..., :3] = background
    i32 = torch.zeros(0, dtype=torch.int32, device=feats.device)
    return {
        "feats": out, "alpha": z(height, width, 1), "depth": z(height, width, 1),
        "median_depth": z(height, width, 1), "zz": z(height, width, 1),
        "normals": z(height, width, 3), "radii": i32, "depths": z(0), "means2d": z(0, 2),
        "n_intersections": 0,
    }  # fmt: skip
