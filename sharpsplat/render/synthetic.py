"""Random Gaussian scenes with controlled screen footprints, for tests and benchmarks."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class RandomScene:
    """Inputs for `rasterize` (float32, CPU). ``colors`` is SH [N, 16, 3] if sh_degree else RGB."""

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    colors: torch.Tensor
    viewmat: torch.Tensor
    K: torch.Tensor
    width: int
    height: int
    sh_degree: int | None

    def args(self) -> tuple:
        """Positional arguments of `rasterize`, in order."""
        return (
            self.means, self.quats, self.scales, self.opacities, self.colors,
            self.viewmat, self.K, self.width, self.height,
        )  # fmt: skip

    def params(self) -> list[torch.Tensor]:
        """The per-Gaussian tensors (those that get gradients)."""
        return [self.means, self.quats, self.scales, self.opacities, self.colors]


def random_scene(
    n: int,
    width: int,
    height: int,
    *,
    sh_degree: int | None = 3,
    radius_px: tuple[float, float] = (1.0, 20.0),
    opacity: tuple[float, float] = (0.05, 0.95),
    margin: float = 0.1,
    fx_ratio: float = 1.0,
    principal: tuple[float, float] = (0.5, 0.5),
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
) -> RandomScene:
    """N Gaussians in front of a camera, each with a 3-sigma screen radius in ``radius_px``.

    The camera is rotated and translated (not identity) so the world-to-camera path is
    exercised. ``margin`` lets that fraction of the image size hang outside the borders;
    ``fx_ratio`` = fx / fy; ``principal`` = (cx / width, cy / height).
    """
    g = torch.Generator().manual_seed(seed)

    def rand(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=g, dtype=torch.float64)

    fy = 0.9 * max(width, height)
    fx = fy * fx_ratio
    cx, cy = principal[0] * width, principal[1] * height
    K = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float64)
    z = 2.0 + 4.0 * rand(n)
    px = (-margin + (1 + 2 * margin) * rand(n)) * width
    py = (-margin + (1 + 2 * margin) * rand(n)) * height
    cam = torch.stack([(px - cx) / fx * z, (py - cy) / fy * z, z], dim=-1)
    # Radius r = 3 sigma_px, sigma_px = s f / z: pick a log-uniform radius, then anisotropy.
    lo, hi = radius_px
    r = torch.exp(torch.log(torch.tensor(lo)) + rand(n) * (torch.log(torch.tensor(hi / lo))))
    s = (r / 3.0 * z / fy)[:, None] * torch.exp(0.5 * (rand(n, 3) - 0.5))
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    # Camera pose: a small rotation about a tilted axis and a translation.
    ang = 0.3
    ax = torch.tensor([0.3, 1.0, 0.2], dtype=torch.float64)
    ax = ax / ax.norm()
    Kx = torch.tensor([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
    R = torch.eye(3, dtype=torch.float64) + torch.sin(torch.tensor(ang)) * Kx
    R = R + (1 - torch.cos(torch.tensor(ang))) * Kx @ Kx
    t = torch.tensor([0.2, -0.1, 0.5], dtype=torch.float64)
    viewmat = torch.eye(4, dtype=torch.float64)
    viewmat[:3, :3], viewmat[:3, 3] = R, t
    means = (cam - t) @ R  # world = R^T (cam - t)
    op = opacity[0] + (opacity[1] - opacity[0]) * rand(n)
    if sh_degree is None:
        colors = rand(n, 3)
    else:
        colors = 0.15 * torch.randn(n, 16, 3, generator=g, dtype=torch.float64)
        colors[:, 0] = (rand(n, 3) - 0.5) / 0.28209479177387814
    return RandomScene(
        means=means.to(dtype),
        quats=quats.to(dtype),
        scales=s.to(dtype),
        opacities=op.to(dtype),
        colors=colors.to(dtype),
        viewmat=viewmat.to(dtype),
        K=K.to(dtype),
        width=width,
        height=height,
        sh_degree=sh_degree,
    )
