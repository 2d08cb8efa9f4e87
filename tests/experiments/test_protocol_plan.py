"""benchmarks/protocol.py: plan (missing seeds, part-way runs, hours left); verdict directions."""

from __future__ import annotations

import json

import pytest

from tests.conftest import load_benchmark


@pytest.fixture
def protocol(tmp_path):
    mod = load_benchmark("protocol", "protocol_plan_test")
    mod.RESULTS = tmp_path / "results"
    mod.TARGETS = (("town96", "nearcam-far", "3dgs", 7000, 3, "protocol"),
                   ("town96", "nearcam-far", "sharpsplat", 7000, 3, "protocol"),
                   ("town96", "2dgs-far", "3dgs", 7000, (2, 5), "2DGS"))  # fmt: skip
    return mod


def _result(mod, method: str, seed: int, iteration: int, iterations: int, wall: float) -> None:
    path = mod.result_path("town96", "nearcam-far", method, iteration, seed, iterations)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"scene": "town96", "config": "nearcam-far", "method": method,
                                "seed": seed, "iteration": iteration, "iterations": iterations,
                                "train_wall_s": wall}))  # fmt: skip


def _rows(text: str) -> dict[tuple[str, str], list[str]]:
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in text.splitlines()
            if ln.startswith("| town96")]  # fmt: skip
    return {(r[1], r[2]): r for r in rows}


def test_plan_counts_missing_seeds_part_way_runs_and_hours(protocol, tmp_path):
    _result(protocol, "3dgs", 1, 7000, 7000, 3600.0)
    _result(protocol, "sharpsplat", 1, 7000, 7000, 7200.0)
    _result(protocol, "3dgs", 2, 2000, 7000, 99999.0)  # iteration 2000 of a run: not finished
    runs = tmp_path / "runs"
    run = runs / "town96" / "nearcam-far" / "3dgs" / "it7000_seed2"
    ck = run / "checkpoints"
    ck.mkdir(parents=True)
    (run / "config.json").write_text("{}")  # a run folder as `run` writes it
    for step in (1000, 3500):
        (ck / f"step_{step:06d}.pt").write_bytes(b"")
    text = protocol.plan([runs])
    rows = _rows(text)
    r = rows[("nearcam-far", "3dgs")]
    # done 1/3; seeds 2 (half done) and 3 missing; the median wall of the configuration's
    # finished runs (any method): 5400 s = 1.5 h; left 0.5 + 1 runs = 2.25 core-h
    assert r[5:] == ["1/3", "2,3", "2 (3500)", "1.50", "2.2"]
    assert rows[("nearcam-far", "sharpsplat")][5:] == ["1/3", "2,3", "-", "1.50", "3.0"]
    # 2DGS: no finished 2DGS run to time it by (the 3DGS ones are another primitive)
    # (its seeds named: 2 and 5)
    assert rows[("2dgs-far", "3dgs")][5:] == ["0/2", "2,5", "-", "?", "?"]
    assert "6 runs missing: about 5 core-hours" in text
    assert "plus 2 runs with no finished run of their kind" in text
    assert ("python benchmarks/protocol.py run --scene town96 --config nearcam-far --method 3dgs "
            "--seeds 2,3 --iterations 7000") in text  # fmt: skip
    assert protocol.plan([runs], scene="fountain-P11").count("| town96") == 0


def test_plan_with_everything_done_lists_no_command(protocol):
    protocol.TARGETS = protocol.TARGETS[:1]
    for seed in (1, 2, 3):
        _result(protocol, "3dgs", seed, 7000, 7000, 3600.0)
    text = protocol.plan([])
    assert _rows(text)[("nearcam-far", "3dgs")][5:] == ["3/3", "-", "-", "1.00", "-"]
    assert "0 runs missing" in text and "Commands" not in text


def test_every_report_metric_has_a_direction(protocol):
    # verdict() must know, for each metric the report compares, which way is better
    for key, _ in protocol.REPORT_METRICS:
        assert protocol.verdict(key, -2.0, -1.0) != protocol.verdict(key, 1.0, 2.0)
    assert protocol.verdict("psnr_covisible", 0.03, 1.9) == "better"
    assert protocol.verdict("edge_loss", 0.03, 1.9) == "worse"
    assert protocol.verdict("psnr_covisible", -0.1, 1.9) == "not distinguishable"


def test_work_queue_puts_part_way_runs_first_then_pairs_seed_by_seed(protocol, tmp_path):
    _result(protocol, "3dgs", 1, 7000, 7000, 3600.0)
    runs = tmp_path / "runs"
    run = runs / "town96" / "nearcam-far" / "sharpsplat" / "it7000_seed3"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text("{}")
    (run / "checkpoints" / "step_003500.pt").write_bytes(b"")
    queue = protocol.work_queue([runs])
    order = [(it["config"], it["method"], it["seed"]) for it in queue]
    assert order == [("nearcam-far", "sharpsplat", 3),  # part-way: first
                     ("nearcam-far", "sharpsplat", 1),
                     ("nearcam-far", "3dgs", 2), ("nearcam-far", "sharpsplat", 2),
                     ("nearcam-far", "3dgs", 3),
                     ("2dgs-far", "3dgs", 2), ("2dgs-far", "3dgs", 5)]  # fmt: skip
    assert queue[0]["step"] == 3500 and queue[0]["hours"] == pytest.approx(0.5)  # half of 1 h left
    assert queue[-1]["hours"] is None  # no 2DGS run finished: never timed
    assert [it["why"] for it in protocol.work_queue([runs], purpose="2DGS")] == ["2DGS", "2DGS"]


def test_work_runs_jobs_at_a_time_skips_what_cannot_fit_and_stops_at_the_deadline(
    protocol, tmp_path
):
    import subprocess
    import sys
    import time

    started, peak = [], [0]
    live: list[subprocess.Popen] = []
    pid_file = tmp_path / "grandchild.pid"

    def launch(it):  # a child that sleeps its item's "secs"
        live[:] = [p for p in live if p.poll() is None]
        peak[0] = max(peak[0], len(live) + 1)
        started.append(it["name"])
        code = f"import time, sys; time.sleep({it['secs']}); sys.exit({it.get('rc', 0)})"
        if it["name"] == "long":  # forks a grandchild first, as the town's worker pool does
            code = (f"import subprocess, sys, time; g = subprocess.Popen([sys.executable, '-c', "
                    f"'import time; time.sleep(60)']); open({str(pid_file)!r}, 'w').write(str(g.pid)); "
                    "time.sleep(60)")  # fmt: skip
        p = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)  # as _launch
        live.append(p)
        return p

    def item(name, secs, hours, rc=0):
        return {"scene": "town96", "config": "c", "method": name, "iterations": 7000, "seed": 1,
                "step": 0, "hours": hours, "name": name, "secs": secs, "rc": rc}  # fmt: skip

    queue = [item("a", 0.1, 0.0001), item("too-long", 0.1, 5.0), item("b", 0.1, None),
             item("taken", 0.1, 0.0001), item("bad", 0.1, 0.0001, rc=3), item("long", 60, 0.0001)]  # fmt: skip
    said = []
    t0 = time.time()
    out = protocol.work(queue, 2, time.time() + 3.0, launch=launch, poll=0.05, grace=5.0,
                        say=said.append, busy=lambda it: it["name"] == "taken")  # fmt: skip
    assert time.time() - t0 < 20  # the 60 s child was stopped at the deadline
    assert started == ["a", "b", "bad", "long"] and peak[0] <= 2
    assert sorted(it["name"] for it in out["finished"]) == ["a", "b"]
    assert [it["name"] for it in out["failed"]] == ["bad"]
    assert [it["name"] for it in out["stopped"]] == ["long"]
    assert [it["name"] for it in out["left"]] == ["too-long"]  # 5 h never fit in 3 s
    assert [it["name"] for it in out["busy"]] == ["taken"]  # another process trains it
    assert any("failed (exit 3)" in m for m in said) and any("stopping" in m for m in said)
    # the stopped child's whole process group went: its grandchild too
    import os

    grandchild = int(pid_file.read_text())
    for _ in range(100):
        try:
            os.kill(grandchild, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        os.kill(grandchild, 9)
        raise AssertionError("the stopped run's grandchild outlived it")


def test_wall_estimate_prefers_runs_timed_on_this_cpu(protocol):
    def rec(wall, machine, config="nearcam-far"):
        return {"scene": "town96", "config": config, "method": "3dgs", "seed": 1, "iteration": 7000,
                "iterations": 7000, "train_wall_s": wall, "machine": machine}  # fmt: skip

    recs = [rec(1000.0, "AMD EPYC"), rec(3000.0, "AMD EPYC"), rec(9000.0, "Intel Xeon")]
    est = protocol._wall_estimate
    assert est(recs, "town96", "nearcam-far", 7000, machine="AMD EPYC") == 2000.0
    assert est(recs, "town96", "nearcam-far", 7000, machine="Intel Xeon") == 9000.0
    assert est(recs, "town96", "nearcam-far", 7000, machine="elsewhere") == 3000.0  # all three
    # the configuration first, then any of the primitive's (this CPU first in each)
    assert (
        est([rec(500.0, "x", "nearcam")] + recs[2:], "town96", "nearcam-far", 7000, machine="x")
        == 9000.0
    )
    assert est([rec(500.0, "x", "nearcam")], "town96", "nearcam-far", 7000, machine="x") == 500.0
    assert est(recs, "town96", "2dgs-far", 7000, machine="AMD EPYC") is None


def test_a_budget_never_run_is_scaled_from_a_shorter_one(protocol):
    def rec(config, it, wall, machine="x"):
        return {"scene": "town96", "config": config, "method": "3dgs", "seed": 1, "iteration": it,
                "iterations": it, "train_wall_s": wall, "machine": machine}  # fmt: skip

    # 2DGS ran only 2000 steps (600 s); two other configurations ran 2000 and 7000 and took
    # 8x and 12x as long for the longer budget: the median ratio, 10, scales 2DGS's 600 s.
    recs = [rec("2dgs-far", 2000, 600.0), rec("nearcam-far", 2000, 100.0),
            rec("nearcam-far", 7000, 800.0), rec("nearcam", 2000, 100.0), rec("nearcam", 7000, 1200.0),
            # part-way scores of a longer run are not a budget of their own
            {**rec("2dgs-far", 2000, 9e9), "iterations": 7000}]  # fmt: skip
    assert protocol._scaled_estimate(recs, "town96", "2dgs-far", 7000, machine="x") == 6000.0
    assert protocol._wall_estimate(recs, "town96", "2dgs-far", 7000, machine="x") is None
    # nothing shorter of its own, or no configuration with both budgets: no estimate
    assert protocol._scaled_estimate(recs, "town96", "2dgs-far", 2000, machine="x") is None
    assert protocol._scaled_estimate(recs[:1], "town96", "2dgs-far", 7000, machine="x") is None
    _, _, _, wall, scaled = protocol._target_status(
        recs, [], "town96", "2dgs-far", "3dgs", 7000, 2, "x"
    )
    assert (wall, scaled) == (6000.0, True)
    _, _, _, wall, scaled = protocol._target_status(
        recs, [], "town96", "nearcam", "3dgs", 7000, 2, "x"
    )
    assert (wall, scaled) == (1200.0, False)


def test_a_run_trained_by_another_process_is_not_trained_twice(protocol, tmp_path, capsys):
    """`run` holds a lock per run while it trains: a second `run` (or `work`) of the same seed
    passes it over instead of resuming the same checkpoint beside the first."""
    import argparse

    protocol.BUILD = tmp_path / "build"
    it = {
        "scene": "town96",
        "config": "nearcam-far",
        "method": "3dgs",
        "iterations": 7000,
        "seed": 2,
    }
    assert not protocol.run_busy(it)
    with protocol._run_lock("town96", "nearcam-far", "3dgs", 7000, 2) as mine:
        assert mine and protocol.run_busy(it)
        # the second process is simulated by a second open file description: flock is per open
        args = argparse.Namespace(scene="town96", config="nearcam-far", method="3dgs",
                                  iterations=7000, seeds="2", rerun=False)  # fmt: skip
        assert protocol._run_seeds(args) == 0  # trains nothing (run_one would need the scene)
        assert "seed 2: another process is training it now; skipped" in capsys.readouterr().err
    assert not protocol.run_busy(it)  # released
