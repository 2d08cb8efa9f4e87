"""Covisibility counting: one held-out view against every training camera, batched vs one by one.

The count behind the covisible metrics (``evaluate/covisibility.py``): every surface pixel of a
held-out view is projected into each training camera and checked against that camera's
rendered depth. Times ``seen_count`` (the batched count the evaluation uses) against the sum of
``seen_by`` over the cameras (the one-camera test it replaced), interleaved, median of
``--repeats`` after one warm-up each, on a synthetic view of the town's size (a held-out view
of 320x240 surface pixels, 84 training cameras of 320x240 around it); also checks the two
counts agree:

    .venv/bin/python benchmarks/bench_covisibility.py
    .venv/bin/python benchmarks/bench_covisibility.py --size 768x512 --cameras 9 --threads 1
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    import numpy as np
    import torch

    from sharpsplat.evaluate.covisibility import seen_by, seen_count

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="320x240", help="WxH of the held-out and training views")
    ap.add_argument("--cameras", type=int, default=84, help="training cameras")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default torch's)")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.lower().split("x"))
    if a.threads:
        torch.set_num_threads(a.threads)
    rng = np.random.default_rng(0)
    n = w * h
    # Surface points 8-12 units in front of the held-out camera, spread over its view.
    f = 0.8 * w
    z = rng.uniform(8, 12, n)
    uv = np.c_[rng.uniform(0, w, n), rng.uniform(0, h, n)]
    pts = np.c_[(uv[:, 0] - w / 2) / f * z, (uv[:, 1] - h / 2) / f * z, z]
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    rels, depths = [], []
    for _ in range(a.cameras):
        rel = np.eye(4)
        t = rng.normal(0, 1.5, 3)
        rel[:3, 3] = t
        rels.append(rel)
        # Its depth map: the points' depths where they land, with gaps (no surface).
        q = (pts + t) @ K.T
        u, v = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
        ins = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d = np.zeros((h, w), np.float32)
        d[v[ins].astype(int), u[ins].astype(int)] = q[ins, 2]
        depths.append(torch.from_numpy(d))
    points = torch.from_numpy(pts.astype(np.float32))
    rel_a, K_a = np.stack(rels), np.stack([K] * a.cameras)

    def batched() -> torch.Tensor:
        return seen_count(points, rel_a, K_a, depths)

    def one_by_one() -> torch.Tensor:
        c = torch.zeros(n, dtype=torch.int32)
        for rel, d in zip(rels, depths, strict=True):
            c += seen_by(points, rel, K, d).int()
        return c

    same = torch.equal(batched(), one_by_one())
    times: dict[str, list[float]] = {"seen_count": [], "seen_by x cameras": []}
    for _ in range(a.repeats):
        for name, fn in (("seen_count", batched), ("seen_by x cameras", one_by_one)):
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(
        f"{n} points x {a.cameras} cameras of {w}x{h}, {torch.get_num_threads()} thread(s), "
        f"median of {a.repeats}; counts equal: {same}"
    )
    for k, v in med.items():
        print(f"  {k:18s} {v * 1e3:8.1f} ms")
    print(f"  ratio              x{med['seen_by x cameras'] / med['seen_count']:.2f}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
