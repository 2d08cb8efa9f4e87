"""Several training seeds per method: means ± spread, and SharpSplat − 3DGS paired by seed.

One run of 3DGS is chaotic enough that a rounding-level change moves its held-out PSNR by
dB (docs/evaluation.md), so a single pair of runs cannot settle whether the edge term helps.
With each method trained once per seed (same seed = same initial model and view order for
both), the questions become: how large is the mean difference, and does its sign hold on every
seed? The two runs of a seed start alike but drift apart within a few steps, so the test here
treats the methods' seeds as independent samples (Welch), not as matched pairs.

Everything here works on :class:`~sharpsplat.experiments.rows.ReportRow` lists whose ``seed``
is set; rows without a seed count as one seed.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

from scipy.stats import ttest_ind

from sharpsplat.evaluate.metrics import HIGHER_IS_BETTER
from sharpsplat.evaluate.tables import DECIMALS, is_better
from sharpsplat.experiments.rows import ReportRow, reference_of, reference_primitive


def seeds_of(rows: Sequence[ReportRow]) -> list[int]:
    """The distinct training seeds among ``rows`` (rows without one are left out), sorted."""
    return sorted({r.seed for r in rows if r.seed is not None})


def is_multi_seed(rows: Sequence[ReportRow]) -> bool:
    return len(seeds_of(rows)) > 1


def _finite(vals: list[float]) -> list[float]:
    return [v for v in vals if v is not None and not math.isnan(v)]


def aggregate_seeds(rows: Sequence[ReportRow]) -> list[ReportRow]:
    """One row per (dataset, method, λ, iteration) with each metric's mean over its seeds.

    The returned rows carry ``spread`` (sample standard deviation over seeds, nan with one
    seed) and ``n_seeds``; ``renders`` is the lowest seed's (for the figures), ``seed`` None.
    Undefined values (nan) are skipped per metric. Input order does not matter.
    """
    groups: dict[tuple[str, str, float, int], list[ReportRow]] = {}
    for r in rows:
        groups.setdefault((r.dataset, r.method, r.lambda_edge, r.iteration), []).append(r)
    out = []
    for group in groups.values():
        group = sorted(group, key=lambda r: -1 if r.seed is None else r.seed)
        mean: dict[str, float] = {}
        spread: dict[str, float] = {}
        for k in HIGHER_IS_BETTER:
            vals = _finite([r.metrics.get(k, math.nan) for r in group])
            mean[k] = statistics.fmean(vals) if vals else math.nan
            spread[k] = statistics.stdev(vals) if len(vals) > 1 else math.nan
        out.append(
            replace(
                group[0], metrics=mean, spread=spread, n_seeds=len(group), seed=None, per_image=[]
            )
        )
    return out


@dataclass
class SeedDifference:
    """SharpSplat − baseline on one metric, paired by seed, at one (dataset, iteration).

    Attributes:
        diffs: per seed, method − baseline in metric units (sorted by seed).
        seeds: the seeds, in the order of ``diffs``.
        better, worse: seeds where the method is better / worse beyond the tie tolerance
            (direction-aware: for LPIPS and GMSD lower is better).
        p_value: two-sided Welch t-test (scipy ``ttest_ind``, unequal variances) of the
            method's values against the baseline's over these seeds; nan with fewer than 2
            seeds or no spread. With 3 seeds it detects only large effects.
        ci_low, ci_high: the 95 % confidence interval of mean(method) − mean(baseline) from the
            same Welch test; nan where the p-value is. An interval that contains 0 does not
            tell the methods apart.
    """

    dataset: str
    method: str
    lambda_edge: float
    iteration: int
    metric: str
    seeds: list[int]
    diffs: list[float]
    better: int
    worse: int
    p_value: float
    ci_low: float = math.nan
    ci_high: float = math.nan
    baseline: str = "3DGS"  # the method label of what it is compared with

    @property
    def n(self) -> int:
        return len(self.diffs)

    @property
    def mean(self) -> float:
        return statistics.fmean(self.diffs) if self.diffs else math.nan

    @property
    def std(self) -> float:
        return statistics.stdev(self.diffs) if len(self.diffs) > 1 else math.nan

    def record(self) -> dict[str, Any]:
        return {
            "dataset": self.dataset,
            "method": self.method,
            "baseline": self.baseline,
            "lambda_edge": self.lambda_edge,
            "iteration": self.iteration,
            "metric": self.metric,
            "n_seeds": self.n,
            "mean_diff": self.mean,
            "std_diff": self.std,
            "min_diff": min(self.diffs) if self.diffs else math.nan,
            "max_diff": max(self.diffs) if self.diffs else math.nan,
            "better_seeds": self.better,
            "worse_seeds": self.worse,
            "p_value": self.p_value,
            "ci95_low": self.ci_low,
            "ci95_high": self.ci_high,
            "seeds": self.seeds,
            "diffs": self.diffs,
        }


def welch(a: list[float], b: list[float]) -> tuple[float, float, float]:
    """(p-value, 95 % CI low, high) of Welch's t-test of mean(a) − mean(b); nans when it is
    undefined (fewer than 2 values a side, or no spread at all)."""
    if len(a) < 2 or len(b) < 2 or (statistics.pstdev(a) == 0 and statistics.pstdev(b) == 0):
        return math.nan, math.nan, math.nan
    res = ttest_ind(a, b, equal_var=False)
    ci = res.confidence_interval(0.95)
    return float(res.pvalue), float(ci.low), float(ci.high)


def paired(diffs: list[float]) -> tuple[float, float, float]:
    """(mean, 95 % CI low, high) of matched differences (Student t, n − 1 degrees of freedom);
    the interval is nan below two differences. The protocol's reading of runs that share a
    seed; `welch` treats the two sides as independent samples instead."""
    from scipy.stats import t

    if len(diffs) < 2:
        return (diffs[0] if diffs else math.nan), math.nan, math.nan
    m, sd = statistics.fmean(diffs), statistics.stdev(diffs)
    half = float(t.ppf(0.975, len(diffs) - 1)) * sd / math.sqrt(len(diffs))
    return m, m - half, m + half


def sd_interval(values: list[float], level: float = 0.95) -> tuple[float, float, float]:
    """(sample sd, low, high): the sd over seeds with its ``level`` interval for the true sd,
    from the chi-square law of (n − 1) s² / σ² (values assumed normal); nans below two values.
    With 5 seeds the interval is about [0.60 s, 2.87 s]: a spread target is resolved only far
    from it."""
    from scipy.stats import chi2

    if len(values) < 2:
        return math.nan, math.nan, math.nan
    s, df = statistics.stdev(values), len(values) - 1
    tail = (1 - level) / 2
    lo = s * math.sqrt(df / float(chi2.ppf(1 - tail, df)))
    hi = s * math.sqrt(df / float(chi2.ppf(tail, df)))
    return s, lo, hi


def correlation(a: list[float], b: list[float]) -> float:
    """Pearson's r of matched values (how much of two runs' spread their shared seed
    explains); nan below three pairs or where either side has no spread."""
    if len(a) != len(b) or len(a) < 3 or statistics.pstdev(a) == 0 or statistics.pstdev(b) == 0:
        return math.nan
    return statistics.correlation(a, b)


def seed_differences(rows: Sequence[ReportRow], metrics: Sequence[str]) -> list[SeedDifference]:
    """Every method against its baseline (`rows.reference_of`: the λ_edge = 0 run of its
    primitive, or 3DGS for another primitive's baseline) of the same dataset, iteration, seed.

    Seeds without a baseline row (or with the metric undefined on either side) are skipped.
    Sorted by dataset, iteration, λ, method, then the order of ``metrics``.
    """
    reference = reference_primitive(list(rows))
    base = {(r.dataset, r.iteration, r.seed, r.primitive): r for r in rows if r.is_baseline}
    groups: dict[tuple[str, int, float, str], list[ReportRow]] = {}
    for r in rows:
        if reference_of(r, reference) is not None:
            groups.setdefault((r.dataset, r.iteration, r.lambda_edge, r.method), []).append(r)
    out = []
    for (dataset, it, lam, method), group in sorted(groups.items()):
        group = sorted(group, key=lambda r: -1 if r.seed is None else r.seed)
        ref = reference_of(group[0], reference)
        for k in metrics:
            seeds, a, b = [], [], []
            baseline = ""
            for r in group:
                br = base.get((dataset, it, r.seed, ref))
                if br is None:
                    continue
                va, vb = r.metrics.get(k, math.nan), br.metrics.get(k, math.nan)
                if math.isnan(va) or math.isnan(vb) or math.isinf(va) or math.isinf(vb):
                    continue
                seeds.append(-1 if r.seed is None else r.seed)
                a.append(va)
                b.append(vb)
                baseline = br.method
            if not seeds:
                continue
            p, lo, hi = welch(a, b)
            out.append(
                SeedDifference(
                    dataset=dataset,
                    method=method,
                    lambda_edge=lam,
                    iteration=it,
                    metric=k,
                    seeds=seeds,
                    diffs=[x - y for x, y in zip(a, b, strict=True)],
                    better=sum(is_better(k, x, y) for x, y in zip(a, b, strict=True)),
                    worse=sum(is_better(k, y, x) for x, y in zip(a, b, strict=True)),
                    p_value=p,
                    ci_low=lo,
                    ci_high=hi,
                    baseline=baseline,
                )
            )
    return out


def _signed(key: str, v: float) -> str:
    if math.isnan(v):
        return "–"
    return f"{v:+.{DECIMALS.get(key, 4)}f}".replace("-", "−")


def difference_cell(d: SeedDifference) -> str:
    """ "−0.44 ± 0.17 [−0.86, −0.02] (0/3)": mean difference ± its std over seeds, its 95 %
    confidence interval, better on k of n seeds."""
    s = _signed(d.metric, d.mean)
    if d.n > 1:
        s += f" ± {_signed(d.metric, d.std).lstrip('+')}"
    if not math.isnan(d.ci_low):
        s += f" [{_signed(d.metric, d.ci_low)}, {_signed(d.metric, d.ci_high)}]"
    return f"{s} ({d.better}/{d.n})"


def against_3dgs_only(diffs: Sequence[SeedDifference]) -> bool:
    """Every difference is against 3DGS (a compare of Gaussians): tables say "− 3DGS" then."""
    return all(d.baseline == "3DGS" for d in diffs)


def difference_rows(
    diffs: Sequence[SeedDifference], columns: Sequence[tuple[str, str]]
) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of the difference table: one row per (dataset, method, iteration), one
    cell per metric column (`difference_cell`), for the Markdown and the HTML report alike."""
    only_3dgs = against_3dgs_only(diffs)
    header = ["Dataset", "Method − 3DGS" if only_3dgs else "A − B", "Iter", "Seeds"]
    header += [h for _, h in columns]
    rows = []
    for (dataset, method, it), cells in _by_row(diffs).items():
        n = max(d.n for d in cells.values())
        base = next(iter(cells.values())).baseline
        row = [dataset, method if only_3dgs else f"{method} − {base}", str(it), str(n)]
        row += [difference_cell(cells[k]) if k in cells else "–" for k, _ in columns]
        rows.append(row)
    return header, rows


def difference_table(diffs: Sequence[SeedDifference], columns: Sequence[tuple[str, str]]) -> str:
    """`difference_rows` as a Markdown table."""
    header, rows = difference_rows(diffs, columns)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _by_row(diffs: Sequence[SeedDifference]) -> dict[tuple[str, str, int], dict[str, Any]]:
    out: dict[tuple[str, str, int], dict[str, SeedDifference]] = {}
    for d in diffs:
        out.setdefault((d.dataset, d.method, d.iteration), {})[d.metric] = d
    return out


def seed_verdicts(diffs: Sequence[SeedDifference], columns: Sequence[tuple[str, str]]) -> list[str]:
    """Plain sentences per (dataset, method, iteration): the sign of each metric across seeds.

    A metric counts as better (or worse) only when it is so on every seed; the rest are
    called mixed, with the counts.
    """
    out = []
    for (dataset, method, it), cells in _by_row(diffs).items():
        always_better, always_worse, mixed = [], [], []
        for k, h in columns:
            d = cells.get(k)
            if d is None:
                continue
            name = h.rstrip("↑↓")
            desc = f"{name} {_signed(k, d.mean)}"
            if d.better == d.n:
                always_better.append(desc)
            elif d.worse == d.n:
                always_worse.append(desc)
            else:
                mixed.append(f"{name} ({d.better} better, {d.worse} worse)")
        n = max(d.n for d in cells.values())
        base = next(iter(cells.values())).baseline
        s = f"{dataset} @ {it}: {method} vs {base} over {n} seeds (mean difference):"
        s += " better on every seed: " + (", ".join(always_better) or "none")
        s += "; worse on every seed: " + (", ".join(always_worse) or "none")
        if mixed:
            s += "; mixed: " + ", ".join(mixed)
        out.append(s + ".")
        out.append(_interval_verdict(dataset, it, method, cells, columns))
    return out


def interval_verdict(d: SeedDifference) -> str:
    """ "better", "worse" or "not distinguishable", from the 95 % interval of the difference
    (direction-aware), never from one run; "not distinguishable" also when it is undefined."""
    if math.isnan(d.ci_low) or d.ci_low <= 0 <= d.ci_high:
        return "not distinguishable"
    higher = d.ci_low > 0
    return "better" if higher == HIGHER_IS_BETTER[d.metric] else "worse"


def _interval_verdict(
    dataset: str,
    it: int,
    method: str,
    cells: dict[str, SeedDifference],
    columns: Sequence[tuple[str, str]],
) -> str:
    groups: dict[str, list[str]] = {"better": [], "worse": [], "not distinguishable": []}
    for k, h in columns:
        if k in cells:
            groups[interval_verdict(cells[k])].append(h.rstrip("↑↓"))
    parts = [f"{v}: {', '.join(names)}" for v, names in groups.items() if names]
    base = next(iter(cells.values())).baseline
    return (f"{dataset} @ {it}: {method} vs {base} by the 95 % intervals — "
            + "; ".join(parts) + ".")  # fmt: skip
