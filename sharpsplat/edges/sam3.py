"""SAM 3 text-prompted building masks through Hugging Face transformers' `Sam3Model`.

No `Sam3Processor` (it needs torchvision): the image is resized and normalised here as the
model's preprocessor_config.json says (SAM 3: 1008 x 1008, bilinear, mean = std = 0.5), and
prompts go through the tokenizer saved with the model (a CLIP BPE tokenizer).

Per image: the vision encoder runs once; its features are shared (broadcast, not copied) by
all prompts, which go through the DETR encoder/decoder and mask head as one batch. Prompt
embeddings are computed once per run. A query counts when sigmoid(logit) * sigmoid(presence)
> score_threshold; the mask is the union over prompts and kept queries of mask prob >
mask_threshold.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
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
from sharpsplat.scene.types import View

NO_QUERY = -1e4  # union logit of a photo where no query was kept: below any threshold
SAM3_DTYPES = ("auto", "float32", "bfloat16", "float16", "int8")


def cpu_has_native_bf16() -> bool:
    """True when this CPU does bf16 arithmetic natively (AMX-BF16 or AVX512-BF16, read from
    /proc/cpuinfo), so oneDNN runs bf16 matmuls faster than float32 ones; False elsewhere
    (other systems included: no detection, no surprise)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(f in flags.split() for f in ("amx_bf16", "avx512_bf16"))


def prompt_batch(vision: Any, b: int, n_prompts: int) -> Any:
    """Image ``b``'s vision features (a ``Sam3VisionEncoderOutput`` of a batch) broadcast to
    ``n_prompts`` rows (expand: no copy), so one model call runs every prompt on the image."""
    from transformers.models.sam3.modeling_sam3 import Sam3VisionEncoderOutput

    def pick(t: torch.Tensor) -> torch.Tensor:
        return t[b : b + 1].expand(n_prompts, *t.shape[1:])

    return Sam3VisionEncoderOutput(
        last_hidden_state=pick(vision.last_hidden_state),
        fpn_hidden_states=tuple(pick(t) for t in vision.fpn_hidden_states),
        fpn_position_encoding=tuple(pick(t) for t in vision.fpn_position_encoding),
    )


def quantize_vision_int8(encoder: torch.nn.Module) -> torch.nn.Module:
    """The image encoder with its linear layers as dynamic int8 (weights int8, activations
    quantized per call; float32 in and out). Only the encoder, which runs once per photo and
    holds almost all of the arithmetic: quantizing the text encoder and the mask heads too
    moved the tiny test model's masks below the agreement the tests hold (IoU < 0.98).
    torch.ao.quantization is deprecated in PyTorch (its warning is silenced here) but present
    in the pinned version."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=UserWarning)
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        from torch.ao.quantization import quantize_dynamic

        return quantize_dynamic(encoder, {torch.nn.Linear}, dtype=torch.qint8)


# PIL resample codes used in preprocessor configs -> torch interpolate modes.
_RESAMPLE = {0: "nearest", 2: "bilinear", 3: "bicubic"}


@dataclass
class Preprocess:
    """How the model wants its pixels: resize to (height, width), then (x * rescale - mean) / std
    with x in 0..255 (we hold x / 255, so the factor applied is rescale * 255)."""

    height: int
    width: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    rescale: float
    mode: str

    @classmethod
    def from_folder(
        cls,
        folder: Path,
        default_size: int,
        default_mean: tuple[float, float, float] = (0.5, 0.5, 0.5),
        default_std: tuple[float, float, float] = (0.5, 0.5, 0.5),
    ) -> Preprocess:
        cfg: dict[str, Any] = {}
        # preprocessor_config.json (image processor alone) or processor_config.json (a whole
        # processor, the image processor's settings nested under "image_processor").
        for name in ("preprocessor_config.json", "processor_config.json"):
            path = folder / name
            if path.is_file():
                try:
                    cfg = json.loads(path.read_text())
                except (OSError, json.JSONDecodeError) as exc:
                    raise ValueError(f"cannot read {path}: {exc}") from None
                if isinstance(cfg.get("image_processor"), dict):
                    cfg = cfg["image_processor"]
                break
        size = cfg.get("size") or {}
        if isinstance(size, int):
            h = w = size
        else:
            h = int(size.get("height", size.get("shortest_edge", default_size)))
            w = int(size.get("width", size.get("shortest_edge", default_size)))
        mean = tuple(float(v) for v in cfg.get("image_mean", default_mean))
        std = tuple(float(v) for v in cfg.get("image_std", default_std))
        if cfg.get("do_normalize", True) is False:
            mean, std = (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)
        rescale = (
            float(cfg.get("rescale_factor", 1.0 / 255.0)) if cfg.get("do_rescale", True) else 1.0
        )
        mode = _RESAMPLE.get(int(cfg.get("resample", 2)), "bilinear")
        return cls(h, w, mean, std, rescale, mode)  # type: ignore[arg-type]

    def __call__(self, images: Sequence[Any], device: Any, dtype: Any) -> Any:
        """[H, W, 3] float tensors in [0, 1] (sizes may differ) -> [B, 3, h, w] model input."""

        batch = []
        for img in images:
            x = img.permute(2, 0, 1)[None].to(device=device, dtype=torch.float32)
            # antialias=True matches the torchvision resize that Sam3ImageProcessor uses.
            x = F.interpolate(
                x,
                size=(self.height, self.width),
                mode=self.mode,
                align_corners=False if self.mode != "nearest" else None,
                antialias=self.mode in ("bilinear", "bicubic"),
            )
            batch.append(x)
        x = torch.cat(batch) * (self.rescale * 255.0)
        mean = torch.tensor(self.mean, device=device).view(1, 3, 1, 1)
        std = torch.tensor(self.std, device=device).view(1, 3, 1, 1)
        return ((x - mean) / std).to(dtype)


class Sam3Masks(MaskSource):
    """`sam3`: union of SAM 3 instance masks over text prompts.

    Args:
        model: local folder or Hub id of a transformers Sam3Model checkpoint.
        prompts: text prompts (default: the paper's five).
        score_threshold: keep a query when sigmoid(logit) * sigmoid(presence) exceeds this.
        mask_threshold: a kept query's pixel is building when its mask probability exceeds it.
        device: "auto" (CUDA when available), "cpu", "cuda", "cuda:1", ...
        dtype: "float32" (default), "bfloat16", "float16" (CUDA) or "auto" (see
            :meth:`resolved_dtype`).
        batch_size: images per vision-encoder batch.
    """

    name = "sam3"
    heavy = True

    def __init__(
        self,
        model: str = MaskConfig.sam3_model,
        *,
        prompts: Sequence[str] = SAM3_PROMPTS,
        score_threshold: float = MaskConfig.score_threshold,
        mask_threshold: float = MaskConfig.mask_threshold,
        device: str = MaskConfig.device,
        dtype: str = MaskConfig.sam3_dtype,
        batch_size: int = MaskConfig.batch_size,
    ) -> None:
        cleaned = [" ".join(p.split()) for p in prompts]
        if not cleaned:
            raise ValueError(
                "no SAM 3 prompts given: pass at least one --prompt TEXT "
                f"(default: {', '.join(SAM3_PROMPTS)})"
            )
        if any(not p for p in cleaned):
            raise ValueError("empty SAM 3 prompt: every --prompt needs some text")
        self.prompts = list(dict.fromkeys(cleaned))  # drop duplicates, keep order
        for name, t in (("score_threshold", score_threshold), ("mask_threshold", mask_threshold)):
            if not 0.0 < t < 1.0:
                raise ValueError(f"{name} must be in (0, 1), got {t}")
        if dtype not in SAM3_DTYPES:
            raise ValueError(f"dtype must be one of {', '.join(SAM3_DTYPES)}, got {dtype!r}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.model_id = str(model)
        self.score_threshold = float(score_threshold)
        self.mask_threshold = float(mask_threshold)
        self.device_name = device
        self.dtype_name = dtype
        self.batch_size = int(batch_size)
        self._dtype: str | None = None  # resolved_dtype(), once
        self._loaded: dict[str, Any] | None = None
        self._text: tuple[Any, Any] | None = None
        self.stats: dict[str, dict[str, Any]] = {}

    # ---- identity -------------------------------------------------------------------------
    def key(self) -> dict[str, Any]:
        if looks_like_path(self.model_id):
            folder = Path(self.model_id).expanduser()
            if not folder.is_dir():
                raise FileNotFoundError(f"SAM 3 model folder not found: {folder}")
            model: Any = folder_identity(folder)
        else:
            model = self.model_id  # a Hub id: its name (the revision is not known offline)
        return {
            "source": "sam3",
            "model": model,
            "prompts": self.prompts,
            "score_threshold": self.score_threshold,
            "mask_threshold": self.mask_threshold,
            "dtype": self.resolved_dtype(),  # the masks depend on it; "auto" as resolved here
        }

    def validate(self, views: Sequence[View]) -> None:
        if looks_like_path(self.model_id):
            folder = Path(self.model_id).expanduser()
            if not folder.is_dir():
                raise FileNotFoundError(f"SAM 3 model folder not found: {folder}")
            check_model_folder(folder)

    def _device(self) -> str:
        device = self.device_name
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise RuntimeError("--device cuda requested but no CUDA GPU is available")
        return device

    def resolved_dtype(self) -> str:
        """The dtype the model runs in: ``auto`` is bfloat16 on a CPU with native bf16 (AMX or
        AVX512-BF16), float32 elsewhere (CUDA included, as before). bfloat16 asked of a CPU
        without native bf16 falls back to float32 with one warning (emulated bf16 is slower
        than float32 there); float16 needs CUDA."""
        if self._dtype is not None:
            return self._dtype
        want, device = self.dtype_name, self._device()
        on_cpu = not device.startswith("cuda")
        if want == "auto":
            want = "bfloat16" if on_cpu and cpu_has_native_bf16() else "float32"
        elif want == "bfloat16" and on_cpu and not cpu_has_native_bf16():
            warnings.warn(
                "--sam3-dtype bfloat16: this CPU has no native bf16 (AMX or AVX512-BF16), "
                "where emulated bf16 is slower than float32; using float32",
                stacklevel=2,
            )
            want = "float32"
        elif want == "float16" and on_cpu:
            raise ValueError("--sam3-dtype float16 needs CUDA; use bfloat16 or float32 on a CPU")
        elif want == "int8" and not on_cpu:
            raise ValueError("--sam3-dtype int8 is for the CPU; use float16 or bfloat16 on CUDA")
        self._dtype = want
        return want

    # ---- loading --------------------------------------------------------------------------
    def load(self) -> dict[str, Any]:
        """Load model, tokenizer and preprocessing (once). Errors are one line with advice."""
        if self._loaded is not None:
            return self._loaded

        folder = resolve_model_folder(self.model_id)
        check_model_folder(folder)
        device = self._device()
        int8 = self.resolved_dtype() == "int8"
        dtype = torch.float32 if int8 else getattr(torch, self.resolved_dtype())
        from transformers import AutoTokenizer, Sam3Model

        try:
            model = Sam3Model.from_pretrained(str(folder), dtype=dtype)
        except Exception as exc:
            raise RuntimeError(
                f"cannot load SAM 3 weights from {folder} ({type(exc).__name__}: {first_line(exc)})"
            ) from None
        try:
            tokenizer = AutoTokenizer.from_pretrained(str(folder))
        except Exception as exc:
            raise RuntimeError(
                f"cannot load the SAM 3 tokenizer from {folder} ({first_line(exc)})"
            ) from None
        model = model.to(device).eval()
        if int8:
            model.vision_encoder = quantize_vision_int8(model.vision_encoder)
        cfg = model.config
        pre = Preprocess.from_folder(folder, int(cfg.vision_config.backbone_config.image_size))
        max_len = int(getattr(cfg.text_config, "max_position_embeddings", 32))
        self._loaded = {
            "model": model,
            "tokenizer": tokenizer,
            "pre": pre,
            "device": torch.device(device),
            "dtype": dtype,
            "max_len": max_len,
            "folder": folder,
        }
        return self._loaded

    def _text_embeds(self) -> tuple[Any, Any]:
        """Prompt features [P, L, D] and attention mask [P, L], computed once per run."""
        if self._text is None:
            m = self.load()
            tok = m["tokenizer"](
                self.prompts,
                padding="max_length",
                max_length=m["max_len"],
                truncation=True,
                return_tensors="pt",
            )
            ids = tok["input_ids"].to(m["device"])
            att = tok["attention_mask"].to(m["device"])
            with torch.inference_mode():
                feats = m["model"].get_text_features(input_ids=ids, attention_mask=att)
            self._text = (feats.pooler_output, att)
        return self._text

    # ---- inference ------------------------------------------------------------------------
    def masks(self, images: Sequence[Any], views: Sequence[View]) -> list[np.ndarray]:
        mask_logit = math.log(self.mask_threshold / (1.0 - self.mask_threshold))
        return [(u > mask_logit).numpy() for u in self.union_logits(images, views)]

    def union_logits(self, images: Sequence[Any], views: Sequence[View]) -> list[torch.Tensor]:
        """Per image, the max over prompts and kept queries of the mask logits, upsampled to
        the photo ([H, W] float32, CPU; NO_QUERY where no query was kept)."""
        from transformers.modeling_outputs import BaseModelOutputWithPooling

        m = self.load()
        model, device = m["model"], m["device"]
        text, att = self._text_embeds()
        n_prompts = text.shape[0]
        out: list[torch.Tensor] = []
        with torch.inference_mode():
            pixels = m["pre"](images, device, m["dtype"])
            vision = model.get_vision_features(pixel_values=pixels)
            for b, (img, view) in enumerate(zip(images, views, strict=True)):
                shared = prompt_batch(vision, b, n_prompts)
                res = model(
                    vision_embeds=shared,
                    text_embeds=BaseModelOutputWithPooling(pooler_output=text),
                    attention_mask=att,
                )
                scores = res.pred_logits.float().sigmoid()  # [P, Q]
                if res.presence_logits is not None:
                    scores = scores * res.presence_logits.float().sigmoid()  # [P, 1] broadcast
                keep = scores > self.score_threshold  # [P, Q]
                h, w = int(img.shape[0]), int(img.shape[1])
                self.stats[view.name] = {
                    "kept_per_prompt": dict(zip(self.prompts, keep.sum(1).tolist(), strict=True)),
                    "best_score": float(scores.max()) if scores.numel() else 0.0,
                }
                if not bool(keep.any()):
                    out.append(torch.full((h, w), NO_QUERY))
                    continue
                logits = res.pred_masks.float()[keep]  # [K, h', w']
                # Union before upsampling: max of logits over kept queries, one resize, one
                # threshold (equal to the per-query union except where two queries' upsampled
                # boundaries interleave within one low-res pixel).
                union = logits.amax(dim=0)[None, None]
                union = F.interpolate(union, size=(h, w), mode="bilinear", align_corners=False)
                out.append(union[0, 0].float().cpu())
        return out

    def info(self, view: View) -> dict[str, Any]:
        return self.stats.get(view.name, {})
