"""Bad inputs and hostile file systems through the CLI: one line on stderr, exit 1, nothing
half-written (issue "Nothing silently wrong"). More cases live beside each verb's tests."""

from __future__ import annotations

import errno
import json
import subprocess
import sys
from pathlib import Path

import pytest

from sharpsplat import atomic
from sharpsplat.cli import main
from sharpsplat.train import checkpoint as ckpt


def _one_line_error(capsys, code: int, want: str) -> str:
    err = capsys.readouterr().err.strip()
    assert code == 1, err
    assert len(err.splitlines()) == 1 and want in err and "Traceback" not in err, err
    return err


def test_output_under_a_file_is_one_line_for_town_and_train(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    code = main(["town", str(blocker / "town"), "--views", "2", "--width", "16", "--height", "16",
                 "--quiet"])  # fmt: skip
    _one_line_error(capsys, code, "a part of that path is a file, not a folder")
    assert not (tmp_path / "a_file.tmp").exists()


def test_a_broken_pipe_is_quiet():
    # `sharpsplat ... | head`: the reader goes away mid-output; no traceback, the shell's
    # SIGPIPE status. A stand-in verb prints far more than a pipe buffer holds.
    code = (
        "import sys, types; import sharpsplat.cli as c\n"
        "m = types.ModuleType('loud'); m.add_arguments = lambda p: None\n"
        "m.run = lambda a: [print('x' * 100) for _ in range(100000)]\n"
        "sys.modules['loud'] = m; c.VERBS['loud'] = ('loud', 'prints a lot')\n"
        "sys.exit(c.main(['loud']))\n"
    )
    p = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    p.stdout.close()  # the reader is gone: the child's writes fail with EPIPE
    err = p.stderr.read().decode()
    assert p.wait() == 141 and err == "", err


def test_a_full_disk_is_one_line_and_the_cache_resumes(tmp_path, monkeypatch, capsys):
    data = tmp_path / "town"
    town = ["town", str(data), "--views", "3", "--width", "24", "--height", "16", "--quiet"]
    assert main([*town, "--workers", "1"]) == 0
    real = atomic.os.fsync

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic.os, "fsync", full)
    edges = ["edges", str(data), "--masks", "scene", "--quiet", "--no-previews", "--workers", "1"]
    _one_line_error(capsys, main(edges), "free some space, then run the same command again")
    assert not (data / "edges" / "cache.json").exists()  # no finished-looking cache
    monkeypatch.setattr(atomic.os, "fsync", real)
    assert main(edges) == 0  # the same command again, once there is space
    assert (data / "edges" / "cache.json").is_file()


def test_atomic_writes_are_durable_and_clean_up_after_killed_writes(tmp_path, monkeypatch):
    synced = []
    real = atomic.os.fsync
    monkeypatch.setattr(atomic.os, "fsync", lambda fd: (synced.append(fd), real(fd)))
    stale = tmp_path / ".out.json.abc123.tmp"  # what a killed write leaves
    stale.write_text("half")
    other = tmp_path / ".other.json.abc123.tmp"  # another target's: not ours to remove
    other.write_text("half")
    atomic.atomic_write_text(tmp_path / "out.json", "{}\n")
    assert (tmp_path / "out.json").read_text() == "{}\n"
    assert len(synced) == 2  # the file's data and its folder's entry
    assert not stale.exists() and other.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.json.abc123.tmp", "out.json"]


def test_resume_falls_back_to_the_newest_checkpoint_that_loads(tmp_path):
    for step in (10, 20):
        ckpt.save_checkpoint(ckpt.checkpoint_path(tmp_path, step), {"step": step})
    newest = ckpt.checkpoint_path(tmp_path, 20)
    newest.write_bytes(newest.read_bytes()[:40])  # a power loss cut it short
    with pytest.warns(UserWarning, match="resuming from the previous one, step_000010.pt"):
        path, state = ckpt.load_latest_checkpoint(tmp_path)
    assert path.name == "step_000010.pt" and state["step"] == 10
    ckpt.checkpoint_path(tmp_path, 10).write_bytes(b"junk")
    with pytest.raises(RuntimeError, match="no checkpoint of .* can be read"):
        ckpt.load_latest_checkpoint(tmp_path)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        ckpt.load_latest_checkpoint(tmp_path / "empty")


def _train_args(tmp_path, iterations: int = 12) -> tuple[list[str], Path]:
    data = tmp_path / "town"
    if not data.is_dir():
        town = ["town", str(data), "--views", "4", "--width", "24", "--height", "16", "--quiet"]
        assert main([*town, "--workers", "1"]) == 0
    run = tmp_path / "run"
    args = ["train", str(data), "--out", str(run), "--lambda-edge", "0"]
    args += ["--iterations", str(iterations), "--checkpoint-every", "4", "--keep-checkpoints", "5"]
    return [*args, "--no-progress"], run


def test_power_loss_and_a_torn_log_resume_from_the_previous_checkpoint(tmp_path, capsys):
    args, run = _train_args(tmp_path, iterations=8)
    assert main(args) == 0  # checkpoints at 4 and 8
    newest = ckpt.checkpoint_path(run, 8)
    newest.write_bytes(newest.read_bytes()[:100])  # the power went during that write
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"step": 9, "lo')  # and a log line was cut short
    with pytest.warns(UserWarning, match="resuming from the previous one, step_000004.pt"):
        assert main(["train", "--resume", str(run), "--iterations", "12", "--no-progress"]) == 0
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == 12  # each step once, from step 5 on


def test_a_run_stopped_before_its_first_checkpoint_starts_again(tmp_path, capsys):
    args, run = _train_args(tmp_path)
    run.mkdir()
    (run / "metrics.jsonl").write_text('{"step": 1}\n')
    from sharpsplat.config import TrainConfig

    TrainConfig(data=args[1], out=str(run), iterations=12).save(run / "config.json")
    with pytest.warns(UserWarning, match="stopped before its first checkpoint"):
        assert main(args) == 0  # no dead end between "use --resume" and "no checkpoint"
    assert (run / "point_cloud" / "iteration_12" / "point_cloud.ply").is_file()
