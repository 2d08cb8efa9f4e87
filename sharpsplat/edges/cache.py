"""The on-disk edge cache: building masks and edge maps for every training image.

Layout of a cache folder:

    cache.json                 index, written LAST by a complete run (params, source, entries)
    entries/<name>.json        per-image manifest, written after that image's files
    entries/<name>.edges.png   16-bit grayscale edge map, value / 65535 in [0, 1]
    entries/<name>.mask.png    8-bit building mask, 255 = building (before dilation)
    previews/<name>.jpg        photo + mask outline + edges
    contact_sheet.png          all previews at a glance

(<name> is the image name, "/" escaped as %2F.) Keys: an entry's `mask_key` hashes the image's
bytes, its size, the mask source's settings and its per-image input (e.g. the mask file's
hash); its `edge_key` hashes the mask key and every EdgeParams field. A re-run skips entries
whose edge key matches, recomputes only the edge map when just the mask key matches (changing
edge parameters does not re-run SAM 3), and everything else. Every file is written to a temp
file and renamed; a manifest exists only after its files do, and `cache.json` is removed before
a run writes its first file, and rewritten when it ends, so an interrupted run is never taken for a finished
one — `EdgeCache.open` refuses it, and the next run resumes where it stopped.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections import Counter, deque
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import torch
from tqdm import tqdm

from sharpsplat.atomic import atomic_write_text
from sharpsplat.edges.io import (
    list_names,
    read_bytes,
    read_png16_raw,
    sha256_bytes,
    write_mask_png,
    write_png16,
)
from sharpsplat.edges.maps import EdgeParams, building_edges
from sharpsplat.edges.masks import MaskSource
from sharpsplat.edges.preview import contact_sheet, sheet_sample, write_preview
from sharpsplat.scene.io import read_mask, read_rgb_u8
from sharpsplat.scene.types import View

FORMAT = 1
INDEX = "cache.json"


class NoBuildingWarning(UserWarning):
    """An image's mask is empty: its edge map is all zero (no edge supervision there)."""


def _safe(name: str) -> str:
    return quote(name, safe="")


def _hash_json(obj: Any) -> str:
    return sha256_bytes(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode())


def _entry_paths(root: Path, name: str) -> dict[str, Path]:
    s = _safe(name)
    return {
        "manifest": root / "entries" / f"{s}.json",
        "edges": root / "entries" / f"{s}.edges.png",
        "mask": root / "entries" / f"{s}.mask.png",
        "preview": root / "previews" / f"{s}.jpg",
    }


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # absent or damaged: treated as not done


@dataclass
class BuildReport:
    """What `build_cache` did. Lists hold image names."""

    root: Path
    computed: list[str] = field(default_factory=list)  # mask and edges made
    edges_only: list[str] = field(default_factory=list)  # mask reused, edges recomputed
    up_to_date: list[str] = field(default_factory=list)
    empty: list[str] = field(default_factory=list)  # no building found
    seconds: float = 0.0

    @property
    def total(self) -> int:
        return len(self.computed) + len(self.edges_only) + len(self.up_to_date)


def _compute_edges(image: np.ndarray, mask: np.ndarray, params: EdgeParams) -> np.ndarray:
    """uint8 [H, W, 3] photo + bool [H, W] mask -> float32 [H, W] edge map."""

    with torch.no_grad():
        img = torch.from_numpy(image).permute(2, 0, 1)[None].to(torch.float32) / 255.0
        m = torch.from_numpy(mask)[None, None]
        return building_edges(img, m, params)[0, 0].numpy()


def build_cache(
    views: Sequence[View],
    source: MaskSource,
    out: Path | str,
    params: EdgeParams | None = None,
    *,
    previews: bool = True,
    force: bool = False,
    progress: bool = True,
    workers: int | None = None,
) -> BuildReport:
    """Compute (or bring up to date) masks and edge maps for `views` into the cache `out`.

    Args:
        views: the training views, at the training resolution.
        source: where masks come from.
        out: cache folder (created).
        params: edge-map parameters (default `EdgeParams()`).
        previews: write per-image previews and the contact sheet.
        force: recompute everything.
        progress: show a tqdm progress bar.
        workers: images processed in parallel (default: min(2, CPU count)).
    Returns:
        A `BuildReport`. Empty masks emit a `NoBuildingWarning` naming the image.
    Raises:
        ValueError / FileNotFoundError: one message listing every image with bad input.
    """

    t0 = time.perf_counter()
    params = params or EdgeParams()
    root = Path(out)
    views = list(views)
    if not views:
        raise ValueError("no training images to compute edge maps for")
    dupes = sorted(name for name, n in Counter(v.name for v in views).items() if n > 1)
    if dupes:
        raise ValueError(f"duplicate image names: {list_names(dupes)}")
    source.validate(views)
    try:
        (root / "entries").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RuntimeError(
            f"cannot create edge cache folder {root}: {exc.strerror}; pass --out DIR"
        ) from None
    old_index = _read_json(root / INDEX) or {}

    source_key = source.key()
    params_dict = params.to_dict()
    report = BuildReport(root=root)
    index: dict[str, Any] = {}

    # Pass 1: hash every image and decide what each needs (cheap: bytes + small JSON).
    # (view, image sha256, mask_key, edge_key, todo); bytes are re-read later, not held.
    plan: list[tuple[View, str, str, str, str]] = []
    for view in views:
        image_sha = sha256_bytes(read_bytes(view.image_path, "image"))
        mask_key = _hash_json(
            {
                "format": FORMAT,
                "image": image_sha,
                "size": [view.width, view.height],
                "source": source_key,
                "mask_input": source.mask_key(view),
            }
        )
        edge_key = _hash_json({"mask": mask_key, "params": params_dict})
        paths = _entry_paths(root, view.name)
        old = None if force else _read_json(paths["manifest"])
        if (
            old is not None
            and old.get("edge_key") == edge_key
            and paths["edges"].is_file()
            and paths["mask"].is_file()
            and (not previews or paths["preview"].is_file())
        ):
            todo = "skip"
            index[view.name] = {**_index_row(old), **_image_identity(view, image_sha)}
            report.up_to_date.append(view.name)
            if old.get("empty"):
                report.empty.append(view.name)
        elif old is not None and old.get("mask_key") == mask_key and paths["mask"].is_file():
            todo = "edges"
        else:
            todo = "full"
        plan.append((view, image_sha, mask_key, edge_key, todo))

    pending = [p for p in plan if p[4] != "skip"]
    # Edges-only items first (fast, no mask source), then the items that need masks.
    pending.sort(key=lambda p: p[4] != "edges")

    sheet_names = {views[i].name for i in sheet_sample(len(views))} if previews else set()
    ctx = _Ctx(root, params, source, source_key, previews, sheet_names)
    thumbs: dict[str, Any] = {}  # made by the workers, so the sheet costs no decoding
    heavy = bool(getattr(source, "heavy", False))
    n_workers = max(1, int(workers if workers is not None else min(2, os.cpu_count() or 1)))
    # Cheap sources: each worker handles whole images with one intra-op thread (torch's
    # thread pool oversubscribes a shared 2-core machine badly; images in parallel scale better).
    # A heavy source (SAM 3) keeps torch's threads for its forward pass in this thread and hands
    # finished masks to one writer thread.
    old_threads = torch_threads(1) if not heavy else None
    bar = tqdm(
        total=len(plan), desc=f"edges ({source.name} masks)", unit="img", disable=not progress
    )
    bar.update(len(report.up_to_date))

    def collect(fut: Future) -> None:
        view, todo, row, thumb = fut.result()
        index[view.name] = row
        if thumb is not None:
            thumbs[view.name] = thumb
        (report.computed if todo == "full" else report.edges_only).append(view.name)
        if row["empty"]:
            report.empty.append(view.name)
            # A file source names the mask file (an empty mask there is the file's doing).
            warnings.warn(
                f"{source.empty_message(view)}, so its edge map is empty (no edge "
                "supervision for this image)",
                NoBuildingWarning,
                stacklevel=3,
            )
        bar.update(1)

    pool = ThreadPoolExecutor(max_workers=1 if heavy else n_workers)
    inflight: deque[Future] = deque()
    index_removed: list[bool] = []

    def submit(*args: Any) -> None:
        if not index_removed:
            # From the first write on, the cache is "in progress" until the index is rewritten
            # at the end. (Not earlier: a run that fails before writing anything, e.g. SAM 3
            # weights not accessible, leaves a finished cache as it was.)
            (root / INDEX).unlink(missing_ok=True)
            index_removed.append(True)
        inflight.append(pool.submit(_process, ctx, *args))
        while len(inflight) > 2 * n_workers:  # bounded memory
            collect(inflight.popleft())

    try:
        if heavy:
            for item in (p for p in pending if p[4] == "edges"):
                submit(item, None, None)
            full_items = [p for p in pending if p[4] == "full"]
            bs = max(1, int(source.batch_size))
            for start in range(0, len(full_items), bs):
                chunk = full_items[start : start + bs]
                images = [_decode_checked(c[0], c[1]) for c in chunk]
                masks = _source_masks(source, images, [c[0] for c in chunk])
                for item, image, mask in zip(chunk, images, masks, strict=True):
                    submit(item, image, mask)
        else:
            for item in pending:
                submit(item, None, None)
        while inflight:
            collect(inflight.popleft())
    except BaseException:
        # Ctrl-C or an error: drop queued images; running ones finish (atomically).
        for fut in inflight:
            fut.cancel()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        bar.close()
        if old_threads is not None:
            torch_threads(old_threads)

    changed = bool(report.computed or report.edges_only) or list(old_index.get("entries", {})) != [
        v.name for v in views
    ]
    if previews and (changed or not (root / "contact_sheet.png").is_file()):
        items = []
        for view in views:
            row = index[view.name]
            label = f"{view.name}  mask {100 * row['mask_fraction']:.0f}%"
            items.append((label, thumbs.get(view.name, _entry_paths(root, view.name)["preview"])))
        contact_sheet(
            items,
            root / "contact_sheet.png",
            title=f"{len(views)} images, {source.name} masks (cyan outline), edges (yellow)",
        )
    index_doc = {
        "format": FORMAT,
        "params": params_dict,
        "mask_source": source_key,
        "entries": {v.name: index[v.name] for v in views},
        "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    atomic_write_text(root / INDEX, json.dumps(index_doc, indent=1, sort_keys=True))
    report.seconds = time.perf_counter() - t0
    return report


def _decode_checked(view: View, image_sha: str) -> np.ndarray:
    """Decode the view's image, checking it is still the file that was hashed and its size."""
    data = read_bytes(view.image_path, "image")
    if sha256_bytes(data) != image_sha:
        raise RuntimeError(f"image {view.image_path} changed while the edge cache was being built")
    image = read_rgb_u8(Path(view.image_path), data)
    h, w = image.shape[:2]
    if (w, h) != (view.width, view.height):
        raise ValueError(
            f"image {view.image_path} is {w}x{h} but the scene expects {view.width}x{view.height}"
        )
    return image


def _read_mask(path: Path) -> np.ndarray:

    return read_mask(path, data=read_bytes(path, "cached mask"))


def _index_row(manifest: dict[str, Any]) -> dict[str, Any]:
    keys = ("edge_key", "width", "height", "empty", "mask_fraction", "files")
    row = {k: manifest[k] for k in keys}
    row.update({k: manifest[k] for k in IDENTITY_KEYS if k in manifest})
    return row


# What training checks against the photo it loads (EdgeCache.check): its bytes' hash, and
# size + mtime to skip re-hashing an untouched file.
IDENTITY_KEYS = ("image_sha256", "image_bytes", "image_mtime_ns")


def _image_identity(view: View, image_sha: str) -> dict[str, Any]:
    st = os.stat(view.image_path)
    return {"image_sha256": image_sha, "image_bytes": st.st_size, "image_mtime_ns": st.st_mtime_ns}


def _changed_images(entries: dict[str, Any], views: Sequence[View]) -> list[str]:
    """Views whose photo is not the one the cache was made from (another dataset with the same
    names and sizes, or photos edited since). Hashes only files whose size or mtime moved;
    entries from caches older than these keys are not checked."""
    changed = []
    for v in views:
        e = entries.get(v.name)
        if e is None or "image_sha256" not in e:
            continue
        try:
            st = os.stat(v.image_path)
        except OSError:
            continue  # a missing photo is reported by whoever reads it
        if (st.st_size, st.st_mtime_ns) == (e["image_bytes"], e["image_mtime_ns"]):
            continue
        if sha256_bytes(read_bytes(v.image_path, "image")) != e["image_sha256"]:
            changed.append(v.name)
    return changed


@dataclass
class _Ctx:
    root: Path
    params: EdgeParams
    source: MaskSource
    source_key: dict[str, Any]
    previews: bool
    sheet_names: set[str] = field(default_factory=set)  # thumbnails wanted for the sheet


def torch_threads(n: int) -> int:
    """Set torch's intra-op thread count; returns the previous one."""

    old = torch.get_num_threads()
    torch.set_num_threads(n)
    return old


def _source_masks(
    source: MaskSource, images: list[np.ndarray], views: list[View]
) -> list[np.ndarray]:

    tensors = [torch.from_numpy(im).to(torch.float32) / 255.0 for im in images]
    masks = [np.asarray(m, dtype=bool) for m in source.masks(tensors, views)]
    for view, mask in zip(views, masks, strict=True):
        if mask.shape != (view.height, view.width):
            raise ValueError(
                f"mask source {source.name} returned a {mask.shape[1]}x{mask.shape[0]} mask "
                f"for image {view.name} ({view.width}x{view.height})"
            )
    return masks


def _process(
    ctx: _Ctx,
    item: tuple[View, str, str, str, str],
    image: np.ndarray | None,
    mask: np.ndarray | None,
) -> tuple[View, str, dict[str, Any], Any]:
    """Make one entry's files, manifest last; returns (view, todo, index row, thumbnail or
    None). Runs in a worker thread."""
    view, image_sha, mask_key, edge_key, todo = item
    paths = _entry_paths(ctx.root, view.name)
    if image is None:
        image = _decode_checked(view, image_sha)
    if mask is None:
        if todo == "edges":
            mask = _read_mask(paths["mask"])
        else:
            mask = _source_masks(ctx.source, [image], [view])[0]
    edges = _compute_edges(image, mask, ctx.params)
    if todo == "full":
        write_mask_png(paths["mask"], mask)
    write_png16(paths["edges"], edges)
    thumb = None
    if ctx.previews:
        thumb = write_preview(
            paths["preview"], image, mask, edges, thumb=view.name in ctx.sheet_names
        )
    if todo == "full":
        info = ctx.source.info(view)
    else:  # keep the diagnostics of the run that made the mask
        info = (_read_json(paths["manifest"]) or {}).get("source_info", {})
    manifest = {
        "format": FORMAT,
        "name": view.name,
        "width": view.width,
        "height": view.height,
        "mask_key": mask_key,
        "edge_key": edge_key,
        "mask_source": ctx.source_key,
        "params": ctx.params.to_dict(),
        "mask_fraction": float(mask.mean()),
        "empty": not bool(mask.any()),
        "edge_mean": float(edges.mean()),
        "source_info": info,
        "files": {k: paths[k].name for k in ("edges", "mask")},
        **_image_identity(view, image_sha),
    }
    # Written last: its presence means the files above are complete.
    atomic_write_text(paths["manifest"], json.dumps(manifest, indent=1, sort_keys=True))
    return view, todo, _index_row(manifest), thumb


class EdgeCache:
    """Read access to a finished edge cache (see the module docstring for the layout)."""

    def __init__(self, root: Path, index: dict[str, Any]) -> None:
        self.root = Path(root)
        self._index = index
        self._entries: dict[str, dict[str, Any]] = index["entries"]
        self.params = EdgeParams.from_dict(index["params"])
        self.mask_source: dict[str, Any] = index["mask_source"]

    @classmethod
    def open(cls, path: Path | str) -> EdgeCache:
        """Open a cache folder written by `build_cache` / `sharpsplat edges`.

        Raises:
            FileNotFoundError: no such folder, or no finished cache in it (a run that was
                interrupted: run `sharpsplat edges` again, it resumes).
            ValueError: a damaged index or another format version.
        """
        root = Path(path)
        if not root.is_dir():
            raise FileNotFoundError(f"edge cache not found: {root} (run `sharpsplat edges DATA`)")
        idx_path = root / INDEX
        if not idx_path.is_file():
            hint = " (an interrupted run?)" if (root / "entries").is_dir() else ""
            raise FileNotFoundError(
                f"edge cache {root} is not finished{hint}: no {INDEX}; run `sharpsplat edges` "
                "again (it resumes where it stopped)"
            )
        try:
            index = json.loads(idx_path.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"damaged edge cache index {idx_path}: {exc}") from None
        if index.get("format") != FORMAT:
            raise ValueError(
                f"edge cache {root} has format {index.get('format')}, this version reads {FORMAT}; "
                "run `sharpsplat edges` again"
            )
        return cls(root, index)

    @property
    def names(self) -> list[str]:
        """Image names in the cache, in the order they were given."""
        return list(self._entries)

    def _entry(self, name: str) -> dict[str, Any]:
        try:
            return self._entries[name]
        except KeyError:
            raise KeyError(f"image {name!r} is not in the edge cache {self.root}") from None

    def info(self, name: str) -> dict[str, Any]:
        """The full per-image manifest (mask fraction, emptiness, SAM 3 diagnostics, keys)."""
        self._entry(name)
        data = _read_json(_entry_paths(self.root, name)["manifest"])
        if data is None:
            raise ValueError(f"edge cache entry for {name} is missing or damaged in {self.root}")
        return data

    def is_empty(self, name: str) -> bool:
        """True when no building was found in `name` (its edge map is all zero)."""
        return bool(self._entry(name)["empty"])

    def size(self, name: str) -> tuple[int, int]:
        """(width, height) of the entry."""
        e = self._entry(name)
        return int(e["width"]), int(e["height"])

    def load(self, name: str) -> Any:
        """Edge map of `name`: torch float32 [H, W] in [0, 1] (CPU)."""

        raw, scale = self.load_raw(name)
        return raw.to(torch.float32) / scale

    def load_raw(self, name: str) -> tuple[Any, float]:
        """Edge map of `name` as stored: (torch uint16 [H, W] (uint8 for a hand-made 8-bit
        file), full scale); `load` = raw / scale. A quarter / half of float32's memory."""

        e = self._entry(name)
        path = self.root / "entries" / e["files"]["edges"]
        try:
            arr, scale = read_png16_raw(path)
        except (OSError, ValueError) as exc:
            raise ValueError(f"cannot read cached edge map {path}: {exc}") from None
        if arr.shape != (e["height"], e["width"]):
            raise ValueError(
                f"cached edge map {path} has size {arr.shape[::-1]}, expected {self.size(name)}"
            )
        return torch.from_numpy(np.array(arr, copy=True)), scale  # writable, for torch

    def load_mask(self, name: str) -> Any:
        """Building mask of `name` (before dilation): torch bool [H, W] (CPU)."""

        e = self._entry(name)
        path = self.root / "entries" / e["files"]["mask"]
        return torch.from_numpy(_read_mask(path))

    def check(self, views: Sequence[View]) -> None:
        """Raise one ValueError if any view is missing from the cache or has another size.

        Call it before training, with the training views at the training resolution.
        """
        missing = [v.name for v in views if v.name not in self._entries]
        wrong = [
            f"{v.name} (cache {self._entries[v.name]['width']}x{self._entries[v.name]['height']}, "
            f"image {v.width}x{v.height})"
            for v in views
            if v.name in self._entries
            and (self._entries[v.name]["width"], self._entries[v.name]["height"])
            != (v.width, v.height)
        ]
        problems = []
        if missing:
            problems.append(f"{len(missing)} image(s) missing: {list_names(missing)}")
        changed = _changed_images(self._entries, views)
        if changed:
            problems.append(
                f"{len(changed)} photo(s) differ from the ones the cache was made from "
                f"(another dataset, or edited since): {list_names(changed)}"
            )
        if wrong:
            problems.append(
                f"{len(wrong)} at another resolution: {list_names(wrong, 5)} "
                "(was the cache made with another --downscale?)"
            )
        if problems:
            raise ValueError(
                f"edge cache {self.root} does not match the training images: "
                + "; ".join(problems)
                + "; run `sharpsplat edges` with the same data and --downscale"
            )
