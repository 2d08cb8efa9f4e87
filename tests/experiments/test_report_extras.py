"""The experiment's extras: the comparison's edge cache reaches every evaluation, the report's
table of held-out L_edge and covisible metrics (seeds aggregated), crops on covisible pixels."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from PIL import Image

from sharpsplat.evaluate.evaluate import EvalResult
from sharpsplat.experiments import compare as C
from sharpsplat.experiments import report as R
from sharpsplat.experiments import runs


def _metrics(psnr: float, edge_loss: float | None = None, cov: float | None = None) -> dict:
    m = {"psnr": psnr, "ssim": 0.9, "lpips": 0.1, "edge_psnr": psnr - 3, "edge_ssim": 0.8}
    m.update({"edge_f1": 0.7, "edge_precision": 0.7, "edge_recall": 0.7, "gmsd": 0.1})
    if edge_loss is not None:
        m["edge_loss"] = edge_loss
    if cov is not None:
        m.update(
            covisible=cov, psnr_covisible=psnr + 1, ssim_covisible=0.95, edge_psnr_covisible=psnr
        )
    return m


def test_ensure_eval_passes_the_cache_and_redoes_old_evaluations(tmp_path, monkeypatch):
    run = tmp_path / "run"
    ply = run / "point_cloud" / "iteration_10" / "point_cloud.ply"
    ply.parent.mkdir(parents=True)
    ply.write_text("ply")
    calls = []

    def fake_eval(run, **kw):
        calls.append(kw)
        res = EvalResult([], _metrics(20.0, 0.05, 0.6))
        res.write(kw["out"])
        return res

    monkeypatch.setattr(runs, "evaluate_run", fake_eval)
    cc = C.CompareConfig(lpips=False)
    scene = SimpleNamespace(train=["a view"])
    cache = tmp_path / "edges"
    # An evaluation from before: no covisible metrics, no edge_loss -> redone, with the cache.
    EvalResult([], _metrics(20.0)).write(run / "eval" / "iteration_10")
    C.ensure_eval(run, 10, scene, cc, cache)
    assert len(calls) == 1 and calls[0]["edges"] == cache
    C.ensure_eval(run, 10, scene, cc, cache)  # now complete: reused
    assert len(calls) == 1


def _rows(tmp_path: Path) -> list[R.ReportRow]:
    rows = []
    for seed, (b, s) in {1: (0.050, 0.040), 2: (0.054, 0.042)}.items():
        rows.append(R.ReportRow("town", "3DGS", 0.0, 100, _metrics(25, b, 0.6), seed=seed))
        rows.append(
            R.ReportRow("town", "SharpSplat λ=0.01", 0.01, 100, _metrics(25, s, 0.7), seed=seed)
        )
    return rows


def test_extra_table_aggregates_seeds(tmp_path):
    header, body = R.extra_table_rows(_rows(tmp_path))
    assert header[:4] == ["Dataset", "Method", "Iter", "Seeds"] and header[-1] == "L_edge↓"
    assert "PSNR covis.↑" in header
    base = next(r for r in body if r[1] == "3DGS")
    assert base[3] == "2" and base[-1] == f"0.0520 ± {np.std([0.050, 0.054], ddof=1):.4f}"
    one = R.extra_table_rows([r for r in _rows(tmp_path) if r.seed == 1])[1]
    assert [r[-1] for r in one] == ["0.0500", "0.0400"]  # one seed: plain means, no Seeds
    # Rows without the keys (older evaluations): no table.
    plain = [R.ReportRow("town", "3DGS", 0.0, 100, _metrics(25))]
    assert R.extra_table(plain) == "" and R.extra_table_rows(plain) == ([], [])
    # Only the keys some row has: L_edge without covisibility.
    only = [R.ReportRow("town", "3DGS", 0.0, 100, _metrics(25, 0.05))]
    assert R.extra_table_rows(only)[0] == ["Dataset", "Method", "Iter", "L_edge↓"]


def test_report_shows_and_saves_the_extras(tmp_path):
    rep = R.Report("t", _rows(tmp_path))
    R.write_report(rep, tmp_path / "report")
    md = (tmp_path / "report" / "report.md").read_text()
    assert "## Held-out L_edge and covisible pixels" in md and "L_edge↓" in md
    assert "Held-out L_edge" in (tmp_path / "report" / "report.html").read_text()
    with open(tmp_path / "report" / "results.csv") as f:
        recs = list(csv.DictReader(f))
    assert {"edge_loss", "psnr_covisible", "covisible"} <= set(recs[0])
    data = json.loads((tmp_path / "report" / "results.json").read_text())
    assert all("edge_loss" in r for r in data["results"])
    # Rows mixing old and new evaluations still give one CSV (missing keys as nan).
    mixed = _rows(tmp_path) + [R.ReportRow("town", "3DGS", 0.0, 50, _metrics(22))]
    recs = R.results_records(mixed)
    assert len({tuple(r) for r in recs}) == 1 and math.isnan(recs[0]["edge_loss"])


def test_pick_crops_prefers_covisible_pixels():
    s = np.zeros((60, 80))
    s[40:44, 50:54] = 5.0  # the strongest edges, but not covisible
    s[5:8, 5:8] = 1.0
    prefer = np.zeros((60, 80), bool)
    prefer[:30, :30] = True
    (y, x), *_ = R.pick_crops(s, 10, 1, prefer=prefer)
    assert y <= 5 and y + 10 >= 8 and x <= 5 and x + 10 >= 8
    # A preferred region without any edge strength falls back to the whole image.
    (y, x), *_ = R.pick_crops(s, 10, 1, prefer=~prefer & (np.arange(80) < 40)[None])
    assert y <= 40 and x <= 50 and x + 10 >= 54


def _save(path: Path, img: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray((np.clip(img, 0, 1) * 255).astype(np.uint8)).save(path)
    return path


def test_figures_zoom_into_pixels_covisible_for_every_method(tmp_path, monkeypatch):
    h, w = 72, 96
    gt = np.full((h, w, 3), 0.8, np.float32)
    gt[10:30, 60:85] = 0.1  # strong window: not covisible for the SharpSplat run
    gt[45:60, 10:25] = 0.5  # weaker one, covisible for both
    gts = {"a.png": _save(tmp_path / "gt" / "a.png", gt)}
    rows = []
    for name, lam in (("base", 0.0), ("sharp", 0.01)):
        ev = tmp_path / name / "eval" / "iteration_100"
        _save(ev / "renders" / "a.png", gt)
        cov = np.ones((h, w))
        if name == "sharp":
            cov[:40, 50:] = 0
        _save(ev / "covisible" / "a.png", cov)
        method = "3DGS" if lam == 0 else "SharpSplat λ=0.01"
        rows.append(R.ReportRow("town", method, lam, 100, _metrics(25), ev / "renders"))
    rep = R.Report("t", rows, ground_truth={"town": gts})
    both = R.covisible_of(rows, "a", (h, w))
    assert both is not None and both.sum() == h * w - 40 * 46
    seen = []
    real = R.pick_crops

    def spy(strength, size, count=2, prefer=None):
        crops = real(strength, size, count, prefer=prefer)
        seen.append(crops)
        return crops

    monkeypatch.setattr(R, "pick_crops", spy)
    assert len(R.make_figures(rep, tmp_path / "out", crops_per_image=1)) == 1
    (y, x) = seen[-1][0]
    assert y >= 30 and x < 40  # the weaker, covisible window
    R.make_figures(rep, tmp_path / "out2", crops_per_image=1, prefer_covisible=False)
    (y, x) = seen[-1][0]
    assert y < 30 and x >= 50  # without the masks: the strongest window
