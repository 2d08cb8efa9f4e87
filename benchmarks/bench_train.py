"""Training speed and memory: baseline 3DGS vs SharpSplat (edge term) on the built-in town.

Prints, per mode, the median time per step broken down into render, loss, backward,
optimizer step and densification, the average it/s over the whole run, the final Gaussian
count, the training PSNR at the end of the run (mean of the last 10 logged steps) and the test
PSNR, the peak memory (CPU: peak RSS of a fresh subprocess per mode; CUDA: peak allocated),
then the SharpSplat / baseline ratios.

    .venv/bin/python benchmarks/bench_train.py                 # 3000 steps, 320x240 town
    .venv/bin/python benchmarks/bench_train.py --steps 300     # quick look
    .venv/bin/python benchmarks/bench_train.py --backend cuda  # the same runs through gsplat
    ... --backend cuda --compare-with benchmarks/results/train_cpu_town320.json   # vs the CPU

``--against ../old`` times whole runs of this checkout and of another one (its own script, the
same flags) in turn, A B B A, for a ratio both measured under the same load.

``--compare-with`` sets the results beside earlier ones (e.g. the CPU's, saved with --json) and
exits 1 unless they are close: training PSNR within 1 dB, test PSNR within 3 dB and the final
Gaussian count within a factor 1.33. A different rasterizer follows another trajectory, and
single runs whose rounding differs spread over ~3.8 dB of test PSNR on the town (22.4-26.2 dB
at 2000 steps, docs/evaluation.md, one test view at a time going bad), while the training PSNR
at the end stays within a few tenths (30.5-30.8 dB in the 3000-step runs measured here).

The town is generated once into build/bench/ (or pass --data).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sharpsplat.config import LossConfig  # noqa: E402  (light: no torch)

# baseline: 3DGS, the default strategy; sharpsplat: + the edge term; mcmc: 3DGS, MCMC strategy;
# 2dgs: the baseline with 2DGS surfels
MODES = ("baseline", "sharpsplat", "mcmc", "2dgs")
PHASES = ("render", "loss", "backward", "optimizer", "densify")


def ensure_town(width: int, height: int) -> Path:
    from sharpsplat.town.generate import TownParams, generate_town

    views = TownParams.num_views
    out = REPO / "build" / "bench" / f"town_{width}x{height}_{views}v"  # build/ is git-ignored
    if not (out / "sparse").is_dir():
        print(f"generating the town into {out} ...", file=sys.stderr)
        generate_town(out, width=width, height=height, overwrite=True)
    return out


def edges_dir(data: Path, downscale: int = 1) -> Path:
    tag = "" if downscale == 1 else f"_d{downscale}"
    return data.parent / f"{data.name}{tag}_edges"


def ensure_edges(data: Path, scene=None, downscale: int = 1) -> Path:
    """Edge cache from the town's ground-truth building masks (no SAM 3 needed)."""
    from sharpsplat.edges.cache import build_cache
    from sharpsplat.edges.masks import SceneMasks

    if scene is None:
        from sharpsplat.scene import load_scene

        scene = load_scene(data, downscale=downscale)
    out = edges_dir(data, downscale)
    build_cache(scene.train, SceneMasks(), out, previews=False, progress=False)
    return out


def ensure_edges_elsewhere(data: Path, downscale: int = 1) -> Path:
    """Build/refresh the cache in a child process, so its memory is not this process's peak."""
    cmd = [sys.executable, __file__, "--build-edges", "--data", str(data)]
    subprocess.run([*cmd, "--downscale", str(downscale)], check=True)
    return edges_dir(data, downscale)


def run_mode(args: argparse.Namespace) -> dict:
    """One training run in this process; returns its measurements."""
    import torch

    from sharpsplat.config import TrainConfig
    from sharpsplat.scene import load_scene
    from sharpsplat.train.loop import Trainer

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.mode not in MODES:
        raise SystemExit(f"unknown mode {args.mode!r}; modes: {', '.join(MODES)}")
    data = Path(args.data)
    scene = load_scene(data, downscale=args.downscale)
    edges = ensure_edges_elsewhere(data, args.downscale) if args.mode == "sharpsplat" else None
    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainConfig(
            data=str(data),
            edges=str(edges) if edges else None,
            out=str(Path(tmp) / "run"),
            iterations=args.steps,
            eval_at=(),
            backend=args.backend,
            progress=False,
            checkpoint_every=0,
            seed=args.seed,
            downscale=args.downscale,
            strategy="mcmc" if args.mode == "mcmc" else TrainConfig.strategy,
            primitive="2dgs" if args.mode == "2dgs" else TrainConfig.primitive,
        )
        cfg.loss.lambda_edge = args.lambda_edge if args.mode == "sharpsplat" else 0.0
        tr = Trainer(cfg, scene)
        cuda = tr.device.type == "cuda"
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        per_step = {p: [] for p in PHASES}
        psnrs = []
        from sharpsplat.train.losses import psnr

        t0 = time.perf_counter()
        for step in range(1, args.steps + 1):
            tm: dict[str, float] = {}
            res = tr.step(step, tm)
            for p in PHASES:
                per_step[p].append(tm.get(p, 0.0))
            if step % 10 == 0:
                psnrs.append(psnr(res["img"].clamp(0, 1), res["gt"], res["mask"]))
            if step % args.report_every == 0:
                print(
                    f"{args.mode} step {step}: {tr.model.num_gaussians} Gaussians, "
                    f"{step / (time.perf_counter() - t0):.2f} it/s, PSNR {psnrs[-1]:.2f}",
                    file=sys.stderr,
                    flush=True,
                )
        wall = time.perf_counter() - t0
        ev = tr.evaluate(args.steps)
        peak = (
            torch.cuda.max_memory_allocated() / 2**20
            if cuda
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        )
        totals = [sum(per_step[p][i] for p in PHASES) for i in range(args.steps)]
        return {
            "mode": args.mode,
            "device": str(tr.device),
            "backend": args.backend,
            "steps": args.steps,
            "median_ms": {p: 1e3 * statistics.median(per_step[p]) for p in PHASES},
            "median_step_ms": 1e3 * statistics.median(totals),
            "it_per_s": args.steps / wall,
            "num_gaussians": tr.model.num_gaussians,
            "train_psnr_final": statistics.fmean(psnrs[-10:]),
            "train_psnr_curve": psnrs[:: max(1, len(psnrs) // 10)],
            "test_psnr": ev["test_psnr"],
            "peak_mem_mb": peak,
        }


def interleave(args: argparse.Namespace, data: Path) -> int:
    """One SharpSplat run whose steps alternate with and without the edge term; print the
    median of each phase for both kinds of step and the ratio of their median step times.

    Both kinds of step see the same model (size, Gaussians in view) and the same warm caches,
    so the difference is what the edge term itself costs, robust to load drift on a shared
    machine.
    """
    import torch

    from sharpsplat.config import TrainConfig
    from sharpsplat.scene import load_scene
    from sharpsplat.train.loop import Trainer

    if args.threads:
        torch.set_num_threads(args.threads)
    scene = load_scene(data)
    edges = ensure_edges(data, scene)
    kinds = ("without edge term", "with edge term")
    times = {k: {p: [] for p in PHASES} for k in kinds}
    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainConfig(
            data=str(data),
            edges=str(edges),
            out=str(Path(tmp) / "run"),
            iterations=max(args.steps, args.interleave),
            eval_at=(),
            backend=args.backend,
            progress=False,
            checkpoint_every=0,
            seed=args.seed,
        )
        cfg.loss.lambda_edge = args.lambda_edge
        tr = Trainer(cfg, scene)
        for step in range(1, args.interleave + 1):
            kind = kinds[step % 2]
            # The trainer adds the edge term from edge_start_iter on: move it past this step
            # to leave the term out.
            tr.cfg.loss.edge_start_iter = 0 if kind == kinds[1] else step + 1
            tm: dict[str, float] = {}
            tr.step(step, tm)
            for p in PHASES:
                times[kind][p].append(tm.get(p, 0.0))
        n = tr.model.num_gaussians
    warm = slice(min(10, args.interleave // 10), None)  # drop the first steps (warm-up)
    med = {}
    print(f"interleaved: {args.interleave} steps of one SharpSplat run (edge weight "
          f"{args.lambda_edge}), {data.name}, backend {args.backend}, {n} Gaussians at the end")  # fmt: skip
    for kind, t in times.items():
        count = len(t[PHASES[0]])
        total = [sum(t[p][i] for p in PHASES) for i in range(count)][warm]
        med[kind] = statistics.median(total)
        parts = "  ".join(f"{p} {1e3 * statistics.median(t[p][warm]):.2f}" for p in PHASES)
        print(f"  {kind:<17} median step {1e3 * med[kind]:.1f} ms ({parts} ms)")
    ratio = med[kinds[1]] / med[kinds[0]]
    print(f"  edge term: +{1e3 * (med[kinds[1]] - med[kinds[0]]):.2f} ms per step, x{ratio:.3f}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="dataset (default: the built-in town, generated once)")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--lambda-edge", type=float, default=LossConfig.lambda_edge)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")
    ap.add_argument("--modes", default="baseline,sharpsplat", help=f"of {', '.join(MODES)}")
    ap.add_argument("--downscale", type=int, default=1, help="image downscale of --data")
    ap.add_argument("--mode", help=argparse.SUPPRESS)  # internal: run one mode, print JSON
    ap.add_argument("--build-edges", action="store_true", help=argparse.SUPPRESS)  # internal
    ap.add_argument(
        "--interleave",
        type=int,
        default=0,
        metavar="N",
        help="instead: N steps of one SharpSplat run, the edge term on every other step "
        "(the edge term's own time cost, robust to load drift on a shared machine)",
    )
    ap.add_argument(
        "--against",
        metavar="CHECKOUT",
        help="instead: this checkout's runs and CHECKOUT's (its own bench_train.py, the same "
        "flags) in turn, A B B A per --rounds, medians and this / that ratios",
    )
    ap.add_argument("--rounds", type=int, default=1, help="A B B A rounds of --against")
    ap.add_argument("--json", help="also write the results to this file")
    ap.add_argument("--compare-with", metavar="JSON", help="earlier results (--json) to compare")
    ap.add_argument("--report-every", type=int, default=250, help="progress line interval")
    args = ap.parse_args()

    if args.build_edges:
        ensure_edges(Path(args.data), downscale=args.downscale)
        return 0
    if args.mode:
        print("RESULT " + json.dumps(run_mode(args)))
        return 0
    if args.interleave:
        data = Path(args.data) if args.data else ensure_town(args.width, args.height)
        return interleave(args, data)

    data = Path(args.data) if args.data else ensure_town(args.width, args.height)
    if args.against:
        return against(args, data, Path(args.against))
    results = []
    for mode in args.modes.split(","):
        # A fresh process per mode: its peak RSS is that mode's alone.
        cmd = [sys.executable, __file__, "--mode", mode, "--data", str(data)]
        for k in (
            "steps",
            "backend",
            "lambda_edge",
            "seed",
            "threads",
            "report_every",
            "downscale",
        ):
            cmd += [f"--{k.replace('_', '-')}", str(getattr(args, k))]
        # stderr (progress lines) passes through; stdout carries the result.
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env=os.environ.copy())
        if proc.returncode != 0:
            print(f"{mode} run failed with exit status {proc.returncode}", file=sys.stderr)
            return 1
        line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
        results.append(json.loads(line[len("RESULT ") :]))

    print(f"\ntraining benchmark: {data.name}, {args.steps} steps, backend {args.backend}, "
          f"device {results[0]['device']}, {os.cpu_count()} CPUs")  # fmt: skip
    head = f"{'mode':<11}" + "".join(f"{p:>10}" for p in PHASES)
    head += f"{'step':>9}{'it/s':>8}{'#Gauss':>9}{'trainPSNR':>10}{'testPSNR':>9}{'peakMB':>8}"
    print(head + "\n" + "-" * len(head))
    for r in results:
        row = f"{r['mode']:<11}" + "".join(f"{r['median_ms'][p]:>8.2f}ms" for p in PHASES)
        tp = "-" if r["test_psnr"] is None else f"{r['test_psnr']:.2f}"
        row += (
            f"{r['median_step_ms']:>7.1f}ms{r['it_per_s']:>8.2f}{r['num_gaussians']:>9}"
            f"{r['train_psnr_final']:>10.2f}{tp:>9}{r['peak_mem_mb']:>8.0f}"
        )
        print(row)
    by = {r["mode"]: r for r in results}
    if "baseline" in by and "sharpsplat" in by:
        b, s = by["baseline"], by["sharpsplat"]
        print(
            f"\nsharpsplat / baseline: median step time x{s['median_step_ms'] / b['median_step_ms']:.3f}"
            f" (loss phase +{s['median_ms']['loss'] - b['median_ms']['loss']:.2f} ms), "
            f"it/s x{s['it_per_s'] / b['it_per_s']:.3f}, peak memory x{s['peak_mem_mb'] / b['peak_mem_mb']:.3f}"
        )
    for r in results:
        curve = ", ".join(f"{v:.1f}" for v in r["train_psnr_curve"])
        print(f"{r['mode']} training PSNR curve (every {args.steps // 10} steps): {curve}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    if args.compare_with:
        return compare_results(results, json.loads(Path(args.compare_with).read_text()))
    return 0


def against(args: argparse.Namespace, data: Path, other: Path) -> int:
    """Whole runs of this checkout (A) and ``other`` (B), each through its own bench_train.py
    with the same flags, A B B A per round, so both see the machine's load alike; prints per
    mode the medians of step time, it/s and peak RSS and the A / B ratios."""
    from protocol import git_rev  # the protocol's own commit stamp (stdlib only)

    script = other / "benchmarks" / "bench_train.py"
    if not script.is_file():
        raise SystemExit(f"bench_train: {other} has no benchmarks/bench_train.py")
    flags = ["--data", str(data), "--steps", str(args.steps), "--modes", args.modes,
             "--threads", str(args.threads), "--downscale", str(args.downscale),
             "--backend", args.backend, "--seed", str(args.seed),
             "--lambda-edge", str(args.lambda_edge)]  # fmt: skip
    sides = {"A": (Path(__file__), git_rev(REPO)), "B": (script, git_rev(other))}
    runs: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for rnd in range(args.rounds):
            for side in "ABBA":
                out = Path(tmp) / f"{rnd}{side}{len(runs)}.json"
                cmd = [sys.executable, str(sides[side][0]), *flags, "--json", str(out)]
                print(f"round {rnd + 1}, {side} ({sides[side][1]})", file=sys.stderr)
                if subprocess.run(cmd, stdout=subprocess.DEVNULL, env=os.environ.copy()).returncode:
                    print(f"the {side} run failed", file=sys.stderr)
                    return 1
                for r in json.loads(out.read_text()):
                    runs.append({"side": side, "commit": sides[side][1], **r})
    summary = {}
    print(f"\n{data.name}, {args.steps} steps, {args.threads or 'default'} threads: "
          f"A {sides['A'][1]} against B {sides['B'][1]}, {args.rounds} x ABBA")  # fmt: skip
    for mode in args.modes.split(","):
        med = {}
        for side in "AB":
            rs = [r for r in runs if r["side"] == side and r["mode"] == mode]
            med[side] = {k: statistics.median(r[k] for r in rs)
                         for k in ("median_step_ms", "it_per_s", "peak_mem_mb")}  # fmt: skip
            med[side]["loss_ms"] = statistics.median(r["median_ms"]["loss"] for r in rs)
        ratio = {k: med["A"][k] / med["B"][k] for k in med["A"]}
        summary[mode] = {"A": med["A"], "B": med["B"], "A_over_B": ratio}
        print(f"  {mode}: step {med['A']['median_step_ms']:.1f} against "
              f"{med['B']['median_step_ms']:.1f} ms (x{1 / ratio['median_step_ms']:.2f} faster), "
              f"it/s {med['A']['it_per_s']:.2f} against {med['B']['it_per_s']:.2f}, loss phase "
              f"{med['A']['loss_ms']:.1f} against {med['B']['loss_ms']:.1f} ms, peak RSS "
              f"{med['A']['peak_mem_mb']:.0f} against {med['B']['peak_mem_mb']:.0f} MB")  # fmt: skip
    if args.json:
        res = {"data": str(data), "steps": args.steps, "threads": args.threads,
               "rounds": args.rounds, "A": sides["A"][1], "B": sides["B"][1],
               "summary": summary, "runs": runs}  # fmt: skip
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


# Tolerances of --compare-with (see the module docstring).
TRAIN_PSNR_TOL, TEST_PSNR_TOL, GAUSSIAN_RATIO_TOL = 1.0, 3.0, 1.33


def compare_results(now: list[dict], before: list[dict]) -> int:
    """Prints these results beside earlier ones, mode by mode; 1 unless all are close."""
    old = {r["mode"]: r for r in before}
    ok = True
    print(f"\ncompared with earlier results ({', '.join(sorted(old))}):")
    for r in now:
        b = old.get(r["mode"])
        if b is None:
            print(f"  {r['mode']}: no earlier result")
            ok = False
            continue
        d_train = r["train_psnr_final"] - b["train_psnr_final"]
        nan = float("nan")
        t_now, t_old = r["test_psnr"] or nan, b["test_psnr"] or nan  # None: no test views
        d_test = t_now - t_old
        ratio = r["num_gaussians"] / max(1, b["num_gaussians"])
        close = (
            abs(d_train) <= TRAIN_PSNR_TOL
            and abs(d_test) <= TEST_PSNR_TOL
            and 1 / GAUSSIAN_RATIO_TOL <= ratio <= GAUSSIAN_RATIO_TOL
        )
        ok &= close
        print(
            f"  {'close' if close else 'FAR  '} {r['mode']:<11} ({r['device']} vs {b['device']}): "
            f"train PSNR {r['train_psnr_final']:.2f} vs {b['train_psnr_final']:.2f} "
            f"({d_train:+.2f} dB), test PSNR {t_now:.2f} vs {t_old:.2f} "
            f"({d_test:+.2f} dB), Gaussians {r['num_gaussians']} vs {b['num_gaussians']} "
            f"(x{ratio:.2f}), it/s {r['it_per_s']:.1f} vs {b['it_per_s']:.1f}"
        )
    print("results close" if ok else "results NOT close")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
