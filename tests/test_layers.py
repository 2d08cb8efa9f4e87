"""The package's import graph: no cycles, no upward imports, no private names across modules."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from sharpsplat.tools import layers

ROOT = Path(layers.__file__).resolve().parents[1]


def test_the_package_has_no_cycles_upward_or_private_imports():
    assert layers.check(ROOT) == []
    units = layers.unit_graph(layers.build_graph(ROOT))
    # The layering the README draws: the engine never reaches up into the paper's experiment.
    assert "sharpsplat.experiments" not in units["sharpsplat.evaluate"]
    assert "sharpsplat.train" not in units["sharpsplat.evaluate"]
    assert "sharpsplat.edges" not in units["sharpsplat.gaussians"]


def test_the_cli_help_imports_no_torch():
    # `sharpsplat --help` (and every verb's parser) must stay fast: no torch, no kornia.
    code = (
        "import sys; from sharpsplat.cli import build_parser; build_parser(); "
        "print(sorted(m for m in ('torch', 'kornia', 'pycolmap', 'transformers') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def _write(root: Path, files: dict[str, str]) -> Path:
    pkg = root / "sharpsplat"
    for rel, text in files.items():
        path = pkg / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return pkg


def test_the_check_finds_cycles_upward_and_private_imports(tmp_path):
    pkg = _write(
        tmp_path,
        {
            "__init__.py": "",
            "config.py": "def load():\n    from sharpsplat.train.loop import train\n",
            "scene/__init__.py": "from .a import x\n",
            "scene/a.py": "from sharpsplat.scene import b\nx = 1\n",
            "scene/b.py": "def f():\n    from sharpsplat.scene.a import x\n",
            "train/__init__.py": "",
            "train/loop.py": "from sharpsplat.render._build import _hash\ndef train(): ...\n",
            "render/__init__.py": "",
            "render/_build.py": "def _hash(): ...\n",
            "newpkg/__init__.py": "",
        },
    )
    problems = layers.check(pkg)
    text = "\n".join(problems)
    assert "sharpsplat.config imports sharpsplat.train.loop: sharpsplat.train is above" in text
    assert "import cycle: sharpsplat.scene.a -> sharpsplat.scene.b" in text  # a local import too
    assert "private import: sharpsplat.train.loop imports sharpsplat.render._build._hash" in text
    assert "private import: sharpsplat.train.loop imports sharpsplat.render._build" in text
    assert "sharpsplat.newpkg is in no layer" in text
    assert layers.main(["--root", str(pkg)]) == 1
    assert layers.main(["--root", str(ROOT)]) == 0
