"""One source for each default: the CLI flags come from the config dataclasses, and every value
is validated once, in the config."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

import pytest

from sharpsplat.cli import build_parser, main
from sharpsplat.config import (
    CompareConfig,
    EdgeParams,
    LossConfig,
    MaskConfig,
    TrainConfig,
    load_config,
)
from sharpsplat.experiments import cli_demo
from sharpsplat.options import apply_options, option_fields, with_values
from sharpsplat.train.cli_train import build_config


def parse(*argv: str):
    return build_parser().parse_args(list(argv))


def test_train_flags_default_to_the_config():
    # No flag given: the config is the dataclass default, field for field (nested ones too).
    got = build_config(parse("train", "D", "--out", "R", "--edges", "C"))
    assert got == TrainConfig(data="D", out="R", edges="C")
    args = parse("train", "D", "--out", "R")
    for name, cls in (("loss", LossConfig), ("densify", None), ("mcmc", None)):
        for f, _ in option_fields(cls or type(getattr(TrainConfig(), name))):
            assert getattr(args, f"{name}.{f.name}") is None  # not given = the config decides


@pytest.mark.parametrize(
    ("verb", "cls", "prefix"),
    [
        ("train", TrainConfig, ""),
        ("train", LossConfig, "loss."),
        ("compare", CompareConfig, ""),
        ("edges", MaskConfig, ""),
        ("edges", EdgeParams, ""),
    ],
)
def test_every_option_field_is_a_flag_whose_help_shows_the_config_default(verb, cls, prefix):
    sub = build_parser()._subparsers._group_actions[0].choices[verb]
    actions = {a.dest: a for a in sub._actions if a.help != argparse.SUPPRESS}  # not aliases
    for f, _ in option_fields(cls):
        action = actions[prefix + f.name]
        assert action.default is None, f.name  # the config's default applies, not argparse's
        assert "default" in action.help, f.name
        shown = action.help.rsplit("(default ", 1)[1].rstrip(")")
        value = f.default
        if isinstance(value, tuple):
            want = ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in value)
        elif isinstance(value, bool):
            want = "on" if value else "off"
        elif isinstance(value, float):
            want = f"{value:g}"
        else:
            want = "none" if value is None else str(value)
        assert shown == want, (f.name, shown, want)


def test_compare_and_demo_take_their_defaults_from_the_trainer():
    cc, tc = CompareConfig(), TrainConfig()
    assert cc.lambda_edges == (tc.loss.lambda_edge,)
    assert (cc.iterations, cc.eval_at, cc.seeds) == (tc.iterations, tc.eval_at, (tc.seed,))
    assert (cc.test_every, cc.backend, cc.strategy) == (tc.test_every, tc.backend, tc.strategy)
    assert cli_demo.FULL.lambda_edges == cli_demo.QUICK.lambda_edges == (tc.loss.lambda_edge,)
    assert apply_options(cc, parse("compare", "D")) == cc


def test_one_name_for_lambda_edge_and_the_old_flag_still_works():
    a = build_config(parse("train", "D", "--out", "R", "--lambda-edge", "0"))
    b = build_config(parse("train", "D", "--out", "R", "--edge-weight", "0"))
    assert a.loss.lambda_edge == b.loss.lambda_edge == 0.0
    helps = build_parser()._subparsers._group_actions[0].choices["train"].format_help()
    assert "--lambda-edge" in helps and "--edge-weight" not in helps


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--lambda-edge", "nan"], "finite"),
        (["--lambda-edge", "inf"], "finite"),
        (["--iterations", "x"], "invalid int"),
        (["--backend", "gpu"], "invalid choice"),
        (["--eval-at", "7000,x"], "positive iterations"),
    ],
)
def test_bad_flags_are_one_line_usage_errors(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        parse("train", "D", "--out", "R", *argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--lambda-edge", "-1"], "LossConfig.lambda_edge must be >= 0, got -1"),
        (["--iterations", "0"], "TrainConfig.iterations must be >= 1, got 0"),
        (["--lambda-ssim", "1.5"], "LossConfig.lambda_ssim must be <= 1"),
        (["--test-every", "-1"], "TrainConfig.test_every must be >= 0"),
        (["--background", "0,0,2"], "want black, white, random or R,G,B"),
    ],
)
def test_out_of_range_values_stop_with_one_sentence(argv, message, tmp_path, capsys):
    try:
        code = main(["train", str(tmp_path), "--out", str(tmp_path / "r"), *argv])
    except SystemExit as exc:  # argparse's usage error
        code = exc.code
    err = capsys.readouterr().err
    assert code in (1, 2) and message in err and "Traceback" not in err
    assert not (tmp_path / "r").exists()  # nothing half-written


def test_config_json_stays_strict_json_and_refuses_nan(tmp_path):
    cfg = TrainConfig(data="D", out="R")
    cfg.save(tmp_path / "config.json")
    json.loads((tmp_path / "config.json").read_text())  # strict: no NaN could be in it
    assert load_config(tmp_path / "config.json") == cfg
    d = cfg.to_dict()
    d["loss"]["lambda_edge"] = math.nan
    with pytest.raises(ValueError, match="finite"):
        TrainConfig.from_dict(d)
    with pytest.raises(ValueError, match="finite"):
        dataclasses.replace(LossConfig(), lambda_edge=math.inf)


def test_with_values_sets_dotted_keys_and_validates():
    cfg = with_values(TrainConfig(), {"densify.max_gaussians": 5, "eval_at": [10, 20]})
    assert cfg.densify.max_gaussians == 5 and cfg.eval_at == (10, 20)
    with pytest.raises(ValueError, match="unknown TrainConfig setting 'nope'"):
        with_values(TrainConfig(), {"nope": 1})
    with pytest.raises(ValueError, match="group of settings"):
        with_values(TrainConfig(), {"loss": 1})
    with pytest.raises(ValueError, match="max_gaussians must be >= 1"):
        with_values(TrainConfig(), {"densify.max_gaussians": 0})


def test_a_misspelt_setting_is_refused_instead_of_ignored():
    """Setting an attribute no option has (a benchmark once wrote densify.densify_start for
    densify.start_iter) raises, instead of adding a field nothing reads."""
    cfg = TrainConfig()
    cfg.densify.start_iter = 7
    assert cfg.densify.start_iter == 7
    with pytest.raises(AttributeError, match="DensifyConfig has no option 'densify_start'"):
        cfg.densify.densify_start = 7
    with pytest.raises(AttributeError, match="TrainConfig has no option 'lamda_edge'"):
        cfg.lamda_edge = 0.1
    assert dataclasses.replace(cfg, seed=3).seed == 3
