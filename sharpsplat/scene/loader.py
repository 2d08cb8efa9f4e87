"""``load_scene``: a dataset folder (COLMAP or nerfstudio) -> a :class:`Scene`.

Conventions (docs/data.md has the user-facing version):
- Poses are world-to-camera, OpenCV axes; intrinsics are in pixels of the working image.
- Downscale by ``d``: the working size is ``(round(W / d), round(H / d))`` and K is scaled by
  ``sx = W' / W`` and ``sy = H' / H`` (fx, cx by sx; fy, cy by sy). This is exact for COLMAP's
  continuous pixel coordinates, where the image spans [0, W] and pixel i has its centre at
  i + 0.5: a point at x maps to x * sx, so cx is scaled as is, with no half-pixel shift.
- Split: views sorted by image name; index ``i`` goes to test when ``i % test_every == 0``
  (the Inria 3DGS ``llffhold`` convention: images 0, 8, 16, ... are held out).
- Extent: 1.1 x the largest distance of a training camera centre from their mean (3DGS
  ``getNerfppNorm``).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import warnings
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from sharpsplat.atomic import atomic_write_text

from . import colmap
from .io import ImageInfo, image_info, image_size, read_mask, read_rgb, resize_image_file
from .types import Scene, View


def load_image(view: View) -> np.ndarray:
    """Decode a view's image at its working resolution, by the photo rule of :mod:`.io`.

    Returns:
        [H, W, 3] float32 in [0, 1] (8-bit values / 255), H = view.height, W = view.width.

    Raises:
        ValueError: unreadable file, or its size differs from the view's (the file changed
            after loading).
    """
    img = read_rgb(view.image_path)
    if img.shape[:2] != (view.height, view.width):
        raise ValueError(
            f"image {view.image_path} is {img.shape[1]}x{img.shape[0]}, expected "
            f"{view.width}x{view.height}"
        )
    return img


def load_mask(path: Path | None, size: tuple[int, int]) -> np.ndarray:
    """A view's mask at the working resolution, by the mask rule of :mod:`.io`.

    Args:
        path: mask file (``View.building_mask_path`` or ``View.loss_mask_path``, at the
            original or the working resolution); None gives an all-ones mask.
        size: (height, width) of the working image.

    Returns:
        [H, W] float32 in {0, 1} (resized by the box rule when the file is larger).
    """
    if path is None:
        return np.ones(size, np.float32)
    return read_mask(path, size).astype(np.float32)


def default_cache_dir(root: Path) -> Path:
    """Where resized / undistorted copies of a dataset go.

    ``$SHARPSPLAT_CACHE/<name>-<hash>`` if that variable is set; else ``ROOT/.sharpsplat`` when
    the dataset folder is writable; else ``~/.cache/sharpsplat/<name>-<hash>`` (read-only data).
    """
    root = Path(root).resolve()
    tag = f"{root.name}-{hashlib.sha1(str(root).encode()).hexdigest()[:10]}"
    env = os.environ.get("SHARPSPLAT_CACHE")
    if env:
        return Path(env) / tag
    if os.access(root, os.W_OK):
        return root / ".sharpsplat"
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return base / "sharpsplat" / tag


def _find_dataset(path: Path) -> tuple[Path, Path | None, Path | None]:
    """(dataset root, COLMAP model dir or None, transforms.json or None)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"dataset not found: {path}")
    if path.is_file():
        if path.suffix.lower() == ".json":
            return path.parent, None, path
        raise ValueError(f"{path}: expected a dataset folder or a transforms.json file")
    model = colmap.find_model_dir(path)
    if model is not None:
        root = path
        if model == path:
            # Given the model folder itself (DATA/sparse/0): the dataset is where images/ is.
            for cand in (path.parent, path.parent.parent):
                if (cand / "images").is_dir():
                    root = cand
                    break
        return root, model, None
    if (path / "transforms.json").is_file():
        return path, None, path / "transforms.json"
    raise FileNotFoundError(
        f"no COLMAP model (sparse/0/cameras.bin or .txt) or transforms.json in {path}"
    )


def _find_mask(folder: Path, name: str) -> Path | None:
    """masks/<name without extension>.png, COLMAP's masks/<name>.png, or masks/<basename>.png."""
    if not folder.is_dir():
        return None
    stem = Path(name).with_suffix("")
    for cand in (folder / f"{stem}.png", folder / f"{name}.png", folder / f"{stem.name}.png"):
        if cand.is_file():
            return cand
    return None


def _fmt_downscale(d: float) -> str:
    return f"{d:g}"


def load_scene(
    path: str | Path,
    *,
    downscale: float = 1,
    test_every: int = 8,
    test_names: Iterable[str] | None = None,
    images: str = "images",
    cache_dir: str | Path | None = None,
) -> Scene:
    """Load a dataset into posed views at the working resolution, a split and initial points.

    Args:
        path: dataset folder holding ``images/`` and a COLMAP model (``sparse/0``, ``sparse``
            or the folder itself; binary or text, with or without rigs/frames), or a
            nerfstudio ``transforms.json`` (the file or its folder). The model folder itself
            (``DATA/sparse/0``) is accepted too.
        downscale: resolution factor d >= 1 (2 is the paper's setting). Resized copies are
            cached on disk, see :func:`default_cache_dir`; a ready ``DATA/images_<d>/`` folder
            (Mip-NeRF 360 style) is used as is.
        test_every: hold out views whose index in name order is divisible by this (8: views 0,
            8, 16, ...); 0 keeps every view for training.
        test_names: explicit test image names (as in the model); overrides ``test_every``.
        images: name of the images folder inside the dataset (COLMAP datasets).
        cache_dir: folder for resized / undistorted copies (default: :func:`default_cache_dir`).

    Returns:
        Scene with train/test views sorted by name, points [P, 3] and colours [P, 3] in [0, 1]
        (P may be 0; a warning then says how to triangulate), and the 3DGS camera extent.

    Raises:
        FileNotFoundError: no dataset, no images folder, or an image listed but absent.
        ValueError: corrupt image, image size differing from its camera, empty model, camera
            that cannot be undistorted, transforms.json without intrinsics, bad split names.
    """
    downscale = float(downscale)
    if not downscale >= 1.0:
        raise ValueError(f"downscale must be >= 1, got {downscale:g}")
    root, model_dir, transforms = _find_dataset(Path(path).absolute())
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir(root)

    extra_loss_masks: dict[str, Path] = {}
    if transforms is not None:
        from .nerfstudio import read_transforms

        tm = read_transforms(transforms)
        recon, image_dir, label = tm.recon, tm.image_dir, transforms
        extra_loss_masks = tm.loss_masks
        model_files = [transforms]
    else:
        recon = colmap.read_model(model_dir)
        image_dir = root / images
        label = model_dir
        model_files = [
            colmap.model_file(model_dir, s)
            for s in colmap.MODEL_FILES
            if colmap.model_file(model_dir, s).is_file()
        ]

    posed = colmap.registered_images(recon)
    if not posed:
        raise ValueError(f"{label}: empty model (no images with a pose)")
    if len(posed) < recon.num_images():
        print(
            f"sharpsplat: {label}: {recon.num_images() - len(posed)} of {recon.num_images()} "
            "images have no pose and are left out",
            file=sys.stderr,
        )
    cameras_label = colmap.model_file(model_dir, "cameras") if model_dir else label
    needs_undistort = colmap.check_cameras(recon, cameras_label)

    pre = root / f"images_{_fmt_downscale(downscale)}"
    use_pre = downscale > 1 and not needs_undistort and transforms is None and pre.is_dir()
    if not use_pre and not image_dir.is_dir():
        raise FileNotFoundError(
            f"images folder not found: {image_dir} (model {label} lists {len(posed)} images)"
        )

    # Check every listed image against its camera before any work: missing, corrupt, size.
    image_files: list[Path] = []
    infos: dict[str, ImageInfo] = {}
    for im in posed:
        cam = recon.cameras[im.camera_id]
        W, H = cam.width, cam.height
        if use_pre:
            p = pre / im.name
            infos[im.name] = info = image_info(p)
            w, h = info.width, info.height
            if abs(w - W / downscale) > 1 or abs(h - H / downscale) > 1:
                raise ValueError(
                    f"image {p} is {w}x{h}, expected about {round(W / downscale)}x"
                    f"{round(H / downscale)} (camera {im.camera_id} is {W}x{H}, downscale "
                    f"{downscale:g})"
                )
        else:
            p = image_dir / im.name
            infos[im.name] = info = image_info(p)
            w, h = info.width, info.height
            if (w, h) != (W, H):
                hint = ""
                if w and h and abs(W / w - H / h) < 0.01 and W != w:
                    hint = f"; it looks downscaled by {W / w:.3g}: resize it or fix the camera"
                raise ValueError(
                    f"image {p} is {w}x{h} but its camera {im.camera_id} in {cameras_label} "
                    f"is {W}x{H}{hint}"
                )
        image_files.append(p)
    _warn_alpha([(f, infos[im.name]) for f, im in zip(image_files, posed, strict=True)])

    distorted_cams = {im.name: recon.cameras[im.camera_id] for im in posed}
    undistorted = False
    if needs_undistort:
        und = colmap.undistort_to_cache(
            recon, image_dir, cache / "undistorted", model_files + image_files, label
        )
        recon = colmap.read_model(und / "sparse")
        image_dir = und / "images"
        posed = colmap.registered_images(recon)
        undistorted = True

    # Working resolution and where its pixels come from.
    specs = []
    for im in posed:
        cam = recon.cameras[im.camera_id]
        W, H = cam.width, cam.height
        if downscale == 1:
            src, dst, (w, h) = image_dir / im.name, None, (W, H)
        elif use_pre:
            src, dst = pre / im.name, None
            w, h = image_size(src)
        else:
            w, h = max(1, round(W / downscale)), max(1, round(H / downscale))
            src = image_dir / im.name
            suffix = "" if im.name.lower().endswith(".png") else ".png"
            tag = "undistorted_" if undistorted else ""
            dst = cache / f"images_{tag}{_fmt_downscale(downscale)}" / f"{im.name}{suffix}"
        K = colmap.pinhole_K(cam).copy()
        K[0, :] *= w / W  # fx, cx (pixel-corner origin: no half-pixel shift)
        K[1, :] *= h / H  # fy, cy
        # 16-bit sources are tagged in the cache manifest: copies made before the one reader
        # clipped them to white and must be redone (8-bit copies come out the same: kept).
        # (Undistorted copies are COLMAP's 8-bit output.)
        tag16 = dst is not None and not undistorted and infos[im.name].wide
        specs.append((im, src, dst, w, h, K, tag16))

    _build_resized(specs, downscale)

    views: list[View] = []
    for im, src, dst, w, h, K, _ in specs:
        building = _find_mask(root / "masks", im.name)
        loss = _find_mask(root / "loss_masks", im.name) or extra_loss_masks.get(im.name)
        dcam = distorted_cams[im.name]
        for m in (building, loss):
            if m is not None and image_size(m, "mask") != (dcam.width, dcam.height):
                mw, mh = image_size(m, "mask")
                raise ValueError(
                    f"mask {m} is {mw}x{mh} but its image {im.name} is {dcam.width}x{dcam.height}"
                )
        if undistorted:
            building = _undistorted_mask(building, dcam, cache, "masks", im.name)
            loss = _undistorted_mask(loss, dcam, cache, "loss_masks", im.name)
        views.append(
            View(
                name=im.name,
                image_path=dst if dst is not None else src,
                viewmat=colmap.world_to_camera(im),
                K=K,
                width=int(w),
                height=int(h),
                loss_mask_path=loss,
                building_mask_path=building,
            )
        )

    train, test = split_views(views, test_every=test_every, test_names=test_names, label=label)
    points, colors = colmap.points_and_colors(recon)
    if len(points) == 0:
        warnings.warn(
            f"{label}: the model has no 3D points. Triangulate them from the known poses with "
            f"`sharpsplat prepare {root} OUT --known-poses`, or pass `--init random` to it "
            "for random points inside the cameras' view volume",
            UserWarning,
            stacklevel=2,
        )
    return Scene(
        root=root,
        train=train,
        test=test,
        points=points,
        colors=colors,
        extent=camera_extent(train),
    )


def _warn_alpha(photos: list[tuple[Path, ImageInfo]]) -> None:
    """One line per dataset when photos carry alpha: it is dropped, not composited."""
    with_alpha = [p for p, info in photos if info.has_alpha]
    if not with_alpha:
        return
    print(
        f"sharpsplat: warning: {len(with_alpha)} of {len(photos)} photos have an alpha channel "
        f"(e.g. {with_alpha[0]}); it is ignored, as COLMAP ignores it (the RGB is used as is); "
        "to leave pixels out of the loss, put masks in loss_masks/",
        file=sys.stderr,
    )


def _undistorted_mask(mask: Path | None, dcam, cache: Path, kind: str, name: str) -> Path | None:
    if mask is None:
        return None
    out = cache / "undistorted" / kind / f"{Path(name).with_suffix('')}.png"
    if not out.is_file() or out.stat().st_mtime_ns < mask.stat().st_mtime_ns:
        colmap.undistort_mask(mask, dcam, out)
    return out


def _build_resized(specs, downscale: float) -> None:
    """Create missing or stale resized copies, in parallel, with a progress bar."""
    todo = []
    manifests: dict[Path, dict] = {}
    for im, src, dst, w, h, _, tag16 in specs:
        if dst is None:
            continue
        folder = dst.parents[len(Path(im.name).parts) - 1]
        if folder not in manifests:
            mpath = folder / "manifest.json"
            try:
                manifests[folder] = json.loads(mpath.read_text()) if mpath.is_file() else {}
            except (OSError, json.JSONDecodeError):
                manifests[folder] = {}
        st = src.stat()
        entry = [st.st_size, st.st_mtime_ns, w, h] + (["grey16"] if tag16 else [])
        if manifests[folder].get(im.name) != entry or not dst.is_file():
            todo.append((src, dst, (w, h)))
            manifests[folder][im.name] = entry
    if not todo:
        return
    from tqdm import tqdm

    print(
        f"sharpsplat: caching {len(todo)} images downscaled by {downscale:g} in "
        f"{todo[0][1].parent}",
        file=sys.stderr,
    )
    workers = max(1, min(4, os.cpu_count() or 1))
    with ThreadPoolExecutor(workers) as pool:
        jobs = [pool.submit(resize_image_file, s, d, size) for s, d, size in todo]
        for job in tqdm(jobs, desc="resize", unit="img", file=sys.stderr, leave=False):
            job.result()
    for folder, manifest in manifests.items():
        atomic_write_text(folder / "manifest.json", json.dumps(manifest, indent=0))


def split_views(
    views: list[View],
    *,
    test_every: int = 8,
    test_names: Iterable[str] | None = None,
    label: object = "scene",
) -> tuple[list[View], list[View]]:
    """Split views, sorted by name, into (train, test).

    ``test_names`` (exact image names) wins over ``test_every``; with ``test_every`` the views
    at sorted index 0, k, 2k, ... are held out; ``test_every <= 0`` holds none out.
    """
    views = sorted(views, key=lambda v: v.name)
    if test_names is not None:
        wanted = list(test_names)
        names = {v.name for v in views}
        unknown = [n for n in wanted if n not in names]
        if unknown:
            shown = ", ".join(unknown[:5]) + (" ..." if len(unknown) > 5 else "")
            raise ValueError(f"{label}: test images not in the model: {shown}")
        chosen = set(wanted)
        test = [v for v in views if v.name in chosen]
        train = [v for v in views if v.name not in chosen]
    elif test_every and test_every > 0:
        test = [v for i, v in enumerate(views) if i % test_every == 0]
        train = [v for i, v in enumerate(views) if i % test_every != 0]
    else:
        train, test = views, []
    if not train:
        raise ValueError(f"{label}: no training views left after the train/test split")
    return train, test


def camera_extent(views: list[View]) -> float:
    """3DGS scene scale: 1.1 x max distance of the camera centres from their mean.

    Falls back to 1.0 when all centres coincide (a single camera), so learning rates that are
    multiplied by it stay usable.
    """
    if not views:
        return 1.0
    centers = np.stack([v.camera_center for v in views])
    radius = float(np.linalg.norm(centers - centers.mean(0), axis=1).max()) * 1.1
    return radius if radius > 1e-9 else 1.0
