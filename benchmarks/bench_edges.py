"""Speed of the edge cache without the SAM 3 forward pass, at 960x540.

Measures `build_cache` end to end (read + hash + decode + mask from a folder of PNGs + bilateral
+ Sobel + dilation + normalisation + 16-bit PNG + mask PNG + preview JPEG + manifest + contact
sheet) on N photos, forcing a full recompute each repeat, and prints the median images/s. Then
the per-image stages alone (single thread), so a slow run can be traced to its stage.

    .venv/bin/python benchmarks/bench_edges.py [--images 40] [--repeats 5] [--workers 1 2]

Target (issue 4): >= 20 images/s on 2 cores. Medians over repeats. On a shared machine the
wall-clock rate moves with the other load; the CPU time per image (all threads) moves much less,
and 2000 / (CPU ms per image) is the rate two otherwise idle cores reach when the two workers
scale (they share no lock: torch and PIL release the GIL).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sharpsplat.edges.cache import build_cache, torch_threads  # noqa: E402
from sharpsplat.edges.masks import FolderMasks  # noqa: E402
from sharpsplat.scene.types import View  # noqa: E402

W, H = 960, 540


def make_data(root: Path, n: int) -> list[View]:
    """n JPEG photos at 960x540 (Strecha facades when available, else synthetic) + masks."""
    from PIL import Image

    src = sorted((REPO.parent / "shared" / "data" / "strecha").glob("*/images/*.jpg"))
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    rng = np.random.default_rng(0)
    views = []
    for i in range(n):
        if src:
            im = (
                Image.open(src[i % len(src)])
                .convert("RGB")
                .resize((W, H), Image.Resampling.BILINEAR)
            )
        else:
            im = Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        path = root / "images" / f"{i:04d}.jpg"
        im.save(path, quality=92)
        mask = np.zeros((H, W), np.uint8)
        mask[int(H * 0.15) :, int(W * 0.05) : int(W * 0.95)] = 255  # a SAM-like building region
        Image.fromarray(mask).save(root / "masks" / f"{i:04d}.png")
        views.append(View(path.name, path, np.eye(4), np.eye(3), W, H))
    return views


def bench_build(views: list[View], root: Path, workers: int, repeats: int) -> dict[str, float]:
    """Median wall-clock images/s, and median CPU time per image (all threads of the process)."""
    source = FolderMasks(root / "masks")
    out = root / f"cache-w{workers}"
    build_cache(views, source, out, progress=False, workers=workers)  # warm-up (imports, files)
    rates, cpu_ms = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        build_cache(views, source, out, progress=False, workers=workers, force=True)
        rates.append(len(views) / (time.perf_counter() - t))
        cpu_ms.append(1000 * (time.process_time() - c) / len(views))
    return {
        "rate": statistics.median(rates),
        "min": min(rates),
        "max": max(rates),
        "cpu_ms": statistics.median(cpu_ms),
    }


def bench_stages(views: list[View], root: Path, repeats: int = 9) -> dict[str, float]:
    import torch

    from sharpsplat.edges.io import write_mask_png, write_png16
    from sharpsplat.edges.maps import EdgeParams, building_edges
    from sharpsplat.edges.preview import write_preview
    from sharpsplat.scene.io import read_mask, read_rgb_u8

    old = torch_threads(1)
    try:
        data = views[0].image_path.read_bytes()
        mdata = (root / "masks" / "0000.png").read_bytes()
        image = read_rgb_u8(views[0].image_path, data)
        mask = read_mask(Path("m.png"), data=mdata)
        x = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255.0
        m = torch.from_numpy(mask)[None, None]
        with torch.no_grad():
            edges = building_edges(x, m)[0, 0].numpy()
        tmp = root / "stage"
        stages = {
            "decode jpeg": lambda: read_rgb_u8(views[0].image_path, data),
            "decode mask": lambda: read_mask(Path("m.png"), data=mdata),
            "edge map (bilateral+sobel+dilate+norm)": lambda: building_edges(x, m, EdgeParams()),
            "write 16-bit png": lambda: write_png16(tmp / "e.png", edges),
            "write mask png": lambda: write_mask_png(tmp / "m.png", mask),
            "write preview jpeg": lambda: write_preview(tmp / "p.jpg", image, mask, edges),
        }
        out = {}
        with torch.no_grad():
            for name, fn in stages.items():
                fn()
                ts = []
                for _ in range(repeats):
                    t = time.perf_counter()
                    fn()
                    ts.append(time.perf_counter() - t)
                out[name] = 1000 * statistics.median(ts)
        return out
    finally:
        torch_threads(old)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        views = make_data(root, args.images)
        print(
            f"{args.images} images at {W}x{H}, folder masks, previews on; median of {args.repeats}"
        )
        results = {}
        for w in args.workers:
            r = bench_build(views, root, w, args.repeats)
            results[w] = r["rate"]
            print(
                f"  workers={w}: median {r['rate']:.1f} images/s wall clock "
                f"(min {r['min']:.1f}, max {r['max']:.1f}); CPU {r['cpu_ms']:.0f} ms/image "
                f"-> {2000 / r['cpu_ms']:.1f} images/s on 2 otherwise idle cores"
            )
        if len(results) > 1:
            lo, hi = min(results), max(results)
            print(f"  ratio workers={hi} / workers={lo}: {results[hi] / results[lo]:.2f}x")
        print("per-image stages, one thread, median ms:")
        for name, ms in bench_stages(views, root).items():
            print(f"  {name:<40s} {ms:7.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
