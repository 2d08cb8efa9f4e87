"""`--primitive 2dgs` through the training loop: surfels train, save and reload as surfels,
resume bitwise, refuse what they do not train with; the normal-consistency term's geometry."""

from __future__ import annotations

import math

import pytest
import torch

from sharpsplat.gaussians.model import FLAT_LOG_SCALE, GaussianModel
from sharpsplat.gaussians.ply import ply_primitive
from sharpsplat.train.loop import Trainer, train
from sharpsplat.train.surfel_loss import depth_normals

from .test_loop import (
    assert_resume_exact,
    build_edge_cache,
    final_params,
    read_jsonl,
    small_config,
)


def surfel_config(out, **kw):
    cfg = small_config(out, iterations=40, primitive="2dgs", seed=1, eval_at=(40,), **kw)
    cfg.loss.normal_from_iter = 20  # the normal term acts within the short run
    return cfg


def test_surfels_train_and_save_as_surfels(tiny_scene, tmp_path):
    run = train(surfel_config(tmp_path / "run"), tiny_scene)
    logs = read_jsonl(run / "metrics.jsonl")
    assert logs[-1]["psnr"] > logs[0]["psnr"] + 1.0  # it learns
    assert logs[0]["normal"] is None and logs[-1]["normal"] is not None  # from step 20 on
    assert math.isfinite(logs[-1]["normal"])
    ply = run / "point_cloud" / "iteration_40" / "point_cloud.ply"
    assert ply_primitive(ply) == "2dgs"
    model = GaussianModel.from_ply(ply)
    assert model.primitive == "2dgs"
    # the third scale stays flat (no gradient reaches it; splits keep it)
    assert torch.all(model.params["log_scales"][:, 2] <= FLAT_LOG_SCALE + 1.0)
    ev = read_jsonl(run / "eval.jsonl")
    assert ev and math.isfinite(ev[-1]["test_psnr"])


def test_surfels_resume_bitwise(tiny_scene, tmp_path):
    assert_resume_exact(surfel_config, tiny_scene, tmp_path, stop_after=25)


def test_3dgs_ply_stays_3dgs(tiny_scene, tmp_path):
    run = train(small_config(tmp_path / "run", iterations=5, eval_at=(5,)), tiny_scene)
    ply = run / "point_cloud" / "iteration_5" / "point_cloud.ply"
    assert ply_primitive(ply) == "3dgs" and b"primitive" not in ply.read_bytes()[:2000]


@pytest.mark.parametrize(
    ("setting", "message"),
    [({"strategy": "mcmc"}, "--strategy mcmc"), ({"antialias": "mip"}, "--antialias mip"),
     ({"absgrad": True}, "--absgrad")],
)  # fmt: skip
def test_surfels_refuse_what_they_do_not_train_with(tiny_scene, tmp_path, setting, message):
    absgrad = setting.pop("absgrad", False)
    cfg = surfel_config(tmp_path / "run", **setting)
    cfg.densify.absgrad = absgrad
    with pytest.raises(ValueError, match=f"--primitive 2dgs does not train with {message}"):
        Trainer(cfg, tiny_scene)


def test_depth_normals_of_a_tilted_plane():
    # The plane z = 2 + 0.5 x seen by a pinhole camera: normal (-0.5, 0, 1) / |.|, flipped to
    # face the camera.
    H, W, f = 20, 24, 30.0
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]], dtype=torch.float64)
    ys, xs = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    rx = (xs.double() - W / 2) / f
    depth = (2.0 / (1 - 0.5 * rx))[..., None]  # z = 2 + 0.5 X with X = z rx
    n = depth_normals(depth, K)
    want = torch.tensor([-0.5, 0.0, 1.0], dtype=torch.float64)
    want = -want / want.norm()  # towards the camera (negative z)
    torch.testing.assert_close(n[1:-1, 1:-1], want.expand(H - 2, W - 2, 3))
    assert n[0].abs().sum() == 0 and n[:, -1].abs().sum() == 0  # no neighbours: no normal


def test_the_edge_term_trains_surfels_too(tiny_scene, tmp_path):
    # The paper's future work: edge supervision on a geometric method. The term sees only the
    # rendered image, so it reaches surfels as it reaches Gaussians.
    cache = build_edge_cache(tiny_scene, tmp_path / "edges")
    sharp = surfel_config(tmp_path / "sharp", edges=str(cache))
    sharp.loss.lambda_edge = 0.1
    sharp.log_every = 1
    train(sharp, tiny_scene)
    edge = [m["edge"] for m in read_jsonl(tmp_path / "sharp" / "metrics.jsonl")]
    assert all(e is not None and e > 0 for e in edge)
    train(surfel_config(tmp_path / "base"), tiny_scene)
    a, b = final_params(tmp_path / "sharp")["means"], final_params(tmp_path / "base")["means"]
    assert not (a.shape == b.shape and torch.equal(a, b))


def test_depth_distortion_term_is_logged_and_reaches_the_parameters(tiny_scene, tmp_path):
    cfg = surfel_config(tmp_path / "on")
    cfg.loss.depth_distortion = 100.0
    cfg.loss.distortion_from_iter = 10
    train(cfg, tiny_scene)
    logs = read_jsonl(tmp_path / "on" / "metrics.jsonl")
    assert logs[0]["distortion"] is None  # step 5: not yet
    assert all(m["distortion"] is not None and m["distortion"] >= -1e-9 for m in logs[2:])
    train(surfel_config(tmp_path / "off"), tiny_scene)
    a, b = final_params(tmp_path / "on")["means"], final_params(tmp_path / "off")["means"]
    assert not (a.shape == b.shape and torch.equal(a, b))


def test_a_camera_just_in_front_of_a_big_disk_is_inside_it():
    # The near-camera prune measures a surfel as the oblate ellipsoid its disk bounds (the
    # flat third scale would put every camera off the plane infinitely far away).
    from sharpsplat.gaussians.strategy import mahalanobis_to_points

    params = {
        "means": torch.zeros(1, 3),
        "log_scales": torch.tensor([[math.log(10.0), math.log(10.0), FLAT_LOG_SCALE]]),
        "quats": torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
        "opacity_logits": torch.zeros(1),
        "sh_dc": torch.zeros(1, 1, 3),
        "sh_rest": torch.zeros(1, 0, 3),
    }
    cam = torch.tensor([[0.0, 0.0, 1.0]])  # 1 unit off the disk's plane, over its centre
    flat = GaussianModel(params, 0, primitive="3dgs")  # the same numbers read as a Gaussian
    disk = GaussianModel(params, 0, primitive="2dgs")
    assert float(mahalanobis_to_points(flat, cam)[0]) > 1e6
    torch.testing.assert_close(mahalanobis_to_points(disk, cam), torch.tensor([0.1]))
