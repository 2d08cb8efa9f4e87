"""Metrics on synthetic images whose answer is known, and LPIPS against the reference images."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter

from sharpsplat.evaluate import metrics as M


def facade(h: int = 96, w: int = 128, seed: int = 0) -> torch.Tensor:
    """A synthetic facade [1, 3, H, W]: a wall with a dark window grid on a sky background."""
    g = torch.Generator().manual_seed(seed)
    img = torch.empty(1, 3, h, w)
    img[:] = torch.tensor([0.55, 0.7, 0.9]).view(1, 3, 1, 1)  # sky
    img[:, :, 20:, 10 : w - 10] = torch.tensor([0.85, 0.8, 0.7]).view(1, 3, 1, 1)  # wall
    for y in range(30, h - 10, 20):
        for x in range(20, w - 20, 18):
            img[:, :, y : y + 10, x : x + 8] = torch.tensor([0.2, 0.25, 0.3]).view(1, 3, 1, 1)
    # Low-contrast stone joints every 6 rows: the fine edges blur erases first.
    img[:, :, 22::6, 10 : w - 10] -= 0.08
    # Mild texture so SSIM's variance terms are not degenerate.
    img += 0.01 * torch.randn(img.shape, generator=g)
    return img.clamp(0, 1)


def building_mask(h: int = 96, w: int = 128) -> torch.Tensor:
    m = torch.zeros(1, 1, h, w, dtype=torch.bool)
    m[:, :, 20:, 10 : w - 10] = True
    return m


def blur(img: torch.Tensor, sigma: float) -> torch.Tensor:
    a = img[0].numpy()
    return torch.from_numpy(np.stack([gaussian_filter(c, sigma, mode="nearest") for c in a]))[None]


def test_identical_is_perfect():
    x, m = facade(), building_mask()
    assert math.isinf(M.psnr(x, x).item())
    assert M.ssim(x, x).item() == pytest.approx(1.0, abs=1e-5)
    band = M.edge_band(x, m)
    assert band.any()
    assert math.isinf(M.psnr(x, x, band).item())
    assert M.ssim(x, x, band).item() == pytest.approx(1.0, abs=1e-5)
    fs = M.edge_fscore(x, x, m)
    assert fs["f1"].item() == 1.0 and fs["precision"].item() == 1.0
    assert M.gmsd(x, x, m).item() == pytest.approx(0.0, abs=1e-6)


def test_psnr_known_values_and_mask():
    gt = torch.full((1, 3, 8, 8), 0.5)
    pred = gt + 0.1  # MSE 0.01 -> 20 dB
    assert M.psnr(pred, gt).item() == pytest.approx(20.0, abs=1e-4)
    # Error only outside the mask: the masked PSNR sees none of it.
    pred2 = gt.clone()
    pred2[:, :, :, :4] += 0.1
    mask = torch.zeros(1, 1, 8, 8, dtype=torch.bool)
    mask[:, :, :, 4:] = True
    assert math.isinf(M.psnr(pred2, gt, mask).item())
    # Half the pixels off by 0.1: MSE 0.005 -> 23.01 dB.
    assert M.psnr(pred2, gt).item() == pytest.approx(10 * math.log10(200), abs=1e-4)


def _ssim_reference(a: np.ndarray, b: np.ndarray) -> float:
    """Wang et al.'s SSIM written from the paper with scipy: Gaussian 11x11, sigma 1.5, valid."""
    c1, c2 = 0.01**2, 0.03**2
    scores = []
    for x, y in zip(a, b, strict=True):
        x, y = x.astype(np.float64), y.astype(np.float64)

        def f(z):
            return gaussian_filter(z, 1.5, truncate=5 / 1.5)[5:-5, 5:-5]

        mx, my = f(x), f(y)
        sxx, syy, sxy = f(x * x) - mx**2, f(y * y) - my**2, f(x * y) - mx * my
        s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2))
        scores.append(s.mean())
    return float(np.mean(scores))


def test_ssim_matches_the_standard_definition():
    gt = facade()
    pred = blur(gt, 1.0) + 0.02 * torch.randn(gt.shape, generator=torch.Generator().manual_seed(1))
    pred = pred.clamp(0, 1)
    ref = _ssim_reference(pred[0].numpy(), gt[0].numpy())
    assert M.ssim(pred, gt).item() == pytest.approx(ref, abs=1e-4)


def test_blur_scores_worse_on_every_edge_metric():
    gt, m = facade(), building_mask()
    g = torch.Generator().manual_seed(2)
    sharp = (gt + 0.01 * torch.randn(gt.shape, generator=g)).clamp(0, 1)
    soft, softer = blur(gt, 1.0), blur(gt, 2.0)
    band = M.edge_band(gt, m)
    results = []
    for img in (sharp, soft, softer):
        fs = M.edge_fscore(img, gt, m)
        results.append(
            (
                M.psnr(img, gt, band).item(),
                M.ssim(img, gt, band).item(),
                fs["f1"].item(),
                -M.gmsd(img, gt, m).item(),  # negated: lower GMSD is better
            )
        )
    for name, a, b, c in zip(("psnr", "ssim", "f1", "-gmsd"), *results, strict=True):
        if name == "f1":
            # Canny with a 2 px tolerance finds a mildly blurred edge in the same place (it
            # measures where edges are, not how steep): strict only once fine edges vanish.
            assert a >= b > c, f"edge F1 not monotone in blur: {a}, {b}, {c}"
        else:
            assert a > b > c, f"edge {name} not monotone in blur: {a}, {b}, {c}"


def test_band_metrics_focus_on_edges():
    """Blur hurts the band PSNR much more than the whole-image PSNR (flat areas are unhurt)."""
    gt, m = facade(), building_mask()
    soft = blur(gt, 1.5)
    band = M.edge_band(gt, m)
    assert band.float().mean() < 0.7  # a band, not the whole image
    assert M.psnr(soft, gt, band).item() < M.psnr(soft, gt).item() - 1.0


def test_edge_fscore_tolerance():
    """A step edge moved by 1 px is a match within 2 px tolerance and a miss with none."""
    gt = torch.zeros(1, 3, 40, 40)
    gt[..., 20:] = 1.0
    pred = torch.zeros(1, 3, 40, 40)
    pred[..., 21:] = 1.0
    assert M.edge_fscore(pred, gt, tolerance=2)["f1"].item() == 1.0
    assert M.edge_fscore(pred, gt, tolerance=0)["f1"].item() == 0.0
    # No edges in the render at all: recall 0, F1 0.
    flat = torch.full_like(gt, 0.5)
    fs = M.edge_fscore(flat, gt)
    assert fs["recall"].item() == 0.0 and fs["f1"].item() == 0.0


def test_edge_fscore_ignores_edges_outside_the_mask():
    gt = torch.full((1, 3, 40, 40), 0.5)
    pred = gt.clone()
    pred[:, :, 5:10, 5:10] = 1.0  # a spurious square outside the building
    mask = torch.zeros(1, 1, 40, 40, dtype=torch.bool)
    mask[:, :, 20:, 20:] = True
    assert M.edge_fscore(pred, gt, mask)["f1"].item() == 1.0
    assert M.edge_fscore(pred, gt)["f1"].item() == 0.0


def test_gmsd_ignores_brightness_offset_but_not_blur():
    gt, m = facade(), building_mask()
    assert M.gmsd((gt + 0.05).clamp(0, 1), gt, m).item() < 1e-3
    assert M.gmsd(blur(gt, 1.5), gt, m).item() > 0.05


def test_image_metrics_hwc_interface():
    gt = facade()[0].permute(1, 2, 0)
    mask = building_mask()[0, 0]
    out = M.image_metrics(blur(facade(), 2.0)[0].permute(1, 2, 0), gt, mask)
    assert set(out) == set(M.HIGHER_IS_BETTER)
    assert math.isnan(out["lpips"])
    assert 0 < out["edge_f1"] < 1 and 0 < out["ssim"] < 1 and out["gmsd"] > 0
    with pytest.raises(ValueError, match="mask"):
        M.image_metrics(gt, gt, mask[:10])
