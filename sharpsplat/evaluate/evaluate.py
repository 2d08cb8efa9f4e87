"""Evaluate a trained model on the held-out views: render, score every metric, write JSON + CSV.

Entry points:
- :func:`evaluate_views`: any render function over a list of views (tests, third-party models);
- :func:`evaluate_model`: a :class:`GaussianModel` over views, through ``render_view``;
- :func:`evaluate_run`: a run folder (its ``config.json`` names the dataset) or a PLY plus a
  dataset, with the camera checks that make a mismatched pair a clear error.

Output folder (default ``RUN/eval/iteration_<N>/``): ``metrics.json`` (per image and mean),
``metrics.csv`` (one row per image, then ``mean``), ``renders/<image stem>.png``, and with
covisibility ``covisible/<image stem>.png`` (white = covisible pixel).
"""

from __future__ import annotations

import io
import json
import math
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from sharpsplat.atomic import atomic_write_bytes, atomic_write_text
from sharpsplat.config import load_config
from sharpsplat.edges.cache import EdgeCache
from sharpsplat.evaluate.appearance_fit import fit_left_score_right
from sharpsplat.evaluate.covisibility import (
    DEPTH_TOLERANCE,
    MIN_VIEWS,
    Covisibility,
    covisible_metrics,
)
from sharpsplat.evaluate.edge_loss import HeldOutEdgeLoss
from sharpsplat.evaluate.lpips import get_lpips
from sharpsplat.evaluate.metrics import HIGHER_IS_BETTER, image_metrics
from sharpsplat.evaluate.tables import json_safe, write_csv
from sharpsplat.gaussians.filter3d import render_settings
from sharpsplat.gaussians.model import GaussianModel
from sharpsplat.gaussians.render import render_view
from sharpsplat.render import available_backends
from sharpsplat.render.api import ALPHA_MAX, require_cuda
from sharpsplat.scene import load_image, load_mask, load_scene

# A render whose mean alpha is below this sees (almost) nothing of the model.
_EMPTY_ALPHA = 1e-3


@dataclass
class EvalResult:
    """Metrics of one model on a set of views.

    Attributes:
        per_image: one dict per view: {"name": image name, metric: value, ...,
            "coverage": mean rendered alpha in [0, 1]}.
        mean: metric -> mean over the views (nan-aware: a view with a nan value, e.g. an empty
            edge band, is left out of that metric's mean).
        info: where it came from (run, ply, data, iteration, backend, ...).
    """

    per_image: list[dict[str, Any]]
    mean: dict[str, float]
    info: dict[str, Any] = field(default_factory=dict)

    def write(self, out_dir: str | os.PathLike) -> tuple[Path, Path]:
        """Writes ``metrics.json`` and ``metrics.csv`` into ``out_dir`` (atomically)."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        payload = {"mean": self.mean, "per_image": self.per_image, "info": self.info}
        jpath, cpath = out / "metrics.json", out / "metrics.csv"
        atomic_write_text(jpath, json.dumps(json_safe(payload), indent=2) + "\n")
        keys = ["name", *metric_keys(self.per_image)]
        recs = [{k: rec.get(k, "") for k in keys} for rec in self.per_image]
        recs.append({"name": "mean", **{k: self.mean.get(k, "") for k in keys[1:]}})
        write_csv(cpath, recs)
        return jpath, cpath

    @classmethod
    def read(cls, path: str | os.PathLike) -> EvalResult:
        """Reads a ``metrics.json`` written by :meth:`write`."""
        d = json.loads(Path(path).read_text())

        def num(v: Any) -> Any:
            if v is None:
                return math.nan
            if v in ("inf", "-inf"):
                return float(v)
            return v

        per = [{k: num(v) for k, v in rec.items()} for rec in d["per_image"]]
        return cls(per, {k: num(v) for k, v in d["mean"].items()}, d.get("info", {}))


def metric_keys(per_image: Sequence[dict[str, Any]]) -> list[str]:
    """The numeric keys of per-image records: the metrics of ``HIGHER_IS_BETTER``,
    ``coverage``, then any others (covisible metrics, ``edge_loss``) in order of appearance."""
    keys = [*HIGHER_IS_BETTER, "coverage"]
    for rec in per_image:
        keys += [
            k
            for k, v in rec.items()
            if k not in keys and isinstance(v, (int, float)) and not isinstance(v, bool)
        ]
    return keys


def _mean(values: list[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else math.nan


def _save_png(path: Path, image: np.ndarray) -> None:

    buf = io.BytesIO()
    Image.fromarray((np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)).save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue())


def evaluate_views(
    render_fn: Callable[[Any], Any],
    views: Sequence[Any],
    *,
    lpips: bool = True,
    render_dir: str | os.PathLike | None = None,
    band_radius: int = 3,
    tolerance: int = 2,
    progress: bool = False,
    extra: Callable[..., dict[str, float]] | None = None,
    fit_appearance: bool = False,
) -> EvalResult:
    """Renders each view with ``render_fn`` and scores it against the view's photo.

    Args:
        render_fn: view -> image [H, W, 3] in [0, 1] (tensor or array), or a RenderOutput
            (then its ``alpha`` gives the coverage used by the camera check).
        views: :class:`sharpsplat.scene.View` list (photo at ``image_path``, optional
            ``building_mask_path``; no mask = the whole image is building).
        lpips: also compute LPIPS (AlexNet v0.1).
        render_dir: save each render as ``<image stem>.png`` there.
        extra: ``(view, render_fn's output, image [H, W, 3] clamped (CPU), photo [H, W, 3],
            building mask [H, W] or None) -> {key: float}``, merged into each view's record
            (and averaged): the covisible metrics and L_edge of :func:`evaluate_model`.
        fit_appearance: the NeRF-W protocol (evaluate/appearance_fit.py): fit an affine colour
            transform on the left half of each view, score only the right half with it
            applied; the record gets the transform as ``appearance`` ([3, 4]). Whole-image
            ``extra`` metrics do not combine with it.
    Raises:
        ValueError: no views, or a render whose size differs from its view's photo.
    """

    if not views:
        raise ValueError("no test views to evaluate (the dataset's split holds none)")
    if fit_appearance and extra is not None:
        raise ValueError("--fit-appearance scores half images; whole-image extras do not apply")
    lp = get_lpips() if lpips else None
    rdir = Path(render_dir) if render_dir is not None else None
    per: list[dict[str, Any]] = []
    it = views
    if progress:
        it = tqdm(views, desc="eval", unit="view", leave=False)
    for view in it:
        with torch.no_grad():
            out = render_fn(view)
        img = getattr(out, "image", out)
        alpha = getattr(out, "alpha", None)
        img = torch.as_tensor(img).detach().float().cpu().clamp(0, 1)
        if img.shape != (view.height, view.width, 3):
            raise ValueError(
                f"render of {view.name} is {tuple(img.shape)}, expected "
                f"({view.height}, {view.width}, 3): the model's cameras do not match the dataset"
            )
        gt = torch.from_numpy(load_image(view))
        mask = None
        if getattr(view, "building_mask_path", None) is not None:
            mask = torch.from_numpy(load_mask(view.building_mask_path, (view.height, view.width)))
        rec: dict[str, Any] = {"name": view.name}
        scored = (img, gt, mask)
        if fit_appearance:  # NeRF-W: colour fitted on the left half, the right half scored
            *scored, transform = fit_left_score_right(img, gt, mask)
            rec["appearance"] = transform.tolist()
        rec.update(image_metrics(*scored, lpips=lp, band_radius=band_radius, tolerance=tolerance))
        rec["coverage"] = (
            float(torch.as_tensor(alpha).float().mean()) if alpha is not None else math.nan
        )
        if extra is not None:
            with torch.no_grad():
                rec.update(extra(view, out, img, gt, mask))
        per.append(rec)
        if rdir is not None:
            _save_png(rdir / f"{Path(view.name).stem}.png", img.numpy())
    mean = {k: _mean([r.get(k, math.nan) for r in per]) for k in metric_keys(per)}
    return EvalResult(per, mean)


def _pick_device(backend: str, device: str) -> str:

    if device != "auto":
        return device
    if backend == "cuda":
        require_cuda()  # one line (no GPU, no gsplat, kernels that do not build), not a traceback
        return "cuda"
    # auto: the GPU only when the cuda backend runs there (a GPU without a working gsplat
    # falls back to the CPU, with one line saying why; render/api.py cuda_status)
    return "cuda" if backend == "auto" and "cuda" in available_backends() else "cpu"


def evaluate_model(
    model: Any,
    views: Sequence[Any],
    *,
    background: Sequence[float] = (0.0, 0.0, 0.0),
    backend: str = "auto",
    antialias: str = "none",
    train_views: Sequence[Any] | None = None,
    covisible_min_views: int = MIN_VIEWS,
    covisible_tolerance: float = DEPTH_TOLERANCE,
    edges: str | os.PathLike | EdgeCache | None = None,
    alpha_max: float = ALPHA_MAX,
    **kwargs: Any,
) -> EvalResult:
    """:func:`evaluate_views` for a GaussianModel rendered by ``render_view``.

    ``alpha_max``: the training run's cap on alpha (``TrainConfig.alpha_max``).

    ``antialias``: the training run's mode ("mip": render with the 2D Mip filter; its 3D
    filter is already baked into the PLYs such a run writes).

    ``train_views``: score covisibility against them (sharpsplat/evaluate/covisibility.py):
    each record gets ``covisible`` (pixel fraction), ``psnr_covisible``, ``ssim_covisible``
    and ``edge_psnr_covisible``, and with ``render_dir`` the mask is saved as
    ``<render_dir>/../covisible/<stem>.png``. None = no covisibility.
    ``edges``: an edge cache (folder or EdgeCache): each record gets ``edge_loss``, the
    training L_edge of the render against the view's cached E_SAM (nan where it has none).

    Raises ValueError when every render is (nearly) empty: the cameras do not see the model,
    which means the model and the dataset do not belong together.
    """

    bg = torch.tensor(list(background), dtype=torch.float32, device=model.device)
    aa = render_settings(antialias)

    def fn(view: Any, sh_degree: int | None = None) -> Any:
        return render_view(
            model, view, background=bg, backend=backend, alpha_max=alpha_max,
            sh_degree=sh_degree, **aa,
        )  # fmt: skip

    covis = None
    if train_views:
        # Depth and alpha do not depend on colour: the training views' depths skip the SH
        # bands (the same depths bit for bit, ~12 % less time on the town).
        covis = Covisibility(
            lambda v: fn(v, sh_degree=0), train_views, min_views=covisible_min_views,
            tolerance=covisible_tolerance,
        )  # fmt: skip
    edge_loss = HeldOutEdgeLoss(edges) if edges is not None else None
    render_dir = kwargs.get("render_dir")
    mask_dir = Path(render_dir).parent / "covisible" if render_dir is not None else None

    def extra(view: Any, out: Any, img: torch.Tensor, gt: torch.Tensor, mask: Any) -> dict:
        rec: dict[str, float] = {}
        if covis is not None:
            cm = covis.mask(view, out).cpu()
            band_radius = kwargs.get("band_radius", 3)
            rec.update(covisible_metrics(img, gt, cm, mask, band_radius=band_radius))
            if mask_dir is not None:
                _save_png(mask_dir / f"{Path(view.name).stem}.png", cm.float().numpy())
        if edge_loss is not None:  # the raw render, as the training loss sees it
            rec["edge_loss"] = edge_loss(view, out.image)
        return rec

    use_extra = covis is not None or edge_loss is not None
    res = evaluate_views(fn, views, extra=extra if use_extra else None, **kwargs)
    if covis is not None:
        res.info["covisibility"] = covis.settings()
    cov = [r["coverage"] for r in res.per_image]
    if cov and all(not math.isnan(c) and c < _EMPTY_ALPHA for c in cov):
        raise ValueError(
            f"no test view sees the model (mean alpha {max(cov):.1e} at best, e.g. "
            f"{views[0].name}): the cameras of the dataset do not match the model"
        )
    return res


# --------------------------------------------------------------------------------------------
# Run folders and camera checks


def list_iterations(run: Path) -> dict[int, Path]:
    """{iteration: PLY path} of ``run/point_cloud/iteration_<N>/point_cloud.ply``."""
    out = {}
    for p in (run / "point_cloud").glob("iteration_*/point_cloud.ply"):
        m = re.fullmatch(r"iteration_(\d+)", p.parent.name)
        if m:
            out[int(m.group(1))] = p
    return dict(sorted(out.items()))


def check_cameras(expected: Sequence[Any], actual: Sequence[Any], what: str) -> None:
    """Raises ValueError unless ``actual`` views match ``expected``: names, sizes, K, pose.

    ``expected`` are the views the model was trained with, ``actual`` the views it is about to
    be evaluated on; ``what`` names the dataset in the message.
    """
    exp = {v.name: v for v in expected}
    act = {v.name: v for v in actual}
    missing = sorted(set(exp) - set(act))
    extra = sorted(set(act) - set(exp))
    if missing or extra:
        detail = f"missing {missing[:3]}" if missing else f"unknown {extra[:3]}"
        raise ValueError(
            f"test views of {what} do not match the run's ({detail}): cameras do not match"
        )
    for name, a in act.items():
        e = exp[name]
        if (a.width, a.height) != (e.width, e.height):
            raise ValueError(
                f"image {name} is {a.width}x{a.height} in {what} but the model was trained at "
                f"{e.width}x{e.height}: cameras do not match (check --downscale)"
            )
        if not np.allclose(a.K, e.K, rtol=1e-3, atol=1e-2):
            raise ValueError(f"image {name}: intrinsics in {what} differ from the run's")
        if not np.allclose(a.viewmat, e.viewmat, rtol=1e-4, atol=1e-4):
            raise ValueError(f"image {name}: camera pose in {what} differs from the run's")


def check_inria_cameras(cameras_json: Path, views: Sequence[Any]) -> None:
    """Checks ``views`` against an Inria-style ``cameras.json`` (names, sizes, centres).

    Only the views that appear in the file are compared (it lists the training views too);
    a view whose resolution differs is an error, as is a dataset sharing no name with it.
    """
    cams = json.loads(cameras_json.read_text())
    by_name = {str(c.get("img_name")): c for c in cams}
    matched = 0
    for v in views:
        c = by_name.get(Path(v.name).stem) or by_name.get(v.name)
        if c is None:
            continue
        matched += 1
        # Inria stores the training resolution; our downscale may differ by a whole factor.
        if "width" in c and "height" in c and (c["width"], c["height"]) != (v.width, v.height):
            raise ValueError(
                f"image {v.name} is {v.width}x{v.height} but {cameras_json} says "
                f"{c['width']}x{c['height']}: cameras do not match (check --downscale)"
            )
        if "position" in c and not np.allclose(c["position"], v.camera_center, atol=1e-3):
            raise ValueError(f"image {v.name}: camera centre differs from {cameras_json}")
    if views and matched == 0:
        raise ValueError(f"no test image of the dataset is listed in {cameras_json}")


def evaluate_run(
    run: str | os.PathLike | None = None,
    *,
    data: str | os.PathLike | None = None,
    ply: str | os.PathLike | None = None,
    iteration: int | None = None,
    out: str | os.PathLike | None = None,
    downscale: float | None = None,
    test_every: int | None = None,
    background: Sequence[float] | None = None,
    backend: str = "auto",
    device: str = "auto",
    scene: Any = None,
    lpips: bool = True,
    save_renders: bool = True,
    progress: bool = False,
    covisibility: bool | None = None,
    edges: str | os.PathLike | bool | None = None,
    fit_appearance: bool = False,
) -> EvalResult:
    """Evaluates a run folder (or ``ply`` + ``data``) on its test views; writes the results.

    Args:
        run: run folder with ``config.json`` and ``point_cloud/iteration_<N>/point_cloud.ply``.
        data: dataset to evaluate on; default the run's. When it is another folder, its test
            views must match the run's (names, resolution, intrinsics, poses).
        ply: evaluate this PLY instead of the run's; without ``run``, ``data`` is required and
            an Inria ``cameras.json`` beside the model (``../../cameras.json``) is checked.
        iteration: which ``iteration_<N>`` (default the last).
        out: output folder (default ``RUN/eval/iteration_<N>``, or ``<ply folder>/eval``).
        downscale, test_every, background: default the run's config (or 1, 8, black).
        scene: an already loaded Scene for ``data`` (skips loading).
        covisibility: add the covisible metrics, against the dataset's training views
            (``scene.train``); None = on when the split has training views.
        edges: edge cache for ``edge_loss`` on the test views it holds; None = the run's
            ``edges`` if it is a finished cache, False = none.
        fit_appearance: the NeRF-W protocol (:func:`evaluate_views`); the default output
            folder becomes ``.../iteration_<N>_fit_appearance`` and covisibility and
            ``edges`` default to off (they score whole images).
    Returns:
        the :class:`EvalResult`, also written as metrics.json / metrics.csv (+ renders).
    Raises:
        FileNotFoundError: no run / PLY / dataset; ValueError: cameras do not match.
    """

    cfg = None
    run_dir = Path(run) if run is not None else None
    if run_dir is not None:
        if not run_dir.is_dir():
            raise FileNotFoundError(f"run folder {run_dir} does not exist")
        cfg = load_config(run_dir / "config.json")
    elif ply is None or data is None:
        raise ValueError("give a run folder, or --ply together with --data")

    if ply is None:
        its = list_iterations(run_dir)
        if not its:
            raise FileNotFoundError(f"{run_dir} holds no point_cloud/iteration_*/point_cloud.ply")
        if iteration is None:
            iteration = max(its)
        if iteration not in its:
            raise FileNotFoundError(
                f"{run_dir} has no iteration {iteration} (saved: {', '.join(map(str, its))})"
            )
        ply_path = its[iteration]
    else:
        ply_path = Path(ply)
        if not ply_path.is_file():
            raise FileNotFoundError(f"PLY {ply_path} does not exist")
        m = re.fullmatch(r"iteration_(\d+)", ply_path.parent.name)
        iteration = iteration if iteration is not None else (int(m.group(1)) if m else None)

    ds = float(downscale if downscale is not None else (cfg.downscale if cfg else 1))
    te = int(test_every if test_every is not None else (cfg.test_every if cfg else 8))
    bg = tuple(background if background is not None else (cfg.background if cfg else (0, 0, 0)))
    data_path = Path(data) if data is not None else Path(cfg.data)
    if data is None and scene is None and not data_path.exists():
        raise FileNotFoundError(
            f"the run's dataset {data_path} (from {run_dir / 'config.json'}) is not there; "
            "pass --data DATA"
        )

    if scene is None:
        scene = load_scene(data_path, downscale=ds, test_every=te)
    if cfg is not None:
        same = Path(cfg.data).resolve() == data_path.resolve()
        same = same and float(cfg.downscale) == ds and int(cfg.test_every) == te
        if not same:
            trained = load_scene(cfg.data, downscale=cfg.downscale, test_every=cfg.test_every)
            check_cameras(trained.test, scene.test, str(data_path))
    else:
        cams = ply_path.parent.parent.parent / "cameras.json"
        if cams.is_file():
            check_inria_cameras(cams, scene.test)
    if not scene.test:
        raise ValueError(f"{data_path} has no test views (test_every={te})")

    model = GaussianModel.from_ply(ply_path).to(_pick_device(backend, device))
    if out is None:
        if run_dir is not None and ply is None:
            out = run_dir / "eval" / f"iteration_{iteration}"
        else:
            out = ply_path.parent / "eval"
        if fit_appearance:  # never over the plain results
            out = Path(out).with_name(Path(out).name + "_fit_appearance")
    out = Path(out)
    cache = None
    if edges is not None and edges is not False:
        cache = EdgeCache.open(edges)  # asked for: a missing cache is an error
    elif edges is None and cfg is not None and cfg.edges and not fit_appearance:
        try:  # the run's own cache, when it is still there
            cache = EdgeCache.open(cfg.edges)
        except (FileNotFoundError, ValueError):
            cache = None
    covis = bool(scene.train) and not fit_appearance
    covis = covis if covisibility is None else bool(covisibility)
    res = evaluate_model(
        model,
        scene.test,
        background=bg,
        backend=backend,
        antialias=cfg.antialias if cfg is not None else "none",  # as trained
        alpha_max=cfg.alpha_max if cfg is not None else ALPHA_MAX,
        lpips=lpips,
        render_dir=out / "renders" if save_renders else None,
        progress=progress,
        train_views=scene.train if covis else None,
        edges=cache,
        fit_appearance=fit_appearance,
    )
    covis_info = res.info.get("covisibility")
    res.info = {
        "run": str(run_dir) if run_dir else None,
        "ply": str(ply_path),
        "data": str(data_path),
        "iteration": iteration,
        "downscale": ds,
        "test_every": te,
        "background": list(bg),
        "backend": backend,
        "antialias": cfg.antialias if cfg is not None else "none",
        "num_gaussians": model.num_gaussians,
        "num_views": len(scene.test),
        "covisibility": covis_info,
        "edges": str(cache.root) if cache is not None else None,
        "fit_appearance": fit_appearance,
        "out": str(out),
    }
    res.write(out)
    return res
