"""SharpSplat: 3D Gaussian Splatting of buildings with building-edge supervision."""

import os

# libgomp's default spin-waiting made 2-thread renders ~3x slower on shared cores (measured in
# benchmarks/bench_rasterizer.py). It only takes effect before torch starts its OpenMP runtime,
# so it is set here, at the first import of the package. A user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
