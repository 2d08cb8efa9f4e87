"""The C++ ``cpu`` backend against the reference: forward, every gradient, edge cases."""

from __future__ import annotations

import math

import pytest
import torch

from sharpsplat.render import rasterize
from sharpsplat.render.parity import compare, rel_err, render_with_grads
from sharpsplat.render.synthetic import random_scene

BG = torch.tensor([0.2, 0.5, 0.9])


@pytest.mark.parametrize(
    "n, w, h, sh_degree, seed, fx_ratio, principal",
    [
        (300, 75, 53, None, 0, 1.0, (0.5, 0.5)),
        (300, 64, 48, 0, 1, 1.3, (0.5, 0.5)),
        (400, 70, 50, 1, 2, 0.8, (0.3, 0.65)),
        (400, 50, 66, 2, 3, 1.0, (0.7, 0.4)),
        (500, 81, 47, 3, 4, 1.15, (0.45, 0.55)),
    ],
)
def test_parity_random_scenes(n, w, h, sh_degree, seed, fx_ratio, principal):
    sc = random_scene(n, w, h, sh_degree=sh_degree, seed=seed, fx_ratio=fx_ratio,
                      principal=principal)  # fmt: skip
    a, b, _, _ = compare(sc.args(), dict(sh_degree=sh_degree, background=BG))
    assert a.n_intersections > n  # the scenes really cover several tiles
    assert 0.3 < b.alpha.mean().item() < 1.0


@pytest.mark.parametrize("absgrad", [False, True])
def test_parity_small_gaussians_half_segments(absgrad):
    # Footprints of 0.5-3 px mostly reach one half of a 16-pixel tile row only, which the
    # kernels then process as half-width vectors (simd.h, "Half segments"); some straddle the
    # middle or the tile edges, some reach both halves. (absgrad: its instantiation of the
    # backward; its own sums are held to the reference in test_antialias.py.)
    sc = random_scene(2500, 70, 52, sh_degree=3, radius_px=(0.5, 3.0), seed=31)
    kw = dict(sh_degree=3, background=BG, absgrad=absgrad)
    a, b, _, _ = compare(sc.args(), kw)
    assert 0.3 < b.alpha.mean().item() < 1.0


def test_parity_alpha_max_and_extra_sh_coefficients():
    # gsplat's alpha_max, and a degree-1 render of degree-3 coefficients (extra ones ignored,
    # their gradient zero).
    sc = random_scene(300, 48, 40, sh_degree=3, opacity=(0.9, 1.0), seed=5)
    _, _, ga, gb = compare(sc.args(), dict(sh_degree=1, alpha_max=0.999))
    assert ga["colors"][:, 4:].abs().max() == 0


def _one(mean, scale=(0.1, 0.1, 0.1), opacity=0.8, quat=(1.0, 0.0, 0.0, 0.0)):
    return (
        torch.tensor([mean], dtype=torch.float32),
        torch.tensor([quat], dtype=torch.float32),
        torch.tensor([scale], dtype=torch.float32),
        torch.tensor([opacity], dtype=torch.float32),
        torch.tensor([[0.9, 0.4, 0.1]], dtype=torch.float32),
    )


def _cam(w=40, h=30, fx=40.0, fy=40.0, cx=None, cy=None):
    K = torch.tensor([[fx, 0, w / 2 if cx is None else cx], [0, fy, h / 2 if cy is None else cy],
                      [0, 0, 1]], dtype=torch.float32)  # fmt: skip
    return torch.eye(4), K, w, h


def test_single_gaussian_parity_and_position():
    vm, K, w, h = _cam(cx=13.0, cy=21.0, fx=50.0, fy=35.0)
    a, _, _, _ = compare((*_one([0.0, 0.0, 3.0]), vm, K, w, h), dict(background=BG))
    # The mean projects onto the principal point: the brightest pixel is the one holding it.
    lum = a.alpha[..., 0]
    iy, ix = divmod(int(lum.argmax()), w)
    assert (ix, iy) == (13, 21) or abs(ix + 0.5 - 13.0) <= 0.5 and abs(iy + 0.5 - 21.0) <= 0.5
    assert a.means2d[0].tolist() == pytest.approx([13.0, 21.0], abs=1e-5)


def test_behind_camera_and_outside_image_are_culled():
    vm, K, w, h = _cam()
    means = torch.tensor([[0.0, 0.0, -2.0], [0.0, 0.0, 0.005], [50.0, 0.0, 2.0], [0.0, 0.0, 2.0]])
    quats = torch.tensor([[1.0, 0, 0, 0]] * 4)
    scales = torch.full((4, 3), 0.05)
    opac = torch.full((4,), 0.9)
    rgb = torch.rand(4, 3)
    a, b, ga, _ = compare((means, quats, scales, opac, rgb, vm, K, w, h), dict(background=BG))
    assert a.radii.tolist()[:3] == [0, 0, 0] and a.radii[3] > 0
    assert a.visible.tolist() == [False, False, False, True]
    for name in ("means", "quats", "scales", "opacities", "colors"):
        assert ga[name][:3].abs().max() == 0


def test_all_behind_camera_renders_background():
    vm, K, w, h = _cam()
    args = (*_one([0.0, 0.0, -3.0]), vm, K, w, h)
    a, b, _, _ = compare(args, dict(background=BG))
    assert torch.allclose(a.image, BG.expand(h, w, 3))
    assert a.alpha.abs().max() == 0 and a.depth.abs().max() == 0 and a.n_intersections == 0


def test_empty_scene():
    vm, K, w, h = _cam(w=33, h=17)
    e = torch.zeros(0, 3)
    args = (e, torch.zeros(0, 4), e, torch.zeros(0), e, vm, K, w, h)
    for backend in ("cpu", "reference"):
        out = rasterize(*args, background=BG, backend=backend)
        assert out.image.shape == (17, 33, 3) and torch.allclose(out.image, BG.expand(17, 33, 3))
        assert out.radii.shape == (0,) and out.n_intersections == 0


@pytest.mark.parametrize("opacity", [0.0, 1e-3, 0.9999, 1.0])
def test_extreme_opacities(opacity):
    vm, K, w, h = _cam()
    # The mean projects onto the centre of pixel (20, 15): there alpha = min(0.99, opacity).
    a, _, ga, _ = compare(
        (*_one([0.025, 0.025, 2.0], opacity=opacity), vm, K, w, h), dict(background=BG)
    )
    assert a.alpha[15, 20, 0].item() == pytest.approx(
        min(0.99, opacity) if opacity >= 1.0 / 255 else 0.0, abs=1e-6
    )
    if opacity < 1.0 / 255:
        assert torch.allclose(a.image, BG.expand(h, w, 3))  # never above the 1/255 threshold


def test_opaque_stack_stops_compositing():
    # Ten near-opaque Gaussians in a row: transmittance hits the 1e-4 floor, the back ones get
    # no gradient at the centre and the result matches the reference.
    vm, K, w, h = _cam()
    n = 10
    means = torch.tensor([[0.0, 0.0, 2.0 + 0.1 * i] for i in range(n)])
    args = (means, torch.tensor([[1.0, 0, 0, 0]] * n), torch.full((n, 3), 0.3),
            torch.full((n,), 0.98), torch.rand(n, 3), vm, K, w, h)  # fmt: skip
    a, _, ga, _ = compare(args, dict(background=BG))
    # Saturated at the centre, yet transmittance never drops below the 1e-4 floor.
    assert a.alpha[15, 20, 0].item() > 0.999
    assert (1 - a.alpha).min().item() >= 1e-4 - 1e-7


def test_faint_gaussian_is_binned_to_the_tiles_it_reaches():
    # Opacity 0.01 reaches alpha 1/255 only within 1.37 sigma of its mean, well inside its
    # 3-sigma rect (64 tiles here): the cpu backend bins it to the ~16 tiles of that box and
    # still renders the reference's image (compare checks forward and gradients).
    vm, K, w, h = _cam(w=160, h=160, fx=40.0, fy=40.0)
    a, b, _, _ = compare(
        (*_one([0.0, 0.0, 3.0], scale=(1.5, 1.5, 1.5), opacity=0.01), vm, K, w, h),
        dict(background=BG),
    )
    assert b.n_intersections == 64 and 0 < a.n_intersections <= 25
    assert a.alpha.max() > 1.0 / 255


def test_huge_and_degenerate_scales():
    vm, K, w, h = _cam(w=45, h=35)
    means = torch.tensor([[0.0, 0.0, 3.0], [0.2, 0.1, 2.0], [-0.3, 0.2, 2.5], [0.1, -0.2, 4.0]])
    quats = torch.nn.functional.normalize(
        torch.randn(4, 4, generator=torch.Generator().manual_seed(0))
    )
    scales = torch.tensor([[50.0, 40.0, 30.0], [0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [1e-8, 0.3, 1e-8]])
    opac = torch.tensor([0.3, 0.9, 0.8, 0.7])
    a, _, _, _ = compare(
        (means, quats, scales, opac, torch.rand(4, 3), vm, K, w, h), dict(background=BG)
    )
    # The huge one covers every tile (radius clamp keeps it representable); the point-like one
    # is still drawn through the 0.3 px dilation.
    tiles = math.ceil(w / 16) * math.ceil(h / 16)
    assert a.radii[0] > 100 and a.n_intersections >= tiles
    assert a.radii[1] == math.ceil(3 * math.sqrt(0.3 + math.sqrt(0.1)))  # eigenvalue floor


def test_unnormalised_quaternions_match_normalised():
    sc = random_scene(100, 40, 30, sh_degree=None, seed=9)
    kw = dict(background=BG, backend="cpu")
    out1 = rasterize(*sc.args(), **kw)
    args = list(sc.args())
    args[1] = args[1] * 7.5
    out2 = rasterize(*args, **kw)
    assert (out1.image - out2.image).abs().max() < 1e-6


def test_auto_backend_is_cpu_on_cpu_tensors():
    sc = random_scene(20, 20, 20, sh_degree=None, seed=1)
    assert rasterize(*sc.args()).backend == "cpu"


def test_means2d_grad_drives_densification_statistic():
    # The quantity 3DGS thresholds: |dL/dmeans2d|. Same in both backends, nonzero for
    # visible Gaussians, zero for culled ones.
    sc = random_scene(200, 48, 36, sh_degree=None, margin=0.6, seed=11)
    a, ga = render_with_grads("cpu", *sc.args(), background=BG)
    g = ga["means2d"].norm(dim=-1)
    assert (g[~a.visible] == 0).all() and (g[a.visible] > 0).float().mean() > 0.5


def test_thread_count_does_not_change_results():
    # Each tile is one thread's work: the image is bitwise identical for 1 and 2 threads; the
    # gradients only differ by the order of float sums over per-thread buffers.
    sc = random_scene(300, 70, 50, sh_degree=2, seed=12)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        a, ga = render_with_grads("cpu", *sc.args(), sh_degree=2, background=BG)
        torch.set_num_threads(2)
        b, gb = render_with_grads("cpu", *sc.args(), sh_degree=2, background=BG)
    finally:
        torch.set_num_threads(before)
    assert torch.equal(a.image, b.image) and torch.equal(a.alpha, b.alpha)
    for name in ga:  # relative to the gradient's scale (single elements may cancel)
        assert rel_err(ga[name], gb[name]) < 1e-5, name


def test_gradients_are_bitwise_reproducible_for_a_thread_count():
    # Tiles are dealt to threads in a fixed order, so every float sum happens in the same
    # order each call: training on the cpu backend is reproducible run to run.
    sc = random_scene(2000, 96, 80, sh_degree=2, seed=13)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        runs = [render_with_grads("cpu", *sc.args(), sh_degree=2, background=BG) for _ in range(4)]
    finally:
        torch.set_num_threads(before)
    (a, ga), rest = runs[0], runs[1:]
    for b, gb in rest:
        assert torch.equal(a.image, b.image)
        for name in ga:
            assert torch.equal(ga[name], gb[name]), name


def test_sh_runs_only_for_gaussians_the_projection_keeps(monkeypatch):
    # Culled Gaussians (off screen here) are never rasterized: their SH is skipped, forward and
    # backward. The bits of everything else must be those of evaluating SH for every Gaussian.
    from sharpsplat.render import cpu

    sc = random_scene(3000, 64, 48, sh_degree=3, margin=1.5, seed=21)  # many off screen
    kw = {"sh_degree": 3, "background": BG}
    a, ga = render_with_grads("cpu", *sc.args(), **kw)
    culled = ~a.visible
    assert 0.2 < float(culled.float().mean()) < 0.9
    assert (ga["colors"][culled] == 0).all() and (ga["means"][culled] == 0).all()
    sh = cpu._SH.apply
    monkeypatch.setattr(
        cpu._SH, "apply", lambda c, s, m, p, d, r: sh(c, s, m, p, d, cpu._EMPTY_I32)
    )
    b, gb = render_with_grads("cpu", *sc.args(), **kw)
    assert torch.equal(a.image, b.image) and torch.equal(a.alpha, b.alpha)
    for name in ga:
        assert torch.equal(ga[name], gb[name]), name  # (-0.0 == 0.0 for the culled ones)


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_split_sh_gives_the_bits_of_the_joined_tensor(degree):
    # A model's two SH tensors read in place (SplitSH, what training renders with) must give
    # the image and every gradient of rendering their concatenation, bit for bit, on cpu and
    # reference; the higher bases beyond the degree get zero gradients, as through a slice.
    from sharpsplat.render.types import SplitSH

    sc = random_scene(2000, 64, 48, sh_degree=3, seed=40 + degree)
    w = torch.rand(48, 64, 3, generator=torch.Generator().manual_seed(degree))
    for backend in ("cpu", "reference"):
        got = []
        for split in (False, True):
            dc = sc.colors[:, :1].clone().requires_grad_(True)
            rest = sc.colors[:, 1:].clone().requires_grad_(True)
            means = sc.means.clone().requires_grad_(True)
            cols = (
                SplitSH(dc, rest) if split else torch.cat([dc, rest[:, : (degree + 1) ** 2 - 1]], 1)
            )
            out = rasterize(
                means, sc.quats, sc.scales, sc.opacities, cols, sc.viewmat, sc.K, 64, 48,
                sh_degree=degree, background=BG, backend=backend,
            )  # fmt: skip
            (out.image * w).sum().backward()
            got.append([out.image.detach(), dc.grad, rest.grad, means.grad])
        for name, a, b in zip(("image", "dc", "rest", "means"), *got, strict=True):
            assert torch.equal(a, b), (backend, name)
        if degree < 3:
            assert float(got[1][2][:, (degree + 1) ** 2 - 1 :].abs().max()) == 0.0
        assert float(got[1][2][:, : (degree + 1) ** 2 - 1].abs().max()) > 0.0
