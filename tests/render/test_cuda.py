"""``cuda`` (gsplat) vs ``reference`` on the GPU; skipped without a GPU and gsplat."""

from __future__ import annotations

import pytest
import torch

from sharpsplat.render import available_backends
from sharpsplat.render.parity import compare
from sharpsplat.render.synthetic import random_scene

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(
        not torch.cuda.is_available() or "cuda" not in available_backends(),
        reason="needs a CUDA GPU and gsplat",
    ),
]


@pytest.mark.parametrize("sh_degree, seed", [(None, 0), (0, 1), (3, 2)])
def test_cuda_parity(sh_degree, seed):
    # Opacity <= 0.35 and alpha_max 0.999: where gsplat's kernels and our semantics coincide.
    sc = random_scene(400, 70, 50, sh_degree=sh_degree, seed=seed, fx_ratio=1.2,
                      principal=(0.45, 0.55), opacity=(0.05, 0.35))  # fmt: skip
    kw = dict(sh_degree=sh_degree, background=torch.tensor([0.2, 0.5, 0.9]), alpha_max=0.999)
    compare(sc.args(), kw, backend="cuda", device="cuda", exact_bins=False)


def test_cuda_means2d_grad_and_auto_backend():
    from sharpsplat.render import rasterize

    sc = random_scene(100, 40, 30, sh_degree=None, seed=3)
    params = [p.cuda().requires_grad_(True) for p in sc.params()]
    out = rasterize(*params, sc.viewmat.cuda(), sc.K.cuda(), 40, 30)
    assert out.backend == "cuda"
    out.image.sum().backward()
    assert out.means2d.grad is not None and out.means2d.grad.shape == (100, 2)


@pytest.mark.parametrize("seed", [0, 1])
def test_cuda_surfels_parity(seed):
    # gsplat's 2DGS kernels against the reference: images, alpha, normals and gradients (depth
    # differs by definition: render/surfel_cuda.py). Never run yet: no GPU has been lent.
    from sharpsplat.render.parity import measure_surfels, random_surfels

    err = measure_surfels(random_surfels(60, 48, 40, seed), backend="cuda", device="cuda")
    bad = {k: e for k, e in err.items() if e > (1e-4 if k.startswith("grad") else 1e-5)}
    assert not bad, bad
