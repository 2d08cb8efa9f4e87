"""2DGS surfels against 3DGS Gaussians on the ``cpu`` backend, in the same run.

The same random scene (`render.synthetic.random_scene`, RGB colours, no SH) rendered as 3DGS
(`rasterize`) and as 2DGS surfels (`rasterize_surfels`: the first two scales as the disk's,
normals and median depth composited too); forward and forward+backward medians, interleaved
repetitions so load drift hits both alike, and the 2DGS / 3DGS ratio.

    .venv/bin/python benchmarks/bench_surfel.py [--reps 10] [--configs 10000x256x192,100000x320x240]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

from sharpsplat.render import rasterize  # noqa: E402
from sharpsplat.render.surfel import rasterize_surfels  # noqa: E402
from sharpsplat.render.synthetic import random_scene  # noqa: E402


def render_gaussians(sc) -> torch.Tensor:
    ps = [p.detach().requires_grad_() for p in sc.params()]
    out = rasterize(*ps, sc.viewmat, sc.K, sc.width, sc.height, sh_degree=None, backend="cpu")
    return out.image


def render_surfels(sc) -> torch.Tensor:
    ps = [p.detach().requires_grad_() for p in sc.params()]
    ps[2] = sc.scales[:, :2].detach().requires_grad_()  # the disk's two axes
    return rasterize_surfels(*ps, sc.viewmat, sc.K, sc.width, sc.height, backend="cpu")["feats"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--configs", default="10000x256x192,100000x320x240")
    args = ap.parse_args()
    print(f"{torch.get_num_threads()} threads; medians of {args.reps} interleaved repetitions")
    for spec in args.configs.split(","):
        n, w, h = (int(v) for v in spec.split("x"))
        sc = random_scene(n, w, h, sh_degree=None, radius_px=(1.0, 20.0), seed=0)
        weight = torch.rand(h, w, 3, generator=torch.Generator().manual_seed(0))

        times: dict[str, tuple[list[float], list[float]]] = {"3dgs": ([], []), "2dgs": ([], [])}
        for rep in range(args.reps + 1):  # the first round warms up (builds, page faults)
            for name, fn in (("3dgs", render_gaussians), ("2dgs", render_surfels)):
                t0 = time.perf_counter()
                img = fn(sc)
                t1 = time.perf_counter()
                (img * weight).sum().backward()
                t2 = time.perf_counter()
                if rep:
                    times[name][0].append(t1 - t0)
                    times[name][1].append(t2 - t0)
        med = {k: (statistics.median(f), statistics.median(b)) for k, (f, b) in times.items()}
        for k, (f, b) in med.items():
            print(f"{n} @ {w}x{h} {k}: forward {1e3 * f:.1f} ms, forward+backward {1e3 * b:.1f} ms")
        print(f"  2dgs / 3dgs: forward x{med['2dgs'][0] / med['3dgs'][0]:.2f}, "
              f"forward+backward x{med['2dgs'][1] / med['3dgs'][1]:.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
