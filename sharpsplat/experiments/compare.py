"""The paper's experiment: plain 3DGS (λ_edge = 0) vs SharpSplat (λ_edge > 0), same everything else.

For each dataset: load the scene once, make (or take) its edge cache, train the baseline and one
SharpSplat run per λ with identical seeds and settings through ``sharpsplat.train.loop.train``,
evaluate every run at every ``eval_at`` iteration (and the last), and write one report. With
several seeds every method is trained once per seed, and the report pairs them by seed.

Layout of ``out``::

    out/<dataset>/runs/3dgs/                 run folders (config.json, metrics.jsonl, PLYs, eval/)
    out/<dataset>/runs/sharpsplat_l0.01/     (with several seeds: 3dgs_seed1/, ... per seed)
    out/<dataset>/runs/2dgs/, 2dgs_sharpsplat_l0.01/   (--primitive 3dgs,2dgs: the surfel runs)
    out/<dataset>/edges/                     edge cache built here when none was given
    out/report/report.html, report.md, results.csv, results.json, curves.png, figures/

Re-running with the same settings reuses finished runs and evaluations (a new λ only trains
that λ); an interrupted run is resumed from its last checkpoint.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sharpsplat.config import CompareConfig, TrainConfig
from sharpsplat.edges.cache import EdgeCache, build_cache
from sharpsplat.edges.sources import make_mask_source
from sharpsplat.experiments.geometry import ensure_geometry, has_ground_truth
from sharpsplat.experiments.report import Report, markdown_table, write_report
from sharpsplat.experiments.rows import ReportRow
from sharpsplat.experiments.runs import ensure_eval, ensure_run, holds_other_run, is_finished
from sharpsplat.options import with_values
from sharpsplat.scene import load_scene


def method_label(lambda_edge: float, primitive: str = "3dgs") -> str:
    """ "3DGS" for the baseline, "SharpSplat λ=<λ>" otherwise; with 2DGS surfels "2DGS" and
    "2DGS + SharpSplat λ=<λ>"."""
    if primitive == "2dgs":
        return "2DGS" if lambda_edge == 0 else f"2DGS + SharpSplat λ={lambda_edge:g}"
    return "3DGS" if lambda_edge == 0 else f"SharpSplat λ={lambda_edge:g}"


def run_name(lambda_edge: float, seed: int | None = None, prefix: str = "") -> str:
    """Folder name of a run: ``3dgs`` or ``sharpsplat_l<λ>``, ``_seed<k>`` added when given.

    ``prefix`` ("2dgs" for the surfel runs of a compare of both primitives) goes in front:
    ``2dgs``, ``2dgs_sharpsplat_l<λ>``; a compare of one primitive keeps the plain names, so
    adding 2DGS to a finished 3DGS compare reuses its runs."""
    name = "3dgs" if lambda_edge == 0 else f"sharpsplat_l{lambda_edge:g}"
    if prefix:
        name = prefix if lambda_edge == 0 else f"{prefix}_{name}"
    return name if seed is None else f"{name}_seed{seed}"


def train_config(
    data: Path,
    out: Path,
    lambda_edge: float,
    edges: Path | None,
    cc: CompareConfig,
    seed: int | None = None,
    primitive: str | None = None,
) -> Any:
    """The TrainConfig of one run: everything from ``cc``, only λ_edge and the cache differ
    (and the seed, ``cc.seeds[0]`` unless given, and the primitive, ``cc.primitives[0]``)."""
    cfg = TrainConfig(
        data=str(data),
        out=str(out),
        edges=str(edges) if (edges is not None and lambda_edge > 0) else None,
        iterations=int(cc.iterations),
        eval_at=tuple(cc.eval_steps()),
        seed=int(cc.seeds[0] if seed is None else seed),
        downscale=cc.downscale,
        test_every=int(cc.test_every),
        backend=cc.backend,
        device=cc.device,
        strategy=cc.strategy,
        primitive=cc.primitives[0] if primitive is None else primitive,
        progress=cc.progress,
    )
    try:
        cfg = with_values(cfg, cc.overrides)
    except ValueError as exc:
        raise ValueError(f"--set: {exc}") from None
    return with_values(cfg, {"loss.lambda_edge": float(lambda_edge)})


def ensure_edges(scene: Any, out: Path, cc: CompareConfig) -> Path:
    """The edge cache of ``scene`` built into ``out`` from ``cc.mask_source`` (reused if fresh).

    Covers the test views too: training reads only its own views' maps, and the report zooms
    into the test views where their edge maps are strongest.
    """
    source = make_mask_source(cc.mask_source, mask_dir=cc.mask_dir, device=cc.device)
    build_cache(scene.views, source, out, previews=False, progress=cc.progress)
    return out


def test_edge_maps(cache: Path | None, views: Sequence[Any]) -> dict[str, Any]:
    """{test image name -> [H, W] edge map} from ``cache`` for the views it holds."""
    if cache is None:
        return {}
    try:
        c = EdgeCache.open(cache)
    except (FileNotFoundError, ValueError):
        return {}
    names = set(c.names)
    out = {}
    for v in views:
        if v.name in names and tuple(c.size(v.name)) == (v.width, v.height):
            out[v.name] = c.load(v.name).numpy()
    return out


@dataclass
class CompareResult:
    """What ``compare`` produced."""

    report: Path  # report.html
    rows: list[ReportRow]
    table: str  # the Markdown table
    # dataset -> (λ, seed) -> run folder; with several primitives (primitive, λ, seed)
    runs: dict[str, dict[tuple, Path]]


def compare(
    datasets: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    *,
    config: CompareConfig | None = None,
    edges: Sequence[str | os.PathLike | None] | None = None,
    labels: Sequence[str] | None = None,
    title: str = "SharpSplat vs 3DGS",
    notes: Sequence[str] = (),
    log: Any = print,
) -> CompareResult:
    """Runs the comparison on each dataset and writes one report into ``out/report``.

    Args:
        datasets: dataset folders (COLMAP layout).
        out: output folder (runs, edge caches, report).
        config: shared settings (default :class:`CompareConfig`).
        edges: one edge cache per dataset (None entries: build from ``config.mask_source``).
        labels: dataset labels in the tables (default the folder names).
        log: where progress lines go (``print``, or a no-op).
    """
    cc = config or CompareConfig()
    out = Path(out)
    datasets = [Path(d) for d in datasets]
    if not datasets:
        raise ValueError("compare needs at least one dataset")
    edges = list(edges) if edges is not None else [None] * len(datasets)
    if len(edges) != len(datasets):
        raise ValueError(f"{len(edges)} edge caches for {len(datasets)} datasets")
    labels = list(labels) if labels is not None else [dataset_label(d) for d in datasets]
    if len(set(labels)) != len(labels):
        raise ValueError(f"dataset labels must differ, got {labels}")
    lambdas = [0.0] + sorted({float(w) for w in cc.lambda_edges if float(w) > 0})
    seeds = list(dict.fromkeys(int(s) for s in cc.seeds))
    if not seeds:
        raise ValueError("compare needs at least one seed")
    multi = len(seeds) > 1
    primitives = list(dict.fromkeys(cc.primitives))
    if not primitives:
        raise ValueError("compare needs at least one primitive")
    # the surfel runs get their own folders only beside 3DGS runs (see run_name)
    prefixes = {p: (p if len(primitives) > 1 and p != "3dgs" else "") for p in primitives}
    # --set and every value are checked here, not after minutes of edge maps and training
    for prim in primitives:
        for lam in lambdas:
            train_config(datasets[0], out / "runs" / "check", lam, None, cc, seeds[0], prim)

    rows: list[ReportRow] = []
    runs: dict[str, dict[tuple, Path]] = {}
    gts: dict[str, dict[str, Path]] = {}
    masks: dict[str, dict[str, Path]] = {}
    edge_maps: dict[str, dict[str, Any]] = {}
    curves: dict[str, Path] = {}
    notes = list(notes)
    if cc.mask_source == "auto":
        source, auto_notes = resolve_mask_source(datasets, edges)
        cc = dataclasses.replace(cc, mask_source=source)
        for n in auto_notes:
            log(f"note: {n}")
        notes += auto_notes
    if cc.mesh:  # before any training: a dataset without ground truth has no geometry table
        bare = [str(d) for d in datasets if not has_ground_truth(d)]
        if bare:
            raise ValueError(
                f"--mesh scores meshes against ground-truth surfaces (DATA/gt_mesh.ply, which "
                f"`sharpsplat town` writes); {', '.join(bare)} has none"
            )
    for data, cache, label in zip(datasets, edges, labels, strict=True):
        if not data.exists():
            raise FileNotFoundError(f"dataset {data} does not exist")
        scene = load_scene(data, downscale=cc.downscale, test_every=cc.test_every)
        if not scene.test:
            raise ValueError(f"{data}: no test views (test_every={cc.test_every})")
        base = out / _slug(label)
        v0 = scene.test[0]
        notes.append(
            f"{label}: {len(scene.train)} training and {len(scene.test)} test views "
            f"({', '.join(v.name for v in scene.test[:6])}) at {v0.width}x{v0.height}; every "
            "number is a mean over the test views, so small differences may be noise"
        )
        if len(lambdas) > 1 and cache is None:
            log(f"[{label}] edge maps ({cc.mask_source} masks)")
            cache = ensure_edges(scene, base / "edges", cc)
        runs[label] = {}
        # Seed-major: after the first seed the report could already be read.
        plan = [
            (seed, prim, lam, train_config(data, base / "runs" / run_name(
                lam, seed if multi else None, prefixes[prim]), lam, cache, cc, seed, prim))
            for seed in seeds for prim in primitives for lam in lambdas
        ]  # fmt: skip
        side_by_side = _train_in_parallel(label, plan, cc, cache, multi, log)
        for seed, prim, lam, cfg in plan:
            method = method_label(lam, prim)
            what = method + (f", seed {seed}" if multi else "")
            if cfg.out not in side_by_side:
                log(f"[{label}] training {what}: {cc.iterations} iterations")
            run = ensure_run(cfg, scene)
            runs[label][(prim, lam, seed) if len(primitives) > 1 else (lam, seed)] = run
            # Curves of the first seed only: one line per method stays readable.
            if seed == seeds[0] and (run / "metrics.jsonl").is_file():
                key = method if len(datasets) == 1 else f"{label}: {method}"
                curves[key] = run / "metrics.jsonl"
            for it in cc.eval_steps():
                if cfg.out not in side_by_side:
                    log(f"[{label}] evaluating {what} @ {it}")
                res = ensure_eval(run, it, scene, cc, Path(cache) if cache else None)
                geometry = {}
                if cc.mesh:
                    log(f"[{label}] meshing {what} @ {it}")
                    geometry = ensure_geometry(run, it, data)
                rows.append(
                    ReportRow(
                        dataset=label,
                        method=method,
                        lambda_edge=lam,
                        iteration=it,
                        metrics=dict(res.mean),
                        renders=run / "eval" / f"iteration_{it}" / "renders",
                        per_image=res.per_image,
                        run=run,
                        seed=seed,
                        geometry=geometry,
                        primitive=prim,
                    )
                )
        edge_maps[label] = test_edge_maps(Path(cache) if cache else None, scene.test)
        gts[label] = {v.name: Path(v.image_path) for v in scene.test}
        masks[label] = {
            v.name: Path(v.building_mask_path) for v in scene.test if v.building_mask_path
        }

    settings = dataclasses.asdict(cc)
    settings["datasets"] = {lab: str(d) for lab, d in zip(labels, datasets, strict=True)}
    report = Report(
        title=title,
        rows=rows,
        ground_truth=gts,
        masks=masks,
        edge_maps=edge_maps,
        curves=curves,
        settings=settings,
        notes=notes,
    )
    html_path = write_report(report, out / "report")
    return CompareResult(html_path, rows, markdown_table(rows), runs)


def _train_in_parallel(
    label: str,
    plan: Sequence[tuple[int, str, float, Any]],
    cc: CompareConfig,
    cache: Path | None,
    multi: bool,
    log: Any,
) -> set[str]:
    """Trains and evaluates the plan's unfinished runs side by side when ``cc.jobs`` allows
    (experiments/parallel.py); returns their folders (the sequential loop then reads them)."""
    from sharpsplat.experiments.parallel import RunTask, cores, resolve_jobs, run_parallel

    if cc.jobs == 1:
        return set()
    # Threads per run from the whole plan, not from what is left: a run resumed after an
    # interruption gets the threads it started with (its bits depend on them).
    jobs, threads = resolve_jobs(cc.jobs, len(plan), cc.device, cores())
    pending = [p for p in plan if not is_finished(p[3])]
    if jobs < 2 or not pending:
        return set()
    tasks = []
    for seed, prim, lam, cfg in pending:
        if holds_other_run(cfg):  # the same one-line refusal as the sequential path, up front
            raise ValueError(
                f"{cfg.out} holds a run with other settings; choose another --out or remove it"
            )
        what = method_label(lam, prim) + (f", seed {seed}" if multi else "")
        tasks.append(RunTask(what, cfg, tuple(cc.eval_steps()), cc, str(cache) if cache else None))
    names = ", ".join(t.label for t in tasks)
    log(
        f"[{label}] training and evaluating {names}: {cc.iterations} iterations, "
        f"{min(jobs, len(tasks))} at once "
        f"({threads} thread{'s' if threads > 1 else ''} each)"
    )
    run_parallel(tasks, min(jobs, len(tasks)), threads, progress=cc.progress, log=log)
    return {t.cfg.out for t in tasks}


def resolve_mask_source(
    datasets: Sequence[Path], edges: Sequence[Path | str | None]
) -> tuple[str, list[str]]:
    """What mask source "auto" means: "scene" when every dataset ships masks/, else "none"
    (with a note for the report, unless every dataset came with its own edge cache)."""
    if all((Path(d) / "masks").is_dir() for d in datasets):
        return "scene", []
    if all(e is not None for e in edges):
        return "none", []
    note = (
        "no building masks shipped with the data: edge maps use the whole image as the "
        "building mask (--masks none)"
    )
    return "none", [note]


def dataset_label(path: Path) -> str:
    """A dataset's short name for tables: its folder (above sparse/0 for a COLMAP model)."""
    p = path.resolve()
    return p.name if p.name not in ("", "sparse", "0") else p.parent.name


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in s)
