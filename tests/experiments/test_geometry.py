"""`compare --mesh`: the geometry table, end to end on a tiny town (two seeds, two methods)."""

from __future__ import annotations

import math
import re

from sharpsplat.cli import main
from sharpsplat.experiments.geometry import GEOMETRY_COLUMNS


def test_compare_mesh_adds_the_geometry_table(tmp_path, capsys):
    town = tmp_path / "town"
    args = ["town", str(town), "--views", "12", "--width", "64", "--height", "48", "--quiet"]
    assert main([*args, "--workers", "1"]) == 0
    out = tmp_path / "cmp"
    argv = ["compare", str(town), "--out", str(out), "--iterations", "40", "--eval-at", "40",
            "--no-lpips", "--masks", "scene", "--seed", "1,2", "--mesh"]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    md = (out / "report" / "report.md").read_text()
    assert "## Geometry: the meshes against the ground truth" in md
    table = [ln for ln in md.splitlines() if ln.startswith("| town | 40 |")]
    rows = {ln.split(" | ")[2]: ln for ln in table if "Chamfer" not in ln}
    geo = [ln for ln in table if ln.count("±") >= len(GEOMETRY_COLUMNS)]
    assert len(geo) == 2, md  # 3DGS and SharpSplat, means ± std over the two seeds
    for line in geo:
        values = [float(v) for v in re.findall(r"(-?\d+\.\d+) ±", line)]
        assert len(values) == len(GEOMETRY_COLUMNS) and all(math.isfinite(v) for v in values)
    assert "3DGS" in rows
    diffs = [
        ln for ln in md.splitlines() if ln.startswith("- town @ 40, SharpSplat") and "− 3DGS" in ln
    ]
    assert len(diffs) == len(GEOMETRY_COLUMNS), md
    assert all(ln.endswith(("better", "worse", "not distinguishable")) for ln in diffs)
    # the meshes and their scores stay in the runs (a second compare reuses them)
    assert (out / "town" / "runs" / "3dgs_seed1" / "mesh" / "iteration_40_metrics.json").is_file()
