"""Compiling and caching the package's C++ extensions (the ``cpu`` rasterizer, the fused
D-SSIM and edge losses).

Each extension is built with ``torch.utils.cpp_extension.load`` (ninja) into a folder the
project controls: ``$SHARPSPLAT_BUILD_DIR`` if set, else ``<repo>/build/torch_extensions``
(next to the package when installed from a checkout) — never the home directory by surprise.
The extension's name carries a hash of its sources and flags, so it is rebuilt exactly when
they change, and an up-to-date build is loaded without recompiling.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path
from types import ModuleType

BASE_CFLAGS = ("-O3", "-fopenmp", "-std=c++17")
LDFLAGS = ("-fopenmp",)


def cflags() -> tuple[str, ...]:
    """Compiler flags. -march=native (AVX2/AVX-512 where present) unless
    SHARPSPLAT_PORTABLE_BUILD=1; the build is keyed by this CPU, so a build folder shared with
    a different CPU gets its own build instead of illegal instructions."""
    if os.environ.get("SHARPSPLAT_PORTABLE_BUILD") == "1":
        return BASE_CFLAGS
    return BASE_CFLAGS + ("-march=native",)


def cpuinfo_field(name: str) -> str | None:
    """The first ``name: value`` of /proc/cpuinfo (Linux), e.g. "model name", "vendor_id";
    None where there is none."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.split(":", 1)[0].strip() == name:
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_model() -> str:
    """This CPU's model name, else the platform's machine type: what benchmark results
    record, since wall times depend on it."""
    import platform

    return cpuinfo_field("model name") or platform.machine()


def _cpu_signature() -> str:
    """Model name and ISA flags of this CPU (Linux), else the platform's description."""
    try:
        text = Path("/proc/cpuinfo").read_text()
        keep = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags"))][:2]
        return "\n".join(keep)
    except OSError:
        import platform

        return platform.platform() + platform.processor()


def find_compiler() -> str | None:
    """Path of the C++ compiler torch would use ($CXX, else c++/g++/clang++), or None."""
    cands = [os.environ["CXX"]] if os.environ.get("CXX") else ["c++", "g++", "clang++"]
    for c in cands:
        path = shutil.which(c)
        if path:
            return path
    return None


def build_dir() -> Path:
    """Folder holding compiled extensions (created on demand)."""
    env = os.environ.get("SHARPSPLAT_BUILD_DIR")
    if env:
        return Path(env).expanduser().resolve()
    # sharpsplat/extensions.py -> the repo root is the package's parent.
    return Path(__file__).resolve().parents[1] / "build" / "torch_extensions"


def source_hash(csrc: Path, sources: tuple[str, ...] | None = None) -> str:
    """Hash of an extension's sources (default: every .cpp of `csrc`), every header in `csrc`,
    and the flags; so editing one extension's source does not rebuild its neighbours."""
    h = hashlib.sha256()
    for name in sorted(os.listdir(csrc)):
        wanted = name in sources if sources is not None else name.endswith(".cpp")
        if wanted or name.endswith(".h"):
            h.update(name.encode())
            h.update((csrc / name).read_bytes())
    h.update(" ".join(cflags() + LDFLAGS).encode())
    if "-march=native" in cflags():
        h.update(_cpu_signature().encode())
    return h.hexdigest()[:12]


def build_extension(
    prefix: str, csrc: Path, sources: tuple[str, ...], what: str, verbose: bool = False
) -> ModuleType:
    """Compile (first time or after a source change) and import a C++ extension of the package.

    Args:
        prefix: extension name before the source hash, e.g. "sharpsplat_rasterizer".
        csrc: folder of its sources; `sources` and every .h file there are part of the hash.
        sources: the files to compile, relative to `csrc`.
        what: what needs it, for error messages.
    """
    verbose = verbose or bool(os.environ.get("SHARPSPLAT_BUILD_VERBOSE"))
    if find_compiler() is None:
        raise RuntimeError(
            f"{what} needs a C++ compiler (g++ or clang++) to build its extension; "
            "install one (e.g. apt-get install g++) or set CXX, or use backend='reference'"
        )
    import torch.utils.cpp_extension as cpp_ext

    name = f"{prefix}_{source_hash(csrc, sources)}"
    out = build_dir() / name
    out.mkdir(parents=True, exist_ok=True)
    # Our sources register torch.ops operators (TORCH_LIBRARY under the extension's name, which
    # compiles in a fraction of a pybind11 module's time); an older checkout's pybind11 sources
    # (benchmarks/bench_ab.py --against) still load as a module.
    ops = registers_operators(csrc, sources)
    try:
        loaded = cpp_ext.load(
            name=name,
            sources=[str(csrc / s) for s in sources],
            extra_cflags=list(cflags()),
            extra_ldflags=list(LDFLAGS),
            build_directory=str(out),
            verbose=verbose,
            is_python_module=not ops,
        )
    except Exception as exc:  # compiler errors are long; keep the first line useful
        raise RuntimeError(
            f"building the C++ extension of {what} in {out} failed ({type(exc).__name__}); "
            "rerun with SHARPSPLAT_BUILD_VERBOSE=1 for the compiler output"
        ) from exc
    if not ops:
        return loaded
    import torch

    return getattr(torch.ops, name)  # the operators' namespace: ext.fn(...) as for a module


def registers_operators(csrc: Path, sources: tuple[str, ...]) -> bool:
    """Whether the extension's sources (or a header of `csrc`) register torch.ops operators
    (TORCH_LIBRARY) rather than define a pybind11 module."""
    files = [csrc / s for s in sources] + sorted(csrc.glob("*.h"))
    return any("TORCH_LIBRARY(" in f.read_text(errors="replace") for f in files)
