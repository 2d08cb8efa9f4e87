"""`sharpsplat edges DATA` end to end on the real Strecha scene (read-only data)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sharpsplat.cli import main
from sharpsplat.edges.cache import EdgeCache

SCENE = "entry-P10"


@pytest.fixture
def data(strecha_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("SHARPSPLAT_CACHE", str(tmp_path / "scene-cache"))  # resized copies
    return strecha_root / SCENE


def test_none_masks_then_rerun_is_up_to_date(data: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "edges"
    assert main(["edges", str(data), "--masks", "none", "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "8 images (8 computed" in text and f"--edges {out}" in text
    cache = EdgeCache.open(out)
    # 10 images, every 8th held out (0001 is index 0) -> 8 training images... at 768x512.
    assert len(cache.names) == 8 and cache.size(cache.names[0]) == (768, 512)
    assert (out / "contact_sheet.png").is_file()
    assert main(["edges", str(data), "--masks", "none", "--out", str(out), "--quiet"]) == 0
    assert "8 up to date" in capsys.readouterr().out


def test_downscale_and_folder_masks_with_warning(data: Path, tmp_path: Path, capsys) -> None:
    masks = tmp_path / "masks"
    masks.mkdir()
    names = sorted(p.stem for p in (data / "images").glob("*.jpg"))
    for i, stem in enumerate(names):
        m = np.zeros((512, 768), np.uint8)  # full-resolution masks for a downscaled run
        if i != 3:
            m[100:, 50:700] = 255
        Image.fromarray(m).save(masks / f"{stem}.png")
    out = tmp_path / "edges"
    argv = ["edges", str(data), "--masks", "folder", "--mask-dir", str(masks), "--out", str(out)]
    assert main([*argv, "--downscale", "2", "--quiet", "--no-previews"]) == 0
    err = capsys.readouterr().err
    # The warning names the mask file (the empty mask is the file's doing, not the photo's).
    assert f"warning: no building found in {names[3]}.jpg: its mask {masks / names[3]}.png" in err
    cache = EdgeCache.open(out)
    assert cache.size(cache.names[0]) == (384, 256)
    m = cache.load_mask(cache.names[0])
    assert m.shape == (256, 384) and m[50:, 25:350].all() and not m[:50].any()
    assert cache.is_empty(f"{names[3]}.jpg")
    # One mask missing -> one line naming it, exit code 1.
    (masks / f"{names[5]}.png").unlink()
    assert main([*argv, "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and f"missing for 1 image(s): {names[5]}.jpg" in err


def test_sam3_hub_id_offline_is_one_helpful_line(
    data: Path, tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.delenv("SHARPSPLAT_SAM3_MODEL", raising=False)
    code = main(["edges", str(data), "--masks", "sam3", "--out", str(tmp_path / "e"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and err.count("\n") == 0
    assert "facebook/sam3" in err and "huggingface-cli login" in err and "--sam3-model" in err


def test_sam3_tiny_model_end_to_end(data: Path, tiny_sam3: Path, tmp_path: Path) -> None:
    out = tmp_path / "edges"

    def argv(*prompts: str) -> list[str]:
        args = ["edges", str(data), "--masks", "sam3", "--sam3-model", str(tiny_sam3)]
        args += ["--score-threshold", "0.25", "--out", str(out), "--quiet"]
        args += ["--batch-size", "3", "--device", "cpu", "--no-previews"]
        for p in prompts:
            args += ["--prompt", p]
        return args

    assert main(argv("building", "roof")) == 0
    cache = EdgeCache.open(out)
    assert cache.mask_source["prompts"] == ["building", "roof"]
    info = cache.info(cache.names[0])
    assert set(info["source_info"]["kept_per_prompt"]) == {"building", "roof"}
    index = json.loads((out / "cache.json").read_text())
    assert len(index["entries"]) == 8


def test_auto_picks_scene_masks_and_all_views(tmp_path: Path, capsys) -> None:
    root = tmp_path / "data"
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    (root / "sparse" / "0").mkdir(parents=True)
    cams, imgs, names = ["# cameras"], ["# images"], []
    for i in range(9):
        name = f"{i:04d}.png"
        names.append(name)
        rng = np.random.default_rng(i)
        Image.fromarray(rng.integers(0, 255, (32, 48, 3), dtype=np.uint8)).save(
            root / "images" / name
        )
        m = np.zeros((32, 48), np.uint8)
        m[8:, 10:40] = 255
        Image.fromarray(m).save(root / "masks" / f"{i:04d}.png")
        cams.append(f"{i + 1} PINHOLE 48 32 40 40 24 16")
        imgs.append(f"{i + 1} 1 0 0 0 {0.1 * i} 0 0 {i + 1} {name}")
        imgs.append("")
    (root / "sparse" / "0" / "cameras.txt").write_text("\n".join(cams) + "\n")
    (root / "sparse" / "0" / "images.txt").write_text("\n".join(imgs) + "\n")
    (root / "sparse" / "0" / "points3D.txt").write_text("# none\n")
    out = tmp_path / "edges"
    assert main(["edges", str(root), "--out", str(out), "--quiet", "--no-previews"]) == 0
    assert "masks: scene (auto)" in capsys.readouterr().err
    cache = EdgeCache.open(out)
    assert cache.mask_source == {"source": "scene"}
    assert cache.names == names[1:8]  # 0000 and 0008 are held out (every 8th)
    assert cache.load_mask(names[1])[8:, 10:40].all()
    assert main(["edges", str(root), "--out", str(out), "--quiet", "--all-views"]) == 0
    assert EdgeCache.open(out).names == names
