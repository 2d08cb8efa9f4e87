"""CLIPSeg masks: a tiny random checkpoint through the production loader; errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sharpsplat.edges.clipseg import ClipSegMasks
from sharpsplat.scene.types import View


def _view(name: str, w: int, h: int) -> View:
    return View(name, Path(name), np.eye(4), np.eye(3), w, h)


def test_tiny_clipseg_matches_independent_forward(tiny_clipseg: Path) -> None:
    from transformers import AutoTokenizer, CLIPSegForImageSegmentation

    prompts = ["building", "roof"]
    img = torch.rand(30, 40, 3, generator=torch.Generator().manual_seed(2))
    # Threshold at the median of the maps: some pixels on, some off, whatever the random weights.
    model = CLIPSegForImageSegmentation.from_pretrained(str(tiny_clipseg)).eval()
    tok = AutoTokenizer.from_pretrained(str(tiny_clipseg))
    x = F.interpolate(img.permute(2, 0, 1)[None], size=(64, 64), mode="bilinear", antialias=True)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    x = (x - mean) / std
    logits = []
    with torch.no_grad():
        for p in prompts:  # one prompt at a time: no padding, nothing shared
            t = tok([p], return_tensors="pt")
            logits.append(model(input_ids=t.input_ids, pixel_values=x).logits.reshape(64, 64))
    # The documented union: max over prompts at the model's resolution, one upsampling.
    union = torch.stack(logits).amax(0)[None, None]
    union_p = F.interpolate(union, size=(30, 40), mode="bilinear")[0, 0].sigmoid()
    thr = float(union_p.median())
    src = ClipSegMasks(str(tiny_clipseg), prompts=prompts, threshold=thr, device="cpu")
    (mask,) = src.masks([img], [_view("a.png", 40, 30)])
    expected = (union_p > thr).numpy()
    assert mask.shape == (30, 40) and 0 < mask.mean() < 1
    assert (mask != expected).mean() < 0.002  # batched, padded prompts: float rounding only
    assert set(src.info(_view("a.png", 40, 30))["fraction_per_prompt"]) == set(prompts)


def test_clipseg_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import huggingface_hub.constants

    with pytest.raises(ValueError, match="no CLIPSeg prompts"):
        ClipSegMasks(prompts=[])
    with pytest.raises(FileNotFoundError, match="CLIPSeg model folder not found"):
        ClipSegMasks(str(tmp_path / "nope")).load()
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path))
    with pytest.raises(RuntimeError, match="--clipseg-model /path/to/folder"):
        ClipSegMasks().load()
