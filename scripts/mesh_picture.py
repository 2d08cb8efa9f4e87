"""A mesh beside the photo it came from, for the docs: the mesh drawn from that photo's camera
(painter's algorithm over its triangles, vertex colours shaded by the normal), as a PNG.

    .venv/bin/python scripts/mesh_picture.py MESH.ply DATA --view NAME --out picture.png
        [--downscale 2]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mesh")
    ap.add_argument("data")
    ap.add_argument("--view", required=True, help="image name of the camera to draw from")
    ap.add_argument("--out", required=True)
    ap.add_argument("--downscale", type=int, default=2)
    args = ap.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection
    from PIL import Image

    from sharpsplat.mesh.io import read_mesh
    from sharpsplat.scene import load_scene

    scene = load_scene(args.data, downscale=args.downscale, test_every=0)
    view = next((v for v in scene.views if v.name == args.view), None)
    if view is None:
        raise SystemExit(f"no view {args.view!r} in {args.data}")
    v, t = read_mesh(args.mesh)
    from plyfile import PlyData

    ply = PlyData.read(args.mesh)["vertex"]
    rgb = np.stack([ply[c] for c in ("red", "green", "blue")], 1) / 255.0
    R, tr = view.viewmat[:3, :3], view.viewmat[:3, 3]
    cam = v @ R.T + tr
    z = cam[:, 2]
    uv = (cam[:, :2] / np.maximum(z[:, None], 1e-6)) @ view.K[:2, :2].T + view.K[:2, 2]
    tri = t[(z[t] > 0.05).all(1)]
    # shade by the facing of each triangle (headlight at the camera), over its vertex colour
    p = cam[tri]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    c = p.mean(1)
    shade = np.abs((n * c).sum(1)) / (np.linalg.norm(c, axis=1) + 1e-12)
    col = np.clip(rgb[tri].mean(1) * (0.35 + 0.65 * shade[:, None]), 0, 1)
    order = np.argsort(-z[tri].mean(1))  # far first
    photo = np.asarray(Image.open(view.image_path).convert("RGB"))
    fig, ax = plt.subplots(1, 2, figsize=(10, 10 * view.height / view.width / 2 + 0.4), dpi=120)
    ax[0].imshow(photo)
    ax[0].set_title(f"photo {view.name}", fontsize=9)
    ax[1].add_collection(PolyCollection(uv[tri[order]], facecolors=col[order], edgecolors="none"))
    ax[1].set_xlim(0, view.width)
    ax[1].set_ylim(view.height, 0)
    ax[1].set_aspect("equal")
    ax[1].set_facecolor("white")
    ax[1].set_title(f"TSDF mesh ({len(t)} triangles) from the same camera", fontsize=9)
    for a in ax:
        a.set_xticks([])
        a.set_yticks([])
    fig.tight_layout()
    fig.savefig(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
