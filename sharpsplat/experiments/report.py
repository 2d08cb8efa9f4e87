"""The comparison report: tables, curves, side-by-side crops, one self-contained HTML file.

Input is a plain structure (:class:`Report` of :class:`ReportRow`), filled by ``compare`` from
evaluated runs, or by hand / by tests from anything that has renders and metrics on disk:

- each row: dataset, method label, lambda_edge, iteration, mean metrics, and the folder with
  that evaluation's renders (``<stem>.png`` per test image);
- the report: the ground-truth test images (and building masks), the ``metrics.jsonl`` of each
  training run (curves), optional edge maps per test image (where to zoom), settings, notes.

:func:`write_report` writes into ``out_dir``: ``report.md`` (the paper-shaped table and the
plain-language verdicts), ``results.csv``, ``results.json``, ``curves.png``, ``sweep.png``
(when several lambdas), ``figures/<stem>.png``, and ``report.html`` with every image embedded.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont
from scipy import ndimage

from sharpsplat.atomic import atomic_write_bytes, atomic_write_text
from sharpsplat.evaluate.tables import (
    COLUMNS,
    EXTRA_COLUMNS,
    format_metric,
    is_better,
    json_safe,
    write_csv,
)
from sharpsplat.experiments import seed_stats
from sharpsplat.experiments.geometry import geometry_markdown
from sharpsplat.experiments.rows import (
    ReportRow,
    best_in_group,
    group_rows,
    reference_of,
    reference_primitive,
    results_records,
    sorted_rows,
)


@dataclass
class Report:
    """Everything the report shows.

    Attributes:
        title: heading.
        rows: evaluated models; several datasets, methods and iterations may be mixed.
        ground_truth: dataset -> {test image name -> photo path} (for the figures).
        masks: dataset -> {test image name -> building mask path}; optional.
        edge_maps: dataset -> {test image name -> edge map [H, W] (array, or PNG/NPY path)}: where the
            crops zoom in; without one, the Sobel magnitude of the photo (inside the mask).
        curves: run label -> metrics.jsonl path (training curves).
        settings: shown as JSON (iterations, resolution, seeds, ...).
        notes: extra lines shown under the verdicts.
    """

    title: str
    rows: list[ReportRow]
    ground_truth: dict[str, dict[str, Path]] = field(default_factory=dict)
    masks: dict[str, dict[str, Path]] = field(default_factory=dict)
    edge_maps: dict[str, dict[str, Any]] = field(default_factory=dict)
    curves: dict[str, Path] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------------------------
# Tables and verdicts


def markdown_table(rows: list[ReportRow]) -> str:
    """The paper-shaped table: Dataset | Method | Iter | PSNR | SSIM | LPIPS | edge metrics.

    The best value of each (dataset, iteration) group is bold, and every value tied with it
    (within the verdicts' tie tolerance), so a difference the table cannot show is not bold.
    Rows of several seeds are shown as "mean ± std" over the seeds (bold by the mean).
    """
    multi = seed_stats.is_multi_seed(rows)
    if multi:
        rows = seed_stats.aggregate_seeds(rows)
    header = ["Dataset", "Method", "Iter"] + (["Seeds"] if multi else []) + [h for _, h in COLUMNS]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for (_, _), group in group_rows(rows).items():
        best = {k: best_in_group(group, k) for k, _ in COLUMNS}
        for r in group:
            cells = [r.dataset, r.method, str(r.iteration)] + ([str(r.n_seeds)] if multi else [])
            for k, _ in COLUMNS:
                v = r.metrics.get(k, math.nan)
                s = format_metric(k, v)
                if best[k] is not None and not math.isnan(v) and not is_better(k, best[k], v):
                    s = f"**{s}**"
                cells.append(s + _spread_suffix(r, k))
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _spread_suffix(r: ReportRow, key: str) -> str:
    sd = r.spread.get(key, math.nan)
    return "" if math.isnan(sd) else f" ± {format_metric(key, sd)}"


def verdicts(rows: list[ReportRow]) -> list[str]:
    """Plain sentences: for each SharpSplat row, where it beats, ties or loses to the baseline.

    Compares against the baseline row (`rows.reference_of`: λ_edge = 0 of the same primitive;
    2DGS against 3DGS) of the same dataset and iteration; says so plainly when
    there is none, and when SharpSplat is worse on a metric, with both numbers. With several
    seeds: the sign of each difference across seeds (:func:`seed_stats.seed_verdicts`).
    """
    if seed_stats.is_multi_seed(rows):
        diffs = seed_stats.seed_differences(rows, [k for k, _ in COLUMNS])
        return seed_stats.seed_verdicts(diffs, COLUMNS)
    out: list[str] = []
    reference = reference_primitive(rows)
    for (dataset, it), group in group_rows(rows).items():
        base = {r.primitive: r for r in group if r.is_baseline}
        others = [r for r in group if reference_of(r, reference) is not None]
        if not others:
            continue
        for r in others:
            b = base.get(reference_of(r, reference))
            if b is None:
                out.append(f"{dataset} @ {it}: no baseline for {r.method} at this iteration.")
                continue
            wins, losses, ties = [], [], []
            for k, h in COLUMNS:
                va, vb = r.metrics.get(k, math.nan), b.metrics.get(k, math.nan)
                if math.isnan(va) or math.isnan(vb):
                    continue
                name = h.rstrip("↑↓")
                if is_better(k, va, vb):
                    wins.append(name)
                elif is_better(k, vb, va):
                    losses.append(f"{name} ({format_metric(k, va)} vs {format_metric(k, vb)})")
                else:
                    ties.append(name)
            s = f"{dataset} @ {it}: {r.method} vs {b.method}: better on {len(wins)}"
            s += f" of {len(wins) + len(losses) + len(ties)} metrics"
            if wins:
                s += f" ({', '.join(wins)})"
            s += "; worse on " + (", ".join(losses) if losses else "none")
            if ties:
                s += f"; tied on {', '.join(ties)}"
            out.append(s + ".")
    return out


def extra_columns(rows: list[ReportRow]) -> list[tuple[str, str]]:
    """The keys of :data:`EXTRA_COLUMNS` (covisible metrics, held-out L_edge) some row has."""
    return [(k, h) for k, h in EXTRA_COLUMNS if any(k in r.metrics for r in rows)]


def extra_table_rows(rows: list[ReportRow]) -> tuple[list[str], list[list[str]]]:
    """Header and cells of the table of extra keys, one row per (dataset, method,
    iteration); with several seeds each cell is "mean ± std" over the seeds. Empty when no
    row has an extra key."""
    cols = extra_columns(rows)
    if not cols:
        return [], []
    multi = seed_stats.is_multi_seed(rows)
    groups: dict[tuple[str, int, float, str], list[ReportRow]] = {}
    for r in sorted_rows(rows):
        groups.setdefault((r.dataset, r.iteration, r.lambda_edge, r.method), []).append(r)
    header = ["Dataset", "Method", "Iter"] + (["Seeds"] if multi else []) + [h for _, h in cols]
    body = []
    for (dataset, it, _, method), group in groups.items():
        cells = [dataset, method, str(it)] + ([str(len(group))] if multi else [])
        for k, _ in cols:
            vals = [r.metrics.get(k, math.nan) for r in group]
            vals = [v for v in vals if v is not None and not math.isnan(v)]
            if not vals:
                cells.append(format_metric(k, math.nan))
                continue
            cell = format_metric(k, float(np.mean(vals)))
            if len(vals) > 1:
                cell += f" ± {format_metric(k, float(np.std(vals, ddof=1)))}"
            cells.append(cell)
        body.append(cells)
    return header, body


def extra_table(rows: list[ReportRow]) -> str:
    """:func:`extra_table_rows` as Markdown ("" when there is nothing to show)."""
    header, body = extra_table_rows(rows)
    if not header:
        return ""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cells) + " |" for cells in body]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# Images: loading, crops, figures


def _load_rgb(path: Path) -> np.ndarray:
    """[H, W, 3] float32 in [0, 1]."""

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0


def _load_gray(path: Path | np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """[H, W] float32: an edge map or mask (array, PNG or NPY), resized to ``shape`` if needed."""

    if isinstance(path, np.ndarray):
        a = path.astype(np.float32).squeeze()
    elif path.suffix == ".npy":
        a = np.load(path).astype(np.float32).squeeze()
    else:
        with Image.open(path) as im:
            a = np.asarray(im.convert("F"), dtype=np.float32)
            a = a / 255.0 if a.max() > 1.0 else a
    if a.shape != shape:
        im = Image.fromarray(a).resize((shape[1], shape[0]), Image.BILINEAR)
        a = np.asarray(im, dtype=np.float32)
    return a


def edge_strength(gt: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Sobel gradient magnitude [H, W] of the photo's luma ``gt`` [H, W, 3], zero off-mask."""

    y = gt @ np.array([0.299, 0.587, 0.114], np.float32)
    mag = np.hypot(ndimage.sobel(y, 1), ndimage.sobel(y, 0))
    if mask is not None:
        mag = mag * (mask > 0)
    return mag


def pick_crops(
    strength: np.ndarray, size: int, count: int = 2, prefer: np.ndarray | None = None
) -> list[tuple[int, int]]:
    """Top-left corners (y, x) of ``count`` non-overlapping ``size`` squares with the most edge.

    Greedy: the square with the largest summed ``strength`` [H, W], then the best square that
    does not overlap the ones already taken. ``prefer`` [H, W] bool (e.g. the covisible
    pixels): only the strength on those pixels counts, unless they hold none.
    """

    if prefer is not None and prefer.shape == strength.shape and (strength * prefer).sum() > 0:
        strength = strength * prefer
    h, w = strength.shape
    size = min(size, h, w)
    # Sum over each size x size window, indexed by its top-left corner.
    box = ndimage.uniform_filter(strength.astype(np.float64), size, mode="constant")
    off = size // 2
    score = np.full((h - size + 1, w - size + 1), -np.inf)
    score[:] = box[off : off + h - size + 1, off : off + w - size + 1]
    out: list[tuple[int, int]] = []
    for _ in range(count):
        if not np.isfinite(score).any():
            break
        y, x = np.unravel_index(np.argmax(score), score.shape)
        out.append((int(y), int(x)))
        score[max(0, y - size + 1) : y + size, max(0, x - size + 1) : x + size] = -np.inf
    return out


_CROP_COLORS = [(255, 60, 60), (60, 200, 255), (255, 220, 0)]


def side_by_side(
    panels: list[tuple[str, np.ndarray]],
    crops: list[tuple[int, int]],
    crop_size: int,
    panel_width: int = 360,
    zoom_width: int | None = None,
) -> np.ndarray:
    """A figure [H', W', 3] uint8: one column per panel (label, image [H, W, 3] in [0, 1]).

    Top row: the whole image, downscaled to ``panel_width`` px wide, with each crop outlined;
    below: each crop enlarged (nearest neighbour, so pixels stay visible) to the same width.
    """

    zoom_width = zoom_width or panel_width
    h, w = panels[0][1].shape[:2]
    s = panel_width / w
    ph = int(round(h * s))
    label_h = 18
    zh = zoom_width  # square crops
    col_w = max(panel_width, zoom_width)
    height = label_h + ph + len(crops) * (zh + 4)
    canvas = Image.new("RGB", (len(panels) * (col_w + 6), height), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    font = _label_font()
    for i, (label, img) in enumerate(panels):
        x0 = i * (col_w + 6)
        im = Image.fromarray((np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8))
        while len(label) > 4 and draw.textlength(label, font=font) > col_w - 6:
            label = label[:-2] + "…"  # narrow panels: shorten rather than overlap
        draw.text((x0 + 4, 2), label, fill=(0, 0, 0), font=font)
        small = im.resize((panel_width, ph), Image.LANCZOS)
        sd = ImageDraw.Draw(small)
        for j, (cy, cx) in enumerate(crops):
            box = (cx * s, cy * s, (cx + crop_size) * s, (cy + crop_size) * s)
            sd.rectangle(box, outline=_CROP_COLORS[j % 3], width=2)
        canvas.paste(small, (x0, label_h))
        for j, (cy, cx) in enumerate(crops):
            crop = im.crop((cx, cy, cx + crop_size, cy + crop_size))
            crop = crop.resize((zoom_width, zh), Image.NEAREST)
            y0 = label_h + ph + 4 + j * (zh + 4)
            canvas.paste(crop, (x0, y0))
            draw.rectangle((x0, y0, x0 + zoom_width - 1, y0 + zh - 1), outline=_CROP_COLORS[j % 3])
    return np.asarray(canvas)


def _label_font():
    """DejaVu Sans from matplotlib's data (has λ); PIL's bitmap default otherwise."""

    try:
        import matplotlib

        ttf = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
        return ImageFont.truetype(str(ttf), 13)
    except (ImportError, OSError):
        return ImageFont.load_default()


def _save_png(path: Path, arr: np.ndarray) -> None:

    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue())


def covisible_of(rows: list[ReportRow], stem: str, shape: tuple[int, int]) -> np.ndarray | None:
    """[H, W] bool: pixels covisible in every row's evaluation (``renders/../covisible/
    <stem>.png``, written by `eval`), so crops compare the methods where all are scored;
    None when no row has such a mask."""
    masks = []
    for r in rows:
        p = r.renders.parent / "covisible" / f"{stem}.png" if r.renders is not None else None
        if p is not None and p.is_file():
            masks.append(_load_gray(p, shape) > 0.5)
    return np.logical_and.reduce(masks) if masks else None


def make_figures(
    report: Report,
    out_dir: Path,
    max_images: int = 3,
    crops_per_image: int = 2,
    prefer_covisible: bool = True,
) -> list[Path]:
    """Side-by-side figures (ground truth | baseline | each SharpSplat λ) at the last iteration.

    One figure per test image (at most ``max_images`` per dataset), zoomed where the edge map
    (or the photo's gradient) is strongest; with ``prefer_covisible``, on the pixels that are
    covisible for every method shown, where the evaluations saved masks. Returns the PNG paths.
    """
    paths = []
    for dataset, gts in sorted(report.ground_truth.items()):
        rows = [r for r in report.rows if r.dataset == dataset and r.renders is not None]
        seeds = seed_stats.seeds_of(rows)
        if len(seeds) > 1:  # one panel per method: the lowest seed's renders
            rows = [r for r in rows if r.seed == seeds[0]]
        if not rows:
            continue
        last = max(r.iteration for r in rows)
        rows = sorted([r for r in rows if r.iteration == last], key=lambda r: r.lambda_edge)
        for name in sorted(gts)[:max_images]:
            stem = Path(name).stem
            gt = _load_rgb(gts[name])
            h, w = gt.shape[:2]
            panels = [("ground truth", gt)]
            for r in rows:
                p = r.renders / f"{stem}.png"
                if p.is_file():
                    img = _load_rgb(p)
                    if img.shape == gt.shape:
                        seed = f" (seed {r.seed})" if len(seeds) > 1 else ""
                        panels.append((f"{r.method}{seed}", img))
            if len(panels) < 2:
                continue
            mask_path = report.masks.get(dataset, {}).get(name)
            mask = _load_gray(mask_path, (h, w)) if mask_path else None
            edge_path = report.edge_maps.get(dataset, {}).get(name)
            if isinstance(edge_path, np.ndarray) or (edge_path is not None and edge_path.is_file()):
                strength = _load_gray(edge_path, (h, w))
            else:
                strength = edge_strength(gt, mask)
            size = max(24, min(h, w) // 6)
            prefer = covisible_of(rows, stem, (h, w)) if prefer_covisible else None
            crops = pick_crops(strength, size, crops_per_image, prefer=prefer)
            fig = side_by_side(panels, crops, size, panel_width=min(360, w))
            path = out_dir / "figures" / f"{_slug(dataset)}_{stem}.png"
            _save_png(path, fig)
            paths.append(path)
    return paths


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in s)


# --------------------------------------------------------------------------------------------
# Plots


def read_metrics_jsonl(path: Path) -> list[dict[str, Any]]:
    """The rows of a training ``metrics.jsonl`` (bad lines, e.g. a cut-off last one, skipped)."""
    rows = []
    with open(path) as f:
        for line in f:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return rows


def plot_curves(curves: dict[str, Path], path: Path) -> Path | None:
    """Training curves PNG (loss, train PSNR, edge loss, Gaussian count vs step), or None.

    Logged values are single-view (noisy): with enough points each curve is drawn faintly
    with its running mean over 1/20 of the run on top.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = {k: read_metrics_jsonl(p) for k, p in curves.items() if Path(p).is_file()}
    series = {k: v for k, v in series.items() if v}
    if not series:
        return None
    panels = [("loss", "loss"), ("psnr", "train PSNR (dB)"), ("edge", "L_edge")]
    panels.append(("num_gaussians", "Gaussians"))
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    color = {name: f"C{i % 10}" for i, name in enumerate(series)}  # same run, same colour
    for ax, (key, label) in zip(axes, panels, strict=True):
        for name, rows in series.items():
            pts = [(r["step"], r[key]) for r in rows if r.get(key) is not None and "step" in r]
            if pts:
                xs, ys = (np.asarray(v, float) for v in zip(*pts, strict=True))
                win = max(3, len(ys) // 20) if key != "num_gaussians" and len(ys) >= 15 else 0
                if win >= 3:
                    # Each logged value is one view's: show it faintly, and its running mean.
                    ax.plot(xs, ys, lw=0.6, alpha=0.3, color=color[name])
                    kernel = np.ones(win) / win
                    smooth = np.convolve(ys, kernel, mode="valid")
                    ax.plot(xs[win - 1 :], smooth, lw=1.4, color=color[name], label=name)
                else:
                    ax.plot(xs, ys, label=name, lw=1.2, color=color[name])
        ax.set_title(label)
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
        if key == "loss":
            ax.set_yscale("log")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def plot_sweep(rows: list[ReportRow], path: Path) -> Path | None:
    """Metric vs λ_edge at the last iteration of each dataset (baseline as a dashed line)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if seed_stats.is_multi_seed(rows):
        rows = seed_stats.aggregate_seeds(rows)
    data = {}
    several = len({r.primitive for r in rows}) > 1
    for dataset, prim in sorted({(r.dataset, r.primitive) for r in rows}):
        rs = [r for r in rows if (r.dataset, r.primitive) == (dataset, prim)]
        last = max(r.iteration for r in rs)
        rs = [r for r in rs if r.iteration == last]
        if len({r.lambda_edge for r in rs if not r.is_baseline}) >= 2:  # a sweep: 2+ λ
            data[f"{dataset} ({prim.upper()})" if several else dataset] = rs
    if not data:
        return None
    ncols = 4
    nrows = math.ceil(len(COLUMNS) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.4 * ncols, 2.8 * nrows), squeeze=False)
    axes = axes.ravel()
    for ax in axes[len(COLUMNS) :]:
        ax.axis("off")
    for ax, (key, header) in zip(axes, COLUMNS, strict=False):
        for dataset, rs in data.items():
            sw = sorted([r for r in rs if not r.is_baseline], key=lambda r: r.lambda_edge)
            (line,) = ax.plot(
                [r.lambda_edge for r in sw], [r.metrics.get(key, math.nan) for r in sw], "o-"
            )
            line.set_label(dataset)
            for b in (r for r in rs if r.is_baseline):
                ax.axhline(b.metrics.get(key, math.nan), ls="--", color=line.get_color(), lw=1)
        ax.set_xscale("log")
        ax.set_xlabel("λ_edge")
        ax.set_title(header, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("λ sweep at the last iteration (dashed: baseline λ=0)", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


# --------------------------------------------------------------------------------------------
# HTML


def _img_tag(path: Path, alt: str) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _html_table(rows: list[ReportRow]) -> str:
    multi = seed_stats.is_multi_seed(rows)
    if multi:
        rows = seed_stats.aggregate_seeds(rows)
    first = ["Dataset", "Method", "Iter"] + (["Seeds"] if multi else [])
    head = "".join(f"<th>{html.escape(h)}</th>" for h in first)
    head += "".join(f"<th>{html.escape(h)}</th>" for _, h in COLUMNS)
    body = []
    for (_, _), group in group_rows(rows).items():
        best = {k: best_in_group(group, k) for k, _ in COLUMNS}
        for r in group:
            cls = ' class="base"' if r.is_baseline else ""
            cells = [html.escape(r.dataset), html.escape(r.method), str(r.iteration)]
            cells += [str(r.n_seeds)] if multi else []
            for k, _ in COLUMNS:
                v = r.metrics.get(k, math.nan)
                s = html.escape(format_metric(k, v))
                if best[k] is not None and not math.isnan(v) and not is_better(k, best[k], v):
                    s = f"<b>{s}</b>"
                cells.append(s + html.escape(_spread_suffix(r, k)))
            body.append(f"<tr{cls}>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def _per_image_html(rows: list[ReportRow]) -> str:
    parts = []
    for r in sorted_rows(rows):
        if not r.per_image:
            continue
        head = "<th>image</th>" + "".join(f"<th>{html.escape(h)}</th>" for _, h in COLUMNS)
        body = ""
        for rec in r.per_image:
            cells = [html.escape(str(rec.get("name", "")))]
            cells += [html.escape(format_metric(k, rec.get(k, math.nan))) for k, _ in COLUMNS]
            body += "<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>"
        seed = "" if r.seed is None else f" · seed {r.seed}"
        summary = html.escape(f"{r.dataset} · {r.method} · iteration {r.iteration}{seed}")
        parts.append(
            f"<details><summary>{summary}</summary><table><tr>{head}</tr>{body}</table></details>"
        )
    return "\n".join(parts)


_CSS = """
body{font-family:system-ui,sans-serif;margin:2em;max-width:1400px;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:14px}
td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}
td:nth-child(-n+2),th:nth-child(-n+2){text-align:left}
tr.base{background:#f4f4f4} img{max-width:100%;border:1px solid #ddd;margin:4px 0}
pre{background:#f7f7f7;padding:1em;overflow:auto;font-size:12px} li{margin:.3em 0}
"""

_METRIC_HELP = (
    "PSNR/SSIM (11×11 Gaussian, σ 1.5)/LPIPS (AlexNet v0.1) on the whole held-out image. "
    "Edge PSNR/SSIM: the same, restricted to a 3 px band around the photo's Canny edges inside "
    "the building mask. Edge F1: Canny edges of render vs photo inside the building mask, 2 px "
    "tolerance. GMSD: gradient magnitude similarity deviation inside the building mask "
    "(0 = identical). See docs/evaluation.md."
)


_EXTRA_HELP = (
    "On the test views, beside the table above: Covisible = fraction of pixels whose rendered "
    "surface at least 2 training cameras see (depth agreeing within 5 %); PSNR/SSIM/Edge PSNR "
    "covis. = those metrics on the covisible pixels only (the mask comes from each model's own "
    "depth, so the pixel sets differ a little between methods); L_edge = the training edge "
    "loss mean |E_render − E_SAM| of the render against the test view's cached edge map, no "
    "gradient, for every method alike (lower = closer to the SAM edges). "
    "See docs/evaluation.md."
)


_DIFF_HELP = (
    "Each cell: the mean over seeds of (SharpSplat − 3DGS; with 2DGS: each method − the "
    "baseline of its primitive, and 2DGS − 3DGS) for runs with the same seed, ± its "
    "standard deviation, in square brackets the 95 % confidence interval of the difference of "
    "the means (Welch's t-test: the runs of a seed drift apart within a few steps, so seeds "
    "are treated as independent samples), and in parentheses on how many seeds SharpSplat "
    "was better (for LPIPS and GMSD lower is better, so better means a negative difference). "
    "An interval that contains 0 does not tell the methods apart. differences.csv adds the "
    "range and the p-value."
)


def viewer_commands(rows: list[ReportRow]) -> list[str]:
    """One ``sharpsplat view`` command per dataset: its runs of the first seed, 3DGS first (the
    viewer switches between them at the same camera; a static page cannot start it)."""
    out = []
    for dataset in dict.fromkeys(r.dataset for r in rows):
        mine = [r for r in rows if r.dataset == dataset and r.run is not None]
        first_seed = min((r.seed for r in mine if r.seed is not None), default=None)
        mine = [r for r in mine if r.seed == first_seed]
        runs = dict.fromkeys(str(r.run) for r in sorted(mine, key=lambda r: r.lambda_edge))
        if runs:
            out.append("sharpsplat view " + " ".join(shlex.quote(p) for p in runs))
    return out


_VIEWER_HELP = (
    "To look around both models in a browser (the held-out views as buttons, one switch between "
    "the runs at the same camera), run on this machine:"
)


def _seed_list(seeds: list[int]) -> str:
    return ", ".join(str(s) for s in seeds)


def _seed_rows(rows: list[ReportRow], seed: int) -> list[ReportRow]:
    return [r for r in rows if r.seed == seed]


def _html_difference_table(diffs: list[seed_stats.SeedDifference]) -> str:
    header, rows = seed_stats.difference_rows(diffs, COLUMNS)
    head = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def _html_extra_table(rows: list[ReportRow]) -> str:
    header, body = extra_table_rows(rows)
    if not header:
        return ""
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    cells = "".join(
        "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in body
    )
    return f"<table><tr>{head}</tr>{cells}</table>"


def write_report(report: Report, out_dir: str | os.PathLike) -> Path:
    """Writes the whole report into ``out_dir``; returns the path of ``report.html``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = markdown_table(report.rows)
    said = verdicts(report.rows)
    records = results_records(report.rows)
    write_csv(out / "results.csv", records)
    seeds = seed_stats.seeds_of(report.rows)
    multi = len(seeds) > 1
    diffs = seed_stats.seed_differences(report.rows, [k for k, _ in COLUMNS]) if multi else []
    diff_table = seed_stats.difference_table(diffs, COLUMNS) if multi else ""
    diff_title = ("SharpSplat − 3DGS" if seed_stats.against_3dgs_only(diffs)
                  else "Each method − its baseline") + ", paired by seed"  # fmt: skip
    if multi:
        write_csv(
            out / "differences.csv",
            [{k: v for k, v in d.record().items() if k not in ("seeds", "diffs")} for d in diffs],
        )
    payload = {
        "title": report.title,
        "results": records,
        "per_image": [
            {
                "dataset": r.dataset,
                "method": r.method,
                "iteration": r.iteration,
                "seed": r.seed,
                "images": r.per_image,
            }
            for r in sorted_rows(report.rows)
        ],
        "verdicts": said,
        "settings": report.settings,
        "notes": report.notes,
    }
    if multi:
        payload["seeds"] = seeds
        payload["differences"] = [d.record() for d in diffs]
    atomic_write_text(out / "results.json", json.dumps(json_safe(payload), indent=2) + "\n")

    curves = plot_curves(report.curves, out / "curves.png") if report.curves else None
    sweep = plot_sweep(report.rows, out / "sweep.png")
    figures = make_figures(report, out)

    md = [f"# {report.title}", ""]
    if multi:
        md += [f"Means ± standard deviations over {len(seeds)} seeds ({_seed_list(seeds)}).", ""]
    md += [table]
    extras = extra_table(report.rows)
    if extras:
        md += ["## Held-out L_edge and covisible pixels", "", _EXTRA_HELP, "", extras]
    if multi:
        md += [f"## {diff_title}", "", _DIFF_HELP, "", diff_table]
    geometry = geometry_markdown(report.rows)
    if geometry:
        md += ["## Geometry: the meshes against the ground truth", "", geometry]
    md += ["## Verdict", ""]
    md += [f"- {s}" for s in said] or ["- (no SharpSplat rows to compare)"]
    md += [f"- {n}" for n in report.notes]
    views = viewer_commands(report.rows)
    if views:
        md += ["", "## Interactive viewer", "", _VIEWER_HELP, "", "```bash", *views, "```"]
    md += ["", "## Metrics", "", _METRIC_HELP, ""]
    if multi:
        md += ["## Every run", ""]
        for seed in seeds:
            md += [f"### seed {seed}", "", markdown_table(_seed_rows(report.rows, seed))]
    if curves:
        md += ["## Training curves", "", "![curves](curves.png)", ""]
    if sweep:
        md += ["## λ sweep", "", "![sweep](sweep.png)", ""]
    if figures:
        md += ["## Renders (ground truth | methods; zoomed where edges are strongest)", ""]
        md += [f"![{p.stem}](figures/{p.name})" for p in figures]
    if report.settings:
        md += [
            "",
            "## Settings",
            "",
            "```json",
            json.dumps(json_safe(report.settings), indent=2),
            "```",
        ]
    atomic_write_text(out / "report.md", "\n".join(md) + "\n")

    h = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>{html.escape(report.title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{html.escape(report.title)}</h1>",
    ]
    if multi:
        means = f"Means ± standard deviations over {len(seeds)} seeds ({_seed_list(seeds)})."
        h.append(f"<p>{html.escape(means)}</p>")
    h += [_html_table(report.rows), f"<p><small>{html.escape(_METRIC_HELP)}</small></p>"]
    if extras:
        h += [
            "<h2>Held-out L_edge and covisible pixels</h2>",
            f"<p><small>{html.escape(_EXTRA_HELP)}</small></p>",
            _html_extra_table(report.rows),
        ]
    if multi:
        h += [
            f"<h2>{html.escape(diff_title)}</h2>",
            f"<p>{html.escape(_DIFF_HELP)}</p>",
            _html_difference_table(diffs),
        ]
    if geometry:
        h += ["<h2>Geometry: the meshes against the ground truth</h2>",
              f"<pre>{html.escape(geometry)}</pre>"]  # fmt: skip
    h.append("<h2>Verdict</h2><ul>")
    h += [f"<li>{html.escape(s)}</li>" for s in said] or ["<li>(no SharpSplat rows)</li>"]
    h += [f"<li>{html.escape(n)}</li>" for n in report.notes]
    h.append("</ul>")
    if views:
        h += ["<h2>Interactive viewer</h2>", f"<p>{html.escape(_VIEWER_HELP)}</p>"]
        h.append("<pre>" + html.escape("\n".join(views)) + "</pre>")
    if curves:
        h += ["<h2>Training curves</h2>", _img_tag(curves, "training curves")]
    if sweep:
        h += ["<h2>λ sweep</h2>", _img_tag(sweep, "lambda sweep")]
    if figures:
        h.append("<h2>Renders: ground truth | methods, zoomed where edges are strongest</h2>")
        for p in figures:
            h += [f"<h3>{html.escape(p.stem)}</h3>", _img_tag(p, p.stem)]
    if multi:
        h.append("<h2>Every run</h2>")
        for seed in seeds:
            h += [f"<h3>seed {seed}</h3>", _html_table(_seed_rows(report.rows, seed))]
    per_image = _per_image_html(report.rows)
    if per_image:
        h += ["<h2>Per image</h2>", per_image]
    if report.settings:
        settings = html.escape(json.dumps(json_safe(report.settings), indent=2))
        h += ["<h2>Settings</h2>", f"<pre>{settings}</pre>"]
    h.append("</body></html>")
    path = out / "report.html"
    atomic_write_text(path, "\n".join(h) + "\n")
    return path
