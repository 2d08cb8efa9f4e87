"""The geometry table of a comparison (`compare --mesh`): each run's TSDF mesh scored against
the dataset's ground-truth building surfaces (the town writes them: gt_mesh.ply), means ± std
over seeds per method, and each method against its baseline (λ_edge = 0 of its primitive;
2DGS against 3DGS when both were trained) with the 95 % interval of the difference and a verdict from it (never from one run)."""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path

from sharpsplat.experiments.rows import ReportRow, reference_of, reference_primitive
from sharpsplat.experiments.seed_stats import welch

# (key, header, higher is better); "fscore" is the F-score at the middle threshold.
GEOMETRY_COLUMNS = (
    ("chamfer", "Chamfer ↓", False),
    ("fscore", "F-score ↑", True),
    ("normal_consistency", "normal consistency ↑", True),
    ("accuracy_mean", "accuracy ↓", False),
    ("completeness_mean", "completeness ↓", False),
)


def has_ground_truth(data: Path) -> bool:
    return (Path(data) / "gt_mesh.ply").is_file()


def ensure_geometry(run: Path, iteration: int, data: Path) -> dict[str, float]:
    """The run's mesh at ``iteration`` (`sharpsplat mesh` defaults; a 2DGS run from its median
    depth) and its scores, computed once (RUN/mesh/iteration_<N>_metrics.json is reused)."""
    from sharpsplat.mesh.accuracy import evaluate_mesh
    from sharpsplat.mesh.fusion import extract_run_mesh

    mesh = run / "mesh" / f"iteration_{iteration}.ply"
    scores = mesh.with_name(f"{mesh.stem}_metrics.json")
    if scores.is_file() and scores.stat().st_mtime >= mesh.stat().st_mtime:
        res = json.loads(scores.read_text())
    else:
        extract_run_mesh(run, mesh, iteration=iteration)
        res = evaluate_mesh(mesh, data, out=scores)
    mid = res["thresholds"][len(res["thresholds"]) // 2]
    out = {k: float(res[k]) for k, _, _ in GEOMETRY_COLUMNS if k in res}
    out["fscore"] = float(res[f"fscore@{mid:g}"])
    out["fscore_threshold"] = float(mid)
    return out


def _cell(vals: list[float]) -> str:
    if not vals:
        return "–"
    s = f"{statistics.fmean(vals):.4f}"
    return s + (f" ± {statistics.stdev(vals):.4f}" if len(vals) > 1 else "")


def _verdict(lo: float, hi: float, higher: bool) -> str:
    if math.isnan(lo) or lo <= 0 <= hi:
        return "not distinguishable"
    return "better" if (lo > 0) == higher else "worse"


def geometry_markdown(rows: list[ReportRow]) -> str:
    """The table (one line per dataset, iteration and method) and the differences to each
    method's baseline (`rows.reference_of`); empty when no row has geometry."""
    rows = [r for r in rows if r.geometry]
    if not rows:
        return ""
    groups: dict[tuple[str, int, str], list[ReportRow]] = {}

    def order(r: ReportRow) -> tuple:  # 3DGS's rows first, then 2DGS's
        return (r.dataset, r.iteration, r.primitive != "3dgs", r.lambda_edge, r.method)

    for r in sorted(rows, key=order):
        groups.setdefault((r.dataset, r.iteration, r.method), []).append(r)
    thr = rows[0].geometry.get("fscore_threshold")
    head = ["dataset", "iteration", "method", "seeds"] + [h for _, h, _ in GEOMETRY_COLUMNS]
    lines = [f"F-score at {thr:g} scene units (the middle of `eval --mesh`'s thresholds).", ""]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (ds, it, method), g in groups.items():
        cells = [
            _cell([r.geometry[k] for r in g if k in r.geometry]) for k, _, _ in GEOMETRY_COLUMNS
        ]
        lines.append(f"| {ds} | {it} | {method} | {len(g)} | " + " | ".join(cells) + " |")
    diffs = []
    reference = reference_primitive(rows)
    for (ds, it, method), g in groups.items():
        ref = reference_of(g[0], reference)
        base = [
            r
            for (d, i, _), gg in groups.items()
            if (d, i) == (ds, it)
            for r in gg
            if r.is_baseline and r.primitive == ref
        ]
        if ref is None or not base:
            continue
        for k, h, higher in GEOMETRY_COLUMNS:
            a = [r.geometry[k] for r in g if k in r.geometry]
            b = [r.geometry[k] for r in base if k in r.geometry]
            if not a or not b:
                continue
            _, lo, hi = welch(a, b)
            d = statistics.fmean(a) - statistics.fmean(b)
            ci = "" if math.isnan(lo) else f" [{lo:+.4f}, {hi:+.4f}]"
            diffs.append(f"- {ds} @ {it}, {method} − {base[0].method}, {h.rstrip(' ↑↓')}: {d:+.4f}{ci} "
                         f"({len(a)}/{len(b)} runs): {_verdict(lo, hi, higher)}")  # fmt: skip
    return "\n".join(lines + ([""] + diffs if diffs else [])) + "\n"
