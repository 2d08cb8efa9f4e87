"""sharpsplat.tools.build_extensions: the set-up's ahead-of-time build of the C++ extensions."""

from __future__ import annotations

from sharpsplat.tools import build_extensions


def test_builds_or_loads_every_extension(capsys):
    assert build_extensions.main() == 0
    assert f"({len(build_extensions.EXTENSIONS)} of {len(build_extensions.EXTENSIONS)})" in (
        capsys.readouterr().err
    )


def test_a_failed_build_is_named_and_fails(monkeypatch, capsys):
    monkeypatch.setattr(
        build_extensions, "EXTENSIONS",
        (("sharpsplat.render.cpu", "load_extension", "the cpu rasterizer"),
         ("sharpsplat.no_such_module", "load", "a missing extension")),
    )  # fmt: skip
    assert build_extensions.main() == 1
    err = capsys.readouterr().err
    assert "could not build a missing extension: ModuleNotFoundError" in err
    assert "(1 of 2)" in err


def test_our_extensions_load_as_operators_an_old_module_source_as_a_module(tmp_path):
    """Our sources register torch.ops operators, and the loader returns their namespace (with
    the functions as attributes, like a module's); pybind11 sources (an older checkout's,
    bench_ab --against) are told apart by their text, so they still load as a module."""
    import torch

    from sharpsplat import extensions
    from sharpsplat.render import cpu
    from sharpsplat.train import fused_edge_loss, fused_ssim

    for ext in (cpu.load_extension(), fused_ssim._ext(), fused_edge_loss._ext()):
        assert isinstance(ext, torch._ops._OpNamespace)
    assert callable(cpu.load_extension().rasterize_forward)
    assert extensions.registers_operators(cpu.CSRC, cpu.SOURCES)  # via rasterizer_impl.h
    old = tmp_path / "csrc"
    old.mkdir()
    (old / "k.cpp").write_text('#include "k.h"\nPYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {}\n')
    (old / "k.h").write_text("// registered with TORCH_LIBRARY in later versions\n")
    assert not extensions.registers_operators(old, ("k.cpp",))
