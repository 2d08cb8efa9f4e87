"""render_view for 2DGS surfels: the cpu backend (C++ SH colours and compositing) against the
reference (PyTorch SH and compositing), image and gradients."""

from __future__ import annotations

import numpy as np
import torch

from sharpsplat.gaussians.model import GaussianModel
from sharpsplat.gaussians.render import render_view
from sharpsplat.render.parity import rel_err
from sharpsplat.scene.types import View


def _surfels_and_view() -> tuple[GaussianModel, View]:
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.6, 0.6, (150, 2)), rng.uniform(-0.5, 0.5, 150)]
    model = GaussianModel.from_points(pts, rng.uniform(0, 1, (150, 3)), sh_degree=3, opacity=0.6)
    with torch.no_grad():  # view-dependent colour and tilted disks of a few pixels
        model.params["sh_rest"].normal_(0, 0.3, generator=torch.Generator().manual_seed(1))
        model.params["log_scales"][:, :2] = -1.8
        model.params["quats"].normal_(generator=torch.Generator().manual_seed(2))
    model.make_surfels()
    viewmat = np.eye(4)
    viewmat[:3, 3] = [0.1, -0.05, 4.0]
    K = np.array([[60.0, 0, 40], [0, 60.0, 30], [0, 0, 1]])
    view = View(name="v.png", image_path=None, viewmat=viewmat, K=K, width=80, height=60)
    return model, view


def _render(backend: str) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    model, view = _surfels_and_view()
    out = render_view(model, view, background=torch.tensor([0.2, 0.4, 0.6]), backend=backend)
    w = torch.rand(out.image.shape, generator=torch.Generator().manual_seed(3))
    ((out.image * w).sum() + 0.1 * out.depth.sum()).backward()
    return out.image.detach(), {k: p.grad for k, p in model.params.items()}


def test_surfels_render_alike_on_cpu_and_reference():
    a, ga = _render("cpu")
    b, gb = _render("reference")
    drawn = (b - torch.tensor([0.2, 0.4, 0.6])).abs().amax(-1) > 0.05
    assert drawn.float().mean() > 0.1  # the surfels cover part of the view
    assert (a - b).abs().max() <= 1e-5
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest"):
        assert ga[name].abs().max() > 0, name  # the gradient reaches every parameter
        assert rel_err(ga[name], gb[name]) <= 1e-4, name
