"""Bad input gets a clear one-line ValueError; the build is cached by source hash."""

from __future__ import annotations

import pytest
import torch

from sharpsplat import extensions
from sharpsplat.render import available_backends, cpu, rasterize
from sharpsplat.render.synthetic import random_scene


@pytest.fixture()
def args():
    return list(random_scene(10, 32, 24, sh_degree=None, seed=0).args())


@pytest.mark.parametrize(
    "index, value, match",
    [
        (0, torch.zeros(10, 2), r"means must have shape \[\*, 3\]"),
        (1, torch.zeros(9, 4), r"quats must have shape \[10, 4\]"),
        (2, torch.zeros(10, 3, dtype=torch.float64), "scales must be torch.float32"),
        (3, torch.zeros(10, 1), r"opacities must have shape \[10\]"),
        (4, torch.zeros(10, 4), r"colors must have shape \[10, 3\]"),
        (5, torch.eye(3), r"viewmat must have shape \[4, 4\]"),
        (6, torch.eye(4), r"K must have shape \[3, 3\]"),
        (7, 0, "width must be a positive int"),
        (8, -5, "height must be a positive int"),
        (7, 32.0, "width must be a positive int"),
        (0, [[0.0, 0.0, 1.0]], "means must be a torch.Tensor"),
    ],
)
def test_bad_shapes_and_types(args, index, value, match):
    args[index] = value
    with pytest.raises(ValueError, match=match):
        rasterize(*args, backend="cpu")


@pytest.mark.parametrize("index, name", [(0, "means"), (1, "quats"), (2, "scales"), (3, "opacities"),
                                         (4, "colors"), (5, "viewmat"), (6, "K")])  # fmt: skip
def test_nan_is_rejected(args, index, name):
    args[index] = args[index].clone()
    args[index].view(-1)[0] = float("nan")
    with pytest.raises(ValueError, match=f"{name} contains NaN"):
        rasterize(*args, backend="cpu")


@pytest.mark.parametrize("threads", [1, 2])
def test_bad_values_anywhere_in_large_inputs(threads):
    # Above 20,000 Gaussians the C++ check splits each tensor among threads: a bad value in the
    # last share, inf as well as NaN, is still found, and so are the per-Gaussian range checks.
    from sharpsplat.render.types import SplitSH

    sc = random_scene(30000, 64, 48, sh_degree=2, seed=0)
    base = list(sc.args())
    dc, rest = sc.colors[:, :1].clone(), sc.colors[:, 1:].clone()
    cases = []
    for index, name in [(0, "means"), (1, "quats"), (2, "scales"), (3, "opacities"), (4, "colors")]:
        for value in (float("inf"), float("nan")):
            a = list(base)
            a[index] = a[index].clone()
            a[index].view(-1)[-1] = value
            cases.append((a, f"{name} contains (NaN|inf)"))
    r = rest.clone()
    r[-1, -1, -1] = float("-inf")
    cases.append(([*base[:4], SplitSH(dc, r), *base[5:]], "colors contains"))
    for index, value, match in [
        (2, -1.0, "log-scales|exp"),
        (3, 1.5, "sigmoid"),
        (1, 0.0, "zero quaternion"),
    ]:
        a = list(base)
        a[index] = a[index].clone()
        a[index][-1] = value
        cases.append((a, match))
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        rasterize(*base, sh_degree=2, backend="cpu")  # the untouched inputs pass
        for a, match in cases:
            with pytest.raises(ValueError, match=match):
                rasterize(*a, sh_degree=2, backend="cpu")
    finally:
        torch.set_num_threads(old)


def test_value_errors(args):
    a = list(args)
    a[2] = -a[2]
    with pytest.raises(ValueError, match="log-scales|exp"):
        rasterize(*a)
    a = list(args)
    a[3] = a[3] + 2
    with pytest.raises(ValueError, match="sigmoid"):
        rasterize(*a)
    a = list(args)
    a[1] = torch.zeros_like(a[1])
    with pytest.raises(ValueError, match="zero quaternion"):
        rasterize(*a)
    with pytest.raises(ValueError, match="sh_degree"):
        rasterize(*args, sh_degree=4)
    with pytest.raises(ValueError, match="needs at least 16"):
        rasterize(*args[:4], torch.zeros(10, 9, 3), *args[5:], sh_degree=3)
    with pytest.raises(ValueError, match="unknown backend"):
        rasterize(*args, backend="opengl")
    with pytest.raises(ValueError, match="background must have shape"):
        rasterize(*args, background=torch.zeros(4))
    with pytest.raises(ValueError, match="alpha_max"):
        rasterize(*args, alpha_max=1.0)
    with pytest.raises(ValueError, match="near_plane"):
        rasterize(*args, near_plane=0.0)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="needs CUDA tensors"):
            rasterize(*args, backend="cuda")


def test_available_backends():
    b = available_backends()
    assert b[-1] == "reference" and "cpu" in b
    assert ("cuda" in b) == (b[0] == "cuda")


def test_build_dir_and_source_hash(tmp_path, monkeypatch):
    monkeypatch.setenv("SHARPSPLAT_BUILD_DIR", str(tmp_path / "ext"))
    assert extensions.build_dir() == (tmp_path / "ext").resolve()
    monkeypatch.delenv("SHARPSPLAT_BUILD_DIR")
    assert extensions.build_dir().parts[-2:] == ("build", "torch_extensions")
    # The extension's name follows its source: a change in the C++ gives a new build.
    src = tmp_path / "csrc"
    src.mkdir()
    (src / "rasterizer.cpp").write_text("int x;\n")
    h1 = extensions.source_hash(src)
    (src / "rasterizer.cpp").write_text("int y;\n")
    assert extensions.source_hash(src) != h1
    # Per extension: a neighbour's source does not count, a header does.
    (src / "other.cpp").write_text("int z;\n")
    h2 = extensions.source_hash(src, ("rasterizer.cpp",))
    (src / "other.cpp").write_text("int w;\n")
    assert extensions.source_hash(src, ("rasterizer.cpp",)) == h2
    (src / "common.h").write_text("#pragma once\n")
    assert extensions.source_hash(src, ("rasterizer.cpp",)) != h2


def test_missing_compiler_is_a_clear_error(monkeypatch):
    monkeypatch.setattr(extensions, "find_compiler", lambda: None)
    with pytest.raises(RuntimeError, match="needs a C\\+\\+ compiler"):
        cpu.load_extension.__wrapped__()


@pytest.mark.parametrize("backend", ["cpu", "reference"])
def test_split_sh_is_validated_like_one_tensor(backend):
    from sharpsplat.render.types import SplitSH

    sc = random_scene(10, 32, 24, sh_degree=3, seed=0)
    a = list(sc.args())
    dc, rest = sc.colors[:, :1].clone(), sc.colors[:, 1:].clone()
    rest[7, 4, 1] = float("nan")  # beyond degree 1's bases: still a bad input
    with pytest.raises(ValueError, match="colors contains NaN"):
        rasterize(*a[:4], SplitSH(dc, rest), *a[5:], sh_degree=1, backend=backend)
    with pytest.raises(ValueError, match=r"needs at least 16"):
        rasterize(*a[:4], SplitSH(dc, rest[:, :8]), *a[5:], sh_degree=3, backend=backend)
    with pytest.raises(ValueError, match=r"colors.dc must have shape \[10, 1, 3\]"):
        rasterize(*a[:4], SplitSH(sc.colors, rest), *a[5:], sh_degree=3, backend=backend)
    with pytest.raises(ValueError, match="need an sh_degree"):
        rasterize(*a[:4], SplitSH(dc, rest), *a[5:], backend=backend)
