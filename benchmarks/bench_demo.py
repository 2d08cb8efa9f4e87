"""Wall time of `sharpsplat demo` as a new user meets it: a fresh clone of this repository, its
set-up (virtual environment, packages) and the demo, each phase timed from the demo's own
progress lines as they arrive.

    .venv/bin/python benchmarks/bench_demo.py                # fresh clone, set-up, full demo
    .venv/bin/python benchmarks/bench_demo.py --no-clone     # this checkout and its .venv
    .venv/bin/python benchmarks/bench_demo.py --quick --no-clone --json out.json
    .venv/bin/python benchmarks/bench_demo.py --no-clone --jobs 1   # the runs one at a time

The clone is made in a temporary folder with ``shared`` beside it linked to this checkout's
``../shared`` (the offline LPIPS weights, as CI has them). Run it on an otherwise idle machine:
the number is the user's first impression (issue: <= 5 minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def phases(lines: list[tuple[float, str]], end: float) -> list[tuple[str, float]]:
    """(phase, seconds) from timestamped demo output: a phase is a ``[demo]`` / ``[town]`` line
    and lasts until the next one (training's own ``[step N]`` lines stay inside it)."""
    marks = [(t, s.strip()) for t, s in lines if s.startswith(("[demo]", "[town]"))]
    out = [("start-up (imports, before the first line)", marks[0][0] if marks else end)]
    for (t, name), (t_next, _) in zip(marks, [*marks[1:], (end, "")], strict=True):
        out.append((name, t_next - t))
    return out


def timed(cmd: list[str], cwd: Path, env: dict[str, str]) -> tuple[float, list[tuple[float, str]]]:
    """Run ``cmd``, echoing its output; returns (wall seconds, [(seconds since start, line)])."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True, bufsize=1)  # fmt: skip
    lines = []
    assert p.stdout is not None
    for line in p.stdout:
        lines.append((time.perf_counter() - t0, line))
        sys.stdout.write(line)
    if p.wait() != 0:
        raise SystemExit(f"{' '.join(cmd)} failed (exit {p.returncode})")
    return time.perf_counter() - t0, lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-clone", action="store_true", help="run in this checkout (no set-up)")
    ap.add_argument("--quick", action="store_true", help="the quick demo (the suite's)")
    ap.add_argument("--jobs", type=int, help="passed to the demo (default: the demo's own)")
    ap.add_argument("--json", help="also write the timings to this file")
    args = ap.parse_args()
    env = {k: v for k, v in os.environ.items() if not k.startswith("SHARPSPLAT_")}
    result: dict[str, object] = {"quick": args.quick, "fresh_clone": not args.no_clone,
                                 "jobs": args.jobs, "cpus": os.cpu_count()}  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="bench_demo_") as tmp:
        demo = ["demo", "--out", str(Path(tmp) / "demo")] + (["--quick"] if args.quick else [])
        if args.jobs is not None:
            demo += ["--jobs", str(args.jobs)]
        if args.no_clone:
            root = REPO
            cmd = [str(REPO / ".venv" / "bin" / "python"), "-m", "sharpsplat.cli", *demo]
        else:
            root = Path(tmp) / "sharpsplat"
            subprocess.run(["git", "clone", "--quiet", str(REPO), str(root)], check=True)
            if (REPO.parent / "shared").is_dir():
                (Path(tmp) / "shared").symlink_to(REPO.parent / "shared")
            setup_s, _ = timed([str(root / "scripts" / "setup")], root, env)
            result["setup_s"] = round(setup_s, 1)
            cmd = [str(root / "scripts" / "sharpsplat"), *demo]
        demo_s, lines = timed(cmd, root, env)
    result["demo_s"] = round(demo_s, 1)
    result["phases_s"] = {name: round(s, 1) for name, s in phases(lines, demo_s)}
    total = demo_s + float(result.get("setup_s", 0.0))  # type: ignore[arg-type]
    result["total_s"] = round(total, 1)
    print("\nphase seconds:")
    for name, s in result["phases_s"].items():  # type: ignore[union-attr]
        print(f"  {s:7.1f}  {name}")
    if "setup_s" in result:
        print(f"set-up {result['setup_s']} s + demo {result['demo_s']} s = {result['total_s']} s")
    else:
        print(f"demo {result['demo_s']} s")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
