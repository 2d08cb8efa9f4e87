"""`sharpsplat demo`: the whole method on the built-in town, in one command.

Generates the procedural UAV town (a COLMAP dataset with ground-truth building masks), builds
its edge maps from those masks (mask source "scene"), runs ``compare`` (3DGS vs SharpSplat,
same seeds and settings) with a CPU-sized budget, prints the table and the report's path.
Re-running reuses what is already there (town, edge cache, finished runs, evaluations).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from sharpsplat.atomic import atomic_write_text
from sharpsplat.config import (
    BACKENDS,
    PRIMITIVES,
    STRATEGIES,
    LossConfig,
    TrainConfig,
    primitive_name,
)
from sharpsplat.options import finite_float, parse_list

_LAMBDAS = parse_list(finite_float, "finite numbers")
_SEEDS = parse_list(int, "seeds")
_PRIMITIVES = parse_list(primitive_name, "primitives (3dgs, 2dgs)")


@dataclass(frozen=True)
class DemoBudget:
    """Town size and training budget of one demo variant."""

    num_views: int
    width: int
    height: int
    samples: int  # town supersampling (rays per pixel side)
    iterations: int
    eval_at: tuple[int, ...]
    lambda_edges: tuple[float, ...]
    max_gaussians: int  # densification cap, keeps CPU time bounded
    sh_degree: int
    test_every: int
    densify_start: int  # densification from this iteration ...
    densify_stop: int  # ... to this one (the 3DGS defaults, 500-15000, assume 30K steps)
    densify_every: int = 100
    # the far-field shell (gaussians/far_field.py): on for the town, whose far field reaches
    # the horizon (+1.06 dB test PSNR over 5 seeds, docs/training.md); the trainer's default
    # leaves it off (it hurt a close-range facade)
    far_points: int = 10000

    def overrides(self) -> dict[str, object]:
        """TrainConfig fields this budget sets (the rest are the trainer's defaults)."""
        return {
            "init.far_points": self.far_points,
            "densify.max_gaussians": self.max_gaussians,
            "densify.start_iter": self.densify_start,
            "densify.stop_iter": self.densify_stop,
            "densify.every": self.densify_every,
            # the same budget for --strategy mcmc (its cap is the count cap above)
            "mcmc.cap_max": self.max_gaussians,
            "mcmc.start_iter": self.densify_start,
            "mcmc.stop_iter": self.densify_stop,
            "mcmc.every": self.densify_every,
            "sh_degree": self.sh_degree,
            # One SH band per quarter of the run, instead of every 1000 steps.
            "sh_degree_every": max(1, self.iterations // 4),
        }


# Full demo: the town at its default size with the trainer's own densification schedule
# (500 to half the run), sized to finish within 15 minutes on 2 idle CPU cores.
FULL = DemoBudget(
    num_views=96,  # 12 held out at every 8th: one bad view moves the mean less
    width=320,
    height=240,
    samples=3,
    iterations=2000,
    eval_at=(1000, 2000),
    lambda_edges=(LossConfig.lambda_edge,),
    max_gaussians=150000,
    sh_degree=3,
    test_every=8,
    densify_start=500,
    densify_stop=1000,
)
# --quick: the CI end-to-end test (well under a minute).
QUICK = DemoBudget(
    num_views=9,
    width=96,
    height=72,
    samples=1,
    iterations=40,
    eval_at=(20, 40),
    lambda_edges=(LossConfig.lambda_edge,),
    max_gaussians=5000,
    sh_degree=0,
    test_every=8,
    densify_start=10,
    densify_stop=30,
    densify_every=10,
    far_points=1000,  # 10 000 would be twice its cap
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    parser.add_argument("--quick", action="store_true", help="tiny town and budget (CI, <1 min)")
    parser.add_argument("--iterations", type=int, help="override the training iterations")
    parser.add_argument(
        "--lambda-edge",
        "--edge-weight",
        dest="lambda_edges",
        metavar="L[,L...]",
        help=f"λ_edge of SharpSplat, comma-separated for a sweep (default {LossConfig.lambda_edge})",
    )
    parser.add_argument("--backend", default=TrainConfig.backend, choices=BACKENDS)
    parser.add_argument(
        "--strategy",
        default=TrainConfig.strategy,
        choices=STRATEGIES,
        help=f"densification strategy (default {TrainConfig.strategy})",
    )
    parser.add_argument(
        "--primitive",
        default=TrainConfig.primitive,
        metavar="P[,P...]",
        help=f"{', '.join(PRIMITIVES)} (planar surfels), or both (every method on each) "
        f"(default {TrainConfig.primitive})",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the town and the training")
    parser.add_argument(
        "--seeds",
        metavar="S,S,...",
        help="training seeds instead (e.g. 1,2,3): every method once per seed, means ± std and "
        "differences paired by seed in the report",
    )
    parser.add_argument("--no-lpips", action="store_true", help="skip LPIPS")
    parser.add_argument(
        "--jobs",
        type=int,
        metavar="N",
        help="runs trained at once, the threads shared out (default: one per thread for the "
        "full demo, 1 for --quick; see `compare --jobs`)",
    )


def ensure_town(out: Path, b: DemoBudget, seed: int, progress: bool) -> Path:
    """The town dataset in ``out`` (generated once; regenerated when its settings differ)."""
    from sharpsplat.town.generate import generate_town

    want = {k: getattr(b, k) for k in ("num_views", "width", "height", "samples")}
    want["seed"] = seed
    stamp = out / "demo_town.json"
    if out.is_dir() and stamp.is_file() and json.loads(stamp.read_text()) == want:
        return out
    path = generate_town(out, overwrite=True, progress=progress, **want)
    atomic_write_text(stamp, json.dumps(want) + "\n")
    return Path(path)


def run(args: argparse.Namespace) -> int:
    from sharpsplat.config import CompareConfig
    from sharpsplat.experiments.compare import compare  # torch and the trainer: not for --help

    t0 = time.perf_counter()
    b = QUICK if args.quick else FULL
    iterations = args.iterations or b.iterations
    eval_at = tuple(s for s in b.eval_at if s < iterations) + (iterations,)
    lambda_edges = _LAMBDAS(args.lambda_edges) if args.lambda_edges else b.lambda_edges
    out = Path(args.out)
    progress = not args.quick
    # Every option is checked (CompareConfig validates) before the town takes minutes to render
    cc = CompareConfig(
        iterations=iterations,
        eval_at=eval_at,
        lambda_edges=lambda_edges,
        seeds=_SEEDS(args.seeds) if args.seeds else (args.seed,),
        downscale=1,
        test_every=b.test_every,
        backend=args.backend,
        strategy=args.strategy,
        primitives=_PRIMITIVES(args.primitive),
        overrides=b.overrides(),
        mask_source="scene",
        lpips=not args.no_lpips,
        # side by side: on 2 cores the demo's two runs finish sooner than one after the other
        jobs=args.jobs if args.jobs is not None else (1 if args.quick else 0),
        progress=progress,
    )
    print(f"[demo] town: {b.num_views} views at {b.width}x{b.height} -> {out / 'town'}")
    data = ensure_town(out / "town", b, args.seed, progress)
    settings_note = (
        f"demo budget: {b.num_views} town views at {b.width}x{b.height}, {iterations} iterations, "
        f"evaluated at {', '.join(map(str, eval_at))}, λ_edge {', '.join(f'{w:g}' for w in lambda_edges)}, "
        f"at most {b.max_gaussians} Gaussians, SH degree {b.sh_degree} (a CPU-sized budget, far "
        "below the paper's 15K iterations: absolute numbers are low, the comparison is the point)"
    )
    res = compare(
        [data],
        out,
        config=cc,
        labels=["town"],
        title="SharpSplat demo: the procedural town",
        notes=[settings_note],
    )
    print()
    print(res.table)
    print(f"report: {res.report}")
    print(f"[demo] done in {time.perf_counter() - t0:.0f} s ({asdict(b)})")
    return 0
