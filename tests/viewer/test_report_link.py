"""`compare`'s report says how to open its runs in the viewer (a static page cannot start it)."""

from __future__ import annotations

import argparse
import shlex

from sharpsplat.experiments import report as R
from sharpsplat.viewer import cli_view

METRICS = {"psnr": 25.0, "ssim": 0.9, "lpips": 0.1}


def row(dataset, method, lam, seed, run, iteration=100):
    return R.ReportRow(dataset, method, lam, iteration, dict(METRICS), run=run, seed=seed)


def test_one_command_per_dataset_baseline_first_first_seed(tmp_path):
    runs = tmp_path / "my runs"  # a space: the command must quote it
    rows = [
        row("town", "SharpSplat λ=0.01", 0.01, 1, runs / "sharpsplat_s1"),
        row("town", "3DGS", 0.0, 1, runs / "3dgs_s1"),
        row("town", "3DGS", 0.0, 1, runs / "3dgs_s1", iteration=50),  # same run, earlier
        row("town", "3DGS", 0.0, 2, runs / "3dgs_s2"),
        row("entry", "3DGS", 0.0, None, tmp_path / "e3dgs"),
        row("entry", "SharpSplat λ=0.01", 0.01, None, tmp_path / "esharp"),
    ]
    cmds = R.viewer_commands(rows)
    assert cmds == [
        f"sharpsplat view {shlex.quote(str(runs / '3dgs_s1'))} "
        f"{shlex.quote(str(runs / 'sharpsplat_s1'))}",
        f"sharpsplat view {tmp_path / 'e3dgs'} {tmp_path / 'esharp'}",
    ]
    # The command parses as the verb's arguments.
    parser = argparse.ArgumentParser()
    cli_view.add_arguments(parser)
    args = parser.parse_args(shlex.split(cmds[0])[2:])
    assert args.runs == [str(runs / "3dgs_s1"), str(runs / "sharpsplat_s1")]


def test_the_report_shows_the_command(tmp_path):
    rows = [
        row("town", "3DGS", 0.0, None, tmp_path / "3dgs"),
        row("town", "SharpSplat λ=0.01", 0.01, None, tmp_path / "sharpsplat"),
    ]
    html_path = R.write_report(R.Report("t", rows), tmp_path / "report")
    want = f"sharpsplat view {tmp_path / '3dgs'} {tmp_path / 'sharpsplat'}"
    assert want in html_path.read_text()
    assert "Interactive viewer" in html_path.read_text()
    assert want in (tmp_path / "report" / "report.md").read_text()
    # Rows without run folders (a report made by hand): no viewer section.
    bare = [R.ReportRow("town", "3DGS", 0.0, 100, dict(METRICS))]
    html_path = R.write_report(R.Report("t", bare), tmp_path / "bare")
    assert "sharpsplat view" not in html_path.read_text()
