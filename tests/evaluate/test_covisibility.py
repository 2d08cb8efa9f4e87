"""Covisibility masks (analytic depths and real renders), the metrics on covisible pixels,
and held-out L_edge in evaluate_model."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from sharpsplat.evaluate.covisibility import (
    Covisibility,
    covisible_mask,
    covisible_metrics,
    seen_by,
    seen_count,
    surface_depth,
)
from sharpsplat.evaluate.evaluate import evaluate_model
from sharpsplat.evaluate.metrics import edge_band, ssim_map
from sharpsplat.gaussians.model import GaussianModel
from sharpsplat.gaussians.render import render_view
from sharpsplat.scene.types import View

W, H, F = 48, 40, 40.0
BACKEND = "auto"  # the C++ rasterizer on CPUs: the reference one takes seconds a render
HEIGHT = 3.0  # cameras this far above the ground plane z = 0, looking straight down


def down_view(x: float, y: float = 0.0, name: str = "v.png", path: Path | None = None) -> View:
    """A camera at (x, y, HEIGHT) looking down -z (image x = world x, image y = world -y)."""
    R = np.diag([1.0, -1.0, -1.0])
    vm = np.eye(4)
    vm[:3, :3] = R
    vm[:3, 3] = -R @ np.array([x, y, HEIGHT])
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]])
    return View(name, path or Path(name), vm, K, W, H)


def plane_depth(view: View, half: float = 3.0) -> torch.Tensor:
    """Analytic z-depth [H, W] of the square |x|, |y| <= half of the plane z = 0 (0 = off it)."""
    cx = -view.viewmat[:3, :3].T @ view.viewmat[:3, 3]
    u = (np.arange(W) + 0.5 - W / 2) / F * HEIGHT + cx[0]
    v = -(np.arange(H) + 0.5 - H / 2) / F * HEIGHT + cx[1]
    on = (np.abs(v)[:, None] <= half) & (np.abs(u)[None, :] <= half)
    return torch.from_numpy(np.where(on, HEIGHT, 0.0).astype(np.float32))


def col_of(x: float) -> int:
    """Column of the test camera (at x = 0) that sees world x on the plane."""
    return int((x / HEIGHT * F) + W / 2)


def test_seen_by_both_cameras_or_not():
    test = down_view(0.0)
    a, b = down_view(1.0, name="a.png"), down_view(-1.0, name="b.png")
    depth, alpha = plane_depth(test), torch.ones(H, W)
    others = [(a, plane_depth(a)), (b, plane_depth(b))]
    mask = covisible_mask(depth, alpha, test, others)
    assert mask.shape == (H, W) and mask.dtype == torch.bool
    # Both cameras see world |x| < 0.8 (their footprints are 3.6 wide, centred on +-1).
    assert mask[:, col_of(-0.7) : col_of(0.7)].all()
    assert not mask[:, : col_of(-0.9)].any() and not mask[:, col_of(0.9) :].any()
    # With one camera enough, the outer columns count: each is inside one of them.
    assert covisible_mask(depth, alpha, test, others, min_views=1).all()
    # Pixels without a surface (alpha <= 0.5) are never covisible.
    alpha[:5] = 0.3
    assert not covisible_mask(depth, alpha, test, others)[:5].any()


def test_seen_count_is_seen_by_summed_over_cameras(monkeypatch):
    """The batched count against the one-camera test, camera by camera: random poses around
    a noisy surface, two image sizes, occluders, cameras behind; batches of one and of many."""
    import sharpsplat.evaluate.covisibility as cov

    rng = np.random.default_rng(3)
    n = 3000
    pts = torch.from_numpy(
        np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(2.5, 3.5, n)].astype(np.float32)
    )
    rels, Ks, depths, want = [], [], [], torch.zeros(n, dtype=torch.int32)
    for c in range(9):
        h, w = (40, 48) if c % 3 else (30, 20)
        ang = rng.normal(0, 0.3, 3) if c != 4 else np.array([np.pi, 0, 0])  # c = 4 faces away
        rx, ry, rz = ang
        R = (
            np.array([[1, 0, 0], [0, np.cos(rx), -np.sin(rx)], [0, np.sin(rx), np.cos(rx)]])
            @ np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
            @ np.array([[np.cos(rz), -np.sin(rz), 0], [np.sin(rz), np.cos(rz), 0], [0, 0, 1]])
        )
        rel = np.eye(4)
        rel[:3, :3], rel[:3, 3] = R, rng.normal(0, 0.3, 3)
        K = np.array([[F, 0, w / 2], [0, F, h / 2], [0, 0, 1]])
        # The camera's "render": the points' own depths splatted, then noise and holes, so
        # that some pixels agree within the tolerance, some do not, some have no surface.
        q = (pts.double().numpy() @ rel[:3, :3].T + rel[:3, 3]) @ K.T
        d = np.zeros((h, w))
        ok = q[:, 2] > 0
        u, v = q[ok, 0] / q[ok, 2], q[ok, 1] / q[ok, 2]
        ins = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d[v[ins].astype(int), u[ins].astype(int)] = q[ok, 2][ins]
        d *= rng.choice([1.0, 1.02, 1.3, 0.0], size=d.shape, p=[0.4, 0.3, 0.2, 0.1])
        depth = torch.from_numpy(d.astype(np.float32))
        rels.append(rel)
        Ks.append(K)
        depths.append(depth)
        want += seen_by(pts, rel, K, depth).int()
    assert 0 < int((want >= 2).sum()) < n  # the case is not trivial either way
    for batch in (1, 1 << 22):  # one camera at a time, and all of one size at once
        monkeypatch.setattr(cov, "_BATCH_ELEMENTS", batch)
        got = seen_count(pts, np.stack(rels), np.stack(Ks), depths)
        assert got.dtype == torch.int32 and torch.equal(got, want)
    empty = seen_count(pts[:0], np.stack(rels), np.stack(Ks), depths)
    assert empty.shape == (0,)


def test_behind_the_camera_and_off_the_plane_is_not_seen():
    test = down_view(0.0)
    up = down_view(0.0, name="up.png")
    up.viewmat = up.viewmat.copy()
    up.viewmat[:3, :3] = np.diag([1.0, 1.0, 1.0])  # looking up, away from the plane
    up.viewmat[:3, 3] = -np.array([0.0, 0.0, HEIGHT])
    a = down_view(0.0, name="a.png")
    others = [(up, torch.full((H, W), HEIGHT)), (a, plane_depth(a))]
    mask = covisible_mask(plane_depth(test), torch.ones(H, W), test, others)
    assert not mask.any()  # `up` has the plane behind it: only one camera sees it
    # A camera whose own render has no surface there confirms nothing either.
    empty = [(a, torch.zeros(H, W)), (a, plane_depth(a))]
    assert not covisible_mask(plane_depth(test), torch.ones(H, W), test, empty).any()


def test_depth_agreement_rejects_an_occluded_point():
    test = down_view(0.0)
    a, b = down_view(0.5, name="a.png"), down_view(-0.5, name="b.png")
    da = plane_depth(a)
    da[10:20, 10:20] = 1.5  # an occluder halfway up, in front of the plane in camera a
    others = [(a, da), (b, plane_depth(b))]
    mask = covisible_mask(plane_depth(test), torch.ones(H, W), test, others)
    # The test pixels whose plane point falls in a's occluded block: a's pixel (r, c) sees
    # world x = (c + 0.5 - 24) * 3 / 40 + 0.5, y = -(r + 0.5 - 20) * 3 / 40.
    occluded = np.zeros((H, W), bool)
    for r in range(H):
        for c in range(W):
            x = (c + 0.5 - W / 2) / F * HEIGHT
            ca = int(np.floor((x - 0.5) / HEIGHT * F + W / 2))
            occluded[r, c] = 10 <= r < 20 and 10 <= ca < 20
    assert occluded.sum() > 50
    assert not mask.numpy()[occluded].any()
    both = covisible_mask(
        plane_depth(test), torch.ones(H, W), test, [(a, plane_depth(a)), (b, plane_depth(b))]
    )
    assert both.numpy()[occluded].all()  # without the occluder the same pixels count
    # The tolerance is relative: 4 % off still agrees, 6 % does not.
    for scale, ok in ((1.04, True), (1.06, False)):
        far = [(a, plane_depth(a) * scale), (b, plane_depth(b) * scale)]
        m = covisible_mask(plane_depth(test), torch.ones(H, W), test, far)
        assert bool(m[:, col_of(-0.3) : col_of(0.3)].all()) == ok


def plane_model(occluder: bool = False) -> GaussianModel:
    """Flat opaque Gaussians tiling the plane z = 0 (|x|, |y| <= 3), a checker texture; with
    ``occluder`` also a small opaque square at z = 1.5 over x in [1.2, 1.6], |y| <= 0.2."""
    g = np.arange(-3.0, 3.0001, 0.1)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
    cols = np.where(((np.floor(xx * 2) + np.floor(yy * 2)) % 2 == 0).ravel()[:, None], 0.9, 0.2)
    cols = np.repeat(cols, 3, 1)
    scale = [0.06, 0.06, 0.003]
    if occluder:
        o = np.arange(1.2, 1.6001, 0.05)
        oy = np.arange(-0.2, 0.2001, 0.05)
        ox, oyy = np.meshgrid(o, oy, indexing="ij")
        occ = np.stack([ox.ravel(), oyy.ravel(), np.full(ox.size, 1.5)], 1)
        pts = np.concatenate([pts, occ])
        cols = np.concatenate([cols, np.full((len(occ), 3), 0.5)])
    model = GaussianModel.from_points(pts, cols, sh_degree=0, opacity=0.99)
    with torch.no_grad():
        model.params["log_scales"].copy_(torch.tensor(scale).log().expand(len(pts), 3))
    return model


def render(model: GaussianModel, view: View):
    with torch.no_grad():
        return render_view(model, view, backend=BACKEND)


def test_covisibility_from_renders_with_an_occluder():
    test, a = down_view(0.0), down_view(1.0, name="a.png")
    calls: list[str] = []

    def renderer(model):
        def fn(view):
            calls.append(view.name)
            return render(model, view)

        return fn

    for occluder in (False, True):
        model = plane_model(occluder)
        fn = renderer(model)
        calls.clear()
        cov = Covisibility(fn, [a], min_views=1)
        out = fn(test)
        assert float(out.alpha.min()) > 0.9  # the test view sees only the plane
        m1 = cov.mask(test, out)
        m2 = cov.mask(test, out)
        assert calls == ["v.png", "a.png"]  # a's depth rendered once, then reused
        assert torch.equal(m1, m2)
        # Seen by a and unoccluded: the plane around x = 0.9.
        assert m1[18:23, col_of(0.85)].all()
        # Around x = 1.6, y = 0 a sees the occluder in front of the plane (ray from (1, 0, 3)
        # through z = 1.5 at x 1.2..1.6 lands at x 1.4..2.2): rejected only with it.
        assert bool(m1[18:23, col_of(1.65)].any()) is (not occluder)


def test_covisible_metrics_equal_the_metrics_by_hand():
    rng = np.random.default_rng(0)
    gt = np.full((H, W, 3), 0.7, np.float32)
    gt[10:30, 15:35] = 0.2  # a dark window: the edge band has something to hold
    pred = np.clip(gt + rng.normal(0, 0.05, gt.shape), 0, 1).astype(np.float32)
    cov = np.zeros((H, W), bool)
    cov[5:35, 8:30] = True
    got = covisible_metrics(torch.from_numpy(pred), torch.from_numpy(gt), torch.from_numpy(cov))
    assert got["covisible"] == pytest.approx(cov.mean())
    mse = ((pred - gt) ** 2)[cov].mean()
    assert got["psnr_covisible"] == pytest.approx(10 * np.log10(1 / mse), rel=1e-5)
    p = torch.from_numpy(pred).permute(2, 0, 1)[None]
    g = torch.from_numpy(gt).permute(2, 0, 1)[None]
    smap = ssim_map(p, g)[0, 0].numpy()
    assert got["ssim_covisible"] == pytest.approx(smap[cov[5:-5, 5:-5]].mean(), rel=1e-5)
    band = edge_band(g)[0, 0].numpy() & cov
    assert 0 < band.sum() < cov.sum()
    mse_band = ((pred - gt) ** 2)[band].mean()
    assert got["edge_psnr_covisible"] == pytest.approx(10 * np.log10(1 / mse_band), rel=1e-5)
    # Nothing covisible: nan, as an empty edge band is.
    none = covisible_metrics(
        torch.from_numpy(pred), torch.from_numpy(gt), torch.zeros(H, W, dtype=torch.bool)
    )
    assert none["covisible"] == 0 and all(
        math.isnan(none[k]) for k in ("psnr_covisible", "ssim_covisible", "edge_psnr_covisible")
    )


def _photo_views(tmp_path: Path, model: GaussianModel) -> tuple[list[View], list[View]]:
    """Views whose photos are the model's own renders (slightly darkened): train at x = +-1,
    test at 0 and 0.3."""
    views = []
    for name, x in (("t0.png", 0.0), ("t1.png", 0.3), ("a.png", 1.0), ("b.png", -1.0)):
        p = tmp_path / "images" / name
        p.parent.mkdir(parents=True, exist_ok=True)
        v = down_view(x, name=name, path=p)
        img = render(model, v).image.clamp(0, 1) * 0.9
        Image.fromarray((img.numpy() * 255 + 0.5).astype(np.uint8)).save(p)
        views.append(v)
    return views[:2], views[2:]


def test_evaluate_model_adds_covisible_metrics_and_edge_loss(tmp_path):
    from sharpsplat.edges.cache import EdgeCache, build_cache
    from sharpsplat.edges.masks import NoMasks
    from sharpsplat.evaluate.evaluate import EvalResult
    from sharpsplat.train.edge_term import edge_loss_reference

    model = plane_model()
    test, train = _photo_views(tmp_path, model)
    cache_dir = tmp_path / "edges"
    build_cache(test[:1] + train, NoMasks(), cache_dir, previews=False, progress=False)
    res = evaluate_model(
        model,
        test,
        backend=BACKEND,
        lpips=False,
        render_dir=tmp_path / "eval" / "renders",
        train_views=train,
        edges=cache_dir,
    )
    keys = ("covisible", "psnr_covisible", "ssim_covisible", "edge_psnr_covisible", "edge_loss")
    for rec in res.per_image:
        assert all(k in rec for k in keys)
    assert res.info["covisibility"] == {
        "min_views": 2,
        "depth_tolerance": 0.05,
        "alpha_threshold": 0.5,
        "train_views": 2,
    }
    r0, r1 = res.per_image
    assert 0.2 < r0["covisible"] < 0.8  # the middle band that both a and b see
    mask = np.asarray(Image.open(tmp_path / "eval" / "covisible" / "t0.png")) > 127
    assert mask.mean() == pytest.approx(r0["covisible"])
    # The same numbers by hand from the render, the photo and the saved mask.
    out = render(model, test[0])
    gt = torch.from_numpy(np.asarray(Image.open(test[0].image_path), np.float32) / 255)
    by_hand = covisible_metrics(out.image.clamp(0, 1), gt, torch.from_numpy(mask))
    for k in ("psnr_covisible", "ssim_covisible", "edge_psnr_covisible"):
        assert r0[k] == pytest.approx(by_hand[k], rel=1e-6), k
    # L_edge is the training loss's definition, against the cached map with its params.
    cache = EdgeCache.open(cache_dir)
    ref = edge_loss_reference(
        out.image.permute(2, 0, 1)[None], cache.load("t0.png")[None, None], cache.params
    )
    assert r0["edge_loss"] == pytest.approx(float(ref), rel=1e-6)
    assert math.isnan(r1["edge_loss"])  # t1 is not in the cache
    assert res.mean["edge_loss"] == pytest.approx(r0["edge_loss"])  # nan-aware mean
    assert res.mean["covisible"] == pytest.approx((r0["covisible"] + r1["covisible"]) / 2)
    # Written beside the standard metrics, JSON and CSV.
    j, c = res.write(tmp_path / "eval")
    back = EvalResult.read(j)
    assert back.mean["psnr_covisible"] == pytest.approx(res.mean["psnr_covisible"])
    header = c.read_text().splitlines()[0].split(",")
    assert header[-5:] == list(keys) and "psnr" in header


def test_evaluate_model_without_train_views_adds_nothing(tmp_path):
    model = plane_model()
    test, _ = _photo_views(tmp_path, model)
    res = evaluate_model(model, test[:1], backend=BACKEND, lpips=False)
    assert "covisible" not in res.per_image[0] and "edge_loss" not in res.mean
    assert "covisibility" not in res.info


def test_surface_depth_threshold():
    d = torch.tensor([[2.0, 2.0], [0.0, 3.0]])[..., None]
    a = torch.tensor([[0.9, 0.4], [0.9, 0.6]])[..., None]
    assert surface_depth(d, a, 0.5).tolist() == [[2.0, 0.0], [0.0, 3.0]]
    with pytest.raises(ValueError, match="min_views"):
        covisible_mask(d, a, down_view(0.0), [], min_views=0)


@pytest.mark.parametrize("primitive", ["3dgs", "2dgs"])
def test_depth_and_alpha_do_not_depend_on_the_sh_bands(primitive):
    """evaluate_model renders the training views' depths at SH degree 0: that must give the
    depths and alphas of the full render bit for bit (random view-dependent colour)."""
    torch.manual_seed(0)
    base = plane_model(occluder=True)
    n = base.num_gaussians
    params = {k: v.detach().clone() for k, v in base.params.items() if k != "sh_rest"}
    params["sh_dc"] = torch.randn(n, 1, 3)
    params["sh_rest"] = torch.randn(n, 15, 3) * 0.5
    params["quats"] = torch.randn(n, 4)
    params["opacity_logits"] = torch.randn(n)
    model = GaussianModel(params, sh_degree=3, primitive=primitive)
    view = down_view(0.4, 0.2)
    with torch.no_grad():
        full = render_view(model, view, backend=BACKEND)
        dc = render_view(model, view, backend=BACKEND, sh_degree=0)
    assert not torch.equal(full.image, dc.image)  # the bands do change the colours
    assert torch.equal(full.depth, dc.depth) and torch.equal(full.alpha, dc.alpha)
