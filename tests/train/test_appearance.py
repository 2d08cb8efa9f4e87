"""Exposure compensation (`--appearance affine`, train/appearance.py) and the NeRF-W evaluation
protocol (`sharpsplat eval --fit-appearance`, evaluate/appearance_fit.py)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from sharpsplat.config import AppearanceConfig, OptimConfig, TrainConfig
from sharpsplat.evaluate.appearance_fit import (
    apply_colour,
    fit_affine_colour,
    fit_left_score_right,
)
from sharpsplat.evaluate.evaluate import evaluate_views
from sharpsplat.gaussians.model import GaussianModel
from sharpsplat.gaussians.render import render_view
from sharpsplat.gaussians.sh import rgb_to_sh_dc
from sharpsplat.options import option_fields
from sharpsplat.scene.types import Scene, View
from sharpsplat.train import appearance as app
from sharpsplat.train import checkpoint as ckpt
from sharpsplat.train.appearance import AffineAppearance, apply_affine
from sharpsplat.train.loop import Trainer, train

from .conftest import look_at
from .test_loop import assert_resume_exact, final_params, read_jsonl, small_config

# The known colour change of the tests: gains 0.8 / 1.1 / 0.9 and an offset, as the issue asks.
GAIN = torch.tensor([0.8, 1.1, 0.9])
OFFSET = torch.tensor([0.03, -0.02, 0.05])
BG = 0.2


def known_change(sign: float = 1.0) -> torch.Tensor:
    """[3, 4] plain transform [A | b]: I + sign * (diag(GAIN) - I), offset sign * OFFSET."""
    a = torch.eye(3) + sign * (torch.diag(GAIN) - torch.eye(3))
    return torch.cat([a, sign * OFFSET[:, None]], dim=1)


# ---------------------------------------------------------------------------- the module
def test_identity_at_start_leaves_the_render_bitwise_unchanged():
    pivots = torch.tensor([[0.3, 0.4, 0.5], [0.1, 0.2, 0.9]])
    a = AffineAppearance(
        ["a", "b"], lr=0.01, lr_final=0.001, iterations=10, reg=0.01, pivots=pivots
    )
    assert torch.equal(a.plain(), torch.eye(3, 4).repeat(2, 1, 1))
    img = torch.rand(1, 3, 5, 7, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a.apply(1, img), img)
    assert float(a.loss(1, 1, img, None).detach()) == 0.0
    assert json.loads(json.dumps(a.as_dict()))["images"]["b"] == {
        "matrix": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        "offset": [0.0, 0.0, 0.0],
    }


def test_apply_affine_is_matrix_times_colour_plus_offset():
    g = torch.Generator().manual_seed(0)
    img = torch.rand(2, 3, 4, 6, dtype=torch.float64, generator=g)
    t = torch.randn(3, 4, dtype=torch.float64, generator=g)
    want = torch.einsum("ij,bjhw->bihw", t[:, :3], img) + t[:, 3].view(1, 3, 1, 1)
    assert torch.allclose(apply_affine(img, t), want)
    pixel = img[1, :, 2, 3]
    assert torch.allclose(apply_affine(img, t)[1, :, 2, 3], t[:, :3] @ pixel + t[:, 3])
    torch.autograd.gradcheck(apply_affine, (img.requires_grad_(), t.requires_grad_()))


def test_pivoted_and_plain_forms_agree():
    g = torch.Generator().manual_seed(0)
    pivots = torch.rand(3, 3, generator=g)
    a = AffineAppearance(
        ["a", "b", "c"], lr=0.01, lr_final=0.01, iterations=1, reg=0, pivots=pivots
    )
    with torch.no_grad():
        a.transforms.add_(0.1 * torch.randn(3, 3, 4, generator=g))
    img = torch.rand(1, 3, 4, 5, generator=g)
    for i in range(3):
        t, p = a.transforms[i].detach(), a.pivots[i]
        pivoted = torch.einsum("ij,bjhw->bihw", t[:, :3], img - p.view(1, 3, 1, 1))
        pivoted = pivoted + (p + t[:, 3]).view(1, 3, 1, 1)
        assert torch.allclose(a.apply(i, img), pivoted, atol=1e-6)


def test_each_image_has_the_adam_of_torch_and_the_mean_stays_identity():
    # Row 0 gets gradients; its update is torch.optim.Adam's on a lone tensor, row 1 (no
    # gradient) only follows the re-centring, and the mean mapping stays the identity.
    a = AffineAppearance(
        ["a", "b"],
        lr=0.02,
        lr_final=0.02,
        iterations=5,
        reg=0,
        eps=1e-15,
        pivots=torch.tensor([[0.3, 0.5, 0.2], [0.6, 0.4, 0.5]]),
    )
    lone = torch.nn.Parameter(torch.zeros(3, 4))
    ref = torch.optim.Adam([lone], lr=0.02, eps=1e-15)
    g = torch.Generator().manual_seed(0)
    for step in range(1, 6):
        grad = torch.randn(3, 4, generator=g)
        before = a.transforms.detach().clone()
        a.transforms.grad = torch.stack([grad, torch.zeros(3, 4)])
        a.optimizer_step(step, 0)
        lone.grad = grad.clone()
        old = lone.detach().clone()
        ref.step()
        change = a.transforms.detach() - before
        # The re-centring moves both rows' matrices alike; the difference is Adam's update.
        assert torch.allclose(
            change[0, :, :3] - change[1, :, :3], (lone - old)[:, :3].detach(), atol=1e-6
        )
        assert a.transforms.grad is None
        mean = a.plain().detach().mean(0)
        assert torch.allclose(mean, torch.eye(3, 4), atol=1e-6)
    assert a.steps.tolist() == [5, 0]
    assert torch.count_nonzero(a.exp_avg[1]) == 0


def test_the_learning_rate_decays_from_lr_to_lr_final():
    # The first Adam step moves each coordinate by lr (|m / sqrt(v)| = 1 after bias correction).
    for step, lr in ((1, 0.1 * (0.001 / 0.1) ** 0.01), (100, 0.001)):
        b = AffineAppearance(["a", "b"], lr=0.1, lr_final=0.001, iterations=100, reg=0)
        b.transforms.grad = torch.zeros(2, 3, 4)
        b.transforms.grad[0, 0, 0] = 1.0
        before = b.transforms[0, 0, 0].item()
        b.optimizer_step(step, 0)
        moved = before - b.transforms[0, 0, 0].item()  # half of it undone by the re-centring
        assert moved == pytest.approx(lr / 2, rel=1e-4)


# ---------------------------------------------------------------------------- training
def truth_model(n: int = 40, seed: int = 0) -> GaussianModel:
    """Random Gaussians with colours in [0.1, 0.8], degree-0 SH (the scene of these tests)."""
    g = torch.Generator().manual_seed(seed)
    rgb = 0.1 + 0.7 * torch.rand(n, 3, generator=g)
    return GaussianModel(
        {
            "means": (torch.rand(n, 3, generator=g) - 0.5) * 1.6,
            "quats": torch.randn(n, 4, generator=g),
            "log_scales": (0.06 + 0.1 * torch.rand(n, 3, generator=g)).log(),
            "opacity_logits": torch.logit(0.5 + 0.4 * torch.rand(n, generator=g)),
            "sh_dc": rgb_to_sh_dc(rgb)[:, None],
            "sh_rest": torch.zeros(n, 0, 3),
        },
        sh_degree=0,
    )


def exposure_scene(
    root: Path,
    model: GaussianModel,
    changes: dict[int, torch.Tensor],
    n_views: int = 5,
    width: int = 32,
    height: int = 24,
) -> Scene:
    """Views around ``model`` (view 0 held out), photo i = changes[i] applied to the render."""
    (root / "images").mkdir(parents=True)
    f = 45.0 * width / 40
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])
    views = []
    for i in range(n_views):
        a = 2 * np.pi * i / n_views
        vm = look_at(np.array([3.0 * np.cos(a), 3.0 * np.sin(a), 1.0]), np.zeros(3))
        v = View(f"{i:03d}.png", root / "images" / f"{i:03d}.png", vm, K, width, height)
        with torch.no_grad():
            img = render_view(model, v, background=torch.full((3,), BG), backend="cpu").image
        if i in changes:
            img = apply_colour(img.double(), changes[i].double())
        assert 0 <= img.min() and img.max() <= 1  # no clipping: the change is exactly affine
        Image.fromarray((img.numpy() * 255).round().astype(np.uint8)).save(v.image_path)
        views.append(v)
    pts = model.means.detach().numpy()
    return Scene(
        root=root,
        train=views[1:],
        test=views[:1],
        points=pts,
        colors=np.full((len(pts), 3), 0.5, np.float32),
        extent=3.3,
    )


def test_recovers_a_known_colour_change_while_the_model_stays_right(tmp_path):
    # Two of the four training photos changed: one by the known transform T, one by 2I - T,
    # so the photos' mean mapping is the identity (the gauge the module holds) and the truth
    # is the one fixed point: transforms T, 2I - T, I, I and the unchanged scene. The model
    # starts right (the true Gaussians) and keeps learning at the default learning rates.
    truth = truth_model()
    t, t_inv = known_change(1.0), known_change(-1.0)
    scene = exposure_scene(tmp_path / "data", truth, {2: t, 3: t_inv})
    truth.save_ply(tmp_path / "truth.ply")
    cfg = small_config(tmp_path / "run", iterations=300, sh_degree=0, background=(BG,) * 3)
    cfg.optim = OptimConfig()
    cfg.init.ply = str(tmp_path / "truth.ply")
    cfg.densify.start_iter = 1000  # never: the test is about colour
    cfg.backend = "cpu"
    cfg.appearance = "affine"
    trainer = Trainer(cfg, scene)
    assert torch.equal(trainer.appearance.plain().detach(), torch.eye(3, 4).repeat(4, 1, 1))
    trainer.run()
    got = {v.name: trainer.appearance.plain(i).detach() for i, v in enumerate(scene.train)}
    # Tolerances: the changes are 0.1-0.2 in gain and 0.02-0.05 in offset. Measured (300 steps,
    # 75 updates per photo): gains within 0.024 (still converging under the decaying rate),
    # offsets within 0.005, the unchanged photos within 0.005 of identity. 8-bit photos alone
    # allow ~0.002. The bounds, a fifth of the gain change and half the smallest offset, fail
    # for a transform that did not learn (errors 0.1-0.2) or drifted off the gauge.
    for name, want in (("002.png", t), ("003.png", t_inv), ("001.png", torch.eye(3, 4))):
        err = (got[name] - want).abs()
        assert err[:, :3].max() < 0.04 and err[:, 3].max() < 0.01, (name, got[name])
    # The held-out view (unchanged) is rendered without a transform: the model stayed right
    # (56.7 dB measured; the 8-bit photo bounds it at ~59 dB).
    assert read_jsonl(tmp_path / "run" / "eval.jsonl")[-1]["test_psnr"] > 45.0


def affine_config(out: Path, **kw) -> TrainConfig:
    cfg = small_config(out, **kw)
    cfg.appearance = "affine"
    cfg.appearance_settings.lr = 0.05  # visible changes within a few dozen steps
    return cfg


def test_resume_matches_an_uninterrupted_run(tiny_scene, tmp_path):
    # The pattern of test_loop.py's test: 30 steps against 15 + resume to 30, bitwise.
    def config(out):
        cfg = affine_config(out, iterations=30, random_background=True, seed=3, eval_at=(20,))
        cfg.backend = "cpu"
        cfg.densify.start_iter = 5
        return cfg

    full, part = assert_resume_exact(config, tiny_scene, tmp_path)
    sa = ckpt.load_checkpoint(ckpt.latest_checkpoint(full))["appearance"]
    sb = ckpt.load_checkpoint(ckpt.latest_checkpoint(part))["appearance"]
    assert sa["names"] == sb["names"] == [v.name for v in tiny_scene.train]
    for k in ("transforms", "exp_avg", "exp_avg_sq", "steps", "pivots"):
        assert torch.equal(sa[k], sb[k]), k
    assert not torch.equal(sa["transforms"], torch.eye(3, 4).repeat(4, 1, 1))  # it learned
    for step in (20, 30):  # readable transforms beside each saved PLY, the same in both runs
        rel = Path("point_cloud") / f"iteration_{step}" / "appearance.json"
        assert (full / rel).read_text() == (part / rel).read_text()
    last = json.loads((full / "point_cloud" / "iteration_30" / "appearance.json").read_text())
    assert list(last["images"]) == sa["names"]
    m = torch.tensor(last["images"]["001.png"]["matrix"])
    off = torch.tensor(last["images"]["001.png"]["offset"])
    trained = AffineAppearance(sa["names"], lr=1, lr_final=1, iterations=1, reg=0)
    trained.load_state_dict(sa)
    assert torch.allclose(torch.cat([m, off[:, None]], 1), trained.plain(1).detach(), atol=1e-6)
    # The pull is logged as the term "appearance".
    assert all(r["appearance"] is not None for r in read_jsonl(full / "metrics.jsonl"))


def test_none_runs_no_appearance_code(tiny_scene, tmp_path, monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("appearance code ran with appearance=none")

    for name in ("apply", "loss", "optimizer_step", "state_dict", "save_json"):
        monkeypatch.setattr(AffineAppearance, name, boom)
    cfg = small_config(tmp_path / "run", iterations=12, eval_at=(6,))
    assert cfg.appearance == "none"
    trainer = Trainer(cfg, tiny_scene)
    assert trainer.appearance is None and trainer.terms == []
    trainer.run()
    run = tmp_path / "run"
    assert "appearance" not in ckpt.load_checkpoint(ckpt.latest_checkpoint(run))
    assert not list(run.glob("point_cloud/*/appearance.json"))
    assert "appearance" not in read_jsonl(run / "metrics.jsonl")[0]


def test_an_identity_transform_changes_nothing_in_training(tiny_scene, tmp_path):
    # With a vanishing learning rate the transforms stay the identity in float32: such a run is
    # bitwise the plain one, so the plug-in disturbs neither the random draws, nor the view
    # order, nor the gradients reaching the model.
    plain = train(small_config(tmp_path / "plain", iterations=20, seed=2), tiny_scene)
    cfg = small_config(tmp_path / "affine", iterations=20, seed=2)
    cfg.appearance = "affine"
    cfg.appearance_settings.lr = cfg.appearance_settings.lr_final = 1e-30
    affine = train(cfg, tiny_scene)
    a, b = final_params(plain), final_params(affine)
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_resuming_a_plain_run_with_affine_starts_at_identity(tiny_scene, tmp_path):
    run = train(small_config(tmp_path / "run", iterations=10), tiny_scene, stop_after=5)
    cfg = affine_config(tmp_path / "run", iterations=10)
    cfg.resume = str(run)
    trainer = Trainer(cfg, tiny_scene)
    assert torch.equal(trainer.appearance.plain().detach(), torch.eye(3, 4).repeat(4, 1, 1))
    trainer.run()


def test_checkpoint_of_other_images_is_refused():
    a = AffineAppearance(["a", "b"], lr=0.01, lr_final=0.01, iterations=1, reg=0)
    b = AffineAppearance(["a", "c"], lr=0.01, lr_final=0.01, iterations=1, reg=0)
    with pytest.raises(ValueError, match="other training images"):
        b.load_state_dict(a.state_dict())


def test_flags_and_config():
    from sharpsplat.cli import build_parser
    from sharpsplat.train.cli_train import build_config

    parser = build_parser()
    args = parser.parse_args(["train", "D", "--out", "R", "--lambda-edge", "0"])
    cfg = build_config(args)
    assert cfg.appearance == "none" and cfg.appearance_settings == AppearanceConfig()
    args = parser.parse_args(
        [
            "train",
            "D",
            "--out",
            "R",
            "--lambda-edge",
            "0",
            "--appearance",
            "affine",
            "--appearance-lr",
            "0.02",
            "--appearance-lr-final",
            "0.002",
            "--appearance-reg",
            "0",
        ]
    )
    cfg = build_config(args)
    assert cfg.appearance == "affine"
    assert cfg.appearance_settings == AppearanceConfig(lr=0.02, lr_final=0.002, reg=0.0)
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    # An older run's config.json, without the keys, still loads (as "none").
    old = cfg.to_dict()
    del old["appearance"], old["appearance_settings"]
    assert TrainConfig.from_dict(old).appearance == "none"
    sub = parser._subparsers._group_actions[0].choices["train"]
    dests = {a.dest for a in sub._actions}
    for f, _ in option_fields(AppearanceConfig):
        assert f"appearance_settings.{f.name}" in dests
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "D", "--appearance", "glo"])
    with pytest.raises(ValueError, match="lr"):
        AppearanceConfig(lr=0.0)
    cfg.appearance = "glo"  # set past the validation
    with pytest.raises(ValueError, match="unknown appearance"):
        app.make_appearance(cfg, ["a"], None, torch.device("cpu"))  # type: ignore[arg-type]


# ---------------------------------------------------------------------------- evaluation
def test_fit_affine_colour_recovers_a_known_transform():
    g = torch.Generator().manual_seed(1)
    render = torch.rand(20, 30, 3, generator=g)
    t = known_change()
    t[0, 1] = 0.05  # and some cross-talk
    photo = apply_colour(render, t)
    assert torch.allclose(fit_affine_colour(render, photo, ridge=0.0), t, atol=1e-5)
    # The default ridge shrinks the change by ~ridge / colour variance (1e-4 / 0.083 here).
    assert torch.allclose(fit_affine_colour(render, photo), t, atol=5e-4)
    # A grey render (R = G = B, up to noise) determines only a gain along grey and the offset:
    # the plain fit follows the noise, the ridge keeps the rest as rendered.
    grey = (0.2 + 0.6 * torch.rand(20, 30, 1, generator=g)).expand(20, 30, 3)
    grey = grey + 1e-4 * torch.randn(20, 30, 3, generator=g)
    photo = grey * 0.9 + 0.05 + 1e-3 * torch.randn(20, 30, 3, generator=g)
    fitted = fit_affine_colour(grey, photo)
    assert (fitted[:, :3] - torch.eye(3)).abs().max() < 0.15
    assert torch.allclose(apply_colour(grey, fitted), photo, atol=5e-3)
    assert (fit_affine_colour(grey, photo, ridge=0.0)[:, :3] - torch.eye(3)).abs().max() > 0.5
    # No pixels to fit on: identity.
    none = torch.zeros(20, 30, dtype=torch.bool)
    assert torch.equal(fit_affine_colour(grey, photo, none), torch.eye(3, 4))


def test_fit_left_score_right_never_fits_on_the_scored_half():
    g = torch.Generator().manual_seed(2)
    render = 0.1 + 0.7 * torch.rand(12, 16, 3, generator=g)  # no clipping under the change
    photo = apply_colour(render, known_change())
    right, gt, mask, t = fit_left_score_right(render, photo, torch.ones(12, 16, dtype=torch.bool))
    assert right.shape == gt.shape == (12, 8, 3) and mask.shape == (12, 8)
    assert torch.allclose(right, photo[:, 8:], atol=1e-3)  # the ridge's shrinkage, ~1e-4
    # Another change on the right half only: the fit (left half) does not see it.
    photo[:, 8:] = apply_colour(render[:, 8:], known_change(-1.0))
    *_, t2 = fit_left_score_right(render, photo)
    assert torch.allclose(t2, t, atol=1e-6)


def test_evaluate_views_with_fit_appearance(tmp_path):
    g = torch.Generator().manual_seed(3)
    render = 0.1 + 0.7 * torch.rand(24, 48, 3, generator=g)  # halves wider than SSIM's window
    photo = apply_colour(render.double(), known_change().double()).clamp(0, 1)
    path = tmp_path / "v.png"
    Image.fromarray((photo.numpy() * 255).round().astype(np.uint8)).save(path)
    view = View("v.png", path, np.eye(4), np.eye(3), 48, 24)
    plain = evaluate_views(lambda v: render, [view], lpips=False)
    fitted = evaluate_views(lambda v: render, [view], lpips=False, fit_appearance=True)
    assert plain.mean["psnr"] < 30  # 26.4 dB measured
    assert fitted.mean["psnr"] > 45  # only the 8-bit rounding of the photo is left
    assert torch.allclose(
        torch.tensor(fitted.per_image[0]["appearance"]), known_change(), atol=5e-3
    )
    with pytest.raises(ValueError, match="half images"):
        evaluate_views(
            lambda v: render, [view], lpips=False, fit_appearance=True, extra=lambda *a: {}
        )
    assert math.isfinite(fitted.mean["ssim"])
