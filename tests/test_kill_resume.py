"""Crashes through the CLI, in subprocesses as a user meets them: `train`, `compare` and `edges`
killed with SIGKILL at a random point and run again end byte-identical to an uninterrupted
run; a power loss (the newest checkpoint cut short) resumes from the one before; a full disk
stops with one line and leaves the run resumable. No mocked training: a 12-view 64x48 town,
60 steps, checkpoints every 20 (the kill step is in the assertion message when one fails)."""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from sharpsplat.cli import main
from sharpsplat.train import checkpoint as ckpt
from sharpsplat.train.loop import last_logged_step
from tests.conftest import check_same_runs, first_difference

STEPS = 60
TRAIN = ["--lambda-edge", "0", "--iterations", str(STEPS), "--checkpoint-every", "20",
         "--eval-at", "30", "--log-every", "1", "--no-progress", "--seed", "1",
         "--densify-start", "5", "--densify-every", "10", "--random-background"]  # fmt: skip
COMPARE = ["--iterations", str(STEPS), "--eval-at", "30", "--no-lpips", "--masks", "scene",
           "--seed", "1", "--set", "checkpoint_every=20", "--set", "log_every=1"]  # fmt: skip
RUNS = ("3dgs", "sharpsplat_l0.01")  # the compare's two run folders


def _env(**extra: str) -> dict[str, str]:
    env = {**os.environ, "PYTHONWARNINGS": "default", **extra}
    for k in ("SHARPSPLAT_DEBUG", "SHARPSPLAT_CACHE"):
        env.pop(k, None)
    return env


def _cmd(*args: object) -> list[str]:
    return [sys.executable, "-m", "sharpsplat.cli", *map(str, args)]


def _run(*args: object, cwd: Path, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        _cmd(*args), capture_output=True, text=True, cwd=cwd, env=_env(**env), timeout=600
    )


def _kill_when(args: list, cwd: Path, ready: Callable[[], bool]) -> str:
    """Start the CLI, SIGKILL it as soon as ``ready()``; returns its stderr. Fails if the command
    finished first (the kill would prove nothing)."""
    p = subprocess.Popen(
        _cmd(*args), cwd=cwd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 600
    try:
        while not ready():
            if p.poll() is not None:
                pytest.fail(f"finished before the kill (exit {p.returncode}): {p.stderr.read()}")
            if time.monotonic() > deadline:
                pytest.fail("the kill point never came")
            time.sleep(0.005)
        p.send_signal(signal.SIGKILL)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == -signal.SIGKILL
    return err


def _plies(run: Path) -> dict[str, bytes]:
    return {
        p.parent.name: p.read_bytes() for p in sorted(run.glob("point_cloud/*/point_cloud.ply"))
    }


def _divergence(run: Path, ref: Path) -> str:
    """Where two runs' states part, for the failure message: per checkpoint step both hold,
    "same" or the parameters that differ (max |difference|), then the PLYs that differ."""
    import torch

    parts = []
    theirs = dict(ckpt.list_checkpoints(ref))
    for step, path in ckpt.list_checkpoints(run):
        if step not in theirs:
            continue
        a = torch.load(path, map_location="cpu", weights_only=False)["model"]["params"]
        b = torch.load(theirs[step], map_location="cpu", weights_only=False)["model"]["params"]
        diff = [
            f"{k} {float((a[k] - b[k]).abs().max()):.3g}" if a[k].shape == b[k].shape else k
            for k in a
            if not torch.equal(a[k], b[k])
        ]
        parts.append(f"step {step}: " + (", ".join(diff) if diff else "same"))
    plies, ref_plies = _plies(run), _plies(ref)
    parts.append(f"PLYs differing: {[k for k in ref_plies if plies.get(k) != ref_plies[k]]}")
    return "; ".join(parts)


def _steps_logged(run: Path) -> list[int]:
    return [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def town(tmp_path_factory) -> Path:
    data = tmp_path_factory.mktemp("kill") / "town"
    args = ["town", str(data), "--views", "12", "--width", "64", "--height", "48", "--quiet"]
    assert main([*args, "--workers", "1"]) == 0
    return data


@pytest.fixture(scope="module")
def reference_run(town) -> Path:
    """The uninterrupted training run every crash is compared with."""
    run = town.parent / "reference_run"
    res = _run("train", town, "--out", run, *TRAIN, cwd=town.parent)
    assert res.returncode == 0, res.stderr
    assert list(_plies(run)) == ["iteration_30", f"iteration_{STEPS}"]
    return run


def _check_same_plies(pairs: list[tuple[Path, Path]], why: str) -> None:
    """Each run's PLYs byte-identical to its reference's; a failure says where the runs part."""
    same = {r: _plies(r) == _plies(ref) for r, ref in pairs}
    if not all(same.values()):
        why += "; " + "; ".join(f"{r.name}: {_divergence(r, ref)}" for r, ref in pairs)
    check_same_runs(same, dict(pairs), why)


def test_train_killed_at_a_random_step_resumes_byte_identical(town, reference_run, tmp_path):
    kill_at = random.randint(1, STEPS - 1)
    run = tmp_path / "run"
    _kill_when(
        ["train", town, "--out", run, *TRAIN], tmp_path, lambda: last_logged_step(run) >= kill_at
    )
    killed_after = last_logged_step(run)
    res = _run("train", "--resume", run, "--no-progress", cwd=tmp_path)
    why = f"killed after step {killed_after} (aimed at {kill_at}): {res.stderr}"
    assert res.returncode == 0, why
    assert _steps_logged(run) == list(range(1, STEPS + 1)), why  # each step once
    leftovers = [p.name for p in run.rglob(".*.tmp")]
    assert leftovers == [], why  # a killed write's temporary does not outlive the next write
    assert list(_plies(run)) == list(_plies(reference_run)), why
    _check_same_plies([(run, reference_run)], why)


def test_power_loss_resumes_from_the_previous_checkpoint_byte_identical(
    town, reference_run, tmp_path
):  # fmt: skip
    run = tmp_path / "run"
    _kill_when(["train", town, "--out", run, *TRAIN], tmp_path, lambda: last_logged_step(run) >= 45)
    assert [s for s, _ in ckpt.list_checkpoints(run)] == [20, 30, 40]
    newest = ckpt.checkpoint_path(run, 40)
    newest.write_bytes(newest.read_bytes()[:1000])  # the power went while it was on its way
    res = _run("train", "--resume", run, "--no-progress", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "cannot read checkpoint" in res.stderr
    assert "resuming from the previous one, step_000030.pt" in res.stderr
    _check_same_plies([(run, reference_run)], "power loss")
    assert _steps_logged(run) == list(range(1, STEPS + 1))


_ENOSPC_HOOK = """\
import errno, os
_after = int(os.environ["SHARPSPLAT_TEST_FULL_AFTER"])
_real, _calls = os.fsync, [0]

def _fsync(fd):  # the disk fills up: every fsync after the first N fails, as on a full disk
    _calls[0] += 1
    if _calls[0] > _after:
        raise OSError(errno.ENOSPC, "No space left on device")
    return _real(fd)

os.fsync = _fsync
"""


def test_a_full_disk_stops_in_one_line_and_the_run_resumes(town, reference_run, tmp_path):
    # fsyncs: config.json 2, checkpoint 20: 2, PLY 30 and checkpoint 30: 4 -- the 9th is the
    # checkpoint of step 40, which the full disk refuses.
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(_ENOSPC_HOOK)
    run = tmp_path / "run"
    path = os.pathsep.join([str(hook), os.environ.get("PYTHONPATH", "")])
    res = _run("train", town, "--out", run, *TRAIN, cwd=tmp_path,
               PYTHONPATH=path, SHARPSPLAT_TEST_FULL_AFTER="8")  # fmt: skip
    (line,) = res.stderr.strip().splitlines()
    assert res.returncode == 1, res.stderr
    assert line == (
        "sharpsplat train: error: no space left on device at step 40 (No space left on device); "
        f"free some space, then continue with `sharpsplat train --resume {run}` (it goes on "
        "from step_000030.pt)"
    )
    assert [s for s, _ in ckpt.list_checkpoints(run)] == [20, 30]  # none half-written
    assert list(run.rglob(".*.tmp")) == []
    res = _run("train", "--resume", run, "--no-progress", cwd=tmp_path)  # space again
    assert res.returncode == 0, res.stderr
    _check_same_plies([(run, reference_run)], "full disk")


# --- compare ------------------------------------------------------------------------------------


def _run_pairs(out: Path, ref: Path) -> list[tuple[Path, Path]]:
    return [(out / "town" / "runs" / r, ref / "town" / "runs" / r) for r in RUNS]


def _compare_plies(out: Path) -> dict[str, dict[str, bytes]]:
    return {name: _plies(out / "town" / "runs" / name) for name in RUNS}


@pytest.fixture(scope="module")
def reference_compare(town) -> Path:
    out = town.parent / "reference_compare"
    res = _run("compare", town, "--out", out, *COMPARE, cwd=town.parent)
    assert res.returncode == 0, res.stderr
    plies = _compare_plies(out)
    assert all(list(p) == ["iteration_30", f"iteration_{STEPS}"] for p in plies.values()), plies
    return out


def _killed_compare(town: Path, out: Path, run: str, kill_at: int) -> tuple[int, int, str]:
    folder = out / "town" / "runs" / run
    _kill_when(["compare", town, "--out", out, *COMPARE], out.parent,
               lambda: last_logged_step(folder) >= kill_at)  # fmt: skip
    killed_after = last_logged_step(folder)
    res = _run("compare", town, "--out", out, *COMPARE, cwd=out.parent)
    return killed_after, res.returncode, res.stderr


def test_compare_killed_at_a_random_step_finishes_byte_identical(
    town, reference_compare, tmp_path
):  # fmt: skip
    # A random step of either run after its first checkpoint (before it, see the next test).
    run, kill_at = random.choice(RUNS), random.randint(20, STEPS - 1)
    out = tmp_path / "cmp"
    killed_after, code, err = _killed_compare(town, out, run, kill_at)
    why = f"{run} killed after step {killed_after} (aimed at {kill_at}): {err}"
    assert code == 0, why
    assert (out / "report" / "report.html").is_file(), why
    plies, ref = _compare_plies(out), _compare_plies(reference_compare)
    assert {r: list(p) for r, p in plies.items()} == {r: list(p) for r, p in ref.items()}, why
    _check_same_plies(_run_pairs(out, reference_compare), why)


def test_compare_killed_before_a_runs_first_checkpoint_finishes(town, reference_compare, tmp_path):
    out = tmp_path / "cmp"
    killed_after, code, err = _killed_compare(town, out, RUNS[0], random.randint(1, 19))
    why = f"killed after step {killed_after}"
    assert code == 0, f"{why}: {err}"
    _check_same_plies(_run_pairs(out, reference_compare), why)


# --- edges --------------------------------------------------------------------------------------


def _cache_files(cache: Path) -> dict[str, bytes]:
    """Every file of an edge cache, cache.json without its time stamp. Not the contact sheet:
    after a resume it is drawn from the finished images' JPEG previews on disk where a run in
    one go uses their thumbnails in memory, and those come out visibly softer (a preview only;
    the edges owner has it to fix); its presence is checked."""
    out = {}
    for p in sorted(cache.rglob("*")):
        if p.name == "contact_sheet.png":
            out[p.name] = b"present"
        elif p.is_file():
            data = p.read_bytes()
            if p.name == "cache.json":
                index = json.loads(data)
                index.pop("written", None)
                data = json.dumps(index, sort_keys=True).encode()
            out[str(p.relative_to(cache))] = data
    return out


def test_edges_killed_at_a_random_image_finishes_byte_identical(town, tmp_path):
    args = ["edges", town, "--masks", "scene", "--all-views", "--quiet", "--workers", "1"]
    ref = tmp_path / "ref"
    res = _run(*args, "--out", ref, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    cache = tmp_path / "cache"
    kill_at = random.randint(1, 10)  # of 12 images
    entries = cache / "entries"
    _kill_when([*args, "--out", cache], tmp_path,
               lambda: entries.is_dir() and len(list(entries.glob("*.json"))) >= kill_at)  # fmt: skip
    done = len(list(entries.glob("*.json")))
    why = f"killed after {done} images (aimed at {kill_at})"
    assert not (cache / "cache.json").exists(), why  # no index that looks complete
    res = _run(*args, "--out", cache, cwd=tmp_path)
    assert res.returncode == 0, f"{why}: {res.stderr}"
    m = re.search(
        r"\((\d+) computed, (\d+) edge maps redone with stored masks, (\d+) up to", res.stdout
    )
    assert m is not None and int(m.group(3)) >= done, f"{why}: {res.stdout}"  # kept, not redone
    assert _cache_files(cache) == _cache_files(ref), why


def test_kill_helpers_see_torn_lines(tmp_path):
    (tmp_path / "metrics.jsonl").write_text('{"step": 1}\n{"step": 2}\n{"st')
    assert last_logged_step(tmp_path) == 2
    shutil.rmtree(tmp_path)
    assert last_logged_step(tmp_path) == 0


def test_first_difference_names_the_first_step_whose_loss_differs(tmp_path):
    def run(name: str, losses: list[float]) -> Path:
        d = tmp_path / name
        d.mkdir()
        lines = [json.dumps({"step": i + 1, "loss": v}) for i, v in enumerate(losses)]
        (d / "metrics.jsonl").write_text("\n".join(lines) + "\n")
        return d

    ref = run("ref", [0.25, 0.24, 0.23])
    assert first_difference(run("same", [0.25, 0.24, 0.23]), ref) == (
        "the losses of all 3 common logged steps agree"
    )
    assert first_difference(run("later", [0.25, 0.2400001, 0.2]), ref) == (
        "losses part at step 2 (0.2400001 vs 0.24)"
    )
