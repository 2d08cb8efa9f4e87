"""Several seeds: means ± std, SharpSplat − 3DGS paired by seed, and the report built on them."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import statistics

import numpy as np
import pytest
from PIL import Image

from sharpsplat.experiments import report as R
from sharpsplat.experiments import seed_stats as S

# Per seed: (3DGS PSNR, SharpSplat PSNR, 3DGS GMSD, SharpSplat GMSD). PSNR: SharpSplat loses on
# seeds 1 and 3, wins on 2 (mixed); GMSD (lower is better): SharpSplat better on every seed.
TABLE = {
    1: (26.02, 25.50, 0.12, 0.11),
    2: (26.17, 26.30, 0.13, 0.10),
    3: (25.93, 25.38, 0.11, 0.10),
}


def _m(psnr: float, gmsd: float) -> dict[str, float]:
    return {"psnr": psnr, "ssim": 0.8, "lpips": 0.2, "edge_psnr": math.nan, "gmsd": gmsd}


def _rows(tmp_path=None) -> list[R.ReportRow]:
    rows = []
    for seed, (bp, sp, bg, sg) in TABLE.items():
        base_dir = sharp_dir = None
        if tmp_path is not None:
            base_dir, sharp_dir = tmp_path / f"b{seed}", tmp_path / f"s{seed}"
            for d, v in ((base_dir, 0.3), (sharp_dir, 0.7)):
                d.mkdir()
                Image.fromarray(np.full((24, 32, 3), int(255 * v), np.uint8)).save(d / "a.png")
        rows.append(R.ReportRow("town", "3DGS", 0.0, 2000, _m(bp, bg), base_dir, seed=seed))
        rows.append(
            R.ReportRow("town", "SharpSplat λ=0.01", 0.01, 2000, _m(sp, sg), sharp_dir, seed=seed)
        )
    return rows


def test_aggregate_means_and_sample_std():
    agg = {r.method: r for r in S.aggregate_seeds(_rows())}
    base = agg["3DGS"]
    psnrs = [v[0] for v in TABLE.values()]
    assert base.n_seeds == 3 and base.seed is None
    assert base.metrics["psnr"] == pytest.approx(statistics.fmean(psnrs))
    assert base.spread["psnr"] == pytest.approx(statistics.stdev(psnrs))
    assert math.isnan(base.metrics["edge_psnr"])  # undefined on every seed stays undefined
    one = S.aggregate_seeds(_rows()[:2])  # one seed: no spread
    assert math.isnan(one[0].spread["psnr"])


def test_differences_are_paired_by_seed_and_direction_aware():
    diffs = {d.metric: d for d in S.seed_differences(_rows(), ["psnr", "gmsd", "edge_psnr"])}
    assert "edge_psnr" not in diffs  # nan on both sides: nothing to compare
    d = diffs["psnr"]
    want = [sp - bp for bp, sp, _, _ in TABLE.values()]
    assert d.seeds == [1, 2, 3] and d.diffs == pytest.approx(want)
    assert (d.better, d.worse) == (1, 2) and d.mean == pytest.approx(statistics.fmean(want))
    from scipy.stats import ttest_ind

    sharp = [v[1] for v in TABLE.values()]
    base = [v[0] for v in TABLE.values()]
    assert d.p_value == pytest.approx(ttest_ind(sharp, base, equal_var=False).pvalue)
    # The 95 % interval of mean(sharp) - mean(base), Welch's, written out by hand.
    va, vb = statistics.variance(sharp) / 3, statistics.variance(base) / 3
    dof = (va + vb) ** 2 / (va**2 / 2 + vb**2 / 2)
    from scipy.stats import t

    half = t.ppf(0.975, dof) * math.sqrt(va + vb)
    mean = statistics.fmean(sharp) - statistics.fmean(base)
    assert (d.ci_low, d.ci_high) == pytest.approx((mean - half, mean + half))
    assert d.ci_low < 0 < d.ci_high  # these three seeds do not tell the methods apart
    g = diffs["gmsd"]
    assert (g.better, g.worse) == (3, 0) and g.mean < 0  # lower GMSD is better
    # A seed without its baseline is left out, not paired with another seed's.
    rows = [r for r in _rows() if not (r.is_baseline and r.seed == 2)]
    assert S.seed_differences(rows, ["psnr"])[0].seeds == [1, 3]


def test_cells_tables_and_verdicts():
    diffs = S.seed_differences(_rows(), [k for k, _ in R.COLUMNS])
    cell = S.difference_cell(next(d for d in diffs if d.metric == "psnr"))
    assert cell.startswith("−0.31 ± 0.38 [−") and cell.endswith("] (1/3)")
    table = S.difference_table(diffs, R.COLUMNS).splitlines()
    assert table[0].startswith("| Dataset | Method − 3DGS | Iter | Seeds | PSNR↑")
    assert len(table) == 3 and "| 3 |" in table[2]
    said = R.verdicts(_rows())
    assert len(said) == 2  # the signs over seeds, then the verdict from the intervals
    s = said[0]
    assert "over 3 seeds" in s and "better on every seed: GMSD −0.0167" in s
    assert "PSNR (1 better, 2 worse)" in s and "worse on every seed: none" in s
    # The plain verdict from the intervals: 3 seeds with PSNR changing sign cannot tell.
    by_ci = next(v for v in said if "95 % intervals" in v)
    assert "not distinguishable: PSNR" in by_ci
    d = next(d for d in diffs if d.metric == "psnr")
    assert S.interval_verdict(d) == "not distinguishable"
    sure = dataclasses.replace(d, ci_low=0.1, ci_high=0.5)
    assert S.interval_verdict(sure) == "better"
    lower_better = dataclasses.replace(d, metric="gmsd", ci_low=0.01, ci_high=0.02)
    assert S.interval_verdict(lower_better) == "worse"  # GMSD up is worse
    md = R.markdown_table(_rows()).splitlines()
    assert "| Seeds |" in md[0] and len(md) == 4  # header, rule, one row per method
    base_line = next(line for line in md if "| 3DGS |" in line)
    assert "**26.04** ± 0.12" in base_line  # bold by the mean, std after it


def test_single_seed_report_is_unchanged():
    rows = _rows()[:2]
    assert not S.is_multi_seed(rows)
    md = R.markdown_table(rows).splitlines()
    assert "Seeds" not in md[0] and "±" not in "\n".join(md)
    assert "better on" in R.verdicts(rows)[0] and "seeds" not in R.verdicts(rows)[0]


def test_write_report_with_seeds(tmp_path):
    gt = tmp_path / "gt.png"
    Image.fromarray(np.full((24, 32, 3), 128, np.uint8)).save(gt)
    rep = R.Report("seeds", _rows(tmp_path), ground_truth={"town": {"a.png": gt}})
    html_path = R.write_report(rep, tmp_path / "report")
    out = tmp_path / "report"
    with open(out / "differences.csv") as f:
        recs = list(csv.DictReader(f))
    psnr = next(r for r in recs if r["metric"] == "psnr")
    assert psnr["better_seeds"] == "1" and psnr["worse_seeds"] == "2" and psnr["n_seeds"] == "3"
    assert float(psnr["min_diff"]) == pytest.approx(25.38 - 25.93)
    data = json.loads((out / "results.json").read_text())
    assert data["seeds"] == [1, 2, 3] and len(data["results"]) == 6
    assert {r["seed"] for r in data["results"]} == {1, 2, 3}
    md = (out / "report.md").read_text()
    assert "over 3 seeds (1, 2, 3)" in md and "paired by seed" in md
    assert md.count("### seed ") == 3
    # Figures: one panel per method (the lowest seed's renders), not one per run.
    (fig,) = (out / "figures").glob("*.png")
    assert np.asarray(Image.open(fig)).shape[1] < 4 * 40
    text = html_path.read_text()
    assert "paired by seed" in text and "(1/3)" in text and "seed 3" in text


def test_paired_interval_is_students_on_the_differences():
    from scipy.stats import ttest_rel

    a, b = [1.0, 2.5, 2.0, 4.0], [0.5, 1.0, 1.8, 2.0]
    m, lo, hi = S.paired([x - y for x, y in zip(a, b, strict=True)])
    ci = ttest_rel(a, b).confidence_interval(0.95)
    assert m == pytest.approx(statistics.fmean(a) - statistics.fmean(b))
    assert (lo, hi) == (pytest.approx(ci.low), pytest.approx(ci.high))
    m, lo, hi = S.paired([0.5])
    assert m == 0.5 and math.isnan(lo) and math.isnan(hi)
    assert math.isnan(S.paired([])[0])


def test_correlation_needs_three_pairs_and_spread():
    assert S.correlation([1.0, 2.0, 3.0], [2.0, 4.0, 6.1]) == pytest.approx(1.0, abs=1e-3)
    assert S.correlation([1.0, 2.0, 3.0], [3.0, 2.0, 1.0]) == pytest.approx(-1.0)
    assert math.isnan(S.correlation([1.0, 2.0], [1.0, 2.0]))  # two pairs
    assert math.isnan(S.correlation([1.0, 1.0, 1.0], [1.0, 2.0, 3.0]))  # no spread


def test_sd_interval_is_the_chi_square_interval_of_the_sd():
    vals = [20.0, 20.5, 21.0, 19.5, 20.2]
    s, lo, hi = S.sd_interval(vals)
    assert s == pytest.approx(statistics.stdev(vals))
    # (n - 1) s^2 / sigma^2 ~ chi2(4): its 2.5 % and 97.5 % points are 0.4844 and 11.1433
    assert lo == pytest.approx(s * math.sqrt(4 / 11.1433), rel=1e-4)
    assert hi == pytest.approx(s * math.sqrt(4 / 0.48442), rel=1e-4)
    wider = S.sd_interval(vals, level=0.99)
    assert wider[1] < lo and wider[2] > hi
    assert all(math.isnan(x) for x in S.sd_interval([1.0]))
