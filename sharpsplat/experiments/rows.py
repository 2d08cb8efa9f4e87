"""The rows of the experiment's tables: one evaluated model each, and how they are grouped."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sharpsplat.evaluate.metrics import HIGHER_IS_BETTER
from sharpsplat.evaluate.tables import EXTRA_COLUMNS


@dataclass
class ReportRow:
    """One evaluated model: a method at one checkpoint on one dataset.

    Attributes:
        dataset: dataset label, e.g. "entry-P10".
        method: method label, e.g. "3DGS" or "SharpSplat λ=0.01".
        lambda_edge: the edge-loss weight (0 = the baseline).
        iteration: training iteration of the evaluated checkpoint.
        metrics: mean metrics over the test views (keys of ``HIGHER_IS_BETTER``).
        renders: folder holding this evaluation's renders, ``<image stem>.png``; optional.
        per_image: optional list of {"name": ..., metric: value} rows.
        run: optional run folder (for the record).
        seed: the training seed; rows of several seeds make the report show means over seeds
            and the differences paired by seed (``sharpsplat.experiments.seed_stats``).
        spread, n_seeds: set on rows that are means over seeds (std per metric, count).
        geometry: the run's mesh scores (`compare --mesh`: experiments/geometry.py); empty
            when not measured.
        primitive: "3dgs" or "2dgs" (surfels); a compare of both sets each method against
            the baseline of its own primitive, and 2DGS against 3DGS (`reference_of`).
    """

    dataset: str
    method: str
    lambda_edge: float
    iteration: int
    metrics: dict[str, float]
    renders: Path | None = None
    per_image: list[dict[str, Any]] = field(default_factory=list)
    run: Path | None = None
    seed: int | None = None
    spread: dict[str, float] = field(default_factory=dict)
    n_seeds: int = 1
    geometry: dict[str, float] = field(default_factory=dict)
    primitive: str = "3dgs"

    @property
    def is_baseline(self) -> bool:
        """λ_edge = 0: the plain engine of its primitive."""
        return self.lambda_edge == 0


def reference_primitive(rows: list[ReportRow]) -> str:
    """The primitive the others are compared with: 3DGS when present, else the only one."""
    prims = {r.primitive for r in rows}
    return "3dgs" if "3dgs" in prims or not prims else min(prims)


def reference_of(row: ReportRow, reference: str) -> str | None:
    """The primitive of the baseline (λ_edge = 0) that ``row`` is compared with: its own for
    an edge term (SharpSplat − 3DGS, 2DGS + SharpSplat − 2DGS), ``reference`` for another
    primitive's baseline (2DGS − 3DGS); None for the reference baseline itself."""
    if not row.is_baseline:
        return row.primitive
    return None if row.primitive == reference else reference


def sorted_rows(rows: list[ReportRow]) -> list[ReportRow]:
    """Rows by dataset, iteration, primitive (3DGS first), lambda_edge, method, seed (the
    tables' order)."""

    def key(r: ReportRow) -> tuple:
        seed = -1 if r.seed is None else r.seed
        return (r.dataset, r.iteration, r.primitive != "3dgs", r.lambda_edge, r.method, seed)

    return sorted(rows, key=key)


def group_rows(rows: list[ReportRow]) -> dict[tuple[str, int], list[ReportRow]]:
    """Rows keyed by (dataset, iteration), each group in table order."""
    out: dict[tuple[str, int], list[ReportRow]] = {}
    for r in sorted_rows(rows):
        out.setdefault((r.dataset, r.iteration), []).append(r)
    return out


def best_in_group(group: list[ReportRow], key: str) -> float | None:
    """The best value of metric ``key`` in a group (None for a group of one or no values)."""
    vals = [r.metrics.get(key, math.nan) for r in group]
    vals = [v for v in vals if not math.isnan(v)]
    if len(group) < 2 or not vals:
        return None
    return max(vals) if HIGHER_IS_BETTER[key] else min(vals)


def results_records(rows: list[ReportRow]) -> list[dict[str, Any]]:
    """Rows as flat JSON-able dicts (dataset, method, lambda_edge, iteration, metrics...),
    then the extra keys (``EXTRA_COLUMNS``: covisible metrics, edge_loss) some row has."""
    extras = [k for k, _ in EXTRA_COLUMNS if any(k in r.metrics for r in rows)]
    recs = []
    for r in sorted_rows(rows):
        rec: dict[str, Any] = {
            "dataset": r.dataset,
            "method": r.method,
            "lambda_edge": r.lambda_edge,
            "iteration": r.iteration,
            "seed": r.seed,
        }
        rec.update({k: r.metrics.get(k, math.nan) for k in HIGHER_IS_BETTER})
        rec.update({k: r.metrics.get(k, math.nan) for k in extras})  # same keys in every row
        recs.append(rec)
    return recs
