"""tests/cli_server.py stands in for `python -m sharpsplat.cli` in the bad-input tests: the same
exit code, stdout and stderr as a real subprocess, for an error, a warning, an argparse refusal
and a run that succeeds."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.cli_server import cli_env, run_cli
from tests.scene.test_bad_inputs import three_photos
from tests.scene.test_reader import H, W, encode, photo


def _real(args: list, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sharpsplat.cli", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, env=cli_env(), timeout=300)  # fmt: skip


def _untimed(text: str) -> str:
    """``text`` with its wall times ("in 0.1 s") blanked: two runs take different times."""
    return re.sub(r"\bin \d+(\.\d+)? s\b", "in _ s", text)


def _rgba_photos(root: Path) -> Path:
    """A three-photo dataset, two of them RGBA (the reader warns that it drops alpha)."""
    rgba = [np.concatenate([photo(i), np.full((H, W, 1), 9, np.uint8)], 2) for i in (0, 2)]
    return three_photos(root, **{"000.png": encode(rgba[0]), "002.png": encode(rgba[1])})


@pytest.mark.parametrize(
    "args",
    [
        ["train", "no-such-folder", "--out", "run"],  # error: one line, code 1
        ["train", "--iterations", "ten"],  # argparse: usage and code 2
        ["eval"],  # argparse: a missing argument
        ["--help"],  # stdout, code 0
        ["edges", "data", "--out", "edges", "--masks", "none", "--quiet", "--no-previews"],
    ],
    ids=["error", "argparse", "missing", "help", "warning"],
)
def test_the_server_gives_what_a_real_subprocess_gives(args, tmp_path):
    _rgba_photos(tmp_path / "data")
    real_dir, served_dir = tmp_path / "real", tmp_path / "served"
    real_dir.mkdir()
    served_dir.mkdir()
    (real_dir / "data").symlink_to(tmp_path / "data")
    (served_dir / "data").symlink_to(tmp_path / "data")
    real, served = _real(args, real_dir), run_cli(args, served_dir)
    assert (served.returncode, _untimed(served.stdout), served.stderr) == (
        real.returncode, _untimed(real.stdout), real.stderr.replace(str(real_dir), str(served_dir))
    )  # fmt: skip
    if args[0] == "edges":  # the case shows a warning, and the command did its work
        assert real.returncode == 0 and "alpha" in real.stderr, real.stderr
        assert sorted(p.name for p in (served_dir / "edges").iterdir()) == sorted(
            p.name for p in (real_dir / "edges").iterdir()
        )
