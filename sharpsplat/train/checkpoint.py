"""Checkpoints: one ``checkpoints/step_<N>.pt`` per save, written atomically."""

from __future__ import annotations

import re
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
