"""How metrics are shown: the table columns, number formats, the tie tolerance of verdicts,
and the CSV / JSON writers shared by `eval` and the experiment's report."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

from sharpsplat.atomic import atomic_write_text
from sharpsplat.evaluate.metrics import HIGHER_IS_BETTER

# Table columns: (metric key, header). Arrows say which way is better.
COLUMNS: list[tuple[str, str]] = [
    ("psnr", "PSNR↑"),
    ("ssim", "SSIM↑"),
    ("lpips", "LPIPS↓"),
    ("edge_psnr", "Edge PSNR↑"),
    ("edge_ssim", "Edge SSIM↑"),
    ("edge_f1", "Edge F1↑"),
    ("gmsd", "GMSD↓"),
]
# Keys `eval` adds beside COLUMNS (not in the main table): the metrics on the covisible pixels
# (evaluate/covisibility.py) and L_edge on the test views (evaluate/edge_loss.py).
EXTRA_COLUMNS: list[tuple[str, str]] = [
    ("covisible", "Covisible"),
    ("psnr_covisible", "PSNR covis.↑"),
    ("ssim_covisible", "SSIM covis.↑"),
    ("edge_psnr_covisible", "Edge PSNR covis.↑"),
    ("edge_loss", "L_edge↓"),
]
DECIMALS = {"psnr": 2, "edge_psnr": 2, "psnr_covisible": 2, "edge_psnr_covisible": 2}
# Differences smaller than this count as a tie in the verdicts (metric units).
TIE = {"psnr": 0.01, "edge_psnr": 0.01}
TIE_DEFAULT = 1e-4


def format_metric(key: str, value: float | None) -> str:
    """A metric value as the tables show it (– for missing, ∞ for infinite)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if math.isinf(value):
        return "∞"
    return f"{value:.{DECIMALS.get(key, 4)}f}"


def is_better(key: str, a: float, b: float) -> bool:
    """True when ``a`` is strictly better than ``b`` beyond the tie tolerance."""
    tie = TIE.get(key, TIE_DEFAULT)
    return a > b + tie if HIGHER_IS_BETTER[key] else a < b - tie


def json_safe(x: Any) -> Any:
    """``x`` with NaN as null, ±inf as strings and paths as text (strict JSON)."""
    if isinstance(x, float) and (math.isnan(x) or math.isinf(x)):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x


def write_csv(path: Path, records: list[dict[str, Any]]) -> None:
    """Writes ``records`` (same keys) as CSV, atomically."""
    buf = io.StringIO()
    if records:
        w = csv.DictWriter(buf, fieldnames=list(records[0]))
        w.writeheader()
        for rec in records:
            w.writerow(rec)
    atomic_write_text(path, buf.getvalue())
