"""Mesh files: coloured PLY (Open3D), OBJ and glTF 2.0 (.glb / .gltf), written atomically.

OBJ and glTF are written here rather than by Open3D: its OBJ keeps 6 significant digits (no
good for projected CRS coordinates) and its .glb does not open in common readers. glTF stores
float32 positions relative to a float64 offset held in a node translation, and a root node
turns the z-up world into glTF's y-up, so Blender, three.js and the like show it upright; the
reader here undoes both.

A .obj/.glb/.gltf is always written with a .ply of the same stem beside it (the file
``sharpsplat eval --mesh`` and MeshLab read best).
"""

from __future__ import annotations

import base64
import json
import os
import struct
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from sharpsplat.mesh.o3d import open3d

MESH_EXTENSIONS = (".ply", ".obj", ".glb", ".gltf")

# glTF root node rotation: world z-up -> glTF y-up (-90 degrees about x), as x, y, z, w.
_Z_UP_TO_Y_UP = [-0.7071067811865476, 0.0, 0.0, 0.7071067811865476]


def check_mesh_extension(path: str | os.PathLike) -> str:
    """The lower-case extension of ``path``; ValueError unless it is one of MESH_EXTENSIONS."""
    ext = Path(path).suffix.lower()
    if ext not in MESH_EXTENSIONS:
        raise ValueError(
            f"unknown mesh format {ext or '(none)'!r} of {path}: use one of "
            + ", ".join(MESH_EXTENSIONS)
        )
    return ext


def _atomic(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(Path(tmp))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it 0600; a mesh is an ordinary file
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _arrays(mesh: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    v = np.asarray(mesh.vertices, np.float64)
    t = np.asarray(mesh.triangles, np.int64)
    c = np.asarray(mesh.vertex_colors, np.float64) if mesh.has_vertex_colors() else None
    n = np.asarray(mesh.vertex_normals, np.float64) if mesh.has_vertex_normals() else None
    return v, t, c, n


def write_mesh(mesh: Any, path: str | os.PathLike) -> list[Path]:
    """Writes an ``open3d.geometry.TriangleMesh`` by extension; returns the files written."""
    o3d = open3d()

    path = Path(path)
    ext = check_mesh_extension(path)
    ply = path.with_suffix(".ply")

    def write_ply(tmp: Path) -> None:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False):
            raise OSError(f"Open3D could not write {ply}")

    _atomic(ply, write_ply)
    written = [ply]
    if ext == ".obj":
        _atomic(path, lambda tmp: _write_obj(mesh, tmp))
        written.append(path)
    elif ext in (".glb", ".gltf"):
        _atomic(path, lambda tmp: _write_gltf(mesh, tmp, binary=ext == ".glb"))
        written.append(path)
    return written


def _write_obj(mesh: Any, path: Path) -> None:
    v, t, c, n = _arrays(mesh)
    with open(path, "w") as f:
        f.write("# sharpsplat mesh (world frame; vertex colours as 'v x y z r g b')\n")
        if c is not None:
            np.savetxt(f, np.hstack([v, c]), fmt="v %.6f %.6f %.6f %.4f %.4f %.4f")
        else:
            np.savetxt(f, v, fmt="v %.6f %.6f %.6f")
        if n is not None:
            np.savetxt(f, n, fmt="vn %.5f %.5f %.5f")
            np.savetxt(f, np.repeat(t + 1, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")
        else:
            np.savetxt(f, t + 1, fmt="f %d %d %d")


def _pad(b: bytes, fill: bytes = b"\0") -> bytes:
    return b + fill * (-len(b) % 4)


def _write_gltf(mesh: Any, path: Path, *, binary: bool) -> None:
    v, t, c, n = _arrays(mesh)
    offset = np.round(v.mean(0), 3) if len(v) else np.zeros(3)
    pos = (v - offset).astype("<f4")
    chunks: list[bytes] = []
    views, accessors, attrs = [], [], {}

    def add(data: np.ndarray, target: int, comp: int, typ: str, extra: dict | None = None) -> int:
        start = sum(len(x) for x in chunks)
        raw = _pad(data.tobytes())
        chunks.append(raw)
        views.append(
            {"buffer": 0, "byteOffset": start, "byteLength": data.nbytes, "target": target}
        )
        acc = {"bufferView": len(views) - 1, "componentType": comp, "count": len(data), "type": typ}
        acc.update(extra or {})
        accessors.append(acc)
        return len(accessors) - 1

    attrs["POSITION"] = add(
        pos, 34962, 5126, "VEC3", {"min": pos.min(0).tolist(), "max": pos.max(0).tolist()}
    )
    if n is not None:
        nn = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        attrs["NORMAL"] = add(nn.astype("<f4"), 34962, 5126, "VEC3")
    if c is not None:
        rgba = np.hstack([c, np.ones((len(c), 1))])
        attrs["COLOR_0"] = add(
            (np.clip(rgba, 0, 1) * 255 + 0.5).astype(np.uint8), 34962, 5121, "VEC4",
            {"normalized": True},
        )  # fmt: skip
    idx = add(t.reshape(-1).astype("<u4"), 34963, 5125, "SCALAR")
    blob = b"".join(chunks)
    doc: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": "sharpsplat mesh"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [
            {"name": "z_up_world", "rotation": _Z_UP_TO_Y_UP, "children": [1]},
            {"name": "mesh", "translation": offset.tolist(), "mesh": 0},
        ],
        "meshes": [{"primitives": [{"attributes": attrs, "indices": idx, "mode": 4}]}],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": len(blob)}],
    }
    if not binary:
        uri = "data:application/octet-stream;base64," + base64.b64encode(blob).decode("ascii")
        doc["buffers"][0]["uri"] = uri
        path.write_text(json.dumps(doc))
        return
    js = _pad(json.dumps(doc).encode("utf-8"), b" ")
    total = 12 + 8 + len(js) + 8 + len(blob)
    with open(path, "wb") as f:
        f.write(struct.pack("<4sII", b"glTF", 2, total))
        f.write(struct.pack("<I4s", len(js), b"JSON") + js)
        f.write(struct.pack("<I4s", len(blob), b"BIN\0") + blob)


def _read_gltf(path: Path) -> tuple[np.ndarray, np.ndarray]:
    raw = path.read_bytes()
    if raw[:4] == b"glTF":
        jlen = struct.unpack_from("<I", raw, 12)[0]
        doc = json.loads(raw[20 : 20 + jlen])
        blen = struct.unpack_from("<I", raw, 20 + jlen)[0]
        blob = raw[28 + jlen : 28 + jlen + blen]
    else:
        doc = json.loads(raw)
        uri = doc["buffers"][0]["uri"]
        if not uri.startswith("data:"):
            raise ValueError(f"{path}: external glTF buffers are not supported")
        blob = base64.b64decode(uri.split(",", 1)[1])
    types = {5126: "<f4", 5125: "<u4", 5123: "<u2", 5121: "u1"}
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}

    def get(i: int) -> np.ndarray:
        acc = doc["accessors"][i]
        bv = doc["bufferViews"][acc["bufferView"]]
        start = bv.get("byteOffset", 0) + acc.get("byteOffset", 0)
        a = np.frombuffer(
            blob, types[acc["componentType"]], acc["count"] * width[acc["type"]], start
        )
        return a.reshape(acc["count"], width[acc["type"]])

    node = next(nd for nd in doc["nodes"] if "mesh" in nd)
    prim = doc["meshes"][node["mesh"]]["primitives"][0]
    v = get(prim["attributes"]["POSITION"]).astype(np.float64) + node.get("translation", [0, 0, 0])
    t = get(prim["indices"]).reshape(-1, 3).astype(np.int64)
    return v, t


def read_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [V, 3] float64, triangles [T, 3] int64) of a .ply/.obj (Open3D) or a .glb/
    .gltf written by :func:`write_mesh` (its world frame: the y-up root rotation is undone).

    Raises FileNotFoundError / ValueError for a missing, unknown or empty file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh {path} does not exist")
    ext = check_mesh_extension(path)
    if ext in (".glb", ".gltf"):
        v, t = _read_gltf(path)
    else:
        o3d = open3d()

        m = o3d.io.read_triangle_mesh(str(path))
        v, t = np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64)
    if len(t) == 0:
        raise ValueError(f"{path} holds no triangles")
    return v, t
