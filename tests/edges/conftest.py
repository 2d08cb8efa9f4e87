"""Fixtures of the edges tests: small synthetic photo sets and a tiny random SAM 3 checkpoint."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sharpsplat.scene.types import View


def facade_image(width: int, height: int, seed: int, building: bool = True) -> np.ndarray:
    """[H, W, 3] uint8: sky gradient, optionally a grey block with a window grid."""
    rng = np.random.default_rng(seed)
    y = np.linspace(0.0, 1.0, height)[:, None, None]
    img = np.concatenate(
        [np.broadcast_to(0.45 + 0.2 * y, (height, width, 1))] * 2
        + [np.broadcast_to(np.full_like(y, 0.9), (height, width, 1))],
        axis=2,
    ).copy()
    if building:
        x0, x1 = width // 5 + seed % 3, 4 * width // 5
        y0 = height // 4
        img[y0:, x0:x1] = 0.6
        for wy in range(y0 + 4, height - 4, 8):
            for wx in range(x0 + 3, x1 - 4, 7):
                img[wy : wy + 4, wx : wx + 3] = 0.2
    img += rng.normal(0.0, 0.01, img.shape)
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8)


def building_mask(width: int, height: int, seed: int) -> np.ndarray:
    m = np.zeros((height, width), dtype=bool)
    m[height // 4 :, width // 5 + seed % 3 : 4 * width // 5] = True
    return m


@pytest.fixture
def make_views(tmp_path: Path) -> Callable[..., list[View]]:
    """make_views(n, width, height, masks=False, building=True) -> views with images on disk."""

    def make(
        n: int = 4,
        width: int = 64,
        height: int = 48,
        masks: bool = False,
        building: bool = True,
        folder: str = "data",
    ) -> list[View]:
        root = tmp_path / folder
        (root / "images").mkdir(parents=True, exist_ok=True)
        views = []
        for i in range(n):
            name = f"{i:04d}.png"
            path = root / "images" / name
            Image.fromarray(facade_image(width, height, i, building)).save(path)
            mask_path = None
            if masks:
                (root / "masks").mkdir(exist_ok=True)
                mask_path = root / "masks" / f"{i:04d}.png"
                Image.fromarray(building_mask(width, height, i).astype(np.uint8) * 255).save(
                    mask_path
                )
            K = np.array([[50.0, 0, width / 2], [0, 50.0, height / 2], [0, 0, 1]])
            views.append(View(name, path, np.eye(4), K, width, height, None, mask_path))
        return views

    return make


def _write_tiny_tokenizer(folder: Path) -> None:
    """A CLIP tokenizer over single letters (no merges): enough for short prompts, no download."""
    from transformers import CLIPTokenizer

    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in "abcdefghijklmnopqrstuvwxyz":
        vocab[c] = len(vocab)
        vocab[c + "</w>"] = len(vocab)
    CLIPTokenizer(vocab=vocab, merges=[]).save_pretrained(folder)


def write_tiny_sam3(folder: Path, image_size: int = 112) -> Path:
    """A randomly initialised Sam3Model (~0.25 M parameters) + CLIP BPE tokenizer + preprocessor.

    Everything is built here; nothing is downloaded.
    """
    import torch
    from transformers import Sam3Config, Sam3Model

    torch.manual_seed(0)
    grid = image_size // 14
    cfg = Sam3Config(
        vision_config=dict(
            backbone_config=dict(
                model_type="sam3_vit_model",
                hidden_size=32,
                intermediate_size=64,
                num_hidden_layers=2,
                num_attention_heads=2,
                image_size=image_size,
                patch_size=14,
                window_size=4,
                global_attn_indexes=[1],
                pretrain_image_size=56,
            ),
            fpn_hidden_size=32,
            backbone_feature_sizes=[[4 * grid] * 2, [2 * grid] * 2, [grid] * 2],
        ),
        text_config=dict(
            model_type="clip_text_model",
            vocab_size=64,
            hidden_size=32,
            intermediate_size=64,
            projection_dim=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            max_position_embeddings=32,
            bos_token_id=0,
            eos_token_id=1,
            pad_token_id=1,
        ),
        geometry_encoder_config=dict(
            hidden_size=32, num_layers=1, num_attention_heads=2, intermediate_size=64
        ),
        detr_encoder_config=dict(
            hidden_size=32, num_layers=1, num_attention_heads=2, intermediate_size=64
        ),
        detr_decoder_config=dict(
            hidden_size=32, num_layers=1, num_queries=6, num_attention_heads=2, intermediate_size=64
        ),
        mask_decoder_config=dict(hidden_size=32, num_attention_heads=2),
    )
    model = Sam3Model(cfg).eval()
    folder.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(folder)
    # Character-level BPE vocabulary: every letter alone and word-final, no merges.
    _write_tiny_tokenizer(folder)
    write_sam3_preprocessor(folder, image_size)
    return folder


def write_sam3_preprocessor(folder: Path, image_size: int) -> None:
    """SAM 3's preprocessor_config.json: square resize, mean = std = 0.5, bilinear."""
    pre = {
        "size": {"height": image_size, "width": image_size},
        "image_mean": [0.5, 0.5, 0.5],
        "image_std": [0.5, 0.5, 0.5],
        "rescale_factor": 1 / 255,
        "resample": 2,
    }
    (folder / "preprocessor_config.json").write_text(json.dumps(pre))


@pytest.fixture(scope="session")
def tiny_sam3(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_sam3(tmp_path_factory.mktemp("tiny_sam3") / "model")


def write_tiny_clipseg(folder: Path, image_size: int = 64) -> Path:
    """A randomly initialised CLIPSegForImageSegmentation (tiny) + tokenizer + preprocessor."""
    import torch
    from transformers import CLIPSegConfig, CLIPSegForImageSegmentation

    torch.manual_seed(0)
    cfg = CLIPSegConfig(
        text_config=dict(
            vocab_size=64, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
            num_attention_heads=2, max_position_embeddings=32, bos_token_id=0, eos_token_id=1,
            pad_token_id=1,
        ),
        vision_config=dict(
            hidden_size=32, intermediate_size=64, num_hidden_layers=3, num_attention_heads=2,
            image_size=image_size, patch_size=16,
        ),
        projection_dim=16, extract_layers=[1, 2], reduce_dim=16, decoder_num_attention_heads=2,
        decoder_intermediate_size=32,
    )  # fmt: skip
    model = CLIPSegForImageSegmentation(cfg).eval()
    folder.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(folder)
    _write_tiny_tokenizer(folder)
    pre = {
        "size": image_size,
        "image_mean": [0.485, 0.456, 0.406],
        "image_std": [0.229, 0.224, 0.225],
        "rescale_factor": 1 / 255,
        "resample": 2,
    }
    (folder / "preprocessor_config.json").write_text(json.dumps(pre))
    return folder


@pytest.fixture(scope="session")
def tiny_clipseg(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_clipseg(tmp_path_factory.mktemp("tiny_clipseg") / "model")
