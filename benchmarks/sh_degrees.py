"""Where a run overfits: held-out and training PSNR of its saved models at every SH degree.

A run that scores worse on held-out views at step 7000 than at step 2000 has fitted something
the training views do not constrain. Evaluating the same PLY with its higher SH bands dropped
(degree 0 = view-independent colour) separates the view-dependent colour from the rest
(geometry, opacities, base colour): if degree 0 scores as well on held-out views as degree 3,
the bands are not what was lost.

    .venv/bin/python benchmarks/sh_degrees.py RUN [RUN ...] [--iterations 2000,7000]
        [--json benchmarks/results/sh_degrees_fountain.json]

Each RUN is a training run folder (config.json, point_cloud/iteration_N/point_cloud.ply); the
scene is loaded as the run was trained (its data, downscale, test split). PSNR is the mean over
views of each view's PSNR, on the `cpu` backend, black background, as training's evaluation.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

from sharpsplat.config import load_config  # noqa: E402
from sharpsplat.evaluate.metrics import psnr  # noqa: E402
from sharpsplat.gaussians.model import GaussianModel  # noqa: E402
from sharpsplat.gaussians.render import render_view  # noqa: E402
from sharpsplat.scene.loader import load_image, load_scene  # noqa: E402


def mean_psnr(
    model: GaussianModel, views: list, photos: dict, degree: int, alpha_max: float
) -> float:
    """Mean per-view PSNR (dB) of ``model`` rendered at SH ``degree`` against the photos."""
    out = []
    for view in views:
        with torch.no_grad():
            img = render_view(model, view, backend="cpu", sh_degree=degree, alpha_max=alpha_max)
        pair = (img.image.permute(2, 0, 1)[None], photos[view.name].permute(2, 0, 1)[None])
        out.append(float(psnr(*pair)))  # as training's evaluation scores it (clamped render)
    return sum(out) / len(out)


def run_table(run: Path, iterations: list[int]) -> dict[str, dict[str, float]]:
    """{"<iteration>": {"test_deg<d>": dB, "train_deg<d>": dB, ...}} for one run folder."""
    cfg = load_config(run / "config.json")
    scene = load_scene(cfg.data, downscale=cfg.downscale, test_every=cfg.test_every)
    if not scene.test:
        raise SystemExit(f"error: {run}: the scene has no held-out views")
    photos = {v.name: torch.from_numpy(load_image(v)) for v in [*scene.test, *scene.train]}
    table: dict[str, dict[str, float]] = {}
    for it in iterations:
        ply = run / "point_cloud" / f"iteration_{it}" / "point_cloud.ply"
        if not ply.is_file():
            raise SystemExit(f"error: {run} has no model at iteration {it} ({ply})")
        model = GaussianModel.from_ply(ply)
        row: dict[str, float] = {}
        for degree in range(model.sh_degree + 1):
            row[f"test_deg{degree}"] = mean_psnr(model, scene.test, photos, degree, cfg.alpha_max)
            row[f"train_deg{degree}"] = mean_psnr(model, scene.train, photos, degree, cfg.alpha_max)
        table[str(it)] = row
    return table


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--iterations", default="2000,7000")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    iterations = [int(s) for s in args.iterations.split(",")]
    results = {}
    for run in args.runs:
        if not (run / "config.json").is_file():
            raise SystemExit(f"error: {run} is not a training run folder (no config.json)")
        table = run_table(run, iterations)
        results["/".join(run.resolve().parts[-4:])] = table  # scene/config/method/run
        for it, row in table.items():
            cells = "  ".join(f"{k} {v:.2f}" for k, v in row.items())
            print(f"{run} @{it}: {cells}", flush=True)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"threads": torch.get_num_threads(), "runs": results}, indent=1)
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
