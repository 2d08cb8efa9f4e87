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


# --- Bad inputs, one subprocess each, as a user meets them ---------------------------------------
# Each case: the exit code (1, or 2 for a flag argparse refuses), exactly one line on stderr
# (`sharpsplat VERB: error: ...`, no traceback), and nothing half-written (the case's outputs
# absent). The cases run two at a time in one fixture, through tests/cli_server.py (a real
# subprocess per case is mostly torch being imported), each test then checks its own. docs/data.md, "What each input problem gives",
# lists them with what to do.

import dataclasses  # noqa: E402
import shutil  # noqa: E402
from collections.abc import Callable  # noqa: E402
from concurrent.futures import ThreadPoolExecutor  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image  # noqa: E402

from tests.cli_server import run_cli  # noqa: E402

_QUICK = ["--lambda-edge", "0", "--iterations", "2", "--no-progress"]


@dataclasses.dataclass(frozen=True)
class Case:
    id: str
    verb: str
    argv: Callable[[Path, dict[str, Path]], list]  # (the case's own folder, fixtures) -> args
    message: str  # in the error line
    code: int = 1
    absent: tuple[str, ...] = ("out",)  # under the case's folder: must not exist afterwards

    def __repr__(self) -> str:
        return self.id


def _no_ground_truth(f: dict[str, Path], root: Path) -> Path:
    """A copy of the tiny town without its gt_mesh.ply."""
    data = _copy(f, root)
    (data / "gt_mesh.ply").unlink()
    return data


def _copy(f: dict[str, Path], root: Path) -> Path:
    """A copy of the tiny town to damage."""
    return Path(shutil.copytree(f["town"], root / "data"))


def _png(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(array).save(path)


def _missing_listed_image(root, f):
    data = _copy(f, root)
    (data / "images" / "0002.png").unlink()
    return ["train", data, "--out", root / "out", *_QUICK]


def _empty_images(root, f):
    data = _copy(f, root)
    for p in (data / "images").iterdir():
        p.unlink()
    return ["train", data, "--out", root / "out", *_QUICK]


def _zero_size_image(root, f):
    data = _copy(f, root)
    (data / "images" / "0003.png").write_bytes(b"")
    return ["train", data, "--out", root / "out", *_QUICK]


def _text_as_image(root, f):
    data = _copy(f, root)
    (data / "images" / "0003.png").write_text("not a photo\n")
    return ["train", data, "--out", root / "out", *_QUICK]


def _loss_mask_wrong_size(root, f):
    data = _copy(f, root)
    _png(data / "loss_masks" / "0001.png", np.full((10, 10), 255, np.uint8))
    return ["train", data, "--out", root / "out", *_QUICK]


def _loss_masks_all_zero(root, f):
    data = _copy(f, root)
    for p in (data / "images").iterdir():
        _png(data / "loss_masks" / p.name, np.zeros((24, 32), np.uint8))
    return ["train", data, "--out", root / "out", *_QUICK]


def _building_mask_wrong_size(root, f):
    data = _copy(f, root)
    _png(data / "masks" / "0001.png", np.zeros((10, 10), np.uint8))
    return ["edges", data, "--masks", "scene", "--out", root / "out", "--quiet", "--no-previews"]


def _existing_run(root, f):
    shutil.copytree(f["run"], root / "out")
    return ["train", f["town"], "--out", root / "out", *_QUICK]


def _train(*extra):
    return lambda root, f: ["train", f["town"], "--out", root / "out", *_QUICK, *extra]


def _edges(*extra):
    return lambda root, f: ["edges", f["town"], "--out", root / "out", "--masks", "none",
                            "--quiet", "--no-previews", *extra]  # fmt: skip


def _eval(*extra, run="run"):
    return lambda root, f: ["eval", f[run], "--out", root / "out", "--no-lpips", *extra]


def _export(*extra, run="run"):
    return lambda root, f: ["export", f[run], *extra]


def _compare(*extra):
    return lambda root, f: ["compare", f["town"], "--out", root / "out", "--iterations", "2",
                            "--no-lpips", "--masks", "none", *extra]  # fmt: skip


CASES = [
    # train: the dataset
    Case("train-missing-dataset", "train",
         lambda root, f: ["train", root / "nothere", "--out", root / "out", *_QUICK],
         "dataset not found"),
    Case("train-folder-without-model", "train",
         lambda root, f: ["train", (root / "empty").mkdir() or root / "empty", "--out",
                          root / "out", *_QUICK],
         "no COLMAP model (sparse/0/cameras.bin or .txt) or transforms.json"),
    Case("train-no-images", "train", _empty_images, "image not found"),
    Case("train-listed-image-missing", "train", _missing_listed_image, "0002.png"),
    Case("train-zero-size-image", "train", _zero_size_image, "cannot read image"),
    Case("train-text-file-named-png", "train", _text_as_image, "cannot identify image file"),
    Case("train-loss-mask-wrong-size", "train", _loss_mask_wrong_size,
         "loss_masks/0001.png is 10x10 but its image 0001.png is 32x24"),
    Case("train-loss-masks-all-zero", "train", _loss_masks_all_zero,
         "every training photo's loss mask is all zero"),
    # train: numbers and names
    Case("train-downscale-0", "train", _train("--downscale", "0"),
         "TrainConfig.downscale must be >= 1, got 0"),
    Case("train-iterations-0", "train", _train("--iterations", "0"),
         "TrainConfig.iterations must be >= 1, got 0"),
    Case("train-iterations-negative", "train", _train("--iterations", "-5"),
         "TrainConfig.iterations must be >= 1, got -5"),
    Case("train-seed-not-an-integer", "train", _train("--seed", "1.5"),
         "argument --seed: invalid int value: '1.5'", code=2),
    Case("train-seed-negative", "train", _train("--seed", "-1"), "TrainConfig.seed must be >= 0"),
    Case("train-lr-nan", "train", _train("--means-lr-init", "nan"),
         "argument --means-lr-init: want a finite number, got 'nan'", code=2),
    Case("train-lr-negative", "train", _train("--means-lr-init", "-1"),
         "OptimConfig.means_lr_init must be > 0, got -1"),
    Case("train-lambda-ssim-above-1", "train", _train("--lambda-ssim", "2"),
         "LossConfig.lambda_ssim must be <= 1"),
    Case("train-unknown-strategy", "train", _train("--strategy", "foo"),
         "argument --strategy: invalid choice: 'foo'", code=2),
    Case("train-test-every-negative", "train", _train("--test-every", "-1"),
         "TrainConfig.test_every must be >= 0, got -1"),
    Case("train-eval-at-0", "train", _train("--eval-at", "0"),
         "want comma-separated positive iterations", code=2),
    Case("train-sh-degree-4", "train", _train("--sh-degree", "4"), "sh_degree must be <= 3"),
    Case("train-alpha-max-1", "train", _train("--alpha-max", "1"), "alpha_max must be <= 0.9999"),
    Case("train-background-unknown", "train", _train("--background", "red"),
         "want black, white, random or R,G,B in [0, 1]", code=2),
    Case("train-unknown-device", "train", _train("--device", "tpu"),
         "--device 'tpu': want auto, cpu, cuda or cuda:N"),
    Case("train-cuda-without-gpu", "train", _train("--backend", "cuda"),
         "no CUDA GPU is visible; use --backend cpu"),
    # train: runs, caches, PLYs
    Case("train-out-and-resume-differ", "train",
         lambda root, f: ["train", "--resume", f["run"], "--out", root / "out", "--no-progress"],
         "--resume continues in the run's own folder; drop --out"),
    Case("train-resume-of-nothing", "train",
         lambda root, f: ["train", "--resume", root / "out", "--no-progress"],
         "no training config at"),
    Case("train-out-holds-a-run", "train", _existing_run,
         "already holds a run; continue it with --resume", absent=()),
    Case("train-edge-weight-without-cache", "train",
         lambda root, f: ["train", f["town"], "--out", root / "out", "--iterations", "2"],
         "needs an edge cache: pass --edges CACHE"),
    Case("train-edge-cache-missing", "train",
         lambda root, f: ["train", f["town"], "--out", root / "out", "--iterations", "2",
                          "--edges", root / "nocache", "--no-progress"],
         "edge cache not found"),
    Case("train-edge-cache-of-another-split", "train",
         lambda root, f: ["train", f["town"], "--out", root / "out", "--iterations", "2",
                          "--edges", f["edges_split2"], "--test-every", "0", "--no-progress"],
         "does not match the training images: 3 image(s) missing"),
    Case("train-init-ply-missing", "train", _train("--init-ply", "/nonexistent/model.ply"),
         "no PLY file at /nonexistent/model.ply"),
    Case("train-init-ply-not-a-ply", "train",
         lambda root, f: ["train", f["town"], "--out", root / "out", *_QUICK, "--init-ply",
                          f["town"] / "town.json"],
         "not a readable PLY"),
    # edges
    Case("edges-missing-dataset", "edges",
         lambda root, f: ["edges", root / "nothere", "--out", root / "out", "--masks", "none"],
         "dataset not found"),
    Case("edges-downscale-0", "edges", _edges("--downscale", "0"), "downscale must be >= 1"),
    Case("edges-test-every-negative", "edges", _edges("--test-every", "-1"),
         "--test-every must be >= 0 (0 holds no view out), got -1"),
    Case("edges-workers-0", "edges", _edges("--workers", "0"), "--workers must be >= 1, got 0"),
    Case("edges-even-dilation", "edges", _edges("--dilate", "4"),
         "dilate_kernel must be a positive odd int, got 4"),
    Case("edges-folder-without-mask-dir", "edges",
         lambda root, f: ["edges", f["town"], "--out", root / "out", "--masks", "folder"],
         "--masks folder needs --mask-dir DIR"),
    Case("edges-mask-dir-missing", "edges",
         lambda root, f: ["edges", f["town"], "--out", root / "out", "--masks", "folder",
                          "--mask-dir", root / "nothere"],
         "mask folder not found"),
    Case("edges-building-mask-wrong-size", "edges", _building_mask_wrong_size,
         "masks/0001.png is 10x10 but its image 0001.png is 32x24"),
    Case("edges-unknown-mask-source", "edges", _edges("--masks", "magic"),
         "argument --masks: invalid choice: 'magic'", code=2),
    # eval
    Case("eval-run-without-ply", "eval", _eval(run="run_noply"),
         "holds no point_cloud/iteration_*/point_cloud.ply"),
    Case("eval-missing-run", "eval",
         lambda root, f: ["eval", root / "nothere", "--no-lpips"], "does not exist"),
    Case("eval-unknown-iteration", "eval", _eval("--iteration", "77"),
         "has no iteration 77 (saved: 2, 4)"),
    Case("eval-downscale-0", "eval", _eval("--downscale", "0"), "downscale must be >= 1, got 0"),
    Case("eval-test-every-0", "eval", _eval("--test-every", "0"),
         "0 holds no view out, which leaves nothing to evaluate"),
    Case("eval-cuda-without-gpu", "eval", _eval("--backend", "cuda"),
         "the cuda backend cannot be used: no CUDA GPU is visible; use --backend cpu"),
    Case("eval-background-out-of-range", "eval", _eval("--background", "2,0,0"),
         "want black, white, random or R,G,B in [0, 1]"),
    Case("eval-ply-without-data", "eval",
         lambda root, f: ["eval", "--ply", f["ply"], "--no-lpips"],
         "give a run folder, or --ply together with --data"),
    Case("eval-ply-not-a-ply", "eval",
         lambda root, f: ["eval", "--ply", f["town"] / "town.json", "--data", f["town"],
                          "--out", root / "out", "--no-lpips"],
         "not a readable PLY"),
    # export
    Case("export-missing-run", "export",
         lambda root, f: ["export", root / "nothere", "--format", "splat"],
         "no run folder or PLY file at"),
    Case("export-unknown-format", "export",
         lambda root, f: ["export", f["run"], "--format", "xyz", "--out", root / "out.xyz"],
         "argument --format: invalid choice: 'xyz'", code=2, absent=("out.xyz",)),
    Case("export-format-from-unknown-extension", "export",
         lambda root, f: ["export", f["run"], "--out", root / "out.xyz"],
         "cannot tell the format from --out", absent=("out.xyz",)),
    Case("export-run-without-ply", "export",
         lambda root, f: ["export", f["run_noply"], "--out", root / "out.splat"],
         "holds no point_cloud/iteration_<N>/point_cloud.ply", absent=("out.splat",)),
    Case("compare-missing-dataset", "compare",
         lambda root, f: ["compare", root / "nothere", "--out", root / "out", "--iterations", "2"],
         "does not exist"),
    Case("compare-test-every-0", "compare", _compare("--test-every", "0"),
         "CompareConfig.test_every must be >= 1, got 0"),
    # refused before anything slow runs: no edge maps, no town rendered ("out" stays absent)
    Case("compare-unknown-set-key", "compare", _compare("--masks", "scene", "--set", "densify.nope=3"),
         "--set: unknown DensifyConfig setting 'nope'"),
    Case("compare-mesh-without-ground-truth", "compare",
         lambda root, f: ["compare", _no_ground_truth(f, root), "--out", root / "out",
                          "--iterations", "2", "--no-lpips", "--masks", "none", "--mesh"],
         "--mesh scores meshes against ground-truth surfaces"),
    Case("demo-bad-seeds", "demo",
         lambda root, f: ["demo", "--quick", "--out", root / "out", "--seeds", "1,x"],
         "want comma-separated seeds, got '1,x'"),
    Case("demo-unknown-primitive", "demo",
         lambda root, f: ["demo", "--quick", "--out", root / "out", "--primitive", "3dgs,4dgs"],
         "want comma-separated primitives (3dgs, 2dgs), got '3dgs,4dgs'"),
    Case("compare-unknown-primitive", "compare", _compare("--primitive", "2dgs,x"),
         "argument --primitive: want comma-separated primitives (3dgs, 2dgs), got '2dgs,x'",
         code=2),
    Case("town-no-views", "town",
         lambda root, f: ["town", root / "out", "--views", "0", "--quiet"],
         "TownParams.num_views must be >= 1, got 0"),
    Case("prepare-missing-photos", "prepare",
         lambda root, f: ["prepare", root / "nothere", root / "out"], "photos folder not found"),
]  # fmt: skip


def _run_cli(args: list, cwd: Path) -> subprocess.CompletedProcess:
    """`python -m sharpsplat.cli ARGS` in CWD, as from a user's shell (tests/cli_server.py)."""
    return run_cli(args, cwd)


@pytest.fixture(scope="module")
def tiny_town(tmp_path_factory) -> Path:
    """6 views of 32x24 (view 0 held out); read-only for the tests."""
    town = tmp_path_factory.mktemp("tiny") / "town"
    args = ["town", str(town), "--views", "6", "--width", "32", "--height", "24", "--quiet"]
    assert main([*args, "--workers", "1"]) == 0
    return town


@pytest.fixture(scope="module")
def bad_input_results(
    request, tmp_path_factory, tiny_town
) -> dict[str, tuple[Path, subprocess.CompletedProcess]]:
    """Runs the selected cases (two at a time) against one tiny town and one tiny run."""
    base = tmp_path_factory.mktemp("bad_inputs")
    town = tiny_town
    run = base / "run"
    argv = ["train", str(town), "--out", str(run), "--lambda-edge", "0", "--iterations", "4"]
    assert main([*argv, "--eval-at", "2", "--no-progress", "--log-every", "2"]) == 0
    noply = base / "run_noply"
    noply.mkdir()
    shutil.copy(run / "config.json", noply / "config.json")
    split2 = base / "edges_split2"  # the training views of --test-every 2: 1, 3, 5
    argv = ["edges", str(town), "--out", str(split2), "--masks", "none", "--test-every", "2"]
    assert main([*argv, "--quiet", "--no-previews", "--workers", "1"]) == 0
    fixtures = {"town": town, "run": run, "run_noply": noply, "edges_split2": split2,
                   "ply": run / "point_cloud" / "iteration_4" / "point_cloud.ply"}  # fmt: skip
    wanted = {
        item.callspec.params["case"].id
        for item in request.session.items
        if getattr(item, "callspec", None) is not None
        and "case" in item.callspec.params
        and Path(str(item.path)) == Path(__file__)  # other files have a "case" parameter too
    }
    todo = []
    for case in CASES:
        if case.id in wanted:
            root = base / case.id
            root.mkdir()
            todo.append((case, root, case.argv(root, fixtures)))
    with ThreadPoolExecutor(max_workers=2) as pool:
        done = pool.map(lambda c: (c[0].id, c[1], _run_cli(c[2], c[1])), todo)
        return {cid: (root, res) for cid, root, res in done}


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line_and_leaves_nothing(case: Case, bad_input_results) -> None:
    if case.id.endswith("cuda-without-gpu") and torch.cuda.is_available():
        pytest.skip("a GPU is visible")
    root, res = bad_input_results[case.id]
    lines = res.stderr.strip().splitlines()
    assert res.returncode == case.code, res.stderr
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert lines[0].startswith(f"sharpsplat {case.verb}: error: "), lines[0]
    assert case.message in lines[0], lines[0]
    for name in case.absent:
        assert not (root / name).exists(), f"{case.id} left {root / name}"


def test_there_are_forty_bad_input_cases() -> None:
    assert len(CASES) >= 40 and len({c.id for c in CASES}) == len(CASES)


def _ply_steps(run: Path) -> list[int]:
    plies = run.glob("point_cloud/*/point_cloud.ply")
    return sorted(int(p.parent.name.split("_")[1]) for p in plies)


def _ckpt_steps(run: Path) -> list[int]:
    return [s for s, _ in ckpt.list_checkpoints(run)]


def test_runaway_positions_stop_with_the_last_good_checkpoint(tiny_town, tmp_path):
    # A position learning rate of 1e30 used to finish "successfully", with coordinates of 1e30
    # in the PLY. Now training stops at the first check, names the likely cause, and writes
    # no PLY and no checkpoint of the broken model.
    run = tmp_path / "run"
    train = ["train", tiny_town, "--out", run, "--lambda-edge", "0", "--no-progress"]
    train += ["--log-every", "5", "--checkpoint-every", "5"]
    res = _run_cli([*train, "--iterations", "20", "--means-lr-init", "1e30"], tmp_path)
    (line,) = res.stderr.strip().splitlines()
    assert res.returncode == 1 and line.startswith("sharpsplat train: error: training diverged")
    assert "the Gaussians left the scene" in line and "no checkpoint was written yet" in line
    assert "--means-lr-init 1e+30 is too high (default 0.00016)" in line
    assert _ply_steps(run) == [] and _ckpt_steps(run) == []
    # Diverging after a good checkpoint: that one is kept, nothing after it is written
    shutil.rmtree(run)
    assert _run_cli([*train, "--iterations", "10", "--eval-at", "10"], tmp_path).returncode == 0
    resume = ["train", "--resume", run, "--no-progress", "--iterations", "30"]
    res = _run_cli([*resume, "--means-lr-init", "1e30"], tmp_path)
    (line,) = res.stderr.strip().splitlines()
    assert res.returncode == 1 and "left the scene" in line, res.stderr
    assert f"last good checkpoint: {ckpt.checkpoint_path(run, 10)}" in line
    assert _ckpt_steps(run) == [5, 10] and _ply_steps(run) == [10]
    # ... and the run goes on from it with a sane learning rate
    res = _run_cli([*resume, "--means-lr-init", "1.6e-4"], tmp_path)
    assert res.returncode == 0, res.stderr
    from sharpsplat.gaussians.ply import read_gaussian_ply

    means = read_gaussian_ply(run / "point_cloud" / "iteration_30" / "point_cloud.ply")["means"]
    assert np.isfinite(means).all() and np.abs(means).max() < 1e4


def test_eval_at_beyond_iterations_is_said_and_test_every_0_trains_on_all(tiny_town, tmp_path):
    run = tmp_path / "run"
    args = ["train", tiny_town, "--out", run, "--lambda-edge", "0", "--no-progress"]
    res = _run_cli([*args, "--iterations", "4", "--eval-at", "2,99", "--test-every", "0"], tmp_path)
    assert res.returncode == 0, res.stderr
    assert res.stderr.strip() == (
        "sharpsplat: warning: --eval-at 99 lies beyond --iterations 4: not evaluated "
        "(the last iteration, 4, always is)"
    )
    evals = [json.loads(x) for x in (run / "eval.jsonl").read_text().splitlines()]
    assert [e["step"] for e in evals] == [2, 4]
    assert all(e["test_psnr"] is None for e in evals)  # --test-every 0: every view trains
    assert res.stdout.strip().splitlines()[-1] == f"done: {run}"


def test_eval_at_warning_is_for_values_given_not_the_default(capsys):
    from sharpsplat.config import CompareConfig, TrainConfig, unreached_eval_at

    assert unreached_eval_at(TrainConfig.eval_at, 2000) == ()  # the default's 7000, 15000
    assert unreached_eval_at((500, 3000), 2000) == (3000,)
    assert CompareConfig(iterations=301, eval_at=(100, 9876)).eval_steps() == [100, 301]
    CompareConfig(iterations=301, eval_at=(100, 9876)).eval_steps()  # said once, not per run
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "sharpsplat: warning: --eval-at 9876 lies beyond --iterations 301: not evaluated "
        "(the last iteration, 301, always is)"
    ]
