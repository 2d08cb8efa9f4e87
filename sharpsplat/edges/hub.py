"""Model weights from a local folder or the Hugging Face Hub, shared by the SAM 3 and CLIPSeg
mask sources: resolving a model id, checking a folder, and a cheap identity for the cache."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sharpsplat.edges.io import list_names, sha256_file

WEIGHT_PATTERNS = ("*.safetensors", "pytorch_model*.bin")
TOKENIZER_FILES = ("tokenizer.json", "vocab.json")


def access_help(model: str) -> str:
    """What to do when SAM 3 weights cannot be fetched (the default advice)."""
    return (
        f"if {model} is gated (facebook/sam3 is), request access at "
        f"https://huggingface.co/{model}, then run `huggingface-cli login` (or set HF_TOKEN); "
        "or copy the model folder (config.json, model.safetensors, tokenizer files, "
        "preprocessor_config.json) from a machine that has it and pass --sam3-model "
        "/path/to/folder; without SAM 3: --masks clipseg, folder, scene or none"
    )


def looks_like_path(model: str) -> bool:
    """True for a local folder, False for a Hub id such as ``facebook/sam3``."""
    return (
        model.startswith(("/", "./", "../", "~", "."))
        or "\\" in model
        or model.count("/") > 1
        or Path(model).expanduser().exists()
    )


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (library errors can be pages long)."""
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def resolve_model_folder(model: str, what: str = "SAM 3", advice: str | None = None) -> Path:
    """A local folder holding a model's files: `model` itself or a Hub download/cache hit.

    Raises:
        FileNotFoundError: a path that does not exist.
        RuntimeError: the Hub id cannot be fetched (gated, offline, unknown); the message says
            how to get access or how to point at a local copy (`advice`).
    """
    if looks_like_path(model):
        folder = Path(model).expanduser()
        if not folder.is_dir():
            raise FileNotFoundError(f"{what} model folder not found: {folder}")
        return folder
    from huggingface_hub import snapshot_download

    try:
        local = snapshot_download(
            model,
            allow_patterns=["*.json", "*.txt", "*.safetensors", "*.model"],
        )
    except Exception as exc:  # gated, offline, unknown repo: all end in the same advice
        raise RuntimeError(
            f"cannot load {what} weights {model!r} ({type(exc).__name__}: {first_line(exc)}). "
            + (advice if advice is not None else access_help(model))
        ) from None
    return Path(local)


def check_model_folder(folder: Path, what: str = "SAM 3", model_class: str = "Sam3Model") -> None:
    """FileNotFoundError listing what a transformers checkpoint folder lacks."""
    missing = []
    if not (folder / "config.json").is_file():
        missing.append("config.json")
    if not any(any(folder.glob(p)) for p in WEIGHT_PATTERNS):
        missing.append("model.safetensors")
    if not any((folder / f).is_file() for f in TOKENIZER_FILES):
        missing.append("tokenizer.json (or vocab.json + merges.txt)")
    if missing:
        raise FileNotFoundError(
            f"{what} model folder {folder} lacks {list_names(missing)}; "
            f"it must hold a transformers {model_class} checkpoint and its tokenizer"
        )


def folder_identity(folder: Path) -> dict[str, Any]:
    """Content identity of a local model folder without hashing gigabytes of weights.

    config.json, preprocessor and tokenizer files are hashed; weight files contribute their
    names and sizes (a re-trained checkpoint of the same architecture and size would collide:
    pass a new folder name and `--force` in that rare case).
    """
    ident: dict[str, Any] = {}
    for name in ("config.json", "preprocessor_config.json", "tokenizer.json", "vocab.json"):
        if (folder / name).is_file():
            ident[name] = sha256_file(folder / name)[:16]
    weights = sorted(p for pat in WEIGHT_PATTERNS for p in folder.glob(pat))
    ident["weights"] = [[p.name, p.stat().st_size] for p in weights]
    return ident
