"""Anti-aliasing (Mip-Splatting's 2D Mip filter + 3D smoothing filter) against plain 3DGS when
rendering at another resolution than the training one, on the built-in town.

Trains the town once per mode and seed (``--antialias none`` and ``mip``; the CPU backend, no
edge term, densification from step 100 to half the run) and renders every trained model, as
``sharpsplat eval`` would (from the run's PLY, with the run's render settings), at 1/2x, 1x and
2x the training resolution: K and the image size scaled alike. Each render is scored by PSNR against the photo resized to that size with PIL's LANCZOS,
on the held-out test views and on the training views. Prints a table and writes one JSON.

    .venv/bin/python benchmarks/bench_antialias.py            # 1000 steps, 48-view town
    .venv/bin/python benchmarks/bench_antialias.py --iterations 300 --seeds 0,1

The town is generated once (``python -m sharpsplat.cli town OUT --views 48``) into
build/bench/town_aa_48v (or pass --data). The 2x "photo" is an upsampled 320x240 photo, so it
holds no detail beyond the training images: 2x scores how cleanly a model zooms in (no thin,
eroded Gaussians), not how much more detail it has.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sharpsplat.config import TrainConfig  # noqa: E402
from sharpsplat.gaussians.filter3d import render_settings  # noqa: E402
from sharpsplat.gaussians.model import GaussianModel  # noqa: E402
from sharpsplat.gaussians.render import render_view  # noqa: E402
from sharpsplat.scene import load_scene  # noqa: E402
from sharpsplat.scene.types import View  # noqa: E402
from sharpsplat.train.loop import train  # noqa: E402

SCALES = (0.5, 1.0, 2.0)
MODES = ("none", "mip")


def ensure_town(views: int) -> Path:
    out = REPO / "build" / "bench" / f"town_aa_{views}v"  # build/ is git-ignored
    if not (out / "sparse").is_dir():
        print(f"generating the town into {out} ...", file=sys.stderr)
        cmd = [sys.executable, "-m", "sharpsplat.cli", "town", str(out), "--views", str(views)]
        subprocess.run([*cmd, "--quiet", "--force"], check=True, cwd=REPO)
    return out


def scaled(view: View, s: float) -> View:
    """The view at s times its resolution: pixel coordinates (corner origin) scale by s."""
    K = view.K.copy()
    K[:2] *= s
    w, h = round(view.width * s), round(view.height * s)
    return View(view.name, view.image_path, view.viewmat, K, w, h)


def photo(view: View, w: int, h: int) -> torch.Tensor:
    """[H, W, 3] float32 in [0, 1]: the view's photo, LANCZOS-resized to w x h if needed."""
    with Image.open(view.image_path) as im:
        im = im.convert("RGB")
        if im.size != (w, h):
            im = im.resize((w, h), Image.LANCZOS)
        return torch.from_numpy(np.asarray(im, dtype=np.float32) / 255.0)


def _rel(path: Path) -> str:
    """The path relative to the repository when inside it (the JSON is kept in git)."""
    path = Path(path).resolve()
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    mse = float(((a.clamp(0, 1) - b) ** 2).mean())
    return float("inf") if mse == 0 else -10.0 * float(np.log10(mse))


@torch.no_grad()
def score(run: Path, scene, antialias: str, iterations: int) -> dict:
    """Mean PSNR per split and scale of the run's final PLY, rendered as eval does."""
    ply = run / "point_cloud" / f"iteration_{iterations}" / "point_cloud.ply"
    model = GaussianModel.from_ply(ply)
    aa = render_settings(antialias)
    bg = torch.zeros(3)
    out: dict = {}
    for split, views in (("test", scene.test), ("train", scene.train)):
        out[split] = {}
        for s in SCALES:
            vals = []
            for v in views:
                sv = scaled(v, s)
                img = render_view(model, sv, background=bg, backend="cpu", **aa).image
                vals.append(psnr(img, photo(v, sv.width, sv.height)))
            out[split][f"{s:g}x"] = {"psnr": statistics.fmean(vals), "views": len(vals)}
    out["num_gaussians"] = model.num_gaussians
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, help="dataset (default: generate the town)")
    ap.add_argument("--views", type=int, default=48, help="town views when generating")
    ap.add_argument("--iterations", type=int, default=1000)
    # The default window (500 .. half the run) is empty in a 1000-step run: start earlier so
    # the models densify (Inria's every-100 cadence) as a full run's do.
    ap.add_argument("--densify-start", type=int, default=100, help="densify after this step")
    ap.add_argument("--seeds", default="0", help="comma-separated training seeds")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    ap.add_argument("--json", type=Path, default=REPO / "benchmarks/results/antialias_town.json")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    data = args.data or ensure_town(args.views)
    scene = load_scene(data)
    seeds = [int(s) for s in args.seeds.split(",")]
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            for mode in MODES:
                cfg = TrainConfig(
                    data=str(data), out=str(Path(tmp) / f"{mode}_{seed}"),
                    iterations=args.iterations, eval_at=(), backend="cpu", progress=False,
                    checkpoint_every=0, seed=seed, antialias=mode,
                )  # fmt: skip
                cfg.loss.lambda_edge = 0.0
                cfg.densify.start_iter = args.densify_start
                t0 = time.perf_counter()
                run = train(cfg, scene)
                wall = time.perf_counter() - t0
                res = score(run, scene, mode, args.iterations)
                res.update(mode=mode, seed=seed, train_s=wall)
                runs.append(res)
                cells = "  ".join(
                    f"{sp} {k} {res[sp][k]['psnr']:.2f}"
                    for sp in ("test", "train")
                    for k in res[sp]
                )
                print(f"{mode:>4} seed {seed}: {wall:.0f} s, {res['num_gaussians']} G | {cells}")
    summary = {}
    for mode in MODES:
        mine = [r for r in runs if r["mode"] == mode]
        summary[mode] = {
            sp: {k: statistics.fmean(r[sp][k]["psnr"] for r in mine) for k in mine[0][sp]}
            for sp in ("test", "train")
        }
    print("\nmean PSNR (dB) over seeds", seeds)
    print(f"{'split':>6} {'scale':>6} {'none':>7} {'mip':>7} {'mip-none':>9}")
    for sp in ("test", "train"):
        for k in summary["none"][sp]:
            a, b = summary["none"][sp][k], summary["mip"][sp][k]
            print(f"{sp:>6} {k:>6} {a:7.2f} {b:7.2f} {b - a:+9.2f}")
    result = {
        "config": {
            "data": _rel(data), "width": scene.train[0].width, "height": scene.train[0].height,
            "train_views": len(scene.train), "test_views": len(scene.test),
            "iterations": args.iterations, "seeds": seeds, "backend": "cpu",
            "lambda_edge": 0.0, "densify_start": args.densify_start,
            "densify_stop": cfg.densify.resolved_stop_iter(args.iterations),
            "torch_threads": torch.get_num_threads(), "scales": SCALES,
            "reference": "photo resized with PIL LANCZOS", "mip": render_settings("mip"),
        },
        "runs": runs,
        "mean": summary,
    }  # fmt: skip
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
