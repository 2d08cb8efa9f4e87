"""The training loop of standard 3DGS, with plug-in loss terms (the paper's edge term).

``train(config)`` builds a :class:`Trainer` and runs it; benchmarks drive ``Trainer.step``
directly to time its phases. One step (iteration ``i``, 1-based)::

    view  <- next of a shuffled pass over the training views
    out   <- render_view(model, view, background)                       # render
    out   <- A_view out + b_view  (--appearance affine only)             #   (appearance.py)
    loss  <- (1 - l_ssim) L1 + l_ssim (1 - SSIM)                         # loss
    loss  += term.weight * term.loss(...) for each plug-in term          #   (edge_term.py)
    loss.backward()                                                      # backward
    Adam step on every parameter; means lr follows its schedule          # optimizer
    strategy.step_post_backward(...)  (clone / split / prune / reset,   # densify
                                       or MCMC relocation / growth / noise)

Run folder: config.json, metrics.jsonl, eval.jsonl, checkpoints/step_<N>.pt,
point_cloud/iteration_<N>/point_cloud.ply.
"""

from __future__ import annotations

import errno
import json
import math
import os
import signal
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from sharpsplat import heap
from sharpsplat.atomic import atomic_write_text
from sharpsplat.config import LEFT_SCENE_FACTOR, TrainConfig, warn_unreached_eval_at
from sharpsplat.gaussians import dropout
from sharpsplat.gaussians import filter3d as mip
from sharpsplat.gaussians.model import GaussianModel
from sharpsplat.gaussians.render import render_view
from sharpsplat.gaussians.strategy import long_window_note, make_strategy
from sharpsplat.render import available_backends
from sharpsplat.render.api import require_cuda
from sharpsplat.scene import load_scene
from sharpsplat.scene.georef import copy_into_run as copy_georef_into_run
from sharpsplat.scene.io import read_mask, read_rgb_u8
from sharpsplat.train import checkpoint as ckpt
from sharpsplat.train.appearance import make_appearance
from sharpsplat.train.edge_term import loss_terms
from sharpsplat.train.losses import dssim_loss, l1_loss, psnr
from sharpsplat.train.schedules import active_sh_degree, exponential_lr
from sharpsplat.train.surfel_loss import check_primitive, normal_consistency
from sharpsplat.train.view_data import CompactViews

PHASES = ("render", "loss", "backward", "optimizer", "densify")


class TrainingInterrupted(KeyboardInterrupt):
    """Raised after Ctrl-C / SIGTERM once the checkpoint of the last finished step is saved."""

    def __init__(self, message: str, run_dir: Path, step: int) -> None:
        super().__init__(message)
        self.run_dir = run_dir
        self.step = step


def train(config: TrainConfig, scene=None, *, stop_after: int | None = None) -> Path:
    """Train (or resume, when ``config.resume`` is set) and return the run folder.

    Args:
        config: the run's configuration (saved as config.json).
        scene: an already loaded Scene; default ``load_scene(config.data, ...)``.
        stop_after: stop after this iteration as if interrupted (checkpoint saved), for
            training in chunks; the run can be continued with ``resume``.
    Raises:
        TrainingInterrupted on Ctrl-C / SIGTERM (after saving a checkpoint); RuntimeError when
        the loss or the parameters become NaN/Inf (the last good checkpoint is kept);
        ValueError / FileNotFoundError for bad inputs (missing edge cache, ...).
    """
    return Trainer(config, scene).run(stop_after=stop_after)


def _pick_device(cfg: TrainConfig) -> torch.device:
    if cfg.device != "auto":
        try:
            device = torch.device(cfg.device)
        except RuntimeError:
            raise ValueError(f"--device {cfg.device!r}: want auto, cpu, cuda or cuda:N") from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise RuntimeError(f"--device {cfg.device}: no CUDA GPU is visible; use --device cpu")
        if device.type == "cuda" and cfg.backend in ("auto", "cuda"):
            require_cuda()
        return device
    if cfg.backend == "cuda":
        require_cuda()  # one line (no GPU, no gsplat, kernels that do not build) before any work
        return torch.device("cuda")
    if cfg.backend == "auto":
        # "cuda" is listed only when a GPU is visible and a tiny render through gsplat runs;
        # a GPU that cannot be used is named in one line (render/api.py cuda_status).
        if "cuda" in available_backends():
            return torch.device("cuda")
    return torch.device("cpu")


def _load_rgb(path: Path, width: int, height: int) -> torch.Tensor:
    """[1, 3, H, W] float32 in [0, 1]; the size must be the view's working resolution."""
    return _load_rgb_u8(path, width, height).to(torch.float32) / 255.0


def _load_rgb_u8(path: Path, width: int, height: int) -> torch.Tensor:
    """[1, 3, H, W] uint8 (value = integer / 255), read by the one photo reader
    (`sharpsplat.scene.io.read_rgb_u8`: 16-bit quantised, alpha dropped); size checked as
    `_load_rgb`. Unreadable or truncated files raise a ValueError naming the file."""
    arr = read_rgb_u8(Path(path))  # a writable array for torch
    if arr.shape[:2] != (height, width):
        raise ValueError(
            f"{path}: image is {arr.shape[1]}x{arr.shape[0]} but its camera says {width}x{height}"
        )
    return torch.from_numpy(arr).permute(2, 0, 1).unsqueeze(0).contiguous()


def _load_mask(path: Path, width: int, height: int) -> torch.Tensor:
    """[1, 1, H, W] bool, True = pixel used by the loss, read by the one mask reader
    (`sharpsplat.scene.io.read_mask`): a mask at the original resolution (``loss_masks/``
    with ``--downscale 2``) is resized to the working ``width`` x ``height`` by its box rule."""
    return torch.from_numpy(read_mask(Path(path), (height, width)))[None, None]


def _check_loss_masks(views: list, masks: list[torch.Tensor | None]) -> None:
    """A loss mask with no pixel on trains nothing from its photo (and logs an infinite
    PSNR): one line naming them; every training photo masked out is an error."""
    empty = [v for v, m in zip(views, masks, strict=True) if m is not None and not bool(m.any())]
    if not empty:
        return
    if len(empty) == len(views):
        raise ValueError(
            f"every training photo's loss mask is all zero (e.g. {empty[0].loss_mask_path}): "
            "nothing to train on; a loss mask is 255 where the loss applies"
        )
    names = ", ".join(v.name for v in empty[:3]) + (" ..." if len(empty) > 3 else "")
    print(
        f"sharpsplat: warning: {len(empty)} of {len(views)} training photos have an all-zero "
        f"loss mask (e.g. {empty[0].loss_mask_path}); they add nothing to the loss: {names}",
        file=sys.stderr,
    )


def _logged_step(line: str) -> int | None:
    """The step of a metrics / eval line; None for a blank or torn one (a kill mid-write)."""
    try:
        return int(json.loads(line)["step"])
    except (ValueError, KeyError, TypeError):
        return None


def last_logged_step(run_dir: str | os.PathLike) -> int:
    """The last step in a run's metrics.jsonl (0 when none yet; a torn last line is skipped).

    Reads the file's tail only, so it is cheap to poll while the run writes."""
    path = Path(run_dir) / "metrics.jsonl"
    try:
        with open(path, "rb") as f:
            size = f.seek(0, os.SEEK_END)
            f.seek(max(0, size - 8192))
            tail = f.read().decode("utf-8", "replace").splitlines()
            if size > 8192 and not any(_logged_step(line) for line in tail):
                f.seek(0)
                tail = f.read().decode("utf-8", "replace").splitlines()
    except FileNotFoundError:
        return 0
    for line in reversed(tail):
        step = _logged_step(line)
        if step is not None:
            return step
    return 0


class Trainer:
    """Holds everything a run needs in memory: images, loss terms, model, strategy, RNG.

    Construction loads the scene, the images (once, as tensors on the training device), the
    plug-in loss terms (the edge term when lambda_edge > 0, with its maps), initialises or
    restores the model, and writes config.json.
    """

    def __init__(self, config: TrainConfig, scene=None) -> None:
        cfg = config
        self.cfg = cfg
        self.device = _pick_device(cfg)
        if self.device.type == "cpu" and cfg.heap == "keep":
            heap.keep_large_blocks()
        self.run_dir = Path(cfg.resume if cfg.resume else cfg.out)
        started = bool(ckpt.list_checkpoints(self.run_dir))
        if (self.run_dir / "config.json").exists() and not started:
            # Killed or diverged before its first checkpoint: nothing to continue; start over
            # in the same folder (its config.json is rewritten below) instead of a dead end.
            warnings.warn(
                f"{self.run_dir} holds a run stopped before its first checkpoint; "
                "starting it again from step 0",
                stacklevel=2,
            )
            for name in ("metrics.jsonl", "eval.jsonl"):
                (self.run_dir / name).unlink(missing_ok=True)
        elif not cfg.resume and started:
            raise ValueError(
                f"{self.run_dir} already holds a run; continue it with --resume {self.run_dir} "
                "or choose another --out"
            )
        resume = ckpt.load_latest_checkpoint(self.run_dir) if cfg.resume and started else None
        resume_from = resume[0] if resume is not None else None
        if cfg.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {cfg.iterations}")

        if scene is None:
            if not cfg.data:
                raise ValueError("no dataset given (config.data is empty)")
            scene = load_scene(cfg.data, downscale=cfg.downscale, test_every=cfg.test_every)
        if not scene.train:
            raise ValueError(f"{scene.root}: the scene has no training views")
        self.scene = scene
        self.views = list(scene.train)

        # Images and masks loaded once: no disk I/O inside the loop. Held as stored (uint8,
        # bool), converted to float32 per step (view_data.py: a quarter of the memory).
        n = len(self.views)
        self.images = CompactViews(
            [_load_rgb_u8(v.image_path, v.width, v.height).to(self.device) for v in self.views],
            [255.0] * n,
        )
        masks = [
            _load_mask(v.loss_mask_path, v.width, v.height) if v.loss_mask_path else None
            for v in self.views
        ]
        _check_loss_masks(self.views, masks)
        self.loss_masks = CompactViews(
            [m.to(self.device) if m is not None else None for m in masks], [1.0] * n
        )
        check_primitive(cfg)  # --primitive 2dgs: the settings surfels train with
        self.terms = loss_terms(cfg, self.views, self.device)
        # --appearance affine: a colour transform per training photo, applied to the render
        # before the loss, its pull to identity one more term; None (the default): no code runs
        names = [v.name for v in self.views]
        self.appearance = make_appearance(cfg, names, self.images, self.device)
        if self.appearance is not None:
            self.terms.append(self.appearance)

        self.generator = torch.Generator().manual_seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        self.extent = float(scene.extent)
        if cfg.init.ply:
            self.model = GaussianModel.from_ply(cfg.init.ply, sh_degree=cfg.sh_degree)
        else:
            self.model = GaussianModel.from_scene(
                scene,
                sh_degree=cfg.sh_degree,
                opacity=cfg.init.opacity,
                random_points=cfg.init.random_points,
                seed=cfg.seed,
                far_points=cfg.init.far_points,
                far_radius=cfg.init.far_radius,
            )
        self.model.to(self.device)
        if cfg.primitive == "2dgs" and self.model.primitive != "2dgs":
            self.model.make_surfels()
        self.model.create_optimizers(cfg.optim, self.extent)
        centers = torch.tensor(np.stack([v.camera_center for v in self.views]), dtype=torch.float32)
        self.strategy = make_strategy(
            cfg.strategy, cfg, self.extent, cfg.iterations, generator=self.generator,
            camera_centers=centers.to(self.device),
        )  # fmt: skip
        if cfg.strategy == "default" and resume is None:
            note = long_window_note(cfg.densify, cfg.iterations, len(self.views))
            if note:
                print(note, file=sys.stderr)
        # densify.absgrad: the renderer also computes means2d.absgrad for the strategy
        self.absgrad = cfg.strategy == "default" and cfg.densify.absgrad
        self.background = torch.tensor(cfg.background, dtype=torch.float32, device=self.device)
        self.view_stack: list[int] = []
        self.start_step = 0
        # --antialias mip: the 2D Mip filter's settings and the 3D filter (gaussians/filter3d.py)
        self.aa = mip.render_settings(cfg.antialias)
        mip_on = cfg.antialias == "mip"
        self.filter3d = mip.update_filter3d(self.model, self.views) if mip_on else None
        if resume is not None:
            self._restore(*resume)

        warn_unreached_eval_at(cfg.eval_at, cfg.iterations)  # one line: they were silent
        self.eval_steps = sorted({s for s in cfg.eval_at if 0 < s <= cfg.iterations})
        self.eval_steps = sorted(set(self.eval_steps) | {cfg.iterations})
        # The scene's centre and radius, for the "left the scene" check (_check_model)
        self.scene_centre = centers.double().mean(dim=0).to(self.device)
        self.scene_radius = max(self.extent, self._median_distance())
        self.last_good_checkpoint: Path | None = resume_from
        self._stop_signal: int | None = None
        self.run_dir.mkdir(parents=True, exist_ok=True)
        cfg.save(self.run_dir / "config.json")
        copy_georef_into_run(getattr(scene, "root", None), self.run_dir)  # DATA/georef.json

    # ------------------------------------------------------------------ setup helpers
    def _restore(self, path: Path, state: dict[str, Any]) -> None:
        """Continue from checkpoint ``path`` (already loaded: ``state``)."""
        self.model.load_state_dict(state["model"], self.cfg.optim, self.extent)
        if self.filter3d is not None:  # the saved filter (bitwise resume), else a fresh one
            f3d = state.get("filter3d")
            ok = f3d is not None and f3d.shape[0] == self.model.num_gaussians
            f3d = f3d if ok else mip.update_filter3d(self.model, self.views)
            self.filter3d = f3d.to(self.device)
        self.strategy.load_state_dict(
            {
                k: (v.to(self.device) if v is not None else None)
                for k, v in state["strategy"].items()
            }
        )
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        self.view_stack = list(state["view_stack"])
        if self.appearance is not None and "appearance" in state:  # else: start at identity
            self.appearance.load_state_dict(state["appearance"])
        self.start_step = int(state["step"])
        if self.start_step >= self.cfg.iterations:
            raise ValueError(
                f"{path}: the run already reached step {self.start_step} of "
                f"{self.cfg.iterations}; pass a larger --iterations to continue it"
            )
        for name in ("metrics.jsonl", "eval.jsonl"):  # drop lines of steps after the checkpoint
            f = self.run_dir / name
            if f.is_file():
                keep = [
                    line
                    for line in f.read_text().splitlines()
                    if (step := _logged_step(line)) is not None and step <= self.start_step
                ]
                atomic_write_text(f, "".join(line + "\n" for line in keep))

    # ------------------------------------------------------------------ one step
    def next_view(self) -> int:
        """Index of the next training view: shuffled passes over all views (Inria)."""
        if not self.view_stack:
            self.view_stack = torch.randperm(len(self.views), generator=self.generator).tolist()
        return self.view_stack.pop()

    def step(self, step: int, timings: dict[str, float] | None = None) -> dict[str, Any]:
        """Run iteration ``step`` (1-based). Returns the step's loss terms (tensors, detached)
        and counts; adds seconds per phase to ``timings`` when given (synchronising on CUDA).
        """
        cfg = self.cfg
        model = self.model
        sync = self.device.type == "cuda" and timings is not None

        def mark(phase: str, t0: float) -> float:
            if timings is None:
                return t0
            if sync:
                torch.cuda.synchronize()
            t1 = time.perf_counter()
            timings[phase] = timings.get(phase, 0.0) + (t1 - t0)
            return t1

        t = time.perf_counter()
        idx = self.next_view()
        view = self.views[idx]
        gt = self.images.get(idx)
        mask = self.loss_masks.get(idx)
        if cfg.random_background:
            bg = torch.rand(3, generator=self.generator).to(self.device)
        else:
            bg = self.background
        degree = active_sh_degree(step, model.sh_degree, cfg.sh_degree_every)
        drop = dropout.opacity_factor(
            model.num_gaussians, cfg.drop_rate, step, cfg.iterations, cfg.seed, self.device
        )
        try:
            out = render_view(
                model, view, background=bg, backend=cfg.backend, sh_degree=degree,
                filter3d=self.filter3d, absgrad=self.absgrad, alpha_max=cfg.alpha_max,
                opacity_factor=drop, **self.aa,
            )  # fmt: skip
        except ValueError:
            # The rasterizer rejects NaN inputs; name the divergence instead of its symptom.
            bad = model.check_finite()
            if bad is not None:
                msg = self._diverged_message(step, f"parameter {bad} holds NaN/Inf", view)
                raise RuntimeError(msg) from None
            raise
        info = {
            "means2d": out.means2d,
            "radii": out.radii,
            "width": view.width,
            "height": view.height,
        }
        self.strategy.step_pre_backward(model, step, info)
        img = out.image.permute(2, 0, 1).unsqueeze(0)  # [1, 3, H, W]
        if self.appearance is not None:  # this photo's exposure / white balance
            img = self.appearance.apply(idx, img)
        t = mark("render", t)

        lam = cfg.loss.lambda_ssim
        l1 = l1_loss(img, gt, mask)
        dssim = dssim_loss(img, gt, mask, cfg.loss.ssim_window)
        loss = (1.0 - lam) * l1 + lam * dssim
        reg = self.strategy.regularization(model)  # MCMC's L1 terms; None for Inria's
        if reg is not None:
            loss = loss + reg
        terms: dict[str, torch.Tensor] = {}
        w_n = cfg.loss.normal_consistency
        if out.normals is not None and w_n > 0 and step >= cfg.loss.normal_from_iter:
            value = normal_consistency(out, torch.as_tensor(view.K, dtype=torch.float32))
            loss = loss + w_n * value
            terms["normal"] = value.detach()
        w_d = cfg.loss.depth_distortion
        if out.distortion is not None and w_d > 0 and step >= cfg.loss.distortion_from_iter:
            value = out.distortion.mean() / (self.extent * self.extent)
            loss = loss + w_d * value
            terms["distortion"] = value.detach()
        for term in self.terms:  # the plug-in point: the edge term, when lambda_edge > 0
            value = term.loss(step, idx, img, mask)
            if value is not None:
                loss = loss + term.weight * value
                terms[term.name] = value.detach()
        loss_value = float(loss.detach())
        if not math.isfinite(loss_value):
            raise RuntimeError(self._diverged_message(step, f"the loss is {loss_value}", view))
        t = mark("loss", t)

        loss.backward()
        t = mark("backward", t)

        model.set_means_lr(
            exponential_lr(
                step,
                cfg.optim.means_lr_init * self.extent,
                cfg.optim.means_lr_final * self.extent,
                cfg.iterations,
            )
        )
        model.optimizer_step()
        if self.appearance is not None:
            self.appearance.optimizer_step(step, idx)
        t = mark("optimizer", t)

        for term in self.terms:  # a plug-in may weight densification (--edge-densify)
            weigh = getattr(term, "densify_weight", None)
            weight = weigh(step, idx, info) if weigh is not None else None
            if weight is not None:
                info["densify_weight"] = weight
        report = self.strategy.step_post_backward(model, step, info)
        if model.num_gaussians == 0:
            raise RuntimeError(f"step {step}: densification pruned every Gaussian")
        if self.filter3d is not None and (
            report or step % mip.UPDATE_EVERY == 0 or len(self.filter3d) != model.num_gaussians
        ):  # Gaussians added, removed or moved: the 3D filter follows (as Mip-Splatting)
            self.filter3d = mip.update_filter3d(model, self.views)
        mark("densify", t)
        return {
            "loss": loss_value,
            "l1": l1.detach(),
            "dssim": dssim.detach(),
            "terms": terms,
            "img": img.detach(),
            "gt": gt,
            "mask": mask,
            "sh_degree": degree,
            "densify": report,
        }

    def _diverged_message(
        self,
        step: int,
        what: str,
        view=None,
        hint: str = "Try lower learning rates or another --seed",
    ) -> str:
        where = f" (view {view.name})" if view is not None else ""
        last = self.last_good_checkpoint
        keep = f"last good checkpoint: {last}" if last else "no checkpoint was written yet"
        return f"training diverged at step {step}{where}: {what}; stopped, {keep}. {hint}"

    @torch.no_grad()
    def _median_distance(self) -> float:
        """Median distance of the Gaussian centres from the cameras' centroid (0 if none)."""
        if self.model.num_gaussians == 0:
            return 0.0
        d = (self.model.means.detach().double() - self.scene_centre).norm(dim=-1)  # no overflow
        return float(d.median())

    def _check_model(self, step: int) -> None:
        """RuntimeError (nothing saved) when the model is broken: a parameter holds NaN/Inf,
        or the Gaussians have left the scene (their median distance from the cameras is
        config.LEFT_SCENE_FACTOR times the scene's radius: run-away positions, whose PLY would
        hold coordinates like 1e30 and look finished)."""
        bad = self.model.check_finite()
        if bad is not None:
            raise RuntimeError(self._diverged_message(step, f"parameter {bad} holds NaN/Inf"))
        dist = self._median_distance()
        if dist > LEFT_SCENE_FACTOR * self.scene_radius:
            lr = self.cfg.optim.means_lr_init
            default = type(self.cfg.optim)().means_lr_init
            what = (
                f"the Gaussians left the scene (median distance {dist:.3g} from the cameras' centre, "
                f"over {LEFT_SCENE_FACTOR:g}x the scene's radius {self.scene_radius:.3g})"
            )
            hint = (
                f"Likely cause: the position learning rate --means-lr-init {lr:g} is too high "
                f"(default {default:g})"
            )
            raise RuntimeError(self._diverged_message(step, what, hint=hint))

    # ------------------------------------------------------------------ saving
    def save_checkpoint(self, step: int, keep: bool = False) -> Path:
        """Checkpoint of the state after iteration ``step``; prunes old periodic ones."""
        self._check_model(step)  # never a checkpoint of a broken model
        path = ckpt.checkpoint_path(self.run_dir, step)
        state = {
            "step": step,
            "model": self.model.state_dict(),
            "strategy": self.strategy.state_dict(),
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "view_stack": list(self.view_stack),
        }
        if self.appearance is not None:
            state["appearance"] = self.appearance.state_dict()
        if self.filter3d is not None:
            state["filter3d"] = self.filter3d
        ckpt.save_checkpoint(path, state)
        self.last_good_checkpoint = path
        # Evaluation checkpoints are kept; only periodic ones rotate.
        periodic = [
            p
            for s, p in ckpt.list_checkpoints(self.run_dir)
            if s not in self.eval_steps and not (keep and p == path)
        ]
        for old in periodic[: max(0, len(periodic) - max(1, self.cfg.keep_checkpoints))]:
            if old != path:
                old.unlink(missing_ok=True)
        return path

    @torch.no_grad()
    def evaluate(self, step: int) -> dict[str, Any]:
        """Save the PLY + a kept checkpoint and write the test views' PSNR to eval.jsonl."""
        self._check_model(step)  # no PLY of a broken model (NaN, or coordinates of 1e30)
        # With the 3D filter the PLY holds the filtered Gaussians (standard layout, as trained)
        f3d = self.filter3d
        ply_model = self.model if f3d is None else mip.baked_model(self.model, f3d)
        ply_model.save_ply(self.run_dir / "point_cloud" / f"iteration_{step}" / "point_cloud.ply")
        if self.appearance is not None:  # the training photos' transforms, readable
            self.appearance.save_json(
                self.run_dir / "point_cloud" / f"iteration_{step}" / "appearance.json"
            )
        self.save_checkpoint(step, keep=True)
        per_view = {}
        for v in self.scene.test:
            gt = _load_rgb(v.image_path, v.width, v.height).to(self.device)
            out = render_view(
                self.model, v, background=self.background, backend=self.cfg.backend,
                filter3d=self.filter3d, alpha_max=self.cfg.alpha_max, **self.aa,
            )  # fmt: skip
            per_view[v.name] = psnr(out.image.permute(2, 0, 1)[None].clamp(0, 1), gt)
        record = {
            "step": step,
            "num_gaussians": self.model.num_gaussians,
            "test_psnr": float(np.mean(list(per_view.values()))) if per_view else None,
            "views": per_view,
        }
        with open(self.run_dir / "eval.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        return record

    # ------------------------------------------------------------------ the loop
    def _on_signal(self, signum, frame) -> None:
        if self._stop_signal is not None:  # second Ctrl-C: stop now, no checkpoint
            raise KeyboardInterrupt
        self._stop_signal = signum

    def run(self, stop_after: int | None = None) -> Path:
        """Train from ``start_step + 1`` to ``config.iterations`` (or ``stop_after``)."""
        cfg = self.cfg
        end = cfg.iterations if stop_after is None else min(stop_after, cfg.iterations)
        handlers = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                handlers[sig] = signal.signal(sig, self._on_signal)
        writer = self._tensorboard()
        bar = tqdm(
            total=cfg.iterations,
            initial=self.start_step,
            disable=not cfg.progress,
            dynamic_ncols=True,
            unit="it",
        )
        metrics = open(self.run_dir / "metrics.jsonl", "a")
        step = self.start_step
        try:
            window_t, window_n = 0.0, 0
            for step in range(self.start_step + 1, end + 1):
                t0 = time.perf_counter()
                res = self.step(step)
                window_t += time.perf_counter() - t0
                window_n += 1
                bar.update(1)
                if step % cfg.log_every == 0 or step == end:
                    rec = self._log(step, res, window_n / max(window_t, 1e-9))
                    window_t, window_n = 0.0, 0
                    metrics.write(json.dumps(rec) + "\n")
                    metrics.flush()
                    bar.set_postfix(
                        loss=f"{rec['loss']:.4f}",
                        psnr=f"{rec['psnr']:.2f}",
                        n=rec["num_gaussians"],
                    )
                    if writer is not None:
                        keys = ("loss", "l1", "ssim", *self.term_names, "psnr", "num_gaussians")
                        for k in keys:
                            if rec.get(k) is not None:
                                writer.add_scalar(f"train/{k}", rec[k], step)
                    self._check_model(step)  # NaN/Inf, or Gaussians that left the scene
                if step in self.eval_steps:
                    ev = self.evaluate(step)
                    if ev["test_psnr"] is not None:
                        bar.write(
                            f"[step {step}] test PSNR {ev['test_psnr']:.2f} dB, "
                            f"{ev['num_gaussians']} Gaussians, saved {self.run_dir}"
                        )
                    if writer is not None and ev["test_psnr"] is not None:
                        writer.add_scalar("test/psnr", ev["test_psnr"], step)
                elif cfg.checkpoint_every > 0 and step % cfg.checkpoint_every == 0:
                    self.save_checkpoint(step)
                if self._stop_signal is not None and step < end:
                    if step not in self.eval_steps:
                        self.save_checkpoint(step)
                    name = signal.Signals(self._stop_signal).name
                    msg = (
                        f"{name}: stopped after step {step}; checkpoint saved. Continue with "
                        f"`sharpsplat train --resume {self.run_dir}`"
                    )
                    bar.write(msg)
                    raise TrainingInterrupted(msg, self.run_dir, step)
            if end < cfg.iterations and end not in self.eval_steps:
                self.save_checkpoint(end)  # stop_after: a resumable stopping point
        except OSError as exc:
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            # Writes are atomic: nothing half-written is left, the last checkpoint stands. The
            # generic hint ("run the same command again") would meet "already holds a run".
            last = self.last_good_checkpoint
            since = f"from {last.name}" if last else "from step 0 (no checkpoint was written)"
            raise RuntimeError(
                f"no space left on device at step {step} ({exc.strerror}); free some space, "
                f"then continue with `sharpsplat train --resume {self.run_dir}` (it goes on "
                f"{since})"
            ) from exc
        finally:
            metrics.close()
            bar.close()
            if writer is not None:
                writer.close()
            for sig, h in handlers.items():
                signal.signal(sig, h)
        return self.run_dir

    @property
    def term_names(self) -> tuple[str, ...]:
        surfel = ("normal", "distortion") if self.cfg.primitive == "2dgs" else ()  # 2DGS's own
        return (*surfel, *(t.name for t in self.terms))

    def _log(self, step: int, res: dict[str, Any], it_per_s: float) -> dict[str, Any]:
        ssim_value = 1.0 - float(res["dssim"])
        terms = {
            name: float(res["terms"][name]) if name in res["terms"] else None
            for name in self.term_names
        }
        return {
            "step": step,
            "loss": res["loss"],
            "l1": float(res["l1"]),
            "ssim": ssim_value,
            **terms,
            "psnr": psnr(res["img"].clamp(0, 1), res["gt"], res["mask"]),
            "num_gaussians": self.model.num_gaussians,
            "it_per_s": it_per_s,
            "sh_degree": res["sh_degree"],
            "lr_means": self.model.optimizers["means"].param_groups[0]["lr"],
        }

    def _tensorboard(self):
        if not self.cfg.tensorboard:
            return None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            warnings.warn(
                "TensorBoard logging asked for but tensorboard is not installed "
                "(pip install tensorboard); logging to metrics.jsonl only",
                stacklevel=2,
            )
            return None
        return SummaryWriter(str(self.run_dir / "tensorboard"))
