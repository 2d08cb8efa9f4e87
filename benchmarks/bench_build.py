"""How long set-up's C++ extensions take to build, or the whole set-up of a fresh clone: this
checkout against another, interleaved.

Each build is ``python -m sharpsplat.tools.build_extensions`` (what ``scripts/setup`` runs: the
extensions side by side, one process each) in a fresh build folder, with the checkout's own
``sharpsplat`` first on the path. With ``--setup``, each is ``scripts/setup`` in a fresh clone
of the checkout's HEAD (its own virtual environment, packages and extensions). They alternate
A B B A ... so both see the same load; the wall time and the CPU time (user + sys of the
process tree, which other jobs on the machine move less) are reported as medians and ratios.

    .venv/bin/python benchmarks/bench_build.py --against ../old --repeats 2 --out results/build.json
    .venv/bin/python benchmarks/bench_build.py --setup --against ../old
    .venv/bin/python benchmarks/bench_build.py --setup --fresh-system --against ../old
        # as on a new machine: set-up's apt packages purged (as root) before every set-up

With ``--fresh-system`` the Debian packages set-up installs (Chromium with what it brought,
libusb-1.0) are purged, and apt's package lists and downloads deleted, before each set-up, so a
set-up that installs them pays what it would on a new machine; ``--setup-args`` passes options
to both sides' ``scripts/setup`` (an older script ignores them).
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


def timed(cmd: list[str], cwd: Path, env: dict[str, str], what: str) -> tuple[float, float]:
    """(wall s, CPU s of its process tree) of one command; exits naming `what` if it fails."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise SystemExit(f"bench_build: {what} failed: {done.stderr.strip()[-400:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def build_once(checkout: Path) -> tuple[float, float]:
    """(wall s, CPU s) of one build of `checkout`'s set-up extensions in a fresh folder."""
    with tempfile.TemporaryDirectory(prefix="bench_build_") as tmp:
        env = dict(os.environ, SHARPSPLAT_BUILD_DIR=tmp, PYTHONPATH=str(checkout))
        cmd = [sys.executable, "-m", "sharpsplat.tools.build_extensions"]
        return timed(cmd, checkout, env, f"building {checkout}")


# what scripts/setup installs with apt (and what Chromium brings), removed again
_SYSTEM_PACKAGES = (
    "chromium", "chromium-driver", "chromium-common", "chromium-sandbox", "libusb-1.0-0",
)  # fmt: skip


def fresh_system() -> None:
    """Purge the system packages set-up installs (Chromium, libusb-1.0), then `apt-get
    autoremove` (what came with Chromium, and any other package nothing needs any more: for
    scratch machines), and apt's lists and downloaded packages, so the next set-up installs
    them as on a new machine."""
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    query = ["dpkg-query", "-W", "-f", "${Package} ${Status}\\n", *_SYSTEM_PACKAGES]
    listed = subprocess.run(query, capture_output=True, text=True).stdout.splitlines()
    installed = [ln.split()[0] for ln in listed if ln.endswith(" installed")]
    cmds = [["apt-get", "autoremove", "--purge", "-y", "-q"], ["apt-get", "clean"]]
    if installed:
        cmds.insert(0, ["apt-get", "purge", "-y", "-q", *installed])
    for cmd in cmds:
        done = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(
                f"bench_build: {' '.join(cmd[:2])} failed: {done.stderr.strip()[-300:]}"
            )
    subprocess.run("rm -rf /var/lib/apt/lists/*", shell=True, check=True)


def setup_once(checkout: Path, extra: list[str] | None = None) -> tuple[float, float]:
    """(wall s, CPU s) of ``scripts/setup [extra]`` in a fresh clone of `checkout`'s HEAD."""
    with tempfile.TemporaryDirectory(prefix="bench_setup_") as tmp:
        clone = Path(tmp) / "clone"
        git = ["git", "-c", "advice.detachedHead=false", "clone", "-q", str(checkout), str(clone)]
        subprocess.run(git, check=True)
        env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
        cmd = ["bash", "scripts/setup", *(extra or [])]
        return timed(cmd, clone, env, f"set-up of {checkout}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", required=True, type=Path, help="the other checkout (B)")
    ap.add_argument("--repeats", type=int, default=2, help="builds per checkout")
    ap.add_argument("--setup", action="store_true", help="time scripts/setup of a fresh clone")
    ap.add_argument("--setup-args", default="", help="options for scripts/setup, e.g. --browser")
    ap.add_argument(
        "--fresh-system",
        action="store_true",
        help="purge set-up's apt packages (as root) before each set-up, as on a new machine",
    )
    ap.add_argument("--out", type=Path, help="write the result as JSON here")
    ap.add_argument("--note", default="", help="the conditions, stored with the result")
    args = ap.parse_args()
    if (args.setup_args or args.fresh_system) and not args.setup:
        ap.error("--setup-args and --fresh-system go with --setup")
    if args.fresh_system and os.geteuid() != 0:
        ap.error("--fresh-system needs root (apt-get)")
    extra = args.setup_args.split()
    sides = {"A": REPO, "B": args.against.resolve()}
    times: dict[str, list[tuple[float, float]]] = {"A": [], "B": []}
    for i in range(2 * args.repeats):
        k = "A" if i % 4 in (0, 3) else "B"
        if args.fresh_system:
            fresh_system()
        times[k].append(setup_once(sides[k], extra) if args.setup else build_once(sides[k]))
        print(f"[{i + 1}/{2 * args.repeats}] {k}: {times[k][-1][0]:.1f} s wall, "
              f"{times[k][-1][1]:.1f} s CPU", file=sys.stderr)  # fmt: skip
    med = {k: [statistics.median(t[j] for t in v) for j in (0, 1)] for k, v in times.items()}
    for k in "AB":
        print(f"{k} = {sides[k]}: median {med[k][0]:.1f} s wall, {med[k][1]:.1f} s CPU")
    print(f"A / B: wall x{med['A'][0] / med['B'][0]:.2f}, CPU x{med['A'][1] / med['B'][1]:.2f}")
    if args.out:
        from sharpsplat.extensions import cpu_model

        res = {
            "a": str(sides["A"]), "b": str(sides["B"]), "cpu": cpu_model(),
            "cores": os.cpu_count(), "date": time.strftime("%Y-%m-%d"), "note": args.note,
            "what": "scripts/setup of a fresh clone" if args.setup else "build_extensions",
            "setup_args": extra, "fresh_system": args.fresh_system,
            "runs": {k: [{"wall_s": round(w, 2), "cpu_s": round(c, 2)} for w, c in v]
                     for k, v in times.items()},
            "median_wall_s": {k: round(m[0], 2) for k, m in med.items()},
            "median_cpu_s": {k: round(m[1], 2) for k, m in med.items()},
        }  # fmt: skip
        args.out.write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
