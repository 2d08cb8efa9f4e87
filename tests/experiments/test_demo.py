"""End to end: `sharpsplat demo --quick` (town -> edges -> compare -> report), the CI variant."""

from __future__ import annotations

import json
import re

import pytest

from sharpsplat import cli


def test_demo_quick_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    # A two-λ sweep, so the sweep part of the report is exercised end to end too.
    argv = ["demo", "--quick", "--out", str(out), "--edge-weight", "0.01,0.1"]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert "| Dataset | Method | Iter | PSNR↑ | SSIM↑ | LPIPS↓" in printed
    assert f"report: {out / 'report' / 'report.html'}" in printed

    data = json.loads((out / "report" / "results.json").read_text())
    got = {(r["method"], r["iteration"]) for r in data["results"]}
    methods = ("3DGS", "SharpSplat λ=0.01", "SharpSplat λ=0.1")
    assert got == {(m, i) for m in methods for i in (20, 40)}
    assert (out / "report" / "sweep.png").is_file()
    for r in data["results"]:
        assert 5 < r["psnr"] < 60 and 0 < r["lpips"] < 1 and 0 <= r["edge_f1"] <= 1
    assert data["verdicts"] and all("vs 3DGS" in v for v in data["verdicts"])

    # Both runs were trained from the same settings but λ_edge (and the edge cache).
    cfgs = [
        json.loads((out / "town" / "runs" / n / "config.json").read_text())
        for n in ("3dgs", "sharpsplat_l0.01")
    ]
    assert cfgs[0]["seed"] == cfgs[1]["seed"] and cfgs[0]["iterations"] == 40
    assert cfgs[0]["loss"]["lambda_edge"] == 0 and cfgs[1]["loss"]["lambda_edge"] == 0.01
    assert cfgs[0]["edges"] is None and cfgs[1]["edges"]

    html = (out / "report" / "report.html").read_text()
    assert not re.findall(r'src="(?!data:image/png;base64,)', html)  # self-contained
    assert len(re.findall(r'src="data:image/png', html)) >= 3  # curves + a figure per view
    assert (out / "town" / "runs" / "3dgs" / "eval" / "iteration_40" / "metrics.csv").is_file()

    # A second run reuses everything: no training, same numbers.
    assert cli.main(argv) == 0
    again = capsys.readouterr().out
    assert "test PSNR" not in again  # the trainer's per-eval line: nothing was retrained
    assert json.loads((out / "report" / "results.json").read_text())["results"] == data["results"]

    # `sharpsplat eval RUN` on the demo's baseline, and the camera check.
    run = out / "town" / "runs" / "3dgs"
    capsys.readouterr()
    assert cli.main(["eval", str(run), "--iteration", "20", "--out", str(tmp_path / "e")]) == 0
    assert "mean over" in capsys.readouterr().out
    assert (tmp_path / "e" / "metrics.json").is_file()
    # A bare PLY plus the dataset (how a model trained elsewhere is scored).
    ply = run / "point_cloud" / "iteration_40" / "point_cloud.ply"
    e2 = tmp_path / "e2"
    argv = ["eval", "--ply", str(ply), "--data", str(out / "town"), "--no-lpips", "--out", str(e2)]
    assert cli.main(argv) == 0
    capsys.readouterr()
    ply_psnr = json.loads((e2 / "metrics.json").read_text())["mean"]["psnr"]
    run_psnr = next(
        r["psnr"] for r in data["results"] if r["method"] == "3DGS" and r["iteration"] == 40
    )
    assert ply_psnr == pytest.approx(run_psnr, abs=1e-3)
    # Same data at half resolution: a one-line camera error, exit code 1.
    assert cli.main(["eval", str(run), "--downscale", "2"]) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("sharpsplat eval: error: image 0000.png is 48x36")
    assert "cameras do not match" in err
    with pytest.raises(SystemExit):
        cli.main(["eval", str(run), "--backend", "nope"])


def test_demo_quick_with_seeds(tmp_path, capsys):
    out = tmp_path / "demo"
    argv = ["demo", "--quick", "--out", str(out), "--seeds", "0,1", "--iterations", "20"]
    assert cli.main([*argv, "--no-lpips"]) == 0
    printed = capsys.readouterr().out
    assert "| Dataset | Method | Iter | Seeds | PSNR↑" in printed
    runs = out / "town" / "runs"
    names = sorted(p.name for p in runs.iterdir())
    assert names == ["3dgs_seed0", "3dgs_seed1", "sharpsplat_l0.01_seed0", "sharpsplat_l0.01_seed1"]
    seeds = {n: json.loads((runs / n / "config.json").read_text())["seed"] for n in names}
    assert seeds == {n: int(n[-1]) for n in names}
    data = json.loads((out / "report" / "results.json").read_text())
    assert data["seeds"] == [0, 1]
    psnr = next(d for d in data["differences"] if d["metric"] == "psnr" and d["iteration"] == 20)
    by = {(r["method"], r["seed"]): r["psnr"] for r in data["results"] if r["iteration"] == 20}
    want = [by[("SharpSplat λ=0.01", s)] - by[("3DGS", s)] for s in (0, 1)]
    assert psnr["diffs"] == pytest.approx(want) and psnr["n_seeds"] == 2
    assert (out / "report" / "differences.csv").is_file()
    signs = [v for v in data["verdicts"] if "95 % intervals" not in v]
    assert signs and all("over 2 seeds" in v for v in signs)
    assert any("95 % intervals" in v for v in data["verdicts"])
