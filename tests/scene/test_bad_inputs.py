"""Bad inputs through the CLI, in a subprocess as a user meets them: exit code 1, one line on
stderr naming the file, nothing half-written; or, for inputs that are fine but unusual (alpha,
coloured masks, 16-bit photos, full-size loss masks with --downscale 2), the run goes through
with at most one line saying what was done. docs/data.md, "What each input problem gives"."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
from PIL import Image

from tests.cli_server import run_cli

from .test_reader import H, W, encode, grey16, photo, png16, target, write_dataset

TRAIN = ["--iterations", "2", "--lambda-edge", "0", "--test-every", "0", "--no-progress"]


def cli(*args: object, cwd: Path) -> subprocess.CompletedProcess:
    """`python -m sharpsplat.cli ARGS` in CWD, as from a user's shell (tests/cli_server.py)."""
    return run_cli(list(args), cwd)


def error_line(res: subprocess.CompletedProcess, verb: str) -> str:
    """The one error line of a failed command (exit code 1, no traceback)."""
    assert res.returncode == 1, res.stderr
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    errors = [line for line in lines if line.startswith(f"sharpsplat {verb}: error: ")]
    assert len(errors) == 1, res.stderr
    return errors[0]


def notes(res: subprocess.CompletedProcess) -> list[str]:
    """The lines on stderr, less blank ones and the downscale cache's progress bar."""
    lines = [line.strip() for line in res.stderr.splitlines()]
    return [line for line in lines if line and not line.startswith("resize:")]


def three_photos(root: Path, **override: bytes) -> Path:
    images = {"000.png": encode(photo(0)), "001.png": encode(photo(1)), "002.png": encode(photo(2))}
    return write_dataset(root, {**images, **override})


def truncated_jpeg() -> bytes:
    data = encode(photo(5), "JPEG")
    return data[: len(data) // 2]


def test_truncated_jpeg_at_full_resolution(tmp_path: Path) -> None:
    data = three_photos(tmp_path / "data", **{"002.jpg": truncated_jpeg()})
    res = cli("train", data, "--out", tmp_path / "run", *TRAIN, cwd=tmp_path)
    line = error_line(res, "train")
    assert res.stderr.strip() == line  # exactly one line
    assert f"cannot read image {data / 'images' / '002.jpg'}: image file is truncated" in line
    assert not (tmp_path / "run").exists()  # no run folder that looks started


def test_truncated_jpeg_at_downscale_2(tmp_path: Path) -> None:
    data = three_photos(tmp_path / "data", **{"002.jpg": truncated_jpeg()})
    res = cli("train", data, "--out", tmp_path / "run", *TRAIN, "--downscale", "2", cwd=tmp_path)
    line = error_line(res, "train")
    assert f"cannot read image {data / 'images' / '002.jpg'}: image file is truncated" in line
    assert not (tmp_path / "run").exists()
    cache = data / ".sharpsplat" / "images_2"
    assert not (cache / "002.jpg.png").exists() and not (cache / "manifest.json").exists()


def test_pinhole_with_three_parameters(tmp_path: Path) -> None:
    data = three_photos(tmp_path / "data")
    cams = data / "sparse" / "0" / "cameras.txt"
    lines = cams.read_text().splitlines()
    lines[1] = " ".join(lines[1].split()[:-1])  # camera 2 loses cy
    cams.write_text("\n".join(lines) + "\n")
    res = cli("train", data, "--out", tmp_path / "run", *TRAIN, cwd=tmp_path)
    line = error_line(res, "train")
    assert res.stderr.strip() == line
    assert line.endswith(
        f"{cams}:2: camera 2 is PINHOLE, which takes 4 parameters (fx, fy, cx, cy), but the "
        "line has 3"
    )
    assert not (tmp_path / "run").exists()


def test_truncated_loss_mask(tmp_path: Path) -> None:
    data = three_photos(tmp_path / "data")
    (data / "loss_masks").mkdir()
    good = encode(target().astype(np.uint8) * 255)
    (data / "loss_masks" / "001.png").write_bytes(good[: len(good) // 2])
    res = cli("train", data, "--out", tmp_path / "run", *TRAIN, cwd=tmp_path)
    line = error_line(res, "train")
    assert res.stderr.strip() == line
    assert f"cannot read mask {data / 'loss_masks' / '001.png'}" in line
    assert not (tmp_path / "run").exists()


def test_prepare_on_a_dataset_folder_with_top_level_files(tmp_path: Path) -> None:
    data = three_photos(tmp_path / "data")
    (data / "town.json").write_text("{}")  # was: "image not found: DATA/000.png"
    (data / "README.txt").write_text("flight of 2024-05-01")
    out = tmp_path / "out"
    args = ("prepare", data, out, "--known-poses", "--init", "random", "--num-points", "50")
    res = cli(*args, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in (out / "images").iterdir()) == ["000.png", "001.png", "002.png"]
    assert (out / "sparse" / "0").is_dir()


def test_rgba_photos_warn_once(tmp_path: Path) -> None:
    rgba = [np.concatenate([photo(i), np.full((H, W, 1), 9, np.uint8)], 2) for i in (0, 2)]
    data = three_photos(
        tmp_path / "data", **{"000.png": encode(rgba[0]), "002.png": encode(rgba[1])}
    )
    res = cli("edges", data, "--masks", "none", "--out", tmp_path / "e", "--quiet",
              "--no-previews", cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith("sharpsplat: warning: 2 of 3 photos have an alpha channel (e.g. ")
    assert str(data / "images" / "000.png") in line and "ignored" in line


def test_coloured_mask_is_read_and_an_empty_one_is_named(tmp_path: Path) -> None:
    data = three_photos(tmp_path / "data")
    masks = tmp_path / "masks"
    masks.mkdir()
    red = np.zeros((H, W, 3), np.uint8)
    red[target(), 0] = 255  # red building on black
    (masks / "000.png").write_bytes(encode(red))
    (masks / "001.png").write_bytes(encode(red))
    (masks / "002.png").write_bytes(encode(np.zeros((H, W), np.uint8)))  # nothing on
    res = cli("edges", data, "--masks", "folder", "--mask-dir", masks, "--out", tmp_path / "e",
              "--quiet", "--no-previews", "--test-every", "0", cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr
    (line,) = res.stderr.strip().splitlines()  # only the empty mask, named, not the photo
    assert (
        line == f"warning: no building found in 002.png: its mask {masks / '002.png'} is all "
        "zero, so its edge map is empty (no edge supervision for this image)"
    )
    assert "1 image(s) without building" in res.stdout


def test_16bit_photo_and_full_size_loss_mask_at_downscale_2(tmp_path: Path) -> None:
    data = three_photos(tmp_path / "data", **{"001.png": png16(grey16())})
    (data / "loss_masks").mkdir()
    (data / "loss_masks" / "001.png").write_bytes(encode(target().astype(np.uint8) * 255))
    res = cli("train", data, "--out", tmp_path / "run", *TRAIN, "--downscale", "2", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    # Only the cache's note (and its progress bar); was "mask is 40x30, want 20x15" (and a
    # white copy of the 16-bit photo).
    (line,) = notes(res)
    assert line.startswith("sharpsplat: caching 3 images downscaled by 2")
    copy = np.asarray(Image.open(data / ".sharpsplat" / "images_2" / "001.png"))
    assert copy.shape == (15, 20) and copy.mean() < 200
