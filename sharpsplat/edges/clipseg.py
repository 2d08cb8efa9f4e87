"""`clipseg`: a lighter text-prompted mask source for users without SAM 3 access.

CLIPSeg (Lüddecke & Ecker, CVPR 2022; transformers' `CLIPSegForImageSegmentation`, e.g. the
ungated `CIDAS/clipseg-rd64-refined`, 150 M parameters) predicts one 352 x 352 relevance map per
(image, prompt) pair. Coarser than SAM 3 (no instances, soft boundaries), but a usable building
mask after the 5x5 dilation of the edge maps. Same prompts as SAM 3; the mask is the union over
prompts of sigmoid(logit) > threshold, upsampled bilinearly to the photo.

Preprocessing is done here (no torchvision): resize to the preprocessor_config.json size
(352 x 352), x / 255, ImageNet mean/std; the tokenizer comes from the model folder.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from sharpsplat.config import SAM3_PROMPTS, MaskConfig
from sharpsplat.edges.hub import (
    check_model_folder,
    first_line,
    folder_identity,
    looks_like_path,
    resolve_model_folder,
)
from sharpsplat.edges.masks import MaskSource
from sharpsplat.edges.sam3 import Preprocess
from sharpsplat.scene.types import View

# Used only when the folder has no preprocessor_config.json (CIDAS' checkpoints ship one).
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


def _advice(model: str) -> str:
    return (
        f"download {model} on a machine with internet (e.g. `huggingface-cli download {model}`) "
        "and pass its folder with --clipseg-model /path/to/folder"
    )


class ClipSegMasks(MaskSource):
    """Union over text prompts of CLIPSeg relevance maps.

    Args:
        model: local folder or Hub id of a CLIPSegForImageSegmentation checkpoint.
        prompts: text prompts (default: the paper's five SAM 3 prompts).
        threshold: a pixel is building when sigmoid(logit) exceeds this for any prompt.
        device: "auto", "cpu", "cuda", ...
        batch_size: images per forward (each image runs once per prompt).
    """

    name = "clipseg"
    heavy = True

    def __init__(
        self,
        model: str = MaskConfig.clipseg_model,
        *,
        prompts: Sequence[str] = SAM3_PROMPTS,
        threshold: float = MaskConfig.clipseg_threshold,
        device: str = MaskConfig.device,
        batch_size: int = MaskConfig.batch_size,
    ) -> None:
        cleaned = [" ".join(p.split()) for p in prompts]
        if not cleaned:
            raise ValueError(
                "no CLIPSeg prompts given: pass at least one --prompt TEXT "
                f"(default: {', '.join(SAM3_PROMPTS)})"
            )
        if any(not p for p in cleaned):
            raise ValueError("empty CLIPSeg prompt: every --prompt needs some text")
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"threshold must be in (0, 1), got {threshold}")
        self.prompts = list(dict.fromkeys(cleaned))
        self.model_id = str(model)
        self.threshold = float(threshold)
        self.device_name = device
        self.batch_size = max(1, int(batch_size))
        self._loaded: dict[str, Any] | None = None
        self.stats: dict[str, dict[str, Any]] = {}

    def key(self) -> dict[str, Any]:
        if looks_like_path(self.model_id):
            folder = Path(self.model_id).expanduser()
            if not folder.is_dir():
                raise FileNotFoundError(f"CLIPSeg model folder not found: {folder}")
            model: Any = folder_identity(folder)
        else:
            model = self.model_id
        return {
            "source": "clipseg",
            "model": model,
            "prompts": self.prompts,
            "threshold": self.threshold,
        }

    def validate(self, views: Sequence[View]) -> None:
        if looks_like_path(self.model_id):
            folder = Path(self.model_id).expanduser()
            if not folder.is_dir():
                raise FileNotFoundError(f"CLIPSeg model folder not found: {folder}")
            check_model_folder(folder, "CLIPSeg", "CLIPSegForImageSegmentation")

    def load(self) -> dict[str, Any]:
        """Load model, tokenizer, preprocessing and the prompts' tokens (once)."""
        if self._loaded is not None:
            return self._loaded
        from transformers import AutoTokenizer, CLIPSegForImageSegmentation

        folder = resolve_model_folder(self.model_id, "CLIPSeg", _advice(self.model_id))
        check_model_folder(folder, "CLIPSeg", "CLIPSegForImageSegmentation")
        device = self.device_name
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise RuntimeError("--device cuda requested but no CUDA GPU is available")
        try:
            model = CLIPSegForImageSegmentation.from_pretrained(str(folder))
            tokenizer = AutoTokenizer.from_pretrained(str(folder))
        except Exception as exc:
            raise RuntimeError(
                f"cannot load CLIPSeg from {folder} ({type(exc).__name__}: {first_line(exc)})"
            ) from None
        model = model.to(device).eval()
        size = int(model.config.vision_config.image_size)
        pre = Preprocess.from_folder(folder, size, _IMAGENET_MEAN, _IMAGENET_STD)
        tok = tokenizer(self.prompts, padding=True, return_tensors="pt")
        self._loaded = {
            "model": model,
            "pre": pre,
            "device": torch.device(device),
            "ids": tok["input_ids"].to(device),
            "att": tok["attention_mask"].to(device),
        }
        return self._loaded

    def masks(self, images: Sequence[Any], views: Sequence[View]) -> list[np.ndarray]:

        m = self.load()
        n_prompts = len(self.prompts)
        logit_t = math.log(self.threshold / (1.0 - self.threshold))
        out = []
        with torch.inference_mode():
            pixels = m["pre"](images, m["device"], torch.float32)  # [B, 3, S, S]
            for b, (img, view) in enumerate(zip(images, views, strict=True)):
                px = pixels[b : b + 1].expand(n_prompts, -1, -1, -1)
                logits = m["model"](
                    input_ids=m["ids"], pixel_values=px, attention_mask=m["att"]
                ).logits  # [P, s, s] (or [s, s] for one prompt)
                logits = logits.reshape(n_prompts, *logits.shape[-2:]).float()
                h, w = int(img.shape[0]), int(img.shape[1])
                union = logits.amax(dim=0)[None, None]
                union = F.interpolate(union, size=(h, w), mode="bilinear", align_corners=False)
                mask = (union[0, 0] > logit_t).cpu().numpy()
                self.stats[view.name] = {
                    "fraction_per_prompt": dict(
                        zip(
                            self.prompts,
                            (logits > logit_t).float().mean(dim=(1, 2)).tolist(),
                            strict=True,
                        )
                    )
                }
                out.append(mask)
        return out

    def info(self, view: View) -> dict[str, Any]:
        return self.stats.get(view.name, {})
