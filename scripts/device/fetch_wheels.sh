#!/usr/bin/env bash
# Downloads, here, the wheels the GPU machine lacks (it has PyTorch + CUDA but no network) into
# .whl/ (git-ignored), for Python 3.12 on x86-64 Linux: gsplat (JIT-compiles its CUDA kernels on
# first use), kornia, kornia_rs, plyfile, and pycolmap (load_scene reads every COLMAP model
# through it, the town's included: without it the training benchmark cannot load its scene).
# See scripts/device/README.md.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
mkdir -p "$root/.whl"
plat=(--platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64
      --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64)
# gsplat's kernel loader (gsplat/cuda/_backend.py) imports rich (+ markdown-it-py, mdurl,
# pygments) and packaging: without them its kernels never load. pytest (+ pluggy, iniconfig)
# runs tests/render/test_cuda.py there.
for pkg in gsplat==1.5.3 kornia==0.9.2 kornia_rs==0.2.0 plyfile==1.1.5 pycolmap==4.2.1 \
           rich==14.3.4 markdown-it-py==4.3.0 mdurl==0.1.2 pygments==2.21.0 packaging==26.4 \
           pytest==9.2.0 pluggy==1.7.0 iniconfig==2.3.1; do
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
    --implementation cp "${plat[@]}" -d "$root/.whl" "$pkg" 2>&1 | grep -v "^WARNING: Location" || true
done
ls -la "$root/.whl"
