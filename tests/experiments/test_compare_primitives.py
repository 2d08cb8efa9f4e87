"""`compare --primitive 3dgs,2dgs`: every method on both primitives, one report; each method
against the baseline of its own primitive, and 2DGS against 3DGS."""

from __future__ import annotations

import json
import re

import pytest

from sharpsplat.cli import main
from sharpsplat.config import CompareConfig
from sharpsplat.experiments import seed_stats
from sharpsplat.experiments.compare import run_name
from sharpsplat.experiments.rows import ReportRow, reference_of, reference_primitive


def _row(method: str, lam: float, prim: str, seed: int, psnr: float) -> ReportRow:
    return ReportRow("d", method, lam, 10, {"psnr": psnr}, seed=seed, primitive=prim)


def test_each_method_against_its_own_baseline():
    rows = []
    for seed, off in ((1, 0.0), (2, 0.5)):
        rows += [
            _row("3DGS", 0, "3dgs", seed, 20 + off),
            _row("SharpSplat λ=0.01", 0.01, "3dgs", seed, 21 + off),
            _row("2DGS", 0, "2dgs", seed, 18 + off),
            _row("2DGS + SharpSplat λ=0.01", 0.01, "2dgs", seed, 18.25 + off),
        ]
    ref = reference_primitive(rows)
    assert ref == "3dgs"
    assert [reference_of(r, ref) for r in rows[:4]] == [None, "3dgs", "3dgs", "2dgs"]
    diffs = {d.method: d for d in seed_stats.seed_differences(rows, ["psnr"])}
    assert set(diffs) == {"SharpSplat λ=0.01", "2DGS", "2DGS + SharpSplat λ=0.01"}
    assert diffs["SharpSplat λ=0.01"].baseline == "3DGS" and diffs["SharpSplat λ=0.01"].diffs == [
        1,
        1,
    ]
    assert diffs["2DGS"].baseline == "3DGS" and diffs["2DGS"].diffs == [-2, -2]
    sharp2 = diffs["2DGS + SharpSplat λ=0.01"]
    assert sharp2.baseline == "2DGS" and sharp2.diffs == [0.25, 0.25]
    header, table = seed_stats.difference_rows(list(diffs.values()), [("psnr", "PSNR")])
    assert header[1] == "A − B"
    assert any(r[1] == "2DGS + SharpSplat λ=0.01 − 2DGS" for r in table)
    # a compare of surfels alone: 2DGS is the baseline, the edge term is compared with it
    only2 = [r for r in rows if r.primitive == "2dgs"]
    assert reference_primitive(only2) == "2dgs"
    d2 = seed_stats.seed_differences(only2, ["psnr"])
    assert [(d.method, d.baseline) for d in d2] == [("2DGS + SharpSplat λ=0.01", "2DGS")]
    # 3DGS alone: the table keeps its old header
    only3 = [r for r in rows if r.primitive == "3dgs"]
    header3, _ = seed_stats.difference_rows(seed_stats.seed_differences(only3, ["psnr"]), [])
    assert header3[1] == "Method − 3DGS"


def test_run_names_and_option():
    assert run_name(0.0, 1) == "3dgs_seed1" and run_name(0.01) == "sharpsplat_l0.01"
    assert run_name(0.0, 2, "2dgs") == "2dgs_seed2"
    assert run_name(0.01, None, "2dgs") == "2dgs_sharpsplat_l0.01"
    with pytest.raises(ValueError, match="primitives must be one of"):
        CompareConfig(primitives=("3dgs", "4dgs"))


def test_compare_both_primitives_one_report(tmp_path, capsys):
    town = tmp_path / "town"
    args = ["town", str(town), "--views", "12", "--width", "64", "--height", "48", "--quiet"]
    assert main([*args, "--workers", "1"]) == 0
    out = tmp_path / "cmp"
    argv = ["compare", str(town), "--out", str(out), "--iterations", "30", "--eval-at", "30",
            "--no-lpips", "--masks", "scene", "--seed", "1,2", "--mesh",
            "--primitive", "3dgs,2dgs"]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    runs = out / "town" / "runs"
    for name, prim in (("3dgs_seed1", "3dgs"), ("sharpsplat_l0.01_seed2", "3dgs"),
                       ("2dgs_seed1", "2dgs"), ("2dgs_sharpsplat_l0.01_seed2", "2dgs")):  # fmt: skip
        cfg = json.loads((runs / name / "config.json").read_text())
        assert cfg["primitive"] == prim, name
    md = (out / "report" / "report.md").read_text()
    assert "## Each method − its baseline, paired by seed" in md
    for pair in ("SharpSplat λ=0.01 − 3DGS", "2DGS − 3DGS", "2DGS + SharpSplat λ=0.01 − 2DGS"):
        assert f"| town | {pair} | 30 | 2 |" in md, pair
    # the geometry table: the four methods, 3DGS first, and each against its baseline
    geo = md.split("## Geometry: the meshes against the ground truth")[1].split("## ")[0]
    methods = [ln.split(" | ")[2] for ln in geo.splitlines() if ln.startswith("| town | 30 |")]
    assert methods == ["3DGS", "SharpSplat λ=0.01", "2DGS", "2DGS + SharpSplat λ=0.01"]
    against = set(re.findall(r"^- town @ 30, (.+?), Chamfer", geo, re.M))
    assert against == {"SharpSplat λ=0.01 − 3DGS", "2DGS − 3DGS", "2DGS + SharpSplat λ=0.01 − 2DGS"}
    # a second compare of 3DGS alone reuses the runs (nothing trained again)
    mtime = (runs / "3dgs_seed1" / "config.json").stat().st_mtime
    argv2 = [a for a in argv if a not in ("--primitive", "3dgs,2dgs", "--mesh")]
    assert main(argv2) == 0
    assert (runs / "3dgs_seed1" / "config.json").stat().st_mtime == mtime
    md2 = (out / "report" / "report.md").read_text()
    assert "| town | SharpSplat λ=0.01 | 30 | 2 |" in md2 and "| town | 2DGS" not in md2
