"""Compile the package's C++ extensions ahead of first use, all at once.

Each extension otherwise compiles the first time a command needs it (~10-12 s of CPU each on
a small machine), one after the other inside a user's first `demo` or `train`. ``scripts/setup``
runs this once after installing, the extensions side by side in their own processes, so a
broken compiler shows during set-up and the first command starts at once. On a loaded 2-core
machine a fresh clone's set-up + quick demo took 203 s with it (then also building the 2DGS
kernel) against 189 s without: the compile moves; that it gets shorter is not measured.
Already built extensions only load.

    python -m sharpsplat.tools.build_extensions
"""

from __future__ import annotations

import subprocess
import sys
import time

# module, loader: the extensions a default CPU training run uses (the 2DGS surfel kernel and
# the scalar rasterizer variant are left to first use)
EXTENSIONS = (
    ("sharpsplat.render.cpu", "load_extension", "the cpu rasterizer"),
    ("sharpsplat.train.fused_ssim", "_ext", "the fused D-SSIM"),
    ("sharpsplat.train.fused_edge_loss", "_ext", "the fused edge loss"),
)


def main() -> int:
    t0 = time.perf_counter()
    procs = [
        (what, subprocess.Popen(
            [sys.executable, "-c", f"import {mod} as m; assert m.{fn}() is not None"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        ))
        for mod, fn, what in EXTENSIONS
    ]  # fmt: skip
    failed = []
    for what, p in procs:
        _, err = p.communicate()
        if p.returncode != 0:
            last = err.strip().splitlines()[-1] if err.strip() else f"exit {p.returncode}"
            failed.append(f"{what}: {last}")
    for line in failed:
        print(f"sharpsplat: could not build {line}", file=sys.stderr)
    print(f"sharpsplat: C++ extensions ready ({len(EXTENSIONS) - len(failed)} of "
          f"{len(EXTENSIONS)}) in {time.perf_counter() - t0:.0f} s", file=sys.stderr)  # fmt: skip
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
