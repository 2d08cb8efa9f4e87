"""`sharpsplat eval RUN`: score a trained run (or a PLY + dataset) on its held-out views."""

from __future__ import annotations

import argparse

from sharpsplat.config import BACKENDS, parse_background


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", nargs="?", help="run folder (config.json, point_cloud/...)")
    parser.add_argument("--data", help="dataset to evaluate on (default: the run's)")
    parser.add_argument("--ply", help="a 3DGS PLY to evaluate instead (with --data: any tool's)")
    parser.add_argument("--iteration", type=int, help="which saved iteration (default: last)")
    parser.add_argument("--out", help="output folder (default RUN/eval/iteration_<N>)")
    parser.add_argument("--downscale", type=float, help="resolution factor (default: the run's)")
    parser.add_argument("--test-every", type=int, help="hold-out split (default: the run's, 8)")
    parser.add_argument(
        "--background", help="R,G,B in [0,1] behind the Gaussians (default: the run's, black)"
    )
    parser.add_argument("--backend", default="auto", choices=BACKENDS)
    parser.add_argument("--no-lpips", action="store_true", help="skip LPIPS")
    parser.add_argument("--no-renders", action="store_true", help="do not save the renders")


def _background(text: str | None) -> tuple[float, float, float] | None:
    """--background as RGB (None = the run's); "random" is a training switch, not a colour."""
    rgb = None if text is None else parse_background(text)
    if rgb == "random":
        raise ValueError("--background random is for training; give black, white or R,G,B")
    return rgb  # type: ignore[return-value]


def format_means(mean: dict[str, float]) -> str:
    """One line of the mean metrics."""
    from sharpsplat.evaluate.tables import COLUMNS, format_metric  # torch: not for --help

    return "  ".join(f"{h} {format_metric(k, mean.get(k, float('nan')))}" for k, h in COLUMNS)


def run(args: argparse.Namespace) -> int:
    # torch and the renderer load only when the verb runs (--help stays fast)
    from sharpsplat.evaluate.evaluate import evaluate_run
    from sharpsplat.evaluate.tables import format_metric

    if args.run is None and (args.ply is None or args.data is None):
        raise ValueError("give a run folder, or --ply together with --data")
    res = evaluate_run(
        args.run,
        data=args.data,
        ply=args.ply,
        iteration=args.iteration,
        out=args.out,
        downscale=args.downscale,
        test_every=args.test_every,
        background=_background(args.background),
        backend=args.backend,
        lpips=not args.no_lpips,
        save_renders=not args.no_renders,
        progress=True,
    )
    for rec in res.per_image:
        psnr, ssim = format_metric("psnr", rec["psnr"]), format_metric("ssim", rec["ssim"])
        print(f"{rec['name']}: PSNR {psnr}  SSIM {ssim}")
    print(f"mean over {len(res.per_image)} views: {format_means(res.mean)}")
    out = res.info.get("out")
    if out:
        print(f"wrote {out}/metrics.json, metrics.csv")
    return 0
