"""Checkpoints: one ``checkpoints/step_<N>.pt`` per save, written atomically."""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Any

import torch

from sharpsplat.atomic import atomic_save

_NAME = re.compile(r"^step_(\d+)\.pt$")


def checkpoint_path(run_dir: Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step_{step:06d}.pt"


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """torch.save through a temporary file + os.replace: never a half-written checkpoint."""
    atomic_save(path, lambda f: torch.save(state, f))


def list_checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """(step, path) of every checkpoint of a run, oldest first."""
    folder = Path(run_dir) / "checkpoints"
    if not folder.is_dir():
        return []
    found = []
    for p in folder.iterdir():
        m = _NAME.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


def latest_checkpoint(run_dir: Path) -> Path:
    ckpts = list_checkpoints(run_dir)
    if not ckpts:
        raise FileNotFoundError(f"no checkpoint in {Path(run_dir) / 'checkpoints'} to resume from")
    return ckpts[-1][1]


def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise RuntimeError(f"cannot read checkpoint {path}: {exc}") from exc


def load_latest_checkpoint(run_dir: Path) -> tuple[Path, dict[str, Any]]:
    """The newest checkpoint of a run that loads, and its state.

    A checkpoint that does not load (cut short by a power loss on a file system that lost the
    write) is skipped with a warning for the one before it, so a run resumes from the last
    good state instead of stopping. Raises FileNotFoundError when there is none at all and
    RuntimeError when none loads.
    """
    ckpts = list_checkpoints(run_dir)
    if not ckpts:
        raise FileNotFoundError(f"no checkpoint in {Path(run_dir) / 'checkpoints'} to resume from")
    errors = []
    for _, path in reversed(ckpts):
        try:
            state = load_checkpoint(path)
        except RuntimeError as exc:
            errors.append(str(exc))
            continue
        for msg in errors:
            warnings.warn(f"{msg}; resuming from the previous one, {path.name}", stacklevel=2)
        return path, state
    raise RuntimeError(f"no checkpoint of {run_dir} can be read ({errors[0]})")
