#!/usr/bin/env bash
# Downloads, here, the wheels the GPU machine lacks (it has PyTorch + CUDA but no network) into
# .whl/ (git-ignored), for Python 3.12 on x86-64 Linux: gsplat (JIT-compiles its CUDA kernels on
# first use), kornia, kornia_rs, plyfile. pycolmap is not needed there: the check carries an
# already generated town. See scripts/device/README.md.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
mkdir -p "$root/.whl"
plat=(--platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64
      --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64)
for pkg in gsplat==1.5.3 kornia==0.9.2 kornia_rs==0.2.0 plyfile==1.1.5; do
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
    --implementation cp "${plat[@]}" -d "$root/.whl" "$pkg" 2>&1 | grep -v "^WARNING: Location" || true
done
ls -la "$root/.whl"
