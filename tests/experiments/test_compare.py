"""compare's orchestration: identical configs but λ, reuse of finished runs, option parsing."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from sharpsplat.evaluate import cli_compare
from sharpsplat.evaluate import compare as C


def test_runs_differ_only_in_lambda_and_edges(tmp_path):
    cc = C.CompareConfig(
        iterations=300,
        eval_at=(100, 9999),
        edge_weights=(0.1, 0.01),
        seeds=(7, 8),
        overrides={"densify.max_gaussians": 1234, "sh_degree": 1},
    )
    base = C.train_config(tmp_path / "d", tmp_path / "a", 0.0, tmp_path / "edges", cc)
    sharp = C.train_config(tmp_path / "d", tmp_path / "b", 0.01, tmp_path / "edges", cc)
    assert base.edges is None and base.loss.lambda_edge == 0
    assert sharp.edges == str(tmp_path / "edges") and sharp.loss.lambda_edge == 0.01
    assert base.eval_at == (100, 300)  # out-of-range steps dropped, the last one added
    assert base.seed == sharp.seed == 7 and base.densify.max_gaussians == 1234
    assert C.train_config(tmp_path, tmp_path / "c", 0.0, None, cc, seed=8).seed == 8
    a, b = base.to_dict(), sharp.to_dict()
    diff = {k for k in a if a[k] != b[k]}
    assert diff == {"out", "edges", "loss"}
    la, lb = dict(a["loss"]), dict(b["loss"])
    la.pop("lambda_edge"), lb.pop("lambda_edge")
    assert la == lb
    with pytest.raises(ValueError, match="unknown training setting"):
        C.train_config(
            tmp_path, tmp_path, 0.0, None, dataclasses.replace(cc, overrides={"nope": 1})
        )


def test_labels_and_names():
    assert C.method_label(0) == "3DGS" and C.method_label(0.01) == "SharpSplat λ=0.01"
    assert C.run_name(0.0) == "3dgs" and C.run_name(0.001) == "sharpsplat_l0.001"
    assert C.run_name(0.01, seed=2) == "sharpsplat_l0.01_seed2"
    assert C._label(Path("/x/strecha/entry-P10")) == "entry-P10"


def test_ensure_run_reuses_finished_and_refuses_other_settings(tmp_path, monkeypatch):
    calls = []

    def fake_train(cfg, scene=None):
        calls.append(cfg)
        run = Path(cfg.out)
        for s in cfg.eval_at:
            p = run / "point_cloud" / f"iteration_{s}" / "point_cloud.ply"
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text("ply")
        cfg.save(run / "config.json")
        return run

    import sharpsplat.train.loop as loop

    monkeypatch.setattr(loop, "train", fake_train)
    cc = C.CompareConfig(iterations=20, eval_at=(10,))
    cfg = C.train_config(tmp_path / "d", tmp_path / "run", 0.0, None, cc)
    C.ensure_run(cfg, scene=None)
    C.ensure_run(C.train_config(tmp_path / "d", tmp_path / "run", 0.0, None, cc), scene=None)
    assert len(calls) == 1  # the second call found the run finished
    other = C.train_config(
        tmp_path / "d", tmp_path / "run", 0.0, None, dataclasses.replace(cc, seeds=(3,))
    )
    with pytest.raises(ValueError, match="other settings"):
        C.ensure_run(other, scene=None)


def test_option_parsing():
    assert cli_compare.parse_floats("0.001,0.01,0.1", "x") == (0.001, 0.01, 0.1)
    assert cli_compare.parse_ints("7000,15000", "x") == (7000, 15000)
    with pytest.raises(ValueError, match="--eval-at"):
        cli_compare.parse_ints("7000,abc", "--eval-at")
    with pytest.raises(ValueError, match="positive integers"):
        cli_compare.parse_ints("0.5", "--eval-at")
    assert cli_compare.parse_overrides(["densify.max_gaussians=5", "backend=cpu"]) == {
        "densify.max_gaussians": 5,
        "backend": "cpu",
    }
    assert cli_compare.parse_seeds("0") == (0,)
    assert cli_compare.parse_seeds("3,1,3") == (3, 1)
    with pytest.raises(ValueError, match="non-negative"):
        cli_compare.parse_seeds("1,-2")
    with pytest.raises(ValueError, match="KEY=VALUE"):
        cli_compare.parse_overrides(["oops"])


def test_mask_source_auto(tmp_path):
    (tmp_path / "a" / "masks").mkdir(parents=True)
    (tmp_path / "b").mkdir()
    assert cli_compare.resolve_mask_source("auto", [str(tmp_path / "a")]) == ("scene", [])
    src, notes = cli_compare.resolve_mask_source("auto", [str(tmp_path / "b")])
    assert src == "none" and "whole image" in notes[0]
    assert cli_compare.resolve_mask_source("sam3", [str(tmp_path / "b")]) == ("sam3", [])
