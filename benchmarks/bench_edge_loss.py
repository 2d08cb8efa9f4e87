"""The edge-alignment loss alone: forward + backward time per image, fused C++ vs tensor ops.

For each image size, the median (over ``--repeats`` timed calls after 3 warm-ups) of one
forward and backward pass of ``losses.edge_loss`` (the fused kernel on the CPU) and of
``losses.edge_loss_reference`` (the tensor version), on a random render and edge map, with
1 thread and with the default thread count, all in the same process:

    .venv/bin/python benchmarks/bench_edge_loss.py
    .venv/bin/python benchmarks/bench_edge_loss.py --sizes 320x240,1368x912 --repeats 50
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def time_loss(fn, render, target, repeats: int) -> float:
    """Median seconds of fn(render, target).backward() (3 untimed calls first)."""
    times = []
    for i in range(repeats + 3):
        r = render.detach().requires_grad_(True)
        t0 = time.perf_counter()
        fn(r, target).backward()
        if i >= 3:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> int:
    import torch

    from sharpsplat.train import fused_edge_loss
    from sharpsplat.train.losses import edge_loss, edge_loss_reference

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="320x240,960x720,1368x912", help="WxH,WxH,...")
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()

    default_threads = torch.get_num_threads()
    g = torch.Generator().manual_seed(0)
    print(f"edge loss forward + backward, median of {args.repeats}; torch {torch.__version__}")
    print(f"{'size':>10} {'threads':>8} {'fused':>10} {'tensor ops':>11} {'tensor/fused':>13}")
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.lower().split("x"))
        render = torch.rand(1, 3, h, w, generator=g)
        target = torch.rand(1, 1, h, w, generator=g) * (torch.rand(1, 1, h, w, generator=g) > 0.7)
        assert fused_edge_loss.supported(render, None, None), "the fused kernel is not built"
        rows = {}
        for threads in sorted({1, default_threads}):
            torch.set_num_threads(threads)
            fused = time_loss(edge_loss, render, target, args.repeats)
            ref = time_loss(edge_loss_reference, render, target, args.repeats)
            rows[threads] = fused
            print(
                f"{size:>10} {threads:>8} {1e3 * fused:>8.2f}ms {1e3 * ref:>9.2f}ms "
                f"{ref / fused:>12.2f}x"
            )
        if len(rows) > 1:
            print(
                f"{size:>10}  fused, 1 thread / {default_threads}: x{rows[1] / rows[default_threads]:.2f}"
            )
        torch.set_num_threads(default_threads)
    return 0


if __name__ == "__main__":
    sys.exit(main())
