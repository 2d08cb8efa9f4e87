"""Shared pytest fixtures and paths."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
STRECHA = SHARED / "data" / "strecha"


@pytest.fixture(scope="session")
def strecha_root() -> Path:
    if not STRECHA.is_dir():
        pytest.skip("../shared/data/strecha not present")
    return STRECHA


# --- the known first-render divergence (issue 15) ----------------------------------------------
# Under CPU load, about one training process in 30-40 (measured: 4 of 151 60-step runs of a
# 12-view 64x48 town, four or five processes at once on 2 cores) renders its *first* step slightly
# differently: the same parameters, view, background and projected means, an image ~1e-6 off
# in nearly every pixel, and always the same alternative image. Later renders of that process
# are normal, and none of 4,891 repeated renders inside running processes differed. Not the
# hash seed, not the heap's contents (MALLOC_PERTURB_), not the thread count. Cause open. Runs
# that must match byte for byte then part at the first step of one process: step 1, or the
# step after the checkpoint a process resumed from. A defect of resuming or restarting shows
# otherwise: at a later step, or as a large difference (another view, another state).
FIRST_STEP_REL = 1e-4  # the measured first-render divergence moves step 1's loss by ~7e-6


def process_first_steps(checkpoints: tuple[int, ...]) -> set[int]:
    """The steps a process of a run can start at: 1, and each one after a checkpoint step."""
    return {1} | {s + 1 for s in checkpoints}


def first_step_divergence(run: Path, ref: Path, starts: set[int]) -> str | None:
    """Where two runs' metrics.jsonl part, when that is the known first-render divergence:
    the first differing loss is at a process's first step (``starts``: 1 and every step after
    a checkpoint the run may have resumed from) and within FIRST_STEP_REL of the other's.
    None otherwise (the runs match, or part in a way this does not explain)."""
    import json

    def losses(p: Path) -> dict[int, float]:
        recs = (json.loads(x) for x in (p / "metrics.jsonl").read_text().splitlines() if x)
        return {r["step"]: r["loss"] for r in recs}

    a, b = losses(run), losses(ref)
    for step in sorted(set(a) & set(b)):
        if a[step] == b[step]:
            continue
        rel = abs(a[step] - b[step]) / max(abs(b[step]), 1e-12)
        if step in starts and rel < FIRST_STEP_REL:
            return f"losses part at step {step}, a process's first ({a[step]!r} vs {b[step]!r})"
        return None
    return None


def check_same_runs(
    same: dict[Path, bool], refs: dict[Path, Path], starts: set[int], why: str
) -> None:
    """Fail unless every run's PLYs equal its reference's (``same[run]``); XFAIL instead when
    each run that differs parts from its reference by the known first-render divergence
    (``first_step_divergence``; open, issue 15). A defect of resuming or restarting shows at
    another step or as a large difference, and fails."""
    import pytest

    differ = [r for r, ok in same.items() if not ok]
    if not differ:
        return
    known = {r: first_step_divergence(r, refs[r], starts) for r in differ}
    names = ", ".join(r.name for r in differ)
    if all(known.values()):
        first = next(iter(known.values()))
        pytest.xfail(f"known first-render divergence (issue 15) in {names}: {first}; {why}")
    pytest.fail(f"PLYs of {names} differ from the reference, not at a first step: {why}")
