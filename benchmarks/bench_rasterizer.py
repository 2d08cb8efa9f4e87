"""Rasterizer speed and memory: the ``cpu`` backend against ``reference`` in the same run.

For each configuration (N Gaussians at W x H, SH degree 3, 3-sigma footprints of ~1-20 px)
it prints the median wall-clock forward time and forward+backward time, the CPU time
(all threads) of one forward+backward, the number of tile-Gaussian
intersections and the peak memory, and the reference / cpu ratio.

Each (configuration, backend) runs in its own subprocess so that peak memory is that run's
own: "peak RSS" is the process's resident-set high-water mark (getrusage ru_maxrss) and
"+RSS" the part above the RSS just before the first render (scene tensors, torch, the
extension already loaded), i.e. what rendering itself needed at its worst.

    .venv/bin/python benchmarks/bench_rasterizer.py            # all four configurations
    .venv/bin/python benchmarks/bench_rasterizer.py --quick    # 10k only, few reps
    .venv/bin/python benchmarks/bench_rasterizer.py --no-large # without 1M@1280x960

The reference is slow; it runs fewer repetitions (--ref-reps) and, by default, not at all for
configurations above --ref-max-n Gaussians (the output says so).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# The last one is a real photo resolution (1280x960, 1M Gaussians; ~10 s per fwd+bwd at
# 2 threads); --no-large leaves it out.
CONFIGS = [(10_000, 256, 192), (100_000, 320, 240), (300_000, 640, 480), (1_000_000, 1280, 960)]


def _rss_mb() -> float:
    """Current resident set size in MiB (Linux /proc; 0 elsewhere)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def worker(n: int, w: int, h: int, backend: str, reps: int, warmup: int) -> dict:
    import resource

    import torch

    sys.path.insert(0, str(REPO))
    from sharpsplat.render import rasterize
    from sharpsplat.render.synthetic import random_scene

    sc = random_scene(n, w, h, sh_degree=3, radius_px=(1.0, 20.0), seed=0)
    params = [p.requires_grad_(True) for p in sc.params()]
    weight = torch.rand(h, w, 3, generator=torch.Generator().manual_seed(0))
    if backend == "cpu":
        from sharpsplat.render import cpu

        cpu.load_extension()  # compile/load outside the timings
    base_rss = _rss_mb()
    fwd, both, cpu_both = [], [], []
    out = None
    for i in range(warmup + reps):
        for p in params:
            p.grad = None
        c0 = time.process_time()
        t0 = time.perf_counter()
        out = rasterize(*sc.args(), sh_degree=3, backend=backend)
        t1 = time.perf_counter()
        (out.image * weight).sum().backward()
        t2 = time.perf_counter()
        if i >= warmup:
            fwd.append(t1 - t0)
            both.append(t2 - t0)
            cpu_both.append(time.process_time() - c0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    return {
        "fwd_ms": 1e3 * statistics.median(fwd),
        "fwdbwd_ms": 1e3 * statistics.median(both),
        "cpu_ms": 1e3 * statistics.median(cpu_both),
        "reps": reps,
        "isect": out.n_intersections,
        "peak_mb": peak,
        "delta_mb": peak - base_rss,
        "threads": torch.get_num_threads(),
    }


def run_one(n: int, w: int, h: int, backend: str, reps: int, warmup: int) -> dict:
    cmd = [sys.executable, __file__, "--worker", f"{n},{w},{h},{backend},{reps},{warmup}"]
    res = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
    if res.returncode != 0:
        raise RuntimeError(f"worker {backend} {n}@{w}x{h} failed:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--reps", type=int, default=10, help="timed repetitions for cpu (>= 10)")
    ap.add_argument("--ref-reps", type=int, default=2, help="timed repetitions for reference")
    ap.add_argument("--ref-max-n", type=int, default=100_000,
                    help="skip the reference above this many Gaussians")  # fmt: skip
    ap.add_argument("--threads", type=int, default=0, help="OMP_NUM_THREADS for the workers")
    ap.add_argument("--cpu-only", action="store_true", help="skip the reference")
    ap.add_argument("--quick", action="store_true", help="10k configuration only, 3 reps")
    ap.add_argument("--no-large", action="store_true", help="skip the 1M@1280x960 configuration")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        n, w, h, backend, reps, warmup = args.worker.split(",")
        print(json.dumps(worker(int(n), int(w), int(h), backend, int(reps), int(warmup))))
        return 0

    configs = CONFIGS[:1] if args.quick else CONFIGS[:-1] if args.no_large else CONFIGS
    reps = 3 if args.quick else args.reps
    import torch

    if args.threads:
        os.environ["OMP_NUM_THREADS"] = str(args.threads)  # inherited by the workers
    # What `import sharpsplat.render` defaults to; the workers import torch first, so set it here.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    print(f"torch {torch.__version__}, {os.environ.get('OMP_NUM_THREADS', torch.get_num_threads())} threads "
          f"(OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']}), {os.cpu_count()} CPUs; "
          f"SH degree 3, footprints 1-20 px; times are medians")  # fmt: skip
    head = (f"{'config':>16} {'backend':>9} {'reps':>4} {'fwd ms':>9} {'fwd+bwd ms':>11} "
            f"{'CPU ms':>8} {'isect':>9} {'peak RSS MB':>11} {'+RSS MB':>8}")  # fmt: skip
    print(head)
    print("-" * len(head))
    for n, w, h in configs:
        name = f"{n // 1000}k@{w}x{h}"
        cpu = run_one(n, w, h, "cpu", reps, 2)
        rows = [("cpu", cpu)]
        ref = None
        if n <= args.ref_max_n and not args.cpu_only:
            ref = run_one(n, w, h, "reference", args.ref_reps, 0)
            rows.append(("reference", ref))
        for backend, r in rows:
            print(f"{name:>16} {backend:>9} {r['reps']:>4} {r['fwd_ms']:>9.1f} "
                  f"{r['fwdbwd_ms']:>11.1f} {r['cpu_ms']:>8.0f} {r['isect']:>9} {r['peak_mb']:>11.0f} "
                  f"{r['delta_mb']:>8.0f}")  # fmt: skip
        if ref is not None:
            print(f"{name:>16} {'ratio':>9} {'':>4} {ref['fwd_ms'] / cpu['fwd_ms']:>8.1f}x "
                  f"{ref['fwdbwd_ms'] / cpu['fwdbwd_ms']:>10.1f}x   (reference / cpu)")  # fmt: skip
        elif not args.cpu_only:
            print(f"{name:>16} {'reference':>9} skipped: above --ref-max-n={args.ref_max_n} "
                  "(too slow and memory-hungry; pass --ref-max-n to run it)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
