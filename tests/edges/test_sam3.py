"""SAM 3 masks: a tiny random checkpoint loaded through the production loader; errors; real weights."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sharpsplat.config import SAM3_PROMPTS
from sharpsplat.edges.sam3 import NO_QUERY, Preprocess, Sam3Masks, cpu_has_native_bf16
from sharpsplat.scene.types import View


def _view(name: str, w: int, h: int) -> View:
    return View(name, Path(name), np.eye(4), np.eye(3), w, h)


def _reference_masks(folder: Path, image: torch.Tensor, prompts, score_t: float, mask_t: float):
    """Independent path: full forward per prompt (pixels + token ids, nothing shared), then the
    per-query post-processing of transformers' Sam3ImageProcessor, then the union."""
    from transformers import AutoTokenizer, Sam3Model

    model = Sam3Model.from_pretrained(str(folder)).eval()
    tok = AutoTokenizer.from_pretrained(str(folder))
    pre = json.loads((folder / "preprocessor_config.json").read_text())
    s = pre["size"]["height"]
    x = image.permute(2, 0, 1)[None]
    x = F.interpolate(x, size=(s, s), mode="bilinear", align_corners=False, antialias=True)
    x = (x - 0.5) / 0.5
    h, w = image.shape[:2]
    union = torch.zeros(h, w, dtype=torch.bool)
    per_prompt = []
    with torch.no_grad():
        for p in prompts:
            t = tok([p], padding="max_length", max_length=32, return_tensors="pt")
            out = model(pixel_values=x, input_ids=t.input_ids, attention_mask=t.attention_mask)
            scores = out.pred_logits.sigmoid() * out.presence_logits.sigmoid()
            keep = scores[0] > score_t
            probs = out.pred_masks[0, keep].sigmoid()
            if len(probs):
                probs = F.interpolate(probs[None], size=(h, w), mode="bilinear")[0]
            m = (probs > mask_t).any(0) if len(probs) else torch.zeros(h, w, dtype=torch.bool)
            per_prompt.append(m)
            union |= m
    return union, per_prompt


def test_tiny_sam3_matches_independent_reference(tiny_sam3: Path) -> None:
    # The tiny model predicts 32x32 masks; a 32x32 image makes the union exact (no resampling
    # between union and threshold), so shared features + batched prompts must match exactly.
    g = torch.Generator().manual_seed(3)
    images = [torch.rand(32, 32, 3, generator=g) for _ in range(2)]
    views = [_view("a.png", 32, 32), _view("b.png", 32, 32)]
    prompts = ["building", "roof", "white building facade"]
    # Random weights give scores around 0.25; a low threshold keeps some queries, not all.
    # float32 as the reference (the default, auto, may run bfloat16 on this CPU)
    src = Sam3Masks(
        str(tiny_sam3), prompts=prompts, score_threshold=0.25, device="cpu", dtype="float32"
    )
    ours = src.masks(images, views)
    kept_any = False
    for img, view, mine in zip(images, views, ours, strict=True):
        ref, per_prompt = _reference_masks(tiny_sam3, img, prompts, 0.25, 0.5)
        assert mine.dtype == bool and mine.shape == (32, 32)
        np.testing.assert_array_equal(mine, ref.numpy())
        kept = src.info(view)["kept_per_prompt"]
        assert list(kept) == prompts
        kept_any |= sum(kept.values()) > 0
        # Union: no prompt's mask is outside ours.
        for m in per_prompt:
            assert not (m.numpy() & ~mine).any()
    assert kept_any, "threshold kept nothing: the test would not exercise the union"
    assert any(m.any() and not m.all() for m in ours)


def test_vision_features_shared_and_text_encoded_once(tiny_sam3: Path) -> None:
    src = Sam3Masks(str(tiny_sam3), score_threshold=0.25, device="cpu", batch_size=2)
    model = src.load()["model"]
    calls = {"vision": 0, "vision_batch": [], "text": 0}

    def on_vision(_m, args, _out):
        calls["vision"] += 1
        calls["vision_batch"].append(args[0].shape[0])

    def on_text(*_):
        calls["text"] += 1

    h1 = model.vision_encoder.register_forward_hook(on_vision)
    h2 = model.text_encoder.register_forward_hook(on_text)
    try:
        imgs = [torch.rand(40, 50, 3) for _ in range(2)]
        views = [_view("a.png", 50, 40), _view("b.png", 50, 40)]
        out = src.masks(imgs, views)
        src.masks(imgs[:1], views[:1])
    finally:
        h1.remove()
        h2.remove()
    assert [m.shape for m in out] == [(40, 50), (40, 50)]
    assert calls["vision"] == 2 and calls["vision_batch"] == [2, 1]  # once per batch
    assert calls["text"] == 1  # five prompts encoded once for the whole run
    assert len(src.prompts) == len(SAM3_PROMPTS)


def test_cache_with_sam3_skips_loading_when_up_to_date(tiny_sam3: Path, make_views, tmp_path):
    from sharpsplat.edges.cache import EdgeCache, build_cache

    views = make_views(3, 32, 24)
    out = tmp_path / "cache"
    src = Sam3Masks(str(tiny_sam3), score_threshold=0.25, device="cpu", batch_size=2)
    r = build_cache(views, src, out, progress=False, previews=False)
    assert len(r.computed) == 3 and src._loaded is not None
    fresh = Sam3Masks(str(tiny_sam3), score_threshold=0.25, device="cpu", batch_size=2)
    r = build_cache(views, fresh, out, progress=False, previews=False)
    assert len(r.up_to_date) == 3 and fresh._loaded is None  # the model was never loaded
    # Another prompt set or threshold is another key.
    other = Sam3Masks(str(tiny_sam3), prompts=["roof"], score_threshold=0.25, device="cpu")
    r = build_cache(views, other, out, progress=False, previews=False)
    assert len(r.computed) == 3
    assert EdgeCache.open(out).mask_source["prompts"] == ["roof"]


def test_threshold_high_gives_empty_masks_with_stats(tiny_sam3: Path) -> None:
    src = Sam3Masks(str(tiny_sam3), score_threshold=0.999, device="cpu")
    (mask,) = src.masks([torch.rand(20, 30, 3)], [_view("x.png", 30, 20)])
    assert mask.shape == (20, 30) and not mask.any()
    assert sum(src.info(_view("x.png", 30, 20))["kept_per_prompt"].values()) == 0


def _agrees_with_float32(tiny_sam3: Path, dtype: str) -> tuple[Sam3Masks, Sam3Masks, list]:
    """Both sources on four random images, and per image (logits, logits, mask, mask) of
    float32 and ``dtype``, checked against the issue's agreement ("Speed to the next level":
    mask logits' correlation >= 0.99, masks' IoU >= 0.98)."""
    g = torch.Generator().manual_seed(5)
    images = [torch.rand(48, 64, 3, generator=g) for _ in range(4)]
    views = [_view(f"{i}.png", 64, 48) for i in range(4)]
    srcs, runs = [], []
    for d in ("float32", dtype):
        src = Sam3Masks(str(tiny_sam3), score_threshold=0.25, device="cpu", dtype=d)
        srcs.append(src)
        runs.append((src.union_logits(images, views), src.masks(images, views)))
    (l32, m32), (lx, mx) = runs
    pairs = list(zip(l32, lx, m32, mx, strict=True))
    for a, b, ma, mb in pairs:
        assert a.min() > NO_QUERY  # some query kept: the logits are compared, not the filler
        corr = float(torch.corrcoef(torch.stack([a.flatten(), b.flatten()]))[0, 1])
        iou = (ma & mb).sum() / (ma | mb).sum()
        assert corr >= 0.99 and iou >= 0.98, (corr, iou)
    return srcs[0], srcs[1], pairs


@pytest.mark.skipif(not cpu_has_native_bf16(), reason="this CPU has no native bf16")
def test_bfloat16_on_the_cpu_agrees_with_float32(tiny_sam3: Path) -> None:
    f32, bf16, pairs = _agrees_with_float32(tiny_sam3, "bfloat16")
    assert f32.load()["model"].dtype == torch.float32
    assert bf16.load()["model"].dtype == torch.bfloat16
    for a, b, ma, mb in pairs:
        assert not np.array_equal(ma, mb) or not torch.equal(a, b)  # bf16 did run: not fp32


def test_int8_image_encoder_agrees_with_float32(tiny_sam3: Path, monkeypatch) -> None:
    # The same agreement as bfloat16's; only the image encoder's linear layers are int8.
    _, src, pairs = _agrees_with_float32(tiny_sam3, "int8")
    model = src.load()["model"]
    kinds = {type(m).__module__ for m in model.vision_encoder.modules()}
    assert "torch.ao.nn.quantized.dynamic.modules.linear" in kinds  # int8 did run
    assert not any(isinstance(m, torch.nn.Linear) for m in model.vision_encoder.modules())
    assert any(isinstance(m, torch.nn.Linear) for m in model.mask_decoder.modules())  # float
    assert src.key()["dtype"] == "int8"  # a cache made in float32 is not taken for this one
    for a, b, _, _ in pairs:
        assert not torch.equal(a, b)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # the dtype check, not a GPU
    with pytest.raises(ValueError, match="int8 is for the CPU"):
        Sam3Masks(str(tiny_sam3), device="cuda", dtype="int8").resolved_dtype()


def test_dtype_auto_and_the_cpu_fallbacks(tiny_sam3: Path, monkeypatch) -> None:
    from sharpsplat.edges import sam3

    native = cpu_has_native_bf16()
    auto = Sam3Masks(str(tiny_sam3), device="cpu", dtype="auto")
    assert auto.resolved_dtype() == ("bfloat16" if native else "float32")
    assert auto.key()["dtype"] == auto.resolved_dtype()  # the cache key names what ran
    monkeypatch.setattr(sam3, "cpu_has_native_bf16", lambda: False)
    assert Sam3Masks(str(tiny_sam3), device="cpu", dtype="auto").resolved_dtype() == "float32"
    emulated = Sam3Masks(str(tiny_sam3), device="cpu", dtype="bfloat16")
    with pytest.warns(UserWarning, match="no native bf16 .* using float32"):
        assert emulated.resolved_dtype() == "float32"
    assert emulated.load()["model"].dtype == torch.float32
    with pytest.raises(ValueError, match="float16 needs CUDA"):
        Sam3Masks(str(tiny_sam3), device="cpu", dtype="float16").load()
    with pytest.raises(ValueError, match="dtype must be one of"):
        Sam3Masks(str(tiny_sam3), dtype="int4")


def test_preprocess_reads_config_and_normalises(tmp_path: Path) -> None:
    (tmp_path / "preprocessor_config.json").write_text(
        json.dumps(
            {
                "size": {"height": 24, "width": 40},
                "image_mean": [0.1, 0.2, 0.3],
                "image_std": [0.5, 0.25, 0.125],
                "rescale_factor": 1 / 255,
            }
        )
    )
    pre = Preprocess.from_folder(tmp_path, default_size=1008)
    assert (pre.height, pre.width, pre.mode) == (24, 40, "bilinear")
    img = torch.full((10, 15, 3), 0.6)
    x = pre([img], "cpu", torch.float32)
    assert x.shape == (1, 3, 24, 40)
    expected = [(0.6 - 0.1) / 0.5, (0.6 - 0.2) / 0.25, (0.6 - 0.3) / 0.125]
    for c in range(3):
        assert torch.allclose(x[0, c], torch.tensor(expected[c]), atol=1e-5)
    # A whole-processor file with the image settings nested.
    nested = tmp_path / "nested"
    nested.mkdir()
    (nested / "processor_config.json").write_text(
        json.dumps({"image_processor": {"size": {"height": 16, "width": 16}, "resample": 3}})
    )
    pre = Preprocess.from_folder(nested, default_size=1008)
    assert (pre.height, pre.width, pre.mode) == (16, 16, "bicubic")
    # No preprocessor file: the model's image size and SAM 3's mean/std of 0.5.
    bare = Preprocess.from_folder(tmp_path / "none", default_size=112)
    assert (bare.height, bare.width, bare.mean, bare.std) == (112, 112, (0.5,) * 3, (0.5,) * 3)


def test_empty_and_blank_prompt_lists_rejected() -> None:
    with pytest.raises(ValueError, match="no SAM 3 prompts"):
        Sam3Masks("facebook/sam3", prompts=[])
    with pytest.raises(ValueError, match="empty SAM 3 prompt"):
        Sam3Masks("facebook/sam3", prompts=["building", "  "])
    src = Sam3Masks("facebook/sam3", prompts=["roof", "roof ", "Roof"])
    assert src.prompts == ["roof", "Roof"]


def test_missing_model_folder_and_incomplete_folder(tmp_path: Path) -> None:
    src = Sam3Masks(str(tmp_path / "nope"))
    with pytest.raises(FileNotFoundError, match="SAM 3 model folder not found"):
        src.load()
    with pytest.raises(FileNotFoundError, match="not found"):
        src.key()
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "config.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match=r"lacks model\.safetensors.*tokenizer"):
        Sam3Masks(str(tmp_path / "half")).load()


def test_gated_hub_id_unreachable_gives_access_advice(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import huggingface_hub.constants

    # Offline mode: fail at once instead of retrying the network for half a minute; an empty
    # cache so a copy cached on this machine is not found either.
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path))
    src = Sam3Masks("facebook/sam3")
    with pytest.raises(RuntimeError) as info:
        src.load()
    msg = str(info.value)
    assert "facebook/sam3" in msg and "huggingface-cli login" in msg and "HF_TOKEN" in msg
    assert "--sam3-model /path/to/folder" in msg and "\n" not in msg


def test_corrupt_weights_give_one_line_error(tiny_sam3: Path, tmp_path: Path) -> None:
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(tiny_sam3, bad)
    (bad / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(RuntimeError, match="cannot load SAM 3 weights"):
        Sam3Masks(str(bad), device="cpu").load()


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_tiny_sam3_on_cuda_matches_cpu(tiny_sam3: Path) -> None:
    img = torch.rand(32, 32, 3, generator=torch.Generator().manual_seed(5))
    v = _view("a.png", 32, 32)
    both = {"score_threshold": 0.25, "dtype": "float32"}
    cpu = Sam3Masks(str(tiny_sam3), device="cpu", **both).masks([img], [v])[0]
    gpu = Sam3Masks(str(tiny_sam3), device="cuda", **both).masks([img], [v])[0]
    assert (cpu != gpu).mean() < 0.01


@pytest.mark.slow
@pytest.mark.skipif(
    not os.environ.get("SHARPSPLAT_SAM3_MODEL"), reason="SHARPSPLAT_SAM3_MODEL not set"
)
def test_real_sam3_finds_the_facade(strecha_root: Path) -> None:
    from PIL import Image

    path = sorted((strecha_root / "entry-P10" / "images").glob("*.jpg"))[0]
    img = torch.from_numpy(np.array(Image.open(path).convert("RGB"))).float() / 255.0
    h, w = img.shape[:2]
    src = Sam3Masks(os.environ["SHARPSPLAT_SAM3_MODEL"])
    (mask,) = src.masks([img], [_view(path.name, w, h)])
    # The Strecha entrance is a facade filling most of the frame.
    assert mask.mean() > 0.4, src.info(_view(path.name, w, h))
    assert math.isfinite(src.info(_view(path.name, w, h))["best_score"])
