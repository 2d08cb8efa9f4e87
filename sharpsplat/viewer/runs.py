"""What the viewer shows: run folders (or PLY files) and the dataset's cameras.

A run folder holds ``config.json`` and ``point_cloud/iteration_<N>/point_cloud.ply``; its config
names the dataset, whose cameras become the frustums (training views) and the jump-to buttons
(held-out views, the run's own split). The dataset may be gone (a run copied to another
machine): the viewer then starts without cameras and says so in one line.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sharpsplat.config import TrainConfig, load_config
from sharpsplat.gaussians.ply import find_run_ply as find_ply
from sharpsplat.gaussians.ply import read_gaussian_ply
from sharpsplat.scene.types import View

__all__ = ["Cameras", "ViewerRun", "find_ply", "load_cameras", "load_run", "run_labels"]


@dataclass
class ViewerRun:
    """One model to show.

    Attributes:
        label: the name in the run switch (the folder's name, made unique by ``run_labels``).
        path: the run folder or PLY file given.
        ply: the PLY read.
        iteration: its training iteration (None for a PLY outside a run folder).
        gaussians: the arrays of ``read_gaussian_ply`` (means [N, 3], sh_dc [N, 1, 3], ...).
        config: the run's config.json, when there is one.
    """

    label: str
    path: Path
    ply: Path
    iteration: int | None
    gaussians: dict[str, np.ndarray]
    config: TrainConfig | None = None

    @property
    def num_gaussians(self) -> int:
        return int(len(self.gaussians["means"]))

    @property
    def sh_degree(self) -> int:
        k = int(self.gaussians["sh_rest"].shape[1]) if "sh_rest" in self.gaussians else 0
        return int(round(np.sqrt(k + 1))) - 1

    def describe(self) -> str:
        """One line: label, size, iteration, method."""
        return f"{self.label}: {self.summary()}"

    def summary(self) -> str:
        """Size, iteration, method: "61,235 Gaussians, iteration 2000, 3DGS (λ_edge = 0)"."""
        parts = [f"{self.num_gaussians:,} Gaussians"]
        if self.iteration is not None:
            parts.append(f"iteration {self.iteration}")
        if self.config is not None:
            lam = self.config.loss.lambda_edge
            parts.append("3DGS (λ_edge = 0)" if lam == 0 else f"SharpSplat (λ_edge = {lam:g})")
        return ", ".join(parts)


def run_labels(paths: Sequence[Path]) -> list[str]:
    """Short unique names: the folder (or PLY stem) name, with parent folders added until the
    names differ; the same path given twice is numbered."""
    paths = [Path(p).absolute() for p in paths]

    def parts(p: Path) -> tuple[str, ...]:
        if p.suffix.lower() != ".ply":
            return p.parts
        if p.parent.name.startswith("iteration_"):  # RUN/point_cloud/iteration_N/x.ply
            return p.parent.parent.parent.parts
        return (*p.parent.parts, p.stem)

    def name(p: Path, depth: int) -> str:
        return "/".join(parts(p)[-depth:])

    labels = [name(p, 1) for p in paths]
    for depth in range(2, 8):
        clash = {
            lab
            for lab in labels
            if len({p for p, other in zip(paths, labels, strict=True) if other == lab}) > 1
        }
        if not clash:
            break
        labels = [
            name(p, depth) if lab in clash else lab for p, lab in zip(paths, labels, strict=True)
        ]
    seen: dict[str, int] = {}
    out = []
    for lab in labels:  # left: the same run given twice
        seen[lab] = seen.get(lab, 0) + 1
        out.append(lab if labels.count(lab) == 1 else f"{lab} #{seen[lab]}")
    return out


def load_run(
    path: str | os.PathLike, iteration: int | None = None, label: str | None = None
) -> ViewerRun:
    """Read a run folder's (or a PLY file's) model and config.

    Raises:
        FileNotFoundError: no such run / no saved PLY; ValueError: not a 3DGS PLY, an empty
            one, or a config.json that does not parse.
    """
    path = Path(path)
    ply, it = find_ply(path, iteration)
    cfg = None
    folder = path if path.is_dir() else None
    if folder is None and ply.parent.name.startswith("iteration_"):
        folder = ply.parent.parent.parent  # RUN/point_cloud/iteration_N/point_cloud.ply
    if folder is not None and (folder / "config.json").is_file():
        cfg = load_config(folder / "config.json")
    gaussians = read_gaussian_ply(ply)
    if len(gaussians["means"]) == 0:
        raise ValueError(f"{ply} holds no Gaussians")
    return ViewerRun(
        label=label or run_labels([path])[0],
        path=path,
        ply=ply,
        iteration=it,
        gaussians=gaussians,
        config=cfg,
    )


@dataclass
class Cameras:
    """The dataset's posed views, split as the run was trained.

    Attributes:
        train, test: the views (world-to-camera, K in working-resolution pixels).
        source: the dataset folder they came from.
        extent: the scene scale (3DGS cameras_extent) of the training cameras.
    """

    train: list[View]
    test: list[View]
    source: Path
    extent: float = 1.0


def _run_dataset(run: ViewerRun) -> Path | None:
    """The dataset a run names, as written, or relative to the run folder's parent when the
    relative path does not resolve from the working directory."""
    if run.config is None or not run.config.data:
        return None
    data = Path(run.config.data)
    if data.exists() or data.is_absolute():
        return data
    folder = run.path if run.path.is_dir() else run.ply.parent.parent.parent
    for base in (folder, folder.parent):
        if (base / data).exists():
            return base / data
    return data


def load_cameras(
    runs: Sequence[ViewerRun], data: str | os.PathLike | None = None
) -> tuple[Cameras | None, list[str]]:
    """The cameras of the first run whose dataset loads (or of ``data``), and notes.

    The split (``test_every``) and ``downscale`` come from that run's config (1 and 8 without
    one). A missing or unreadable dataset gives ``None`` and a note, not an error: the viewer
    shows the models anyway.
    """
    from sharpsplat.scene import load_scene  # the loader, only when there are cameras to load

    notes: list[str] = []
    candidates: list[tuple[Path, ViewerRun | None]] = []
    if data is not None:
        candidates.append((Path(data), runs[0] if runs else None))
    else:
        seen: set[Path] = set()
        for run in runs:
            d = _run_dataset(run)
            if d is not None and d.absolute() not in seen:  # compare's runs share theirs
                seen.add(d.absolute())
                candidates.append((d, run))
    if not candidates:
        notes.append("no dataset (no config.json names one, and no --data): no camera frustums")
        return None, notes
    for path, run in candidates:
        cfg = run.config if run is not None else None
        where = f" (from {run.path / 'config.json'})" if data is None and run is not None else ""
        if not path.exists():
            notes.append(
                f"dataset {path}{where} is not there: no camera frustums or held-out views"
            )
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # "no 3D points" and the like: not ours to say
                scene = load_scene(
                    path,
                    downscale=cfg.downscale if cfg is not None else 1,
                    test_every=cfg.test_every if cfg is not None else 8,
                )
        except (FileNotFoundError, ValueError, OSError) as exc:
            notes.append(f"dataset {path}{where} does not load ({exc}): no camera frustums")
            continue
        cams = Cameras(train=scene.train, test=scene.test, source=path, extent=float(scene.extent))
        others = {
            str(d.resolve())
            for d in (_run_dataset(r) for r in runs if r is not run)
            if d is not None and d.exists() and d.resolve() != path.resolve()
        }
        if data is None and others:
            notes.append(
                f"the runs name {len(others) + 1} datasets; the cameras shown are {path}'s"
            )
        return cams, notes
    return None, notes
