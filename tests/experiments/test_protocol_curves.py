"""benchmarks/protocol.py's training curves: stored per run, compared per phase over seeds."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from tests.conftest import load_benchmark


@pytest.fixture(scope="module")
def protocol():
    return load_benchmark("protocol")


def _log(run: Path, rows: list[dict], torn: bool = False) -> None:
    run.mkdir(parents=True, exist_ok=True)
    text = "".join(json.dumps(r) + "\n" for r in rows)
    (run / "metrics.jsonl").write_text(text + ('{"step": 9' if torn else ""))


def test_train_curve_bins_logged_steps(protocol, tmp_path):
    # steps 10..200 every 10; l1 = step, edge only on even tens
    rows = [{"step": s, "l1": float(s), **({"edge": 1.0} if s % 20 == 0 else {})}
            for s in range(10, 210, 10)]  # fmt: skip
    _log(tmp_path / "r", rows, torn=True)  # a torn last line is skipped
    c = protocol.train_curve(tmp_path / "r", iteration=150, window=50)
    assert c["window"] == 50
    # (0, 50]: 10..50 -> 30; (50, 100]: 60..100 -> 80; (100, 150]: 110..150 -> 130
    assert c["l1"] == [30.0, 80.0, 130.0]
    assert c["edge"] == [1.0, 1.0, 1.0]
    assert protocol.train_curve(tmp_path / "none", iteration=150) is None


def test_train_curve_gap_is_none(protocol, tmp_path):
    _log(tmp_path / "r", [{"step": 10, "l1": 1.0}, {"step": 160, "l1": 3.0}])
    c = protocol.train_curve(tmp_path / "r", iteration=200, window=50)
    assert c["l1"] == [1.0, None, None, 3.0]
    assert "edge" not in c  # never logged (a 3DGS run)
    assert protocol._phase_l1(c, 0, 200) == 2.0
    assert protocol._phase_l1(c, 50, 150) is None


def test_paired_ci(protocol):
    m, lo, hi = protocol.paired_ci([1.0, 2.0, 3.0])
    # mean 2, sd 1, t(0.975, 2) = 4.3027 -> half width 4.3027 / sqrt(3)
    assert m == 2.0 and hi - m == pytest.approx(4.302653 / math.sqrt(3), rel=1e-5)
    assert m - lo == pytest.approx(hi - m)
    m, lo, hi = protocol.paired_ci([0.5])
    assert m == 0.5 and math.isnan(lo) and math.isnan(hi)


def _scored(method: str, seed: int, psnr: float) -> dict:
    return {"scene": "s", "config": "c", "method": method, "seed": seed, "iteration": 100,
            "mean": {"psnr": psnr}}  # fmt: skip


def test_paired_rows_set_welch_beside_the_paired_interval(protocol):
    from scipy.stats import ttest_ind, ttest_rel

    # B's seeds spread widely and A follows them, +0.1 dB each: the pairs are tightly
    # correlated, so the paired interval excludes zero and Welch's (independent sides) does not.
    b = [20.0, 22.0, 24.0, 26.0]
    a = [x + 0.1 + 0.01 * i for i, x in enumerate(b)]
    ra = [_scored("sharpsplat", s + 1, v) for s, v in enumerate(a)]
    rb = [_scored("3dgs", s + 1, v) for s, v in enumerate(b)]
    check: list = []
    rows = protocol.paired_rows(ra + [_scored("sharpsplat", 9, 99.0)], rb, "| s | 100 | x |", check)
    assert len(rows) == 1  # only PSNR is scored; seed 9 has no partner
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    assert cells[3] == "4" and cells[4] == "PSNR" and cells[7] == "better"
    ci = ttest_rel(a, b).confidence_interval()
    assert cells[6] == f"[{ci.low:+.4g}, {ci.high:+.4g}]"
    w = ttest_ind(a, b, equal_var=False).confidence_interval()
    assert cells[8] == f"[{w.low:+.4g}, {w.high:+.4g}] not distinguishable"
    assert (
        len(check) == 1 and check[0][0] > 0.99 and check[0][1:] == ("better", "not distinguishable")
    )
    # Uncorrelated pairs with a clear shift: both tests agree, and the Welch cell has no verdict.
    b2, a2 = [20.0, 20.2, 19.9, 20.1], [21.1, 20.9, 21.2, 21.0]
    rows = protocol.paired_rows([_scored("sharpsplat", s + 1, v) for s, v in enumerate(a2)],
                                [_scored("3dgs", s + 1, v) for s, v in enumerate(b2)], "|")  # fmt: skip
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    assert cells[-2] == "better" and not cells[-1].endswith(("better", "worse", "distinguishable"))
    assert protocol.paired_rows(ra[:1], rb, "|") == []  # one pair: no row


def test_pairing_check_summarises_correlations_and_disagreements(protocol):
    check = [(0.9, "better", "not distinguishable"), (-0.5, "worse", "worse"),
             (0.1, "not distinguishable", "not distinguishable"), (math.nan, "better", "better")]  # fmt: skip
    (line,) = protocol.pairing_check(check)
    assert "3 comparison-metric cells" in line and "median +0.10" in line
    assert "differ on 1 of 4 rows" in line
    assert protocol.pairing_check([(math.nan, "better", "better")]) == []


def _rec(method: str, seed: int, l1: list[float]) -> dict:
    return {"scene": "s", "config": "c", "method": method, "seed": seed, "iteration": 100,
            "train_curve": {"window": 50, "l1": l1}}  # fmt: skip


def test_curve_table_pairs_seeds(protocol):
    groups = {
        ("s", "c", "3dgs", "100"): [_rec("3dgs", 1, [1.0, 2.0]), _rec("3dgs", 2, [1.0, 2.0])],
        # seed 1: +10 % then -50 %; seed 2: +30 % then -50 %; seed 3 has no baseline
        ("s", "c", "sharpsplat", "100"): [
            _rec("sharpsplat", 1, [1.1, 1.0]),
            _rec("sharpsplat", 2, [1.3, 1.0]),
            _rec("sharpsplat", 3, [9.0, 9.0]),
        ],
    }
    order = sorted(groups)
    old = protocol.CURVE_PHASES
    protocol.CURVE_PHASES = (0, 50, 100)
    try:
        lines = protocol.curve_table(groups, order)
    finally:
        protocol.CURVE_PHASES = old
    row = [ln for ln in lines if ln.startswith("| s | 100 | c/sharpsplat")]
    assert len(row) == 1
    cells = [x.strip() for x in row[0].strip("|").split("|")]
    assert cells[3] == "2"  # seeds paired
    assert cells[4].startswith("+20.00 [") and cells[5] == "-50.00 [-50.00, -50.00]"
    assert any("0–50 | 50–100" in ln for ln in lines)
    # one pair: no interval, shown as "–"
    one = {k: v[:1] for k, v in groups.items()}
    protocol.CURVE_PHASES = (0, 50, 100)
    try:
        row = [ln for ln in protocol.curve_table(one, order) if ln.startswith("| s | 100 |")]
    finally:
        protocol.CURVE_PHASES = old
    assert row == ["| s | 100 | c/sharpsplat − c/3dgs | 1 | +10.00 – | -50.00 – |"]
    # nothing to pair: no table
    assert (
        protocol.curve_table({k: v for k, v in groups.items() if k[2] == "3dgs"}, order[:1]) == []
    )


def test_crop_figure_shows_the_same_edges_for_each_method(protocol, tmp_path, monkeypatch):
    import numpy as np
    from PIL import Image

    from sharpsplat.cli import main
    from sharpsplat.edges.cache import EdgeCache
    from sharpsplat.scene import load_scene

    town = tmp_path / "town"
    args = ["town", str(town), "--views", "12", "--width", "64", "--height", "48", "--quiet"]
    assert main([*args, "--workers", "1"]) == 0
    cache = tmp_path / "edges"
    from sharpsplat.edges.cache import build_cache
    from sharpsplat.edges.sources import make_mask_source

    # as the protocol builds it: every view, held-out ones included
    build_cache(load_scene(town).views, make_mask_source("scene"), cache, progress=False)
    monkeypatch.setattr(protocol, "SCENES", {"tiny": {"downscale": 1}})
    monkeypatch.setattr(protocol, "scene_dir", lambda name: town)
    monkeypatch.setattr(protocol, "edge_cache", lambda name, data: cache)
    monkeypatch.setattr(protocol, "RESULTS", tmp_path / "results")
    roots = [tmp_path / "empty", tmp_path / "runs"]  # searched in order
    for method, lam in (("3dgs", "0"), ("sharpsplat", "0.01")):
        run = roots[1] / "tiny" / "nearcam" / method / "it30_seed1"
        argv = ["train", str(town), "--out", str(run), "--iterations", "30", "--eval-at", "30",
                "--lambda-edge", lam, "--seed", "1", "--no-progress"]  # fmt: skip
        if lam != "0":
            argv += ["--edges", str(cache)]
        assert main(argv) == 0
    scene = load_scene(town)
    best = max(scene.test, key=lambda v: float(EdgeCache.open(cache).load(v.name).sum()))
    protocol._write_json(
        protocol.result_path("tiny", "nearcam", "3dgs", 30, 1),
        {"per_view": {best.name: {"psnr": 12.345, "edge_psnr": 6.789}}},
    )
    out = tmp_path / "fig.png"
    path, names = protocol.crop_figure("tiny", "nearcam", ["3dgs", "sharpsplat"], 1, 30, 30,
                                       roots, out, views=2)  # fmt: skip
    assert path == out and names[0] == best.name and len(names) == 2
    fig = np.asarray(Image.open(out).convert("RGB"))
    # two views stacked, each: labels, the whole image, two crops; three columns
    assert fig.shape[0] > 2 * (48 + 2 * 64) and fig.shape[1] >= 3 * 64
    col = fig.shape[1] // 3
    photo, a, b = (fig[:, i * col : (i + 1) * col] for i in range(3))
    assert not np.array_equal(photo, a) and not np.array_equal(a, b)  # renders, not copies
    with pytest.raises(SystemExit, match=r"no run folder for sharpsplat-building \(seed 1\)"):
        protocol.crop_figure("tiny", "nearcam", ["3dgs", "sharpsplat-building"], 1, 30, 30,
                             roots, out)  # fmt: skip


def test_mechanism_figure_pairs_seeds(protocol, tmp_path, monkeypatch):
    import numpy as np
    from PIL import Image

    monkeypatch.setattr(protocol, "RESULTS", tmp_path / "results")
    for method, seeds, tr in (("3dgs", (1, 2, 3), 0.05), ("sharpsplat", (1, 2), 0.04)):
        for seed in seeds:
            rec = {"scene": "tiny", "config": "nearcam", "method": method, "seed": seed,
                   "iterations": 30, "iteration": 30, "train_edge_loss": tr + 0.001 * seed,
                   "mean": {"edge_loss": tr + 0.002, "psnr": 20.0}}  # fmt: skip
            protocol._write_json(protocol.result_path("tiny", "nearcam", method, 30, seed), rec)
    out = protocol.mechanism_figure([("tiny", "nearcam", "sharpsplat")], 30, tmp_path / "m.png")
    img = np.asarray(Image.open(out).convert("RGB")).astype(int)
    red = (abs(img[..., 0] - 214) < 25) & (img[..., 1] < 80) & (img[..., 2] < 80)
    assert red.sum() > 20  # the edge-term runs are drawn (two seeds, two panels)
    with pytest.raises(SystemExit, match="no seed has both"):
        protocol.mechanism_figure([("tiny", "nearcam", "sharpsplat-building")], 30, out)


def test_sweep_figure_draws_each_lambda(protocol, tmp_path, monkeypatch):
    import numpy as np
    from PIL import Image

    monkeypatch.setattr(protocol, "RESULTS", tmp_path / "results")
    for method, lam in (("3dgs", 0.0), ("sharpsplat-l0.001", 0.001), ("sharpsplat-l0.1", 0.1)):
        for seed in (1, 2, 3):
            m = {"psnr": 20 + 10 * lam + 0.01 * seed, "edge_psnr": 15 + 0.02 * seed - 5 * lam,
                 "edge_loss": 0.05 - lam / 10}  # fmt: skip
            rec = {"scene": "tiny", "config": "nearcam", "method": method, "seed": seed,
                   "iterations": 30, "iteration": 30, "lambda_edge": lam, "mean": m}  # fmt: skip
            protocol._write_json(protocol.result_path("tiny", "nearcam", method, 30, seed), rec)
    out = protocol.sweep_figure("tiny", "nearcam", 30, tmp_path / "s.png")
    img = np.asarray(Image.open(out).convert("RGB")).astype(int)
    red = (abs(img[..., 0] - 214) < 25) & (img[..., 1] < 80) & (img[..., 2] < 80)
    cols = np.nonzero(red.any(axis=0))[0]
    assert cols.size and cols.max() - cols.min() > img.shape[1] // 2  # points in every panel
    with pytest.raises(SystemExit, match="no sweep method"):
        protocol.sweep_figure("tiny", "inria", 30, out)


def test_report_compares_methods_budgets_and_names_the_mask_source(protocol, tmp_path, monkeypatch):
    monkeypatch.setattr(protocol, "RESULTS", tmp_path / "results")
    for method, its, base in (
        ("3dgs", 2000, 20.0),
        ("sharpsplat", 2000, 21.0),
        ("3dgs", 7000, 19.0),
        ("3dgs", 15000, 19.5),
    ):
        for seed in (1, 2, 3):
            m = {"psnr": base + 0.01 * seed, "ssim": 0.8, "lpips": 0.2, "edge_psnr": 18.0}
            rec = {"scene": "town96", "config": "nearcam", "method": method, "seed": seed,
                   "iterations": its, "iteration": its, "mean": m, "num_gaussians": 10,
                   "train_wall_s": 1.0, "per_view": {"a": {"psnr": base}}}  # fmt: skip
            protocol._write_json(protocol.result_path("town96", "nearcam", method, its, seed), rec)
    text = protocol.report("town96")
    assert "town96 scene (the town's exact building masks)" in text
    method = [
        ln for ln in text.splitlines() if "nearcam/sharpsplat − nearcam/3dgs | 3/3 | PSNR" in ln
    ]
    assert len(method) == 1 and method[0].endswith("| better |") and "+1" in method[0]
    budget = [
        ln for ln in text.splitlines() if "nearcam/3dgs 7000 − 2000 iterations | 3/3 | PSNR" in ln
    ]
    assert len(budget) == 1 and budget[0].endswith("| worse |")
    # the paper's 15K against its 7K (better here) and against 2000 (worse)
    longer = {
        ref: [ln for ln in text.splitlines()
              if f"nearcam/3dgs 15000 − {ref} iterations | 3/3 | PSNR" in ln]
        for ref in (2000, 7000)
    }  # fmt: skip
    assert len(longer[7000]) == 1 and longer[7000][0].endswith("| better |")
    assert len(longer[2000]) == 1 and longer[2000][0].endswith("| worse |")


def test_report_marks_undefined_spreads_and_intervals(protocol, tmp_path, monkeypatch):
    """One run of a kind: its sd and its intervals are undefined, shown as "–" (not "nan")."""
    monkeypatch.setattr(protocol, "RESULTS", tmp_path / "results")
    for method, seeds in (("3dgs", (1, 2, 3)), ("sharpsplat", (1,))):
        for seed in seeds:
            m = {"psnr": 20.0 + 0.1 * seed, "ssim": 0.8, "lpips": 0.2, "edge_psnr": 18.0,
                 "edge_loss": 0.05}  # fmt: skip
            rec = {"scene": "town96", "config": "nearcam", "method": method, "seed": seed,
                   "iterations": 2000, "iteration": 2000, "mean": m, "num_gaussians": 10,
                   "train_wall_s": 1.0, "per_view": {"a": {"psnr": 20.0}},
                   "train_edge_loss": 0.04}  # fmt: skip
            protocol._write_json(protocol.result_path("town96", "nearcam", method, 2000, seed), rec)
    lines = protocol.report("town96").splitlines()
    assert "nan" not in "\n".join(lines)
    mech = [ln for ln in lines if ln.startswith("| town96 | nearcam | sharpsplat | 2000 | 0.0400")]
    assert mech == ["| town96 | nearcam | sharpsplat | 2000 | 0.0400 ± – (1) | 0.0500 ± – (1) |"]
    one = [ln for ln in lines if ln.startswith("| town96 | nearcam | sharpsplat | 2000 | 1 |")]
    assert len(one) == 1 and one[0].split(" | ")[6] == "–"
    three = [ln for ln in lines if ln.startswith("| town96 | nearcam | 3dgs | 2000 | 3 |")]
    # the results table's row, then the stability table's (sd with its interval)
    assert len(three) == 2 and three[0].split(" | ")[6] == "0.10"
    assert three[1].split(" | ")[5].startswith("0.10 [")
    diff = [ln for ln in lines if "nearcam/sharpsplat − nearcam/3dgs | 1/3 | PSNR" in ln]
    assert len(diff) == 1 and diff[0].endswith("| -0.1 | – | not distinguishable |")


def test_report_flags_results_from_different_preparations(protocol, tmp_path, monkeypatch):
    monkeypatch.setattr(protocol, "RESULTS", tmp_path / "results")

    def write(seed, sha):
        m = {"psnr": 20.0 + seed, "ssim": 0.8, "lpips": 0.2, "edge_psnr": 18.0}
        rec = {"scene": "fountain-P11", "config": "nearcam", "method": "3dgs", "seed": seed,
               "iterations": 2000, "iteration": 2000, "mean": m, "num_gaussians": 10,
               "train_wall_s": 1.0, "per_view": {"a": {"psnr": 20.0}},
               **({"scene_sha": sha} if sha else {})}  # fmt: skip
        protocol._write_json(
            protocol.result_path("fountain-P11", "nearcam", "3dgs", 2000, seed), rec
        )

    write(1, None)
    write(2, "aaaa")
    text = protocol.report("fountain-P11")
    assert "- fountain-P11: 1 results stored before the scene fingerprint was recorded; 1 from " \
           "scene aaaa" in text  # fmt: skip
    write(3, "bbbb")
    text = protocol.report("fountain-P11")
    assert "- fountain-P11: results from 2 different preparations of the scene" in text
    assert "aaaa (1), bbbb (1)" in text
    write(1, "aaaa")
    write(3, "aaaa")
    assert "Reconstructions:" not in protocol.report("fountain-P11")


def test_report_pairs_seeds_on_one_reconstruction(protocol, tmp_path, monkeypatch):
    """Seeds that spread by dB with a constant +0.1 dB between methods: Welch cannot tell, the
    pairs can; a seed whose two runs trained on different reconstructions is not a pair."""
    monkeypatch.setattr(protocol, "RESULTS", tmp_path / "results")
    spread = {1: 20.0, 2: 22.0, 3: 21.0, 4: 23.5}
    for method, delta in (("3dgs", 0.0), ("sharpsplat", 0.1)):
        for seed, base in spread.items():
            sha = "bbbb" if (seed == 4 and method == "sharpsplat") else "aaaa"
            m = {"psnr": base + delta + 0.001 * seed, "ssim": 0.8, "lpips": 0.2,
                 "edge_psnr": 18.0}  # fmt: skip
            rec = {"scene": "town96", "config": "nearcam", "method": method, "seed": seed,
                   "iterations": 2000, "iteration": 2000, "mean": m, "num_gaussians": 10,
                   "train_wall_s": 1.0, "per_view": {"a": {"psnr": base}}, "scene_sha": sha}  # fmt: skip
            protocol._write_json(protocol.result_path("town96", "nearcam", method, 2000, seed), rec)
    lines = protocol.report("town96").splitlines()
    name = "| town96 | 2000 | nearcam/sharpsplat − nearcam/3dgs |"
    welch = [ln for ln in lines if ln.startswith(name + " 4/4 | PSNR |")]
    pair = [ln for ln in lines if ln.startswith(name + " 3 | PSNR |")]  # seed 4 left out
    assert len(welch) == 1 and welch[0].endswith("| not distinguishable |")
    assert len(pair) == 1 and "| +0.1 |" in pair[0]
    # the paired verdict, then Welch's interval on the same three pairs, which disagrees
    assert pair[0].endswith("| better | [-2.168, +2.368] not distinguishable |")
    assert not [ln for ln in lines if ln.startswith(name + " 3 | SSIM |") and "better" in ln]


def test_sweep_uses_only_the_sweeps_reconstruction(protocol, tmp_path, monkeypatch):
    monkeypatch.setattr(protocol, "RESULTS", tmp_path / "results")
    runs = [("3dgs", 1, "aaaa"), ("3dgs", 6, "bbbb"), ("3dgs", 7, "bbbb"), ("sharpsplat", 1, "aaaa"),
            ("sharpsplat", 6, "bbbb"), ("sharpsplat-l0.1", 6, "bbbb"), ("sharpsplat-l0.1", 7, "bbbb")]  # fmt: skip
    for method, seed, sha in runs:
        rec = {"scene": "tiny", "config": "nearcam", "method": method, "seed": seed, "iterations": 30,
               "iteration": 30, "scene_sha": sha, "mean": {"psnr": 20.0}}  # fmt: skip
        protocol._write_json(protocol.result_path("tiny", "nearcam", method, 30, seed), rec)
    sha, by_method = protocol.sweep_runs("tiny", "nearcam", 30)
    assert sha == "bbbb"
    assert {m: sorted(s) for m, s in by_method.items()} == {
        "3dgs": [6, 7], "sharpsplat": [6], "sharpsplat-l0.1": [6, 7]}  # fmt: skip
    # a sweep over two reconstructions limits nothing (the figure's title then names none)
    rec = {**rec, "seed": 1, "scene_sha": "aaaa"}
    protocol._write_json(protocol.result_path("tiny", "nearcam", "sharpsplat-l0.1", 30, 1), rec)
    sha, by_method = protocol.sweep_runs("tiny", "nearcam", 30)
    assert sha is None and sorted(by_method["3dgs"]) == [1, 6, 7]


def test_seeds_for_half_width_is_the_fewest_that_reach_it(protocol):
    from scipy.stats import t

    def half(sa, sb, n):
        v = sa * sa + sb * sb
        df = (n - 1) * v * v / (sa**4 + sb**4)
        return t.ppf(0.975, df) * math.sqrt(v / n)

    for sa, sb, h in ((0.7, 0.5, 0.1), (0.05, 0.07, 0.1), (1.0, 0.0, 0.3), (0.3, 0.3, 0.46)):
        n = protocol.seeds_for_half_width(sa, sb, h)
        assert half(sa, sb, n) <= h and (n == 2 or half(sa, sb, n - 1) > h)
    # the normal approximation would say 2 * (1.96 * 0.07 / 0.1)^2 = 3.8; t asks for more
    assert protocol.seeds_for_half_width(0.07, 0.07, 0.1) == 6
    assert protocol.seeds_for_half_width(0.0, 0.0, 0.1) == 2
    assert protocol.seeds_for_half_width(1.0, 1.0, 0.0, most=50) == 50


def test_resolution_rows_compare_each_method_with_its_3dgs(protocol):
    def runs(psnrs):
        return [
            {"seed": i + 1, "mean": {"psnr": v, "edge_psnr": v - 1.0}} for i, v in enumerate(psnrs)
        ]

    groups = {
        ("s", "c", "3dgs", "7000"): runs([20.0, 20.2, 20.4]),
        ("s", "c", "sharpsplat", "7000"): runs([20.1, 20.5, 20.9]),
        ("s", "c", "sharpsplat", "2000"): runs([20.0, 20.1]),  # no 3DGS at 2000
    }
    lines = protocol.resolution(groups, sorted(groups))
    rows = [ln for ln in lines if ln.startswith("| s | c | sharpsplat |")]
    assert len(rows) == 2  # PSNR and edge PSNR at 7000 only
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    assert cells[3:7] == ["7000", "PSNR", "3/3", "0.40 / 0.20"]
    assert int(cells[8]) == protocol.seeds_for_half_width(0.4, 0.2, protocol.PAPER_GAIN_DB)
    assert protocol.resolution({("s", "c", "3dgs", "7000"): groups[("s", "c", "3dgs", "7000")]},
                               [("s", "c", "3dgs", "7000")]) == []  # fmt: skip


def test_goal_rows_check_each_default_variant_against_its_3dgs(protocol):
    def runs(edge, gmsd, psnr):
        return [{"seed": i + 1, "mean": {"edge_psnr": e, "gmsd": g, "psnr": p, "ssim": 0.9,
                                         "lpips": 0.1}}
                for i, (e, g, p) in enumerate(zip(edge, gmsd, psnr, strict=True))]  # fmt: skip

    base = runs([20.0, 20.1, 19.9], [0.10, 0.11, 0.09], [25.0, 25.1, 24.9])
    groups = {
        ("s", "c", "3dgs", "7000"): base,
        # +0.6 dB edge PSNR, GMSD lower, PSNR the same: the goal is met
        ("s", "c", "sharpsplat", "7000"): runs([20.6, 20.7, 20.5], [0.05, 0.06, 0.04],
                                               [25.0, 25.1, 24.9]),
        # a large edge gain bought with PSNR: not met, and says why
        ("s", "c", "sharpsplat-building", "7000"): runs([21.0, 21.1, 20.9], [0.05, 0.06, 0.04],
                                                        [24.0, 24.1, 23.9]),
        # resolved but below the 10 % MSE bar
        ("s", "c", "sharpsplat-edgedens", "7000"): runs([20.3, 20.4, 20.2], [0.05, 0.06, 0.04],
                                                        [25.0, 25.1, 24.9]),
        ("s", "c", "sharpsplat-l0.1", "7000"): runs([22.0] * 3, [0.0] * 3, [25.0] * 3),  # a sweep
        ("s", "c", "sharpsplat", "2000/7000"): base,  # part-way: not a budget of its own
        ("t", "c", "sharpsplat", "7000"): base,  # no 3DGS to compare with
    }  # fmt: skip
    lines = protocol.goal_rows(groups, sorted(groups))
    rows = {ln.split("|")[3].strip(): ln for ln in lines if ln.startswith("| s |")}
    assert set(rows) == {"sharpsplat", "sharpsplat-building", "sharpsplat-edgedens"}
    assert rows["sharpsplat"].rstrip().endswith("| none | met |") and "+0.600" in rows["sharpsplat"]
    assert rows["sharpsplat-building"].rstrip().endswith("| PSNR | not met: PSNR worse |")
    assert "not met: edge PSNR +0.30 < +0.46 dB |" in rows["sharpsplat-edgedens"]
    assert lines[-1] == "Per scene: s met by c/sharpsplat @ 7000"
    assert protocol.GOAL_EDGE_DB == pytest.approx(0.4576, abs=1e-4)
    # not better: the interval reaches zero
    flat = {("s", "c", "3dgs", "7000"): base, ("s", "c", "sharpsplat", "7000"): base}
    lines = protocol.goal_rows(flat, sorted(flat))
    assert "not met: edge PSNR not better; GMSD not better" in lines[-3]
    assert lines[-1] == "Per scene: s not met (1 comparison)"
    assert (
        protocol.goal_rows({("s", "c", "3dgs", "7000"): base}, [("s", "c", "3dgs", "7000")]) == []
    )


def test_headline_rows_give_each_scenes_budgets_on_its_engine(protocol):
    def runs(psnrs, loss):
        return [{"seed": i + 1, "num_gaussians": 1, "train_wall_s": 1.0,
                 "per_view": {"a": {"psnr": p}},
                 "mean": {"psnr": p, "edge_psnr": p - 2.0, "edge_loss": loss}}
                for i, p in enumerate(psnrs)]  # fmt: skip

    groups = {
        ("town96", "nearcam-far", "3dgs", "2000"): runs([29.0, 29.1, 28.9], 0.05),
        ("town96", "nearcam-far", "sharpsplat", "2000"): runs([29.5, 29.6, 29.4], 0.04),
        ("town96", "nearcam-far", "sharpsplat", "2000/7000"): runs([29.5], 0.04),  # part-way
        ("town96", "nearcam", "sharpsplat", "2000"): runs([20.0, 20.1], 0.04),  # not its engine
        ("sheffield", "nearcam", "3dgs", "7000"): runs([30.2], 0.04),
        ("sheffield", "nearcam", "sharpsplat", "7000"): runs([30.19], 0.03),
        ("entry-P10", "nearcam", "3dgs", "7000"): runs([22.0, 22.1], 0.04),  # no SharpSplat
    }  # fmt: skip
    lines = protocol.headline_rows(groups)
    rows = [ln for ln in lines if ln.startswith("| ")][1:]  # past the header
    assert len(rows) == 2
    town = [c.strip() for c in rows[0].strip("|").split("|")]
    assert town[:6] == ["town96", "nearcam-far", "2000", "3/3", "29.00 ± 0.10", "29.50 ± 0.10"]
    assert town[6].startswith("+0.50 [+0.") and town[6].endswith("better")
    assert town[7].startswith("+0.50 [") and town[8] == "-20 %"
    flight = [c.strip() for c in rows[1].strip("|").split("|")]
    assert flight[3:7] == ["1/1", "30.20", "30.19", "-0.01 one run on a side"]
    assert (
        protocol.headline_rows({("town96", "nearcam-far", "3dgs", "2000"): runs([1.0], 0.1)}) == []
    )


def test_report_glance_is_the_two_tables(protocol, tmp_path, monkeypatch):
    monkeypatch.setattr(protocol, "RESULTS", tmp_path / "results")
    for method, base in (("3dgs", 29.0), ("sharpsplat", 29.1)):
        for seed in (1, 2):
            m = {"psnr": base + 0.01 * seed, "ssim": 0.9, "lpips": 0.1, "edge_psnr": base - 2,
                 "gmsd": 0.05}  # fmt: skip
            rec = {"scene": "town96", "config": "nearcam-far", "method": method, "seed": seed,
                   "iterations": 2000, "iteration": 2000, "mean": m, "num_gaussians": 10,
                   "train_wall_s": 1.0, "per_view": {"a": {"psnr": base}}}  # fmt: skip
            path = protocol.result_path("town96", "nearcam-far", method, 2000, seed)
            protocol._write_json(path, rec)
    text = protocol.report(None, glance=True)
    assert text.startswith("The paper's protocol at a glance")
    assert "| town96 | nearcam-far | 2000 | 2/2 |" in text
    assert "| town96 | nearcam-far | sharpsplat | 2000 | 2/2 |" in text  # the goal table's row
    assert "A − B" not in text and "Verdicts" not in text  # nothing of the full report


def test_write_glance_fills_both_blocks_and_refuses_a_file_without_one(protocol, tmp_path):
    start, end = protocol.GLANCE_MARKS
    docs = tmp_path / "evaluation.md"
    readme = tmp_path / "README.md"
    docs.write_text(f"intro\n{start}\nold tables\n{end}\nafter\n")
    readme.write_text(f"top\n{start}\n| old |\n{end}\nfindings\n")
    glance = ("The paper's protocol at a glance (...):\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n"
              "The goal (...):\n\n| g |\n|---|\n| 3 |\n\nPer scene: x not met")  # fmt: skip
    assert protocol.write_glance(glance, (docs, readme)) == [docs, readme]
    assert docs.read_text() == f"intro\n{start}\n{glance}\n{end}\nafter\n"
    assert readme.read_text() == f"top\n{start}\n| a | b |\n|---|---|\n| 1 | 2 |\n{end}\nfindings\n"
    before = docs.read_text()
    readme.write_text("no markers here\n")
    with pytest.raises(ValueError, match="README.md: no"):
        protocol.write_glance(glance.replace("| 1 | 2 |", "| 9 | 9 |"), (docs, readme))
    assert docs.read_text() == before  # nothing written when either file lacks its block


def test_stability_rows_read_the_sd_target_from_its_interval(protocol):
    def runs(psnrs, gap=1.0):
        return [{"seed": i + 1, "num_gaussians": 1, "train_wall_s": 1.0,
                 "per_view": {"a": {"psnr": p - gap}, "b": {"psnr": p + gap}},
                 "mean": {"psnr": p}} for i, p in enumerate(psnrs)]  # fmt: skip

    groups = {
        ("town96", "nearcam-far", "3dgs", "2000"): runs([29.0, 29.01, 29.02, 29.0, 29.01]),
        ("town96", "nearcam-far", "3dgs", "2000/7000"): runs([28.0, 28.5, 29.0]),  # part-way
        ("town96", "inria", "3dgs", "2000"): runs([27.0, 28.5, 26.2, 27.9, 27.0], gap=8.0),
        ("entry-P10", "nearcam", "3dgs", "2000"): runs([22.4, 22.9, 22.6, 22.8, 22.5]),
        ("fountain-P11", "nearcam", "3dgs", "7000"): runs([20.0, 20.9, 21.5, 20.2, 21.8]),
        ("sheffield", "nearcam", "3dgs", "7000"): runs([30.0, 31.0]),  # two runs: left out
        # two preparations: a row each (the jump between them is not seed noise)
        ("fountain-P11", "nearcam", "3dgs", "2000"): [
            {**r, "scene_sha": sha} for sha, ps in (("aaaa1111bb", [23.0, 23.1, 23.05]),
                                                    (None, [24.0, 24.05, 24.1]))
            for r in runs(ps)],
    }  # fmt: skip
    rows = protocol.stability_rows(groups, sorted(groups))
    body = [[c.strip() for c in r.strip("|").split("|")] for r in rows if r.startswith("| ") and
            not r.startswith("| scene")]  # fmt: skip
    by = {tuple(r[:4]): r[4:] for r in body}
    assert set(by) == {("town96", "nearcam-far", "3dgs", "2000"), ("town96", "inria", "3dgs", "2000"),
                       ("entry-P10", "nearcam", "3dgs", "2000"),
                       ("fountain-P11", "nearcam", "3dgs", "7000"),
                       ("fountain-P11", "nearcam (SfM aaaa1111)", "3dgs", "2000"),
                       ("fountain-P11", "nearcam (SfM unrecorded)", "3dgs", "2000")}  # fmt: skip
    assert by[("fountain-P11", "nearcam (SfM aaaa1111)", "3dgs", "2000")][:2] == [
        "3",
        "0.05 [0.03, 0.31]",
    ]
    assert by[("town96", "nearcam-far", "3dgs", "2000")][2:] == ["met", "1.0", "met"]
    entry = by[("entry-P10", "nearcam", "3dgs", "2000")]  # sd 0.21 <= 0.3, interval up to ~0.6
    assert entry[1].startswith("0.21 [") and entry[2] == "not resolved (sd ≤ 0.3)"
    assert (
        by[("fountain-P11", "nearcam", "3dgs", "7000")][2] == "not met"
    )  # sd 0.8: lower end > 0.3
    assert by[("town96", "inria", "3dgs", "2000")][3:] == ["8.0", "not met"]  # a veil
    assert protocol.stability_rows({}, []) == []


def test_goal_rows_compare_on_the_variants_reconstruction(protocol):
    def runs(psnrs, sha, first_seed=1):
        return [{"seed": first_seed + i, "num_gaussians": 1, "train_wall_s": 1.0,
                 "scene_sha": sha, "per_view": {"a": {"psnr": p}},
                 "mean": {"psnr": p, "edge_psnr": p, "gmsd": 0.1, "ssim": 0.8, "lpips": 0.2}}
                for i, p in enumerate(psnrs)]  # fmt: skip

    old, new = runs([22.6, 22.7, 22.8], None), runs([22.1, 22.2, 22.3], "abc", first_seed=6)
    variant = runs([22.3, 22.4, 22.5], "abc", first_seed=6)
    assert protocol.same_reconstruction(variant, old + new) == (new, True)
    assert protocol.same_reconstruction(variant, new) == (new, False)  # nothing to leave out
    assert protocol.same_reconstruction(variant + old, old + new) == (old + new, False)  # mixed
    assert protocol.same_reconstruction(variant, old + new[:1]) == (old + new[:1], False)  # 1 run
    groups = {("entry-P10", "nearcam", "3dgs", "2000"): old + new,
              ("entry-P10", "nearcam", "sharpsplat-edgedens", "2000"): variant}  # fmt: skip
    row = [r for r in protocol.goal_rows(groups, sorted(groups)) if r.startswith("| entry-P10")]
    cells = [c.strip() for c in row[0].strip("|").split("|")]
    assert cells[4] == "3/3 †" and cells[5].startswith("+0.200 [")  # against 22.2, not 22.45
