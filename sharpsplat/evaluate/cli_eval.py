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
    parser.add_argument(
        "--fit-appearance",
        action="store_true",
        help="NeRF-W protocol for photos with their own exposure: fit an affine colour "
        "transform on each view's left half, score the right half (into ..._fit_appearance)",
    )
    parser.add_argument(
        "--no-covisibility",
        action="store_true",
        help="skip the metrics on the pixels the training views see (covisible)",
    )
    parser.add_argument(
        "--edges",
        metavar="CACHE",
        help="edge cache holding the test views, for L_edge (default: the run's --edges)",
    )
    parser.add_argument(
        "--mesh",
        help="score this mesh against the dataset's ground-truth surface instead (town: "
        "accuracy, completeness, Chamfer, F-score; docs/mesh.md)",
    )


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


def format_extras(mean: dict[str, float]) -> str | None:
    """One line of the covisible metrics and held-out L_edge, or None when there are none."""
    from sharpsplat.evaluate.tables import format_metric

    nan = float("nan")
    parts = []
    if "covisible" in mean:
        cov = mean["covisible"]
        share = "–" if cov != cov else f"{100 * cov:.1f} %"  # nan != nan
        parts.append(
            f"covisible pixels ({share}): PSNR {format_metric('psnr', mean.get('psnr_covisible', nan))}"
            f"  SSIM {format_metric('ssim', mean.get('ssim_covisible', nan))}"
            f"  Edge PSNR {format_metric('edge_psnr', mean.get('edge_psnr_covisible', nan))}"
        )
    if "edge_loss" in mean:
        parts.append(f"L_edge {format_metric('edge_loss', mean['edge_loss'])}")
    return "    ".join(parts) if parts else None


def run(args: argparse.Namespace) -> int:
    if getattr(args, "mesh", None):  # the mesh report (sharpsplat/mesh/), not the views
        from sharpsplat.mesh.cli_mesh import run_eval

        return run_eval(args)
    # The options first (a bad one is refused before torch loads)
    if args.run is None and (args.ply is None or args.data is None):
        raise ValueError("give a run folder, or --ply together with --data")
    if args.test_every is not None and args.test_every < 1:
        raise ValueError(
            f"--test-every {args.test_every}: want K >= 1 (view i is held out when i % K == 0); "
            "0 holds no view out, which leaves nothing to evaluate"
        )
    background = _background(args.background)

    # torch and the renderer load only when the verb runs (--help stays fast)
    from sharpsplat.evaluate.evaluate import evaluate_run
    from sharpsplat.evaluate.tables import format_metric

    res = evaluate_run(
        args.run,
        data=args.data,
        ply=args.ply,
        iteration=args.iteration,
        out=args.out,
        downscale=args.downscale,
        test_every=args.test_every,
        background=background,
        backend=args.backend,
        lpips=not args.no_lpips,
        save_renders=not args.no_renders,
        progress=True,
        covisibility=False if args.no_covisibility else None,
        edges=args.edges,
        fit_appearance=args.fit_appearance,
    )
    for rec in res.per_image:
        psnr, ssim = format_metric("psnr", rec["psnr"]), format_metric("ssim", rec["ssim"])
        print(f"{rec['name']}: PSNR {psnr}  SSIM {ssim}")
    print(f"mean over {len(res.per_image)} views: {format_means(res.mean)}")
    extras = format_extras(res.mean)
    if extras:
        print(f"  {extras}")
    out = res.info.get("out")
    if out:
        print(f"wrote {out}/metrics.json, metrics.csv")
    return 0
