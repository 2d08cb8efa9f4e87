"""Evaluation of renders against held-out views; the camera checks; JSON/CSV output."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.ndimage import gaussian_filter

from sharpsplat.evaluate.evaluate import (
    EvalResult,
    check_cameras,
    check_inria_cameras,
    evaluate_model,
    evaluate_views,
)
from sharpsplat.scene.types import View


def _photo(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.full((h, w, 3), 0.75, np.float32)
    for _ in range(4):
        y, x = rng.integers(0, h - 8), rng.integers(0, w - 8)
        img[y : y + 8, x : x + 6] = rng.uniform(0, 0.4, 3)
    return img


def _views(tmp_path: Path, n: int = 2, h: int = 40, w: int = 56) -> list[View]:
    views = []
    for i in range(n):
        p = tmp_path / "images" / f"v{i}.png"
        p.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray((_photo(h, w, i) * 255).astype(np.uint8)).save(p)
        K = np.array([[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]])
        vm = np.eye(4)
        vm[2, 3] = 3.0  # camera 3 units in front of the origin, looking along +z
        views.append(View(f"v{i}.png", p, vm, K, w, h))
    return views


def _read(view: View) -> torch.Tensor:
    return torch.from_numpy(np.asarray(Image.open(view.image_path), np.float32) / 255.0)


def test_perfect_and_blurred_renders(tmp_path):
    views = _views(tmp_path)
    same = evaluate_views(_read, views, lpips=False, render_dir=tmp_path / "r")
    assert len(same.per_image) == 2
    assert math.isinf(same.mean["psnr"]) and same.mean["ssim"] == pytest.approx(1, abs=1e-5)
    assert same.mean["edge_f1"] == 1.0 and same.mean["gmsd"] == pytest.approx(0, abs=1e-6)
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["v0.png", "v1.png"]

    def blurred(view):
        a = _read(view).numpy()
        return torch.from_numpy(np.stack([gaussian_filter(a[..., c], 1.5) for c in range(3)], -1))

    soft = evaluate_views(blurred, views, lpips=True)
    assert soft.mean["psnr"] < 40 and soft.mean["lpips"] > 0.0
    assert soft.mean["edge_psnr"] < soft.mean["psnr"]  # the error sits at the edges
    assert soft.mean["gmsd"] > 0.01


def test_results_round_trip_json_csv(tmp_path):
    views = _views(tmp_path)
    res = evaluate_views(_read, views, lpips=False)
    res.info = {"iteration": 7}
    j, c = res.write(tmp_path / "out")
    back = EvalResult.read(j)
    assert math.isinf(back.mean["psnr"]) and math.isnan(back.mean["lpips"])
    assert back.info["iteration"] == 7
    with open(c) as f:
        rows = list(csv.DictReader(f))
    assert [r["name"] for r in rows] == ["v0.png", "v1.png", "mean"]


def test_wrong_render_size_is_a_camera_error(tmp_path):
    views = _views(tmp_path)
    with pytest.raises(ValueError, match="cameras do not match"):
        evaluate_views(lambda v: torch.zeros(10, 10, 3), views, lpips=False)
    with pytest.raises(ValueError, match="no test views"):
        evaluate_views(_read, [], lpips=False)


def test_check_cameras(tmp_path):
    a = _views(tmp_path)
    check_cameras(a, a, "same")
    b = _views(tmp_path / "b", h=20, w=28)
    with pytest.raises(ValueError, match=r"v0.png is 28x20 .* trained at 56x40"):
        check_cameras(a, b, "DATA")
    c = _views(tmp_path / "c", n=3)
    with pytest.raises(ValueError, match="unknown"):
        check_cameras(a, c, "DATA")
    d = _views(tmp_path / "d")
    d[1].viewmat = d[1].viewmat.copy()
    d[1].viewmat[0, 3] += 0.5
    with pytest.raises(ValueError, match="v1.png: camera pose"):
        check_cameras(a, d, "DATA")


def test_check_inria_cameras(tmp_path):
    import json

    views = _views(tmp_path)
    cams = [{"img_name": "v0", "width": 56, "height": 40, "position": [0, 0, -3.0]}]
    p = tmp_path / "cameras.json"
    p.write_text(json.dumps(cams))
    check_inria_cameras(p, views)
    cams[0]["width"] = 112
    p.write_text(json.dumps(cams))
    with pytest.raises(ValueError, match="v0.png is 56x40"):
        check_inria_cameras(p, views)
    p.write_text(json.dumps([{"img_name": "other", "width": 56, "height": 40}]))
    with pytest.raises(ValueError, match="no test image"):
        check_inria_cameras(p, views)


def test_evaluate_model_through_the_rasterizer(tmp_path):
    """A real GaussianModel via render_view; cameras that look away are a clear error."""
    model_mod = pytest.importorskip("sharpsplat.gaussians.model")
    pytest.importorskip("sharpsplat.gaussians.render")
    g = torch.Generator().manual_seed(0)
    pts = (torch.rand(200, 3, generator=g) - 0.5) * torch.tensor([2.0, 1.5, 0.2])
    model = model_mod.GaussianModel.from_points(pts.numpy(), np.full((200, 3), 0.5), sh_degree=0)
    views = _views(tmp_path, n=1)
    res = evaluate_model(model, views, backend="reference", lpips=False)
    assert res.per_image[0]["coverage"] > 0.05
    assert np.isfinite(res.mean["psnr"])
    away = _views(tmp_path / "away", n=1)
    away[0].viewmat = np.diag([-1.0, 1.0, -1.0, 1.0])  # turned around: the model is behind
    away[0].viewmat[2, 3] = -3.0
    with pytest.raises(ValueError, match="no test view sees the model"):
        evaluate_model(model, away, backend="reference", lpips=False)
