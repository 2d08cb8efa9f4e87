"""`compare --jobs N`: runs side by side in worker processes (experiments/parallel.py).

Through the CLI in subprocesses, as a user meets it: the same bytes as the runs trained one
after the other with the same threads, a worker's error in one line, Ctrl-C and a killed parent
leave resumable runs and no orphan, and a re-run finishes them byte-identical.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sharpsplat.cli import main
from sharpsplat.experiments.parallel import resolve_jobs
from sharpsplat.train.loop import last_logged_step
from tests.conftest import check_same_runs

STEPS = 60
COMPARE = ["--iterations", str(STEPS), "--eval-at", "30", "--no-lpips", "--masks", "scene",
           "--seed", "1", "--set", "checkpoint_every=20", "--set", "log_every=1"]  # fmt: skip
RUNS = ("3dgs", "sharpsplat_l0.01")


def _cmd(*args: object) -> list[str]:
    return [sys.executable, "-m", "sharpsplat.cli", *map(str, args)]


def _env(threads: int) -> dict[str, str]:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    env.pop("SHARPSPLAT_DEBUG", None)
    return env


def _compare(town: Path, out: Path, *extra: object, threads: int) -> subprocess.CompletedProcess:
    return subprocess.run(_cmd("compare", town, "--out", out, *COMPARE, *extra),
                          capture_output=True, text=True, env=_env(threads), timeout=600)  # fmt: skip


def _check_same(out: Path, ref_plies: dict[str, bytes], town: Path, why: str) -> None:
    """The runs' PLYs equal the one-thread sequential compare's (a failure says at which
    logged step each differing run parts: tests/conftest.py check_same_runs)."""
    plies = _plies(out)
    assert plies.keys() == ref_plies.keys(), why
    ref = town.parent / "sequential"  # one_thread_sequential's compare
    runs = {out / "town" / "runs" / r: ref / "town" / "runs" / r for r in RUNS}
    same = {d: all(plies[k] == ref_plies[k] for k in plies if k.startswith(d.name + "/"))
            for d in runs}  # fmt: skip
    check_same_runs(same, runs, why)


def _plies(out: Path) -> dict[str, bytes]:
    return {
        f"{r}/{p.parent.name}": p.read_bytes()
        for r in RUNS
        for p in sorted((out / "town" / "runs" / r).glob("point_cloud/*/point_cloud.ply"))
    }


def _children(pid: int) -> list[int]:
    """Direct children of ``pid`` (Linux /proc)."""
    kids: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids += [int(k) for k in (task / "children").read_text().split()]
    return kids


def _alive(pid: int) -> bool:
    """Running (a zombie waiting for its reaper does not count)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "\nState:\tZ" not in status


@pytest.fixture(scope="module")
def town(tmp_path_factory) -> Path:
    data = tmp_path_factory.mktemp("jobs") / "town"
    args = ["town", str(data), "--views", "12", "--width", "64", "--height", "48", "--quiet"]
    assert main([*args, "--workers", "1"]) == 0
    return data


@pytest.fixture(scope="module")
def one_thread_sequential(town) -> dict[str, bytes]:
    """The two runs one after the other, each on one thread: what two jobs on two threads give."""
    out = town.parent / "sequential"
    res = _compare(town, out, threads=1)
    assert res.returncode == 0, res.stderr
    plies = _plies(out)
    assert len(plies) == 4, plies.keys()
    return plies


def test_resolve_jobs():
    assert resolve_jobs(0, 2, "cpu", 2) == (2, 1)  # one per core
    assert resolve_jobs(0, 5, "cpu", 16) == (5, 3)  # no more than pending runs
    assert resolve_jobs(4, 10, "cpu", 2) == (2, 1)  # no more than cores
    assert resolve_jobs(0, 4, "cuda", 8) == (1, 8)  # one GPU: one at a time
    assert resolve_jobs(1, 4, "auto", 8) == (1, 8)
    with pytest.raises(ValueError, match="--jobs"):
        resolve_jobs(-1, 2, "cpu", 2)


def test_two_jobs_give_the_bytes_of_one_thread_runs(town, one_thread_sequential, tmp_path):
    res = _compare(town, tmp_path / "par", "--jobs", "2", threads=2)
    assert res.returncode == 0, res.stderr
    assert "2 at once (1 thread each)" in res.stdout
    _check_same(tmp_path / "par", one_thread_sequential, town, "two jobs")
    assert (tmp_path / "par" / "report" / "report.html").is_file()
    for r in RUNS:  # each run evaluated by its worker: the report read those
        assert (
            tmp_path / "par" / "town" / "runs" / r / "eval" / "iteration_60" / "metrics.json"
        ).is_file()


def test_a_workers_error_is_one_line(town, tmp_path):
    # a position learning rate that throws the model out of the scene: the trainer stops
    res = _compare(town, tmp_path / "bad", "--jobs", "2", "--set", "optim.means_lr_init=1e30",
                   threads=2)  # fmt: skip
    assert res.returncode == 1
    err = res.stderr.strip().splitlines()
    assert err[-1].startswith("sharpsplat compare: error: 3DGS: ") or err[-1].startswith(
        "sharpsplat compare: error: SharpSplat λ=0.01: "
    ), res.stderr
    assert "Traceback" not in res.stderr


def _started(town: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen(_cmd("compare", town, "--out", out, *COMPARE, "--jobs", "2"),
                            env=_env(2), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip


def _wait_for_steps(p: subprocess.Popen, out: Path, step: int) -> None:
    deadline = time.monotonic() + 300
    runs = [out / "town" / "runs" / r for r in RUNS]
    while min(last_logged_step(r) for r in runs) < step:
        assert p.poll() is None, f"finished before the signal: {p.stderr.read()}"
        assert time.monotonic() < deadline, "the runs never got there"
        time.sleep(0.005)


def test_parent_killed_leaves_no_orphan_and_resumes_byte_identical(
    town, one_thread_sequential, tmp_path
):  # fmt: skip
    out = tmp_path / "killed"
    p = _started(town, out)
    try:
        _wait_for_steps(p, out, 25)  # past both runs' first checkpoint (step 20)
        workers = _children(p.pid)
        assert len(workers) >= 2, workers  # (the spawn start-up may add its tracker process)
        p.send_signal(signal.SIGKILL)
        p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    deadline = time.monotonic() + 60
    while any(_alive(w) for w in workers):  # SIGTERM from the kernel: checkpoint, then exit
        assert time.monotonic() < deadline, "a worker outlived its parent"
        time.sleep(0.05)
    assert any(
        last_logged_step(out / "town" / "runs" / r) < STEPS for r in RUNS
    )  # cut off for real
    res = _compare(town, out, "--jobs", "2", threads=2)
    assert res.returncode == 0, res.stderr
    _check_same(out, one_thread_sequential, town, "parent killed")


def test_ctrl_c_saves_every_run_and_says_how_to_go_on(town, one_thread_sequential, tmp_path):
    out = tmp_path / "ctrl_c"
    p = subprocess.Popen(_cmd("compare", town, "--out", out, *COMPARE, "--jobs", "2"),
                         env=_env(2), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)  # fmt: skip
    try:
        _wait_for_steps(p, out, 25)
        os.killpg(p.pid, signal.SIGINT)  # as the terminal does: to the whole foreground group
        stdout, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, stderr
    assert "run the same command again to continue" in stdout + stderr
    res = _compare(town, out, "--jobs", "2", threads=2)
    assert res.returncode == 0, res.stderr
    _check_same(out, one_thread_sequential, town, "Ctrl-C")
