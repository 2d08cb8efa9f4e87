"""The viewer in a real browser: headless Chromium (SwiftShader WebGL) loads the page, the test
moves the camera to a held-out view as the view's button does, takes a screenshot and compares
it with our own `rasterize` of the same camera.

viser renders the splats with its own WebGL renderer, so the two images differ by design:
- viser culls every Gaussian whose centre projects outside 1.1x the image (ours keeps the big
  ones just outside the frame, whose tails reach into it) -- the largest difference by far;
- its splats end at about 2.8 sigma and below alpha 0.01 (ours at 3 sigma and 1/255), colours
  and opacities are 8-bit, covariances float16, and it blends back to front after one global
  depth sort per frame (ours: front to back, per tile);
- degree-0 colour only (the tiny run's model has no higher degree trained yet).
The test measures the PSNR both against the plain render and against a render of the Gaussians
viser keeps, and prints both.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from sharpsplat.gaussians.model import GaussianModel
from sharpsplat.gaussians.render import render_view
from sharpsplat.scene.types import View
from sharpsplat.viewer.browser import HeadlessBrowser, unavailable_reason
from sharpsplat.viewer.geometry import viewer_intrinsics
from sharpsplat.viewer.server import _camera_is, serve

SCALE = 5  # the 64x48 view at 320x240 in the browser
REASON = unavailable_reason()  # selenium, Chromium, chromedriver
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"browser test: {REASON}")


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(-10 * np.log10(max(float(np.mean((a - b) ** 2)), 1e-12)))


def kept_by_viser(means: np.ndarray, viewmat: np.ndarray, K: np.ndarray, w: int, h: int):
    """[N] bool: the Gaussians viser's vertex shader keeps (centre in front of the near plane
    and inside 1.1x the clip box)."""
    pc = means @ viewmat[:3, :3].T + viewmat[:3, 3]
    z = np.maximum(pc[:, 2], 1e-9)
    x = (K[0, 0] * pc[:, 0] / z + K[0, 2]) / (w / 2) - 1
    y = (K[1, 1] * pc[:, 1] / z + K[1, 2]) / (h / 2) - 1
    return (pc[:, 2] > 0.01) & (np.abs(x) <= 1.1) & (np.abs(y) <= 1.1)


def render(model: GaussianModel, view: View, background, keep: np.ndarray | None = None):
    if keep is not None:
        mask = torch.from_numpy(keep)
        model = GaussianModel(
            {k: v.detach()[mask] for k, v in model.params.items()}, model.sh_degree
        )
    bg = torch.tensor(background, dtype=torch.float32)
    with torch.no_grad():
        out = render_view(model, view, sh_degree=0, background=bg, backend="cpu")
    return out.image.clamp(0, 1).numpy()


def stable_frame(browser: HeadlessBrowser, timeout: float = 30.0) -> np.ndarray:
    """A screenshot equal to the one before it (the depth sort and fade-in are done)."""
    last = [browser.screenshot()]

    def settled(img: np.ndarray) -> bool:
        same = float(np.abs(img - last[0]).mean()) < 1e-3 and float(img.std()) > 0.02
        last[0] = img
        return same

    return browser.wait_until(settled, timeout, interval=0.5)


def test_a_held_out_view_in_chromium_matches_our_rasterizer(tiny_run, tmp_path, record_property):
    with serve([tiny_run], port=0, verbose=False) as viewer:
        view = viewer.test_views[1]
        W, H = view.width * SCALE, view.height * SCALE
        viewer.show_cameras(train=False, test=False)  # no frustum lines in the picture
        with HeadlessBrowser(W, H) as browser:
            browser.open(viewer.url)
            client = viewer.wait_for_client(timeout=30)
            assert (client.camera.image_width, client.camera.image_height) == (W, H)
            for _ in range(3):  # a browser's late initial camera can undo a jump: shoot again
                jump = viewer.jump_to(1, wait=20)  # the "0008.png" button, for every browser
                browser.hide_overlays()
                shot = stable_frame(browser)
                if _camera_is(client, jump):
                    break
            errors = browser.console_errors()
    Image.fromarray((shot * 255).round().astype(np.uint8)).save(tmp_path / "viewer.png")

    K = viewer_intrinsics(jump.fov_y, W, H)
    np.testing.assert_allclose(K[:2] / SCALE, view.K[:2], rtol=1e-9)  # the view, scaled
    cam = View("shot", view.image_path, view.viewmat, K, W, H)
    model = GaussianModel.from_ply(viewer.runs[0].ply)
    background = viewer.runs[0].config.background
    ours = render(model, cam, background)
    keep = kept_by_viser(model.params["means"].detach().numpy(), view.viewmat, K, W, H)
    ours_kept = render(model, cam, background, keep)
    Image.fromarray((ours * 255).round().astype(np.uint8)).save(tmp_path / "rasterize.png")

    # Not blank: the model covers the frame, with structure.
    bg = np.asarray(background, np.float32)
    covered = float((np.abs(shot - bg).max(axis=2) > 0.05).mean())
    p_all, p_kept = psnr(shot, ours), psnr(shot, ours_kept)
    record_property("psnr_viewer_vs_rasterize_db", round(p_all, 2))
    record_property("psnr_viewer_vs_rasterize_same_culling_db", round(p_kept, 2))
    print(
        f"\nviewer vs rasterize at {W}x{H}: PSNR {p_all:.2f} dB; with viser's culling "
        f"({int(keep.sum())} of {len(keep)} Gaussians) {p_kept:.2f} dB; "
        f"{covered:.0%} of pixels covered; console errors: {len(errors)}"
    )
    assert covered > 0.5 and float(shot.std()) > 0.03
    assert p_all >= 20.0
    assert p_kept >= 30.0  # same camera, same colours: what remains is the splat shape/order
