"""The training losses alone: forward + backward time per image, fused C++ vs tensor ops.

For each image size, the median (over ``--repeats`` timed calls after 3 warm-ups) of one
forward and backward pass of D-SSIM (``losses.dssim_loss``: the fused kernel on the CPU, and
``losses.dssim_loss_reference``, the tensor version) and of the edge loss (``edge_term.edge_loss``
/ ``losses.edge_loss_reference``), on a random render, photo and edge map, with 1 thread and
with the default thread count, all in the same process:

    .venv/bin/python benchmarks/bench_losses.py
    .venv/bin/python benchmarks/bench_losses.py --sizes 320x240,1368x912 --repeats 50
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

    from sharpsplat.train import fused_edge_loss, fused_ssim
    from sharpsplat.train.edge_term import edge_loss, edge_loss_reference
    from sharpsplat.train.losses import dssim_loss, dssim_loss_reference

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="320x240,960x720,1368x912", help="WxH,WxH,...")
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()

    default_threads = torch.get_num_threads()
    g = torch.Generator().manual_seed(0)
    print(f"forward + backward per image, median of {args.repeats}; torch {torch.__version__}")
    print(f"{'loss':>6} {'size':>10} {'threads':>8} {'fused':>10} {'tensor ops':>11} {'ratio':>7}")
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.lower().split("x"))
        render = torch.rand(1, 3, h, w, generator=g)
        photo = (render + 0.05 * torch.randn(1, 3, h, w, generator=g)).clamp(0, 1)
        edges = torch.rand(1, 1, h, w, generator=g) * (torch.rand(1, 1, h, w, generator=g) > 0.7)
        assert fused_edge_loss.supported(render, None, None), "the fused edge loss is not built"
        assert fused_ssim.supported(render, None, 11), "the fused D-SSIM is not built"
        cases = [
            ("dssim", dssim_loss, dssim_loss_reference, photo),
            ("edge", edge_loss, edge_loss_reference, edges),
        ]
        for name, fast, ref, target in cases:
            fused_by_threads = {}
            for threads in sorted({1, default_threads}):
                torch.set_num_threads(threads)
                t_fast = time_loss(fast, render, target, args.repeats)
                t_ref = time_loss(ref, render, target, args.repeats)
                fused_by_threads[threads] = t_fast
                print(
                    f"{name:>6} {size:>10} {threads:>8} {1e3 * t_fast:>8.2f}ms "
                    f"{1e3 * t_ref:>9.2f}ms {t_ref / t_fast:>6.1f}x"
                )
            torch.set_num_threads(default_threads)
            if len(fused_by_threads) > 1:
                speedup = fused_by_threads[1] / fused_by_threads[default_threads]
                print(f"{name:>6} {size:>10}  fused: 1 thread / {default_threads}: x{speedup:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
