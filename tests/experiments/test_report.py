"""The report from synthetic inputs: tables, verdicts, CSV/JSON, curves, crops, one HTML file."""

from __future__ import annotations

import base64
import csv
import json
import math
import re
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.ndimage import gaussian_filter

from sharpsplat.experiments import report as R


def _facade(h: int = 72, w: int = 96) -> np.ndarray:
    img = np.full((h, w, 3), 0.8, np.float32)
    img[10:30, 60:85] = 0.1  # one strong dark window: the crops must find it
    img[50:60, 10:20] = 0.6  # a faint one
    return img


def _save(path: Path, img: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray((np.clip(img, 0, 1) * 255).astype(np.uint8)).save(path)
    return path


def _metrics(psnr: float, f1: float) -> dict[str, float]:
    return {
        "psnr": psnr,
        "ssim": 0.9,
        "lpips": 0.1,
        "edge_psnr": psnr - 3,
        "edge_ssim": 0.8,
        "edge_f1": f1,
        "edge_precision": f1,
        "edge_recall": f1,
        "gmsd": 0.1,
    }


def _inputs(tmp_path: Path) -> R.Report:
    gt = _facade()
    gts = {"a.png": _save(tmp_path / "gt" / "a.png", gt)}
    blurred = np.stack([gaussian_filter(gt[..., c], 2) for c in range(3)], -1)
    _save(tmp_path / "base" / "a.png", blurred)
    _save(tmp_path / "sharp" / "a.png", gt)
    rows = [
        R.ReportRow("town", "3DGS", 0.0, 100, _metrics(25.0, 0.5), tmp_path / "base"),
        R.ReportRow(
            "town", "SharpSplat λ=0.01", 0.01, 100, _metrics(24.5, 0.7), tmp_path / "sharp"
        ),
        R.ReportRow("town", "SharpSplat λ=0.1", 0.1, 100, _metrics(25.0, 0.7), tmp_path / "sharp"),
        R.ReportRow("town", "3DGS", 0.0, 50, _metrics(22.0, 0.4)),
    ]
    rows[0].per_image = [{"name": "a.png", **_metrics(25.0, 0.5)}]
    curves = {}
    for name in ("3DGS", "SharpSplat λ=0.01"):
        p = tmp_path / name / "metrics.jsonl"
        p.parent.mkdir(parents=True, exist_ok=True)
        lines = [
            json.dumps(
                {"step": s, "loss": 1 / s, "psnr": s / 10, "edge": 0.1, "num_gaussians": 100 + s}
            )
            for s in range(1, 101, 10)
        ]
        p.write_text("\n".join(lines) + "\n{broken")  # a cut-off last line is skipped
        curves[name] = p
    return R.Report(
        "test",
        rows,
        ground_truth={"town": gts},
        curves=curves,
        settings={"iterations": 100, "path": tmp_path},
    )


def test_markdown_table_shape_and_best_bold(tmp_path):
    md = R.markdown_table(_inputs(tmp_path).rows)
    lines = md.strip().splitlines()
    assert lines[0].startswith("| Dataset | Method | Iter | PSNR↑ | SSIM↑ | LPIPS↓")
    assert len(lines) == 2 + 4
    # At iteration 100 the best PSNR (25.00, a tie) is bold, 24.50 is not.
    row = next(line for line in lines if "λ=0.01" in line)
    assert "24.50" in row and "**24.50**" not in row and "**0.7000**" in row
    # A group with one row has nothing to bold.
    row50 = next(line for line in lines if "| 50 |" in line)
    assert "**" not in row50


def test_verdicts_say_where_sharpsplat_loses(tmp_path):
    said = R.verdicts(_inputs(tmp_path).rows)
    assert len(said) == 2
    v001 = next(s for s in said if "λ=0.01" in s)
    assert "worse on PSNR (24.50 vs 25.00)" in v001 and "Edge F1" in v001
    v01 = next(s for s in said if "λ=0.1 " in s)
    assert "worse on none" in v01 and "tied on PSNR" in v01


def test_pick_crops_finds_strongest_edges():
    s = np.zeros((60, 80))
    s[40:44, 50:54] = 5.0
    s[5:8, 5:8] = 1.0
    crops = R.pick_crops(s, 10, 2)
    (y0, x0), (y1, x1) = crops
    assert y0 <= 40 and y0 + 10 >= 44 and x0 <= 50 and x0 + 10 >= 54
    assert y1 <= 5 and y1 + 10 >= 8 and x1 <= 5 and x1 + 10 >= 8
    # Non-overlapping.
    assert abs(y0 - y1) >= 10 or abs(x0 - x1) >= 10


def test_write_report_is_complete_and_self_contained(tmp_path):
    rep = _inputs(tmp_path)
    html_path = R.write_report(rep, tmp_path / "report")
    out = tmp_path / "report"
    for name in ("report.md", "results.csv", "results.json", "curves.png", "sweep.png"):
        assert (out / name).is_file(), name
    figs = list((out / "figures").glob("*.png"))
    assert len(figs) == 1
    fig = np.asarray(Image.open(figs[0]))
    assert fig.shape[1] > 3 * 96  # GT + three methods side by side
    with open(out / "results.csv") as f:
        recs = list(csv.DictReader(f))
    assert len(recs) == 4 and {"dataset", "method", "lambda_edge", "psnr", "gmsd"} <= set(recs[0])
    data = json.loads((out / "results.json").read_text())
    assert len(data["results"]) == 4 and data["verdicts"]
    text = html_path.read_text()
    # Self-contained: every image is inline base64 and decodes to a PNG; no external src.
    srcs = re.findall(r'src="([^"]+)"', text)
    assert len(srcs) >= 3
    for s in srcs:
        assert s.startswith("data:image/png;base64,")
        assert base64.b64decode(s.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert "worse on PSNR" in text and "<table>" in text


def test_json_has_no_nan_tokens(tmp_path):
    rep = _inputs(tmp_path)
    rep.rows[0].metrics["lpips"] = math.nan
    rep.rows[1].metrics["psnr"] = math.inf
    R.write_report(rep, tmp_path / "r")
    raw = (tmp_path / "r" / "results.json").read_text()
    assert "NaN" not in raw and "Infinity" not in raw
    json.loads(raw)
