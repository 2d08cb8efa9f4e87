"""`sharpsplat compare DATA`: baseline 3DGS vs SharpSplat, same seeds and settings, one report."""

from __future__ import annotations

import argparse
import json


def parse_floats(text: str, what: str) -> tuple[float, ...]:
    """ "0.001,0.01" -> (0.001, 0.01); a clear error otherwise."""
    try:
        vals = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise ValueError(f"{what} wants comma-separated numbers, got {text!r}") from None
    if not vals:
        raise ValueError(f"{what} is empty")
    return vals


def parse_ints(text: str, what: str) -> tuple[int, ...]:
    vals = parse_floats(text, what)
    if any(v != int(v) or v <= 0 for v in vals):
        raise ValueError(f"{what} wants positive integers, got {text!r}")
    return tuple(int(v) for v in vals)


def parse_seeds(text: str) -> tuple[int, ...]:
    """ "1,2,3" -> (1, 2, 3): non-negative integers, duplicates dropped, order kept."""
    vals = parse_floats(text, "--seed")
    if any(v != int(v) or v < 0 for v in vals):
        raise ValueError(f"--seed wants non-negative integers, got {text!r}")
    return tuple(dict.fromkeys(int(v) for v in vals))


def parse_overrides(items: list[str] | None) -> dict[str, object]:
    """["densify.max_gaussians=50000", "sh_degree=1"] -> dict (values parsed as JSON if they can be)."""
    out: dict[str, object] = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--set wants KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out


def add_common(
    parser: argparse.ArgumentParser, iterations: int, eval_at: str, weights: str
) -> None:
    """Training-budget options shared by compare and demo."""
    parser.add_argument(
        "--edge-weight",
        default=weights,
        help=f"λ_edge of the SharpSplat runs, comma-separated (default {weights})",
    )
    parser.add_argument(
        "--iterations",
        type=int,
        default=iterations,
        help=f"training iterations per run (default {iterations})",
    )
    parser.add_argument(
        "--eval-at",
        default=eval_at,
        help=f"iterations to evaluate, comma-separated (default {eval_at})",
    )
    parser.add_argument(
        "--seed",
        default="0",
        metavar="S[,S...]",
        help="training seed; several (e.g. 1,2,3) train every method once per seed and report "
        "means ± std and the differences paired by seed (default 0)",
    )
    parser.add_argument("--backend", default="auto", choices=["auto", "cpu", "cuda", "reference"])
    parser.add_argument("--device", default="auto")
    parser.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="any training setting for every run, e.g. densify.max_gaussians=50000",
    )
    parser.add_argument("--no-lpips", action="store_true", help="skip LPIPS")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", nargs="+", help="dataset folder(s); one report covers them all")
    parser.add_argument("--out", help="output folder (default runs/compare_<dataset>)")
    parser.add_argument(
        "--edges", nargs="+", help="edge cache per dataset (from `sharpsplat edges`)"
    )
    parser.add_argument(
        "--masks",
        default="auto",
        choices=["auto", "scene", "folder", "sam3", "none"],
        help="mask source for edge maps built here when --edges is not given; "
        "auto = the dataset's masks/ when present, else the whole image (none)",
    )
    parser.add_argument("--mask-dir", help="mask folder for --masks folder")
    parser.add_argument("--downscale", type=float, default=1)
    parser.add_argument("--test-every", type=int, default=8)
    add_common(parser, 15000, "7000,15000", "0.01")


def resolve_mask_source(kind: str, datas: list[str]) -> tuple[str, list[str]]:
    """ "auto" -> "scene" when every dataset ships masks/, else "none" (with a note)."""
    from pathlib import Path

    if kind != "auto":
        return kind, []
    if all((Path(d) / "masks").is_dir() for d in datas):
        return "scene", []
    note = (
        "no building masks shipped with the data: edge maps use the whole image as the "
        "building mask (--masks none)"
    )
    return "none", [note]


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sharpsplat.evaluate.compare import CompareConfig, _label, compare

    if args.edges and len(args.edges) != len(args.data):
        raise ValueError(f"--edges names {len(args.edges)} caches for {len(args.data)} datasets")
    source, notes = resolve_mask_source(args.masks, args.data)
    if args.edges:
        notes = []
    cc = CompareConfig(
        iterations=args.iterations,
        eval_at=parse_ints(args.eval_at, "--eval-at"),
        edge_weights=parse_floats(args.edge_weight, "--edge-weight"),
        seeds=parse_seeds(args.seed),
        downscale=args.downscale,
        test_every=args.test_every,
        backend=args.backend,
        device=args.device,
        overrides=parse_overrides(args.set),
        mask_source=source,
        mask_dir=args.mask_dir,
        lpips=not args.no_lpips,
    )
    out = args.out or str(
        Path("runs") / ("compare_" + "_".join(_label(Path(d)) for d in args.data))
    )
    for n in notes:
        print(f"note: {n}")
    res = compare(args.data, out, config=cc, edges=args.edges, notes=notes)
    print()
    print(res.table)
    print(f"report: {res.report}")
    return 0
