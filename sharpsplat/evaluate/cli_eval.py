"""`sharpsplat eval RUN`: score a trained run (or a PLY + dataset) on its held-out views."""

from __future__ import annotations

import argparse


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
    parser.add_argument("--backend", default="auto", choices=["auto", "cpu", "cuda", "reference"])
    parser.add_argument("--no-lpips", action="store_true", help="skip LPIPS")
    parser.add_argument("--no-renders", action="store_true", help="do not save the renders")


def parse_background(text: str | None) -> tuple[float, float, float] | None:
    """ "1,1,1" / "white" / "black" -> RGB tuple; None stays None."""
    if text is None:
        return None
    named = {"white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0)}
    if text.lower() in named:
        return named[text.lower()]
    parts = [float(p) for p in text.split(",")]
    if len(parts) != 3 or not all(0 <= p <= 1 for p in parts):
        raise ValueError(f"--background wants R,G,B in [0, 1], got {text!r}")
    return (parts[0], parts[1], parts[2])


def format_means(mean: dict[str, float]) -> str:
    """One line of the mean metrics."""
    from sharpsplat.evaluate.report import COLUMNS, _fmt

    return "  ".join(f"{h} {_fmt(k, mean.get(k, float('nan')))}" for k, h in COLUMNS)


def run(args: argparse.Namespace) -> int:
    from sharpsplat.evaluate.evaluate import evaluate_run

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
        background=parse_background(args.background),
        backend=args.backend,
        lpips=not args.no_lpips,
        save_renders=not args.no_renders,
        progress=True,
    )
    from sharpsplat.evaluate.report import _fmt

    for rec in res.per_image:
        print(f"{rec['name']}: PSNR {_fmt('psnr', rec['psnr'])}  SSIM {_fmt('ssim', rec['ssim'])}")
    print(f"mean over {len(res.per_image)} views: {format_means(res.mean)}")
    out = res.info.get("out")
    if out:
        print(f"wrote {out}/metrics.json, metrics.csv")
    return 0
