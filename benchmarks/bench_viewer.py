"""Time to first frame of `sharpsplat view` with a large model (default 1M Gaussians).

A synthetic model (N Gaussians over a 12-view town's 90 x 90 m area, SH degree 3 as a trained
PLY stores it: 248 bytes a Gaussian) is written as a run folder whose config.json names the town,
then timed:

    read      read_gaussian_ply of the PLY (plyfile), alone
    convert   splat_arrays: covariances, 8-bit colours and alpha, alone
and per repeat, in seconds from the serve() call:
    serve     serve(): check the port, read + convert every run, load the cameras, start viser,
              queue the scene (the command's own start-up before it prints its URL)
    browser   launching headless Chromium (counted apart, not from serve())
    page      the URL opened: HTML loaded
    connect   the page's websocket is up and has reported its camera
    first     first screenshot with splats in it (>= 5 % of pixels off the background, not a
              uniform page)
    settled   first screenshot equal to the one before it (sort done, fade-in done)

"first" minus "browser" is the time to first frame a user sees when the browser is already
open. Screenshots are taken every --poll seconds and each waits for a frame of its own: "first"
and "settled" are upper bounds by up to one poll and one frame. Without a GPU, WebGL runs in
software (Mesa's llvmpipe by default, or Chromium's SwiftShader), where one frame of 1M splats
takes about a minute on two cores: the browser's part is then the software renderer's speed, not
the viewer's. Medians over repeats.

    .venv/bin/python benchmarks/bench_viewer.py [--gaussians 1000000] [--size 1280x720]
        [--repeats 1] [--webgl llvmpipe|swiftshader|gpu] [--json benchmarks/results/viewer_1m.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sharpsplat import cli  # noqa: E402
from sharpsplat.config import TrainConfig  # noqa: E402
from sharpsplat.gaussians.ply import read_gaussian_ply, write_gaussian_ply  # noqa: E402
from sharpsplat.viewer.browser import HeadlessBrowser, unavailable_reason  # noqa: E402
from sharpsplat.viewer.geometry import splat_arrays  # noqa: E402
from sharpsplat.viewer.server import serve  # noqa: E402


def make_model(n: int, degree: int, seed: int = 0) -> dict[str, np.ndarray]:
    """N Gaussians on the town's ground and in box 'buildings', coloured by position."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-45, 45, (n, 2))
    z = np.where(rng.random(n) < 0.6, rng.normal(0, 0.2, n), rng.uniform(0, 12, n))
    means = np.column_stack([xy, z]).astype(np.float32)
    hue = 0.5 + 0.5 * np.sin(np.column_stack([xy[:, 0] / 7, xy[:, 1] / 9, z / 3 + 1]))
    k = (degree + 1) ** 2 - 1
    return {
        "means": means,
        "sh_dc": ((hue - 0.5) / 0.28209479177387814).astype(np.float32).reshape(n, 1, 3),
        "sh_rest": rng.normal(0, 0.05, (n, k, 3)).astype(np.float32),
        "opacity_logits": rng.normal(1.0, 1.5, n).astype(np.float32),
        "log_scales": rng.normal(np.log(0.12), 0.5, (n, 3)).astype(np.float32),
        "quats": rng.normal(0, 1, (n, 4)).astype(np.float32),
    }


def make_run(root: Path, n: int, degree: int) -> Path:
    data, run = root / "town", root / "run"
    town = ["town", str(data), "--views", "12", "--width", "64", "--height", "48", "--quiet"]
    assert cli.main(town) == 0
    ply = run / "point_cloud" / "iteration_30000" / "point_cloud.ply"
    ply.parent.mkdir(parents=True)
    write_gaussian_ply(ply, **make_model(n, degree))
    TrainConfig(data=str(data), out=str(run)).save(run / "config.json")
    return run


class Phases(dict):
    """Phase -> seconds, each printed as it is reached (a 1M frame in software takes minutes)."""

    def __setitem__(self, key: str, value: float) -> None:
        super().__setitem__(key, value)
        print(f"  {key} {value:.2f} s", flush=True)


def one_repeat(
    run: Path, width: int, height: int, timeout: float, webgl: str, poll: float
) -> dict[str, float]:
    t = Phases()
    t0 = time.perf_counter()
    viewer = serve([run], port=0, verbose=False)
    t["serve"] = time.perf_counter() - t0
    try:
        viewer.show_cameras(train=False, test=False)  # frustum lines would count as pixels
        tb = time.perf_counter()
        with HeadlessBrowser(width, height, webgl, frame_timeout=timeout) as browser:
            t["browser"] = time.perf_counter() - tb
            print(f"  WebGL: {browser.renderer()}", flush=True)
            browser.open(viewer.url)
            t["page"] = time.perf_counter() - t0
            browser.hide_overlays()
            viewer.wait_for_client(timeout)
            t["connect"] = time.perf_counter() - t0
            bg = np.zeros(3, np.float32)  # the run's background (black)

            def has_splats(img: np.ndarray) -> bool:
                # Not the page before the canvas draws (uniform white): structure, off black.
                off = float((np.abs(img - bg).max(axis=2) > 0.05).mean())
                return off >= 0.05 and float(img.std()) > 0.02

            first = browser.wait_until(has_splats, timeout, interval=poll)
            t["first"] = time.perf_counter() - t0
            last = [first]

            def settled(img: np.ndarray) -> bool:
                same = float(np.abs(img - last[0]).mean()) < 1e-3
                last[0] = img
                return same

            try:
                browser.wait_until(settled, timeout, interval=poll)
                t["settled"] = time.perf_counter() - t0
            except TimeoutError:
                print(f"  not settled within {timeout:g} s", flush=True)
    finally:
        viewer.stop()
    return t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gaussians", type=int, default=1_000_000)
    ap.add_argument("--sh-degree", type=int, default=3)
    ap.add_argument("--size", default="1280x720", help="browser viewport WxH")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--timeout", type=float, default=1800.0, help="per phase, seconds")
    ap.add_argument(
        "--webgl",
        default="llvmpipe",
        choices=("llvmpipe", "swiftshader", "gpu"),
        help="Chromium's WebGL: Mesa's llvmpipe (software, the faster one here), SwiftShader "
        "(software, Chromium's own) or the GPU",
    )
    ap.add_argument(
        "--poll", type=float, default=2.0, help="seconds between screenshots (each costs a frame)"
    )
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()
    # A `timeout` or kill: unwind, so the browser and its driver are closed too.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    reason = unavailable_reason()
    if reason:
        print(f"bench_viewer: cannot run: {reason}", file=sys.stderr)
        return 1
    width, height = (int(x) for x in args.size.lower().split("x"))

    with tempfile.TemporaryDirectory() as tmp:
        run = make_run(Path(tmp), args.gaussians, args.sh_degree)
        ply = next(run.glob("point_cloud/*/point_cloud.ply"))
        size_mb = ply.stat().st_size / 1e6
        reads, converts = [], []
        for _ in range(args.repeats):
            t = time.perf_counter()
            g = read_gaussian_ply(ply)
            reads.append(time.perf_counter() - t)
            t = time.perf_counter()
            splat_arrays(g)
            converts.append(time.perf_counter() - t)
            del g
        phases: dict[str, list[float]] = {"read": reads, "convert": converts}
        print(f"read {statistics.median(reads):.2f} s, convert {statistics.median(converts):.2f} s")
        for i in range(args.repeats):
            print(f"repeat {i + 1}:", flush=True)
            t = one_repeat(run, width, height, args.timeout, args.webgl, args.poll)
            for key, value in t.items():
                phases.setdefault(key, []).append(value)
            print(
                f"repeat {i + 1}: " + ", ".join(f"{k} {v:.2f} s" for k, v in t.items()), flush=True
            )

    med = {k: statistics.median(v) for k, v in phases.items()}
    load = os.getloadavg()[0]
    print(
        f"\n{args.gaussians:,} Gaussians (SH degree {args.sh_degree}, PLY {size_mb:.0f} MB), "
        f"{width}x{height}, {os.cpu_count()} CPUs (load average {load:.1f}), headless Chromium, "
        f"WebGL {args.webgl}; medians of {args.repeats}:"
    )
    for key in ("read", "convert", "serve", "browser", "page", "connect", "first", "settled"):
        if key in med:
            print(f"  {key:8s} {med[key]:8.2f} s")
    ttff = med["first"] - med["browser"]
    print(f"time to first frame (browser already open): {ttff:.2f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        record = {
            "gaussians": args.gaussians,
            "sh_degree": args.sh_degree,
            "ply_mb": round(size_mb, 1),
            "viewport": [width, height],
            "repeats": args.repeats,
            "poll_s": args.poll,
            "cpus": os.cpu_count(),
            "load_average_1min_at_end": round(load, 2),
            "machine": platform.platform(),
            "webgl": f"headless Chromium, {args.webgl} (no GPU)" if args.webgl != "gpu" else "gpu",
            "median_s": {k: round(v, 3) for k, v in med.items()},
            "all_s": {k: [round(x, 3) for x in v] for k, v in phases.items()},
            "time_to_first_frame_s": round(ttff, 3),
        }
        args.json.write_text(json.dumps(record, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
