"""Shared pytest fixtures and paths."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
STRECHA = SHARED / "data" / "strecha"


def load_benchmark(name: str, module_name: str | None = None) -> ModuleType:
    """A fresh instance of benchmarks/<name>.py (not a package), so a test may monkeypatch its
    globals without touching another test's copy."""
    spec = importlib.util.spec_from_file_location(
        module_name or name, REPO / "benchmarks" / f"{name}.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def train_tiny_town(root: Path, iterations: int, *train_args: str) -> Path:
    """A 12-view 64x48 town under ``root / "town"`` and a 3DGS run trained on it for
    ``iterations`` steps (``--lambda-edge 0``, evaluated at the end, cpu backend) under
    ``root / "run"``, with ``train_args`` added; returns the run folder."""
    from sharpsplat.cli import main

    data, run = root / "town", root / "run"
    town = ["town", str(data), "--views", "12", "--width", "64", "--height", "48", "--quiet"]
    assert main([*town, "--workers", "1", "--samples", "1"]) == 0
    train = ["train", str(data), "--out", str(run), "--lambda-edge", "0"]
    train += ["--iterations", str(iterations), "--eval-at", str(iterations)]
    assert main([*train, "--no-progress", "--backend", "cpu", *train_args]) == 0
    return run


@pytest.fixture(scope="session")
def strecha_root() -> Path:
    if not STRECHA.is_dir():
        pytest.skip("../shared/data/strecha not present")
    return STRECHA


# --- runs that must match byte for byte ------------------------------------------------------
# A fresh process used to render its first step slightly differently about once in 30-100 runs
# under load (issue 15): MKL VML's first-call race gave one thread's chunk of the first
# torch.exp (the scales) a low-accuracy kernel. sharpsplat.vml_warmup settles VML's dispatch as
# torch is imported, so any mismatch is now a defect of resuming or restarting, and fails.


def first_difference(run: Path, ref: Path) -> str:
    """Where two runs' metrics.jsonl part: the first logged step whose loss differs, with both
    values, or that every common step's loss agrees (then the difference is after the log)."""
    import json

    def losses(p: Path) -> dict[int, float]:
        recs = (json.loads(x) for x in (p / "metrics.jsonl").read_text().splitlines() if x)
        return {r["step"]: r["loss"] for r in recs}

    a, b = losses(run), losses(ref)
    for step in sorted(set(a) & set(b)):
        if a[step] != b[step]:
            return f"losses part at step {step} ({a[step]!r} vs {b[step]!r})"
    return f"the losses of all {len(set(a) & set(b))} common logged steps agree"


def check_same_runs(same: dict[Path, bool], refs: dict[Path, Path], why: str) -> None:
    """Fail unless every run's PLYs equal its reference's (``same[run]``), saying where each
    run that differs parts from its reference (``refs[run]``)."""
    differ = [r for r, ok in same.items() if not ok]
    if differ:
        parts = "; ".join(f"{r.name}: {first_difference(r, refs[r])}" for r in differ)
        pytest.fail(f"PLYs differ from the reference ({parts}): {why}")
