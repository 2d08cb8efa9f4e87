"""scripts/setup refuses an unknown option before it touches anything."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_an_unknown_option_is_refused_in_one_line_before_any_work(tmp_path):
    # a copy of the script in an empty checkout: had it gone past its options it would make a
    # virtual environment there
    (tmp_path / "scripts").mkdir()
    shutil.copy(ROOT / "scripts" / "setup", tmp_path / "scripts" / "setup")
    done = subprocess.run(["bash", str(tmp_path / "scripts" / "setup"), "--bogus"],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 2
    assert done.stderr.strip() == "scripts/setup: unknown option --bogus (only --browser)"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scripts"]  # no .venv
