"""Edge maps: values against scipy references, safety on flat images, gradients, masking."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import ndimage

from sharpsplat.edges.maps import (
    EdgeParams,
    building_edges,
    dilate_mask,
    edge_magnitude,
    image_edges,
    normalize_edges,
    to_gray,
)


def _rand_images(b: int = 2, h: int = 24, w: int = 32, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, h, w, generator=g)


def test_magnitude_matches_scipy_sobel() -> None:
    gray = _rand_images(1, 20, 30)[:, :1].double()
    ours = edge_magnitude(gray)[0, 0].numpy()
    a = gray[0, 0].numpy()
    # kornia's normalised Sobel = scipy's Sobel / 8, replicated border ("nearest").
    gx = ndimage.sobel(a, axis=1, mode="nearest") / 8.0
    gy = ndimage.sobel(a, axis=0, mode="nearest") / 8.0
    np.testing.assert_allclose(ours, np.hypot(gx, gy), atol=1e-6)


@pytest.mark.parametrize("shape", [(1, 1), (1, 5), (4, 1), (2, 3), (20, 30), (57, 41)])
def test_training_side_sobel_equals_kornia_in_values_and_gradients(shape) -> None:
    """The loss side (a gradient needed: sliced Sobel) and the target side (no gradient:
    kornia's convolution) give the same map, and the same gradient as autograd through kornia,
    borders and one-pixel images included."""
    from sharpsplat.edges.maps import _kornia_sobel

    h, w = shape
    gray = torch.rand(2, 1, h, w, generator=torch.Generator().manual_seed(h * 100 + w)).double()
    weights = torch.rand(2, 1, h, w, dtype=torch.float64)  # an arbitrary upstream gradient
    x = gray.clone().requires_grad_(True)
    sliced = edge_magnitude(x)
    (g_sliced,) = torch.autograd.grad((sliced * weights).sum(), x)
    with torch.no_grad():
        target_side = edge_magnitude(gray)
    torch.testing.assert_close(sliced.detach(), target_side, rtol=0, atol=1e-12)

    y = gray.clone().requires_grad_(True)
    grad = _kornia_sobel(y)
    gx, gy = grad[:, :, 0], grad[:, :, 1]
    reference = torch.sqrt(gx * gx + gy * gy + 1e-12) - 1e-6
    (g_kornia,) = torch.autograd.grad((reference * weights).sum(), y)
    torch.testing.assert_close(g_sliced, g_kornia, rtol=0, atol=1e-10)


def test_gray_weights_bt601() -> None:
    img = torch.tensor([1.0, 0.0, 0.0]).view(1, 3, 1, 1).expand(1, 3, 2, 2)
    assert to_gray(img)[0, 0, 0, 0].item() == pytest.approx(0.299, abs=1e-6)


def test_step_edge_max_normalised_to_one() -> None:
    img = torch.zeros(1, 3, 16, 16)
    img[..., 8:] = 1.0
    e = image_edges(img)
    assert e.shape == (1, 1, 16, 16)
    assert e.amax().item() == pytest.approx(1.0)
    # Edge only on the two columns straddling the step; border replicated -> no border edge.
    assert torch.all(e[..., :6] == 0) and torch.all(e[..., 10:] == 0)
    assert torch.all(e[..., 7:9] > 0.99)


@pytest.mark.parametrize("mode", ["max", "percentile"])
def test_flat_and_zero_images_give_zero_maps_and_finite_grads(mode: str) -> None:
    params = EdgeParams(normalize=mode)
    for value in (0.0, 0.5):
        img = torch.full((2, 3, 12, 12), value, requires_grad=True)
        e = image_edges(img, params)
        assert torch.all(e == 0)
        e.sum().backward()
        assert torch.isfinite(img.grad).all()
    m = torch.zeros(2, 1, 12, 12)
    e = building_edges(_rand_images(2, 12, 12), m, params)
    assert torch.all(e == 0) and torch.isfinite(e).all()


def test_weak_edges_are_not_stretched_below_floor() -> None:
    img = torch.zeros(1, 3, 16, 16)
    img[..., 8:] = 0.002  # half an 8-bit level: magnitude 0.001 < min_scale 0.01
    e = image_edges(img)
    assert e.amax().item() == pytest.approx(0.001 / 0.01, rel=1e-3)


def test_image_edges_gradcheck() -> None:
    img = _rand_images(1, 5, 6).double().requires_grad_(True)
    for mode in ("max", "percentile"):
        params = EdgeParams(normalize=mode, percentile=90.0)
        assert torch.autograd.gradcheck(
            lambda x, p=params: image_edges(x, p), (img,), fast_mode=True
        )


def test_percentile_clips_outliers_and_uses_region() -> None:
    mag = torch.zeros(1, 1, 10, 10)
    mag[0, 0, :5] = 0.2  # 50 pixels of 0.2
    mag[0, 0, 9, 9] = 5.0  # one outlier
    out = normalize_edges(mag, EdgeParams(normalize="percentile", percentile=50.0))
    # Median over the whole image is 0 -> floor 0.01 -> everything saturates.
    assert out[0, 0, 0, 0].item() == 1.0
    region = torch.zeros_like(mag)
    region[0, 0, :5] = 1
    out = normalize_edges(mag, EdgeParams(normalize="percentile", percentile=50.0), region)
    assert out[0, 0, 0, 0].item() == pytest.approx(1.0)
    out = normalize_edges(mag, EdgeParams(normalize="percentile", percentile=99.0), mag > 0)
    assert out[0, 0, 0, 0].item() == pytest.approx(0.2 / 0.2)
    out_max = normalize_edges(mag, EdgeParams(normalize="max"))
    assert out_max[0, 0, 0, 0].item() == pytest.approx(0.2 / 5.0)


def test_dilation_is_5x5_square_and_does_not_grow_from_border() -> None:
    m = torch.zeros(1, 1, 11, 11)
    m[0, 0, 5, 5] = 1
    d = dilate_mask(m, 5)
    assert d.sum().item() == 25 and d[0, 0, 3:8, 3:8].min().item() == 1
    assert dilate_mask(torch.zeros(1, 1, 6, 6), 5).sum().item() == 0


def test_building_edges_mask_before_normalise() -> None:
    img = torch.zeros(1, 3, 32, 32)
    img[:, :, :, 8:] = 0.3  # weak building edge at x = 8
    img[:, :, :, 24:] = 1.0  # strong non-building edge at x = 24
    mask = torch.zeros(1, 1, 32, 32)
    mask[..., :16] = 1
    e = building_edges(img, mask)
    # Masked before normalising: the weak building edge becomes 1, the strong one vanishes.
    assert e[..., 7:9].amax().item() == pytest.approx(1.0)
    assert torch.all(e[..., 20:] == 0)
    assert e.min().item() >= 0 and e.max().item() <= 1


def test_building_edges_bilateral_suppresses_noise_keeps_edge() -> None:
    g = torch.Generator().manual_seed(1)
    img = torch.zeros(1, 3, 40, 40)
    img[..., 20:] = 0.8
    noisy = (img + 0.03 * torch.randn(img.shape, generator=g)).clamp(0, 1)
    ones = torch.ones(1, 1, 40, 40)
    plain = normalize_edges(edge_magnitude(to_gray(noisy)), EdgeParams())
    for on in ("gray", "rgb"):
        e = building_edges(noisy, ones, EdgeParams(bilateral_on=on))
        assert e[..., 19:21].mean() > 0.8
        flat = e[..., 4:16].mean()
        assert flat < 0.5 * plain[..., 4:16].mean()


def test_bad_shapes_and_params() -> None:
    with pytest.raises(ValueError, match="B, 3, H, W"):
        image_edges(torch.zeros(3, 8, 8))
    with pytest.raises(ValueError, match="mask size"):
        building_edges(torch.zeros(1, 3, 8, 8), torch.zeros(1, 1, 8, 9))
    with pytest.raises(ValueError, match="odd"):
        EdgeParams(bilateral_kernel=4)
    with pytest.raises(ValueError, match="percentile"):
        EdgeParams(percentile=0)
    p = EdgeParams(normalize="percentile", percentile=95.0)
    assert EdgeParams.from_dict(p.to_dict()) == p
    with pytest.raises(ValueError, match="unknown"):
        EdgeParams.from_dict({"nope": 1})


@pytest.mark.parametrize("on", ["gray", "rgb"])
def test_building_edges_crop_to_mask_box_is_exact(on: str) -> None:
    import kornia

    imgs = _rand_images(2, 40, 50, seed=4)
    masks = torch.zeros(2, 1, 40, 50)
    masks[0, 0, 10:20, 12:30] = 1
    masks[1, 0, 25:38, 30:45] = 1
    params = EdgeParams(bilateral_on=on)
    got = building_edges(imgs, masks, params)
    # Reference: the formula on the whole image, no cropping.
    if on == "rgb":
        gray = to_gray(kornia.filters.bilateral_blur(imgs, 5, 0.1, (1.5, 1.5)))
    else:
        gray = kornia.filters.bilateral_blur(to_gray(imgs), 5, 0.1, (1.5, 1.5))
    region = dilate_mask(masks, 5)
    ref = normalize_edges(edge_magnitude(gray) * region, params, region)
    assert torch.allclose(got, ref, atol=1e-6)
    # A mask touching the image border (crop clipped there) is exact too.
    masks[0, 0, :5, :8] = 1
    got = building_edges(imgs, masks, params)
    region = dilate_mask(masks, 5)
    ref = normalize_edges(edge_magnitude(gray) * region, params, region)
    assert torch.allclose(got, ref, atol=1e-6)
