#!/usr/bin/env python3
"""GPU check (<= 5 min): the ``cuda`` backend (gsplat) against ``reference`` on the GPU, for
3DGS and for 2DGS surfels.

Run on a machine with a CUDA GPU and gsplat installed (pip install .[cuda]):

    .venv/bin/python scripts/check_cuda.py

It prints forward and gradient errors per scene (max abs pixel difference; gradient error
max|a - b| / max|b|), the timings of cpu-free GPU renders, and exits 1 if a tolerance fails.
Scenes keep opacities <= 0.35 and use alpha_max=0.999, where gsplat's semantics and ours
coincide exactly (see sharpsplat/render/cuda.py).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    import torch

    try:  # the scene loader reads COLMAP models through pycolmap: a GPU run needs it too
        import pycolmap
    except ImportError as exc:
        print(f"pycolmap does not import ({exc}): install it (scripts/device/fetch_wheels.sh)")
        return 2

    from sharpsplat.render import rasterize
    from sharpsplat.render.api import cuda_status
    from sharpsplat.render.parity import measure
    from sharpsplat.render.synthetic import random_scene

    if not torch.cuda.is_available():
        print("no CUDA GPU visible: nothing to check")
        return 2
    ok, why = cuda_status()  # gsplat imports and a tiny render through it runs (compiles it)
    if not ok:
        print(f"the cuda backend cannot be used: {why}")
        return 2
    import gsplat

    print(
        f"torch {torch.__version__}, gsplat {gsplat.__version__}, pycolmap {pycolmap.__version__}, "
        f"{torch.cuda.get_device_name()}"
    )
    img_tol, grad_tol = 1e-5, 1e-4
    ok = True
    cases = [
        (300, 75, 53, None, 0, 1.0, (0.5, 0.5)),
        (400, 64, 48, 0, 1, 1.3, (0.4, 0.6)),
        (400, 70, 50, 2, 2, 0.8, (0.3, 0.65)),
        (500, 81, 47, 3, 3, 1.15, (0.55, 0.45)),
    ]
    for n, w, h, deg, seed, fxr, pp in cases:
        sc = random_scene(n, w, h, sh_degree=deg, seed=seed, fx_ratio=fxr, principal=pp,
                          opacity=(0.05, 0.35))  # fmt: skip
        kw = dict(sh_degree=deg, background=torch.tensor([0.2, 0.5, 0.9]), alpha_max=0.999)
        *_, err = measure(sc.args(), kw, backend="cuda", device="cuda")
        bad = [k for k, e in err.items() if e > (grad_tol if k.startswith("grad") else img_tol)]
        ok &= not bad
        line = "  ".join(f"{k}={e:.1e}" for k, e in err.items())
        print(f"{'FAIL' if bad else 'ok  '} N={n} {w}x{h} sh={deg}: {line}")
    # 2DGS surfels: gsplat's rasterization_2dgs against the reference (depth left out: gsplat
    # composites centre depths, render/surfel_cuda.py)
    from sharpsplat.render.parity import measure_surfels, random_surfels

    for n, w, h, seed in ((60, 48, 40, 0), (200, 64, 48, 1), (400, 45, 37, 2)):
        err = measure_surfels(random_surfels(n, w, h, seed), backend="cuda", device="cuda")
        bad = [k for k, e in err.items() if e > (grad_tol if k.startswith("grad") else img_tol)]
        ok &= not bad
        line = "  ".join(f"{k}={e:.1e}" for k, e in err.items())
        print(f"{'FAIL' if bad else 'ok  '} 2DGS N={n} {w}x{h}: {line}")
    # Timing of the GPU path on the benchmark's middle configuration.
    sc = random_scene(100_000, 320, 240, sh_degree=3, seed=0)
    params = [p.cuda().requires_grad_(True) for p in sc.params()]
    args = (*params, sc.viewmat.cuda(), sc.K.cuda(), 320, 240)
    times = []
    for i in range(12):
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        out = rasterize(*args, sh_degree=3, alpha_max=0.999, backend="cuda")
        out.image.sum().backward()
        torch.cuda.synchronize()
        if i >= 2:
            times.append(time.perf_counter() - t0)
    times.sort()
    print(f"cuda 100k@320x240 fwd+bwd median {1e3 * times[len(times) // 2]:.2f} ms")
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
