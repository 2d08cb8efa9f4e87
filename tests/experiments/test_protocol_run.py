"""benchmarks/protocol.py run_one: an interrupted run resumes from its checkpoint and scores
exactly as an uninterrupted one; --rerun (fresh) trains again from scratch."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.conftest import load_benchmark


@pytest.fixture
def protocol(tmp_path, monkeypatch):
    mod = load_benchmark("protocol", "protocol_run")
    from sharpsplat.cli import main

    town = tmp_path / "town"
    args = ["town", str(town), "--views", "12", "--width", "64", "--height", "48", "--quiet"]
    assert main([*args, "--workers", "1"]) == 0
    monkeypatch.setattr(mod, "SCENES", {"tiny": {"downscale": 1, "masks": "scene"}})
    monkeypatch.setattr(mod, "scene_dir", lambda name: town)
    monkeypatch.setattr(mod, "BUILD", tmp_path / "build")
    monkeypatch.setattr(mod, "RESULTS", tmp_path / "results")
    monkeypatch.setattr(mod, "mesh_geometry", lambda run, it, data: None)  # TSDF: not tested here
    return mod


def _ply(protocol, method="sharpsplat") -> bytes:
    run = protocol.BUILD / "runs" / "tiny" / "nearcam" / method / "it30_seed1"
    return (run / "point_cloud" / "iteration_30" / "point_cloud.ply").read_bytes()


def test_an_interrupted_run_resumes_and_scores_as_an_uninterrupted_one(protocol, monkeypatch):
    import shutil

    import sharpsplat.experiments.runs as compare  # ensure_run trains through runs.train

    # checkpoints every 10 steps: the trainer's every-1000 scaled to this run
    monkeypatch.setitem(protocol.CONFIGS, "nearcam", {**protocol.CONFIGS["nearcam"],
                                                      "checkpoint_every": 10})  # fmt: skip
    (path,) = protocol.run_one("tiny", "nearcam", "sharpsplat", 1, 30)
    reference, ref_rec = _ply(protocol), json.loads(path.read_text())
    assert "resumed_from_step" not in ref_rec
    assert ref_rec["scene_sha"] == protocol.scene_fingerprint(protocol.scene_dir("tiny"))

    real_train = compare.train

    def killed_at_20(cfg, scene=None, stop_after=None):  # cut off after its step-20 checkpoint
        real_train(cfg, scene=scene, stop_after=20)
        raise KeyboardInterrupt

    shutil.rmtree(protocol.BUILD / "runs")
    monkeypatch.setattr(compare, "train", killed_at_20)
    with pytest.raises(KeyboardInterrupt):
        protocol.run_one("tiny", "nearcam", "sharpsplat", 1, 30)
    monkeypatch.setattr(compare, "train", real_train)
    (path,) = protocol.run_one("tiny", "nearcam", "sharpsplat", 1, 30)
    rec = json.loads(path.read_text())
    assert _ply(protocol) == reference  # resumed, bit for bit
    assert rec["resumed_from_step"] == 20 and rec["train_wall_s"] > 0
    assert rec["mean"] == ref_rec["mean"]
    # fresh (--rerun): trained again from step 0, the same run again
    (path,) = protocol.run_one("tiny", "nearcam", "sharpsplat", 1, 30, fresh=True)
    assert "resumed_from_step" not in json.loads(path.read_text())
    assert _ply(protocol) == reference
    # a cut-off run of other settings (older code): not resumed, trained again from scratch
    shutil.rmtree(protocol.BUILD / "runs")
    monkeypatch.setattr(compare, "train", killed_at_20)
    with pytest.raises(KeyboardInterrupt):
        protocol.run_one("tiny", "nearcam", "sharpsplat", 1, 30)
    monkeypatch.setattr(compare, "train", real_train)
    run = protocol.BUILD / "runs" / "tiny" / "nearcam" / "sharpsplat" / "it30_seed1"
    cfg = json.loads((run / "config.json").read_text())
    cfg["densify"]["grad_threshold"] = 1e-3
    (run / "config.json").write_text(json.dumps(cfg))
    (path,) = protocol.run_one("tiny", "nearcam", "sharpsplat", 1, 30)
    assert "resumed_from_step" not in json.loads(path.read_text())
    assert _ply(protocol) == reference


def test_part_way_scores_are_written_when_reached(protocol, monkeypatch):
    """A long run's part-way score (iteration 2000 of 7000; here 10 of 30) is on disk as soon
    as the run passes it, so a machine lost later keeps it; stopping there changes nothing."""
    import shutil

    import sharpsplat.experiments.runs as compare

    monkeypatch.setattr(protocol, "PART_WAY", ())
    protocol.run_one("tiny", "nearcam", "3dgs", 1, 30)  # scored at 30 only: one chunk
    reference = _ply(protocol, "3dgs")
    shutil.rmtree(protocol.BUILD / "runs")
    shutil.rmtree(protocol.RESULTS)
    monkeypatch.setattr(protocol, "PART_WAY", (10,))
    real_train = compare.train

    def lost_after_the_first_chunk(cfg, scene=None, stop_after=None):
        if stop_after is None:  # the chunk after step 10: the machine goes away
            raise KeyboardInterrupt
        return real_train(cfg, scene=scene, stop_after=stop_after)

    monkeypatch.setattr(compare, "train", lost_after_the_first_chunk)
    with pytest.raises(KeyboardInterrupt):
        protocol.run_one("tiny", "nearcam", "3dgs", 1, 30)
    part = protocol.result_path("tiny", "nearcam", "3dgs", 10, 1, 30)
    assert part.is_file() and not protocol.result_path("tiny", "nearcam", "3dgs", 30, 1).is_file()
    early = json.loads(part.read_text())
    assert early["iteration"] == 10 and early["iterations"] == 30 and early["train_wall_s"] > 0

    monkeypatch.setattr(compare, "train", real_train)
    paths = protocol.run_one("tiny", "nearcam", "3dgs", 1, 30)
    assert [p.name for p in paths] == ["it10of30_seed1.json", "it30_seed1.json"]
    assert _ply(protocol, "3dgs") == reference  # stopped at 10 and went on: bit for bit
    late, final = (json.loads(p.read_text()) for p in paths)
    assert late["mean"] == early["mean"]  # the score written early stands
    assert final["resumed_from_step"] == 10  # from the stopping point's checkpoint, not step 0
    from sharpsplat.extensions import cpu_model

    assert final["machine"] == cpu_model() and final["machine"] != "x86_64"  # the CPU's name
    assert late["train_wall_s"] == final["train_wall_s"]  # rewritten with the whole run's time

    # A run that goes through in one call scores each iteration once (the part-way score is
    # kept, not evaluated again at the end), and stopping at 10 still changes nothing.
    import sharpsplat.evaluate.evaluate as E

    calls = []
    real_eval = E.evaluate_run
    monkeypatch.setattr(E, "evaluate_run", lambda run, **kw: calls.append(kw["iteration"])
                        or real_eval(run, **kw))  # fmt: skip
    protocol.run_one("tiny", "nearcam", "3dgs", 1, 30, fresh=True)
    assert calls == [10, 30]
    assert _ply(protocol, "3dgs") == reference


def test_runs_started_side_by_side_prepare_a_scene_once(tmp_path, monkeypatch):
    """Two `run`s of one scene (one per method, started together) must not both prepare it: SfM
    differs between processes, so the methods would train on different point sets."""
    import threading
    import time

    mod = load_benchmark("protocol", "protocol_lock")
    monkeypatch.setattr(mod, "BUILD", tmp_path / "build")
    out = tmp_path / "scene"
    inside, overlaps, prepared = [0], [], []

    def slow_prepare(name):  # the real one: return the folder if prepared, else prepare it
        inside[0] += 1
        overlaps.append(inside[0] > 1)
        if not out.is_dir():
            time.sleep(0.3)
            out.mkdir()
            prepared.append(name)
        inside[0] -= 1
        return out

    monkeypatch.setattr(mod, "_scene_dir", slow_prepare)
    got = []
    threads = [
        threading.Thread(target=lambda: got.append(mod.scene_dir("town96"))) for _ in range(2)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert got == [out, out]
    assert prepared == ["town96"] and overlaps == [False, False]


def test_an_interrupted_protocol_run_says_so_in_one_line(protocol, monkeypatch, capsys):
    """Ctrl-C of `protocol.py run` (the trainer saves, then raises TrainingInterrupted): exit
    130 and one line saying the same command goes on, not a traceback."""
    import sys

    import sharpsplat.experiments.runs as compare
    from sharpsplat.train.loop import TrainingInterrupted

    def interrupted(cfg, scene=None, stop_after=None):
        raise TrainingInterrupted("interrupted", Path(cfg.out), 17)

    monkeypatch.setattr(compare, "train", interrupted)
    monkeypatch.setattr(sys, "argv", ["protocol.py", "run", "--scene", "tiny", "--seeds", "1",
                                      "--iterations", "30"])  # fmt: skip
    assert protocol.main() == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["protocol: interrupted at step 17; the same command goes on from the last "
                   "checkpoint"]  # fmt: skip


def test_a_scene_prepared_again_is_named_before_training(protocol, monkeypatch, capsys):
    """Seeds added on a machine that prepared the scene again (different SfM points) would mix
    reconstructions: `run` says so before it trains, and not when the scene is the same."""
    import sharpsplat.experiments.runs as compare

    town = protocol.scene_dir("tiny")
    sha = protocol.scene_fingerprint(town)
    assert len(sha) == 16 and sha == protocol.scene_fingerprint(town)

    def stop(
        cfg, scene=None, stop_after=None
    ):  # what is said before training is all this test needs
        raise KeyboardInterrupt

    monkeypatch.setattr(compare, "train", stop)
    old = {"scene": "tiny", "config": "nearcam", "method": "3dgs", "seed": 1, "iterations": 30,
           "iteration": 30, "scene_sha": sha}  # fmt: skip
    protocol._write_json(protocol.result_path("tiny", "nearcam", "3dgs", 30, 1), old)
    with pytest.raises(KeyboardInterrupt):
        protocol.run_one("tiny", "nearcam", "3dgs", 2, 30)
    assert "prepared again" not in capsys.readouterr().err
    old["scene_sha"] = "0123456789abcdef"
    protocol._write_json(protocol.result_path("tiny", "nearcam", "3dgs", 30, 1), old)
    with pytest.raises(KeyboardInterrupt):
        protocol.run_one("tiny", "nearcam", "3dgs", 2, 30)
    err = capsys.readouterr().err
    assert f"tiny was prepared again here (scene {sha})" in err and "0123456789abcdef" in err
    # another configuration's runs, or another method's other seeds, are not this run's peers
    for cfg_, method_, seed_ in (("inria", "3dgs", 2), ("nearcam", "sharpsplat", 1)):
        protocol._write_json(
            protocol.result_path("tiny", "nearcam", "3dgs", 30, 1), {**old, "scene_sha": sha}
        )
        rec = {**old, "config": cfg_, "method": method_, "seed": seed_}
        protocol._write_json(protocol.result_path("tiny", cfg_, method_, 30, seed_), rec)
        with pytest.raises(KeyboardInterrupt):
            protocol.run_one("tiny", "nearcam", "3dgs", 2, 30)
        assert "prepared again" not in capsys.readouterr().err
    # its own method's other seeds are (sharpsplat seed 1 on the other scene)
    with pytest.raises(KeyboardInterrupt):
        protocol.run_one("tiny", "nearcam", "sharpsplat", 2, 30)
    assert "prepared again" in capsys.readouterr().err
    # a changed point file is a different reconstruction
    points = town / "sparse" / "0" / "points3D.bin"
    points.write_bytes(points.read_bytes() + b"\0")
    assert protocol.scene_fingerprint(town) != sha
