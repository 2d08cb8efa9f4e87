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
