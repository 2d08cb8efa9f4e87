"""The edge term as a plug-in: none for plain 3DGS, the paper's image-wide average, and the
building-only variant averaged inside the dilated building mask."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from sharpsplat.config import TrainConfig
from sharpsplat.edges.cache import EdgeCache, NoBuildingWarning, build_cache
from sharpsplat.edges.maps import dilate_mask
from sharpsplat.edges.masks import FolderMasks
from sharpsplat.scene.types import View
from sharpsplat.train.edge_term import EdgeTerm, edge_loss_reference, loss_terms

W, H = 40, 30


def _views_with_masks(root: Path, empty_last: bool = False) -> list[View]:
    rng = np.random.default_rng(0)
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    views = []
    for i in range(3):
        img = (rng.random((H, W, 3)) * 255).astype(np.uint8)
        img[8:20, 10:30] = 230  # a bright block with sharp edges
        Image.fromarray(img).save(root / "images" / f"{i}.png")
        m = np.zeros((H, W), np.uint8)
        if not (empty_last and i == 2):
            m[6:22, 8:32] = 255
        Image.fromarray(m).save(root / "masks" / f"{i}.png")
        K = np.array([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]])
        views.append(View(f"{i}.png", root / "images" / f"{i}.png", np.eye(4), K, W, H))
    return views


def _cache(tmp_path: Path, empty_last: bool = False) -> tuple[list[View], Path]:
    views = _views_with_masks(tmp_path / "data", empty_last)
    out = tmp_path / "edges"
    source = FolderMasks(tmp_path / "data" / "masks")
    if empty_last:
        with pytest.warns(NoBuildingWarning, match="no building found in 2.png"):
            build_cache(views, source, out, previews=False, progress=False)
    else:
        build_cache(views, source, out, previews=False, progress=False)
    return views, out


def test_plain_3dgs_has_no_terms_and_a_weight_needs_a_cache(tmp_path):
    cfg = TrainConfig()
    cfg.loss.lambda_edge = 0.0
    assert loss_terms(cfg, [], torch.device("cpu")) == []
    cfg.loss.lambda_edge = 0.01
    with pytest.raises(ValueError, match="no edge cache was given"):
        loss_terms(cfg, [], torch.device("cpu"))


@pytest.mark.parametrize("fused", [True, False])
def test_building_region_averages_inside_the_dilated_mask_only(tmp_path, fused):
    views, cache_dir = _cache(tmp_path)
    image = EdgeTerm(str(cache_dir), views, weight=0.1)
    building = EdgeTerm(str(cache_dir), views, weight=0.1, region="building")
    cache = EdgeCache.open(cache_dir)
    g = torch.Generator().manual_seed(1)
    render = torch.rand(1, 3, H, W, generator=g).requires_grad_(fused)
    region = dilate_mask(cache.load_mask("1.png")[None, None].float(), cache.params.dilate_kernel)
    target = cache.load(views[1].name)[None, None]
    want = edge_loss_reference(render.detach(), target, cache.params, region)
    got = building.loss(1, 1, render, None)
    assert got.item() == pytest.approx(want.item(), rel=1e-5)
    whole = image.loss(1, 1, render, None)
    assert whole.item() == pytest.approx(
        edge_loss_reference(render.detach(), target, cache.params).item(), rel=1e-5
    )
    assert got.item() != pytest.approx(whole.item(), rel=1e-3)
    # A loss mask is combined with the region, not replaced by it.
    loss_mask = torch.zeros(1, 1, H, W)
    loss_mask[..., : W // 2] = 1.0
    both = building.loss(1, 1, render, loss_mask)
    want = edge_loss_reference(render.detach(), target, cache.params, region * loss_mask)
    assert both.item() == pytest.approx(want.item(), rel=1e-5)
    if fused:  # the gradient reaches no pixel far outside the region
        got.backward()
        far = ~dilate_mask(region, 5).bool()
        assert render.grad.abs().amax(dim=1, keepdim=True)[far].max() == 0


def test_a_view_without_building_adds_nothing_in_building_mode(tmp_path):
    views, cache_dir = _cache(tmp_path, empty_last=True)
    term = EdgeTerm(str(cache_dir), views, weight=0.1, region="building")
    render = torch.rand(1, 3, H, W).requires_grad_(True)
    value = term.loss(1, 2, render, None)
    assert torch.isfinite(value) and value.item() == 0.0
    value.backward()
    assert render.grad.abs().max() == 0
    with pytest.raises(ValueError, match="edge region"):
        EdgeTerm(str(cache_dir), views, weight=0.1, region="roads")


# --- edge-aware densification (loss.edge_densify) ---


def test_footprint_mean_matches_a_brute_force_box_mean():
    from sharpsplat.train.edge_term import footprint_mean

    g = torch.Generator().manual_seed(3)
    edges = torch.rand(H, W, generator=g)
    means2d = torch.tensor([[5.5, 4.5], [39.0, 29.0], [-30.0, 5.0], [20.2, 15.7], [10.0, 10.0]])
    radii = torch.tensor([2, 3, 4, 100, 0], dtype=torch.int32)
    got = footprint_mean(edges, means2d, radii)
    for i, ((x, y), r) in enumerate(zip(means2d.tolist(), radii.tolist(), strict=True)):
        x0, x1 = (min(W, max(0, int(v))) for v in (np.floor(x - r), np.ceil(x + r)))
        y0, y1 = (min(H, max(0, int(v))) for v in (np.floor(y - r), np.ceil(y + r)))
        box = edges[y0:y1, x0:x1]
        want = float(box.mean()) if r > 0 and x1 > x0 and y1 > y0 else 0.0
        assert got[i].item() == pytest.approx(want, abs=1e-6), i
    assert got[2].item() == 0.0 and got[4].item() == 0.0  # off-image, not visible


def test_densify_weight_is_one_off_edges_and_raised_on_them(tmp_path):
    views, cache_dir = _cache(tmp_path)
    off = EdgeTerm(str(cache_dir), views, weight=0.1)
    on = EdgeTerm(str(cache_dir), views, weight=0.0, densify=4.0)
    edges = EdgeCache.open(cache_dir).load(views[0].name)
    ys, xs = np.nonzero(edges.numpy() > 0.5)
    assert len(xs), "the fixture's block must have strong edges"
    # one Gaussian on a strong edge pixel, one in a corner without edges (the mask is 0 there)
    means2d = torch.tensor([[xs[0] + 0.5, ys[0] + 0.5], [1.5, 1.5]], dtype=torch.float32)
    info = {"means2d": means2d, "radii": torch.tensor([1, 1], dtype=torch.int32)}
    assert off.densify_weight(1, 0, info) is None
    w = on.densify_weight(1, 0, info)
    assert w[0].item() > 1.5 and w[1].item() == pytest.approx(1.0)
    assert on.loss(1, 0, torch.rand(1, 3, H, W), None) is None  # λ_edge 0: no loss term


def test_edge_densify_needs_a_cache_and_the_default_strategy(tmp_path):
    views, cache_dir = _cache(tmp_path)
    cfg = TrainConfig()
    cfg.loss.lambda_edge = 0.0
    cfg.loss.edge_densify = 2.0
    with pytest.raises(ValueError, match="--edge-densify is 2.0 but no edge cache"):
        loss_terms(cfg, views, torch.device("cpu"))
    cfg.edges = str(cache_dir)
    (term,) = loss_terms(cfg, views, torch.device("cpu"))
    assert term.weight == 0.0 and term.densify == 2.0
    cfg.strategy = "mcmc"
    with pytest.raises(ValueError, match="--strategy mcmc has none"):
        loss_terms(cfg, views, torch.device("cpu"))
