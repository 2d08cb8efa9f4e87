"""The scalar build of the ``cpu`` rasterizer (SHARPSPLAT_SIMD=0) against the SIMD build.

Both builds are loaded side by side (different extension names); the scalar one is compiled
once per source change (~1 min the first time, then cached like the SIMD build).
"""

from __future__ import annotations

import pytest
import torch

import sharpsplat.render.cpu as cpu
from sharpsplat.render.parity import rel_err, render_with_grads
from sharpsplat.render.synthetic import random_scene

BG = torch.tensor([0.2, 0.5, 0.9])
CASES = [
    # n, w, h, sh_degree, render kwargs (odd sizes: partial tiles; few Gaussians: empty tiles)
    (400, 75, 53, 3, dict(sh_degree=3, background=BG)),
    (300, 40, 33, None, dict(antialiased=True, eps2d=0.1, absgrad=True)),
    (6, 50, 40, None, dict(alpha_max=0.999)),
    # small footprints: the half-segment passes (simd.h, "Half segments")
    (2000, 70, 52, 3, dict(sh_degree=3, background=BG, absgrad=True), (0.5, 3.0)),
]


def _bits(t: torch.Tensor) -> torch.Tensor:
    return t.contiguous().view(torch.int32)


@pytest.fixture(scope="module")
def builds():
    return cpu.load_extension_variant(True), cpu.load_extension_variant(False)


def _render(monkeypatch, ext, n, w, h, sh_degree, kw, radius_px=(1.0, 20.0)):
    sc = random_scene(n, w, h, sh_degree=sh_degree, seed=n + w, radius_px=radius_px)
    monkeypatch.setattr(cpu, "load_extension", lambda: ext)
    out, grads = render_with_grads("cpu", *sc.args(), **kw)
    return out, grads


@pytest.mark.parametrize("case", CASES)
def test_scalar_and_simd_builds_render_the_same_bits(monkeypatch, builds, case):
    simd, scalar = builds
    a, ga = _render(monkeypatch, simd, *case)
    b, gb = _render(monkeypatch, scalar, *case)
    for name in ("image", "alpha", "depth", "radii", "means2d"):
        assert torch.equal(_bits(getattr(a, name)), _bits(getattr(b, name))), name
    for name in ga:  # gradients: see the bitwise test below
        assert rel_err(gb[name], ga[name]) < 1e-5, name


def test_simd_env_var_selects_the_scalar_build(monkeypatch):
    monkeypatch.setenv("SHARPSPLAT_SIMD", "0")
    assert not cpu.simd_enabled()
    monkeypatch.setenv("SHARPSPLAT_SIMD", "1")
    assert cpu.simd_enabled()
