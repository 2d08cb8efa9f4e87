"""SAM 3 on the CPU: float32 against bfloat16 and int8 (dynamic quantisation of the image
encoder's linear layers, `--sam3-dtype int8`; mode `int8-all`: of every linear layer), on the
full-size architecture with random weights (the real ones are not reachable here), through
the production loader and pipeline (`Sam3Masks`: one vision pass per photo, the five prompts
as one batch).

    .venv/bin/python benchmarks/bench_sam3.py [--repeats 3] [--modes float32,bfloat16]
        [--size full|tiny] [--json benchmarks/results/sam3_cpu.json]

The model folder (`Sam3Config()` defaults, ~840 M parameters, ~3.4 GB) is written once under
build/bench/sam3_full. Each repeat runs every mode once, interleaved, on one 768x512 Strecha
photo; medians and the ratios to float32 come from the same run. Agreement with float32 is
reported too (correlation of the union mask logits, IoU of the masks); with random weights it
says how far the arithmetic moves the outputs, not how good the masks are.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

from sharpsplat.edges.sam3 import Sam3Masks, cpu_has_native_bf16  # noqa: E402
from sharpsplat.scene.types import View  # noqa: E402

W, H = 768, 512


def _test_helpers():
    """tests/edges/conftest.py: the tokenizer and tiny-model writers the tests use."""
    spec = importlib.util.spec_from_file_location(
        "edges_conftest", REPO / "tests/edges/conftest.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def model_folder(size: str) -> Path:
    """A random-weight SAM 3 folder: the full-size architecture, or the tests' tiny one."""
    out = REPO / "build" / "bench" / f"sam3_{size}"
    if (out / "preprocessor_config.json").is_file():
        return out
    helpers = _test_helpers()
    if size == "tiny":
        return helpers.write_tiny_sam3(out)
    from transformers import Sam3Config, Sam3Model

    torch.manual_seed(0)
    print(f"writing a random full-size SAM 3 to {out} (once)", flush=True)
    model = Sam3Model(Sam3Config()).eval()
    out.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(out)
    helpers._write_tiny_tokenizer(out)  # a character-level vocabulary: ids < 64 of 49408
    helpers.write_sam3_preprocessor(out, 1008)  # the full model's input size
    return out


def photo() -> torch.Tensor:
    """[H, W, 3] float in [0, 1]: a Strecha facade at 768x512 (noise when absent)."""
    from PIL import Image

    src = sorted((REPO.parent / "shared" / "data" / "strecha").glob("*/images/*.jpg"))
    if not src:
        return torch.rand(H, W, 3, generator=torch.Generator().manual_seed(0))
    im = Image.open(src[0]).convert("RGB").resize((W, H), Image.BILINEAR)
    return torch.from_numpy(np.asarray(im, dtype=np.float32) / 255.0)


def make_source(folder: Path, mode: str) -> Sam3Masks:
    """The production source in one mode: float32, bfloat16, int8 (`--sam3-dtype int8`: the
    image encoder quantized) or int8-all (every linear layer, as measured before)."""
    dtype = "float32" if mode == "int8-all" else mode
    src = Sam3Masks(str(folder), device="cpu", dtype=dtype, score_threshold=0.02)
    if mode == "int8-all":
        m = src.load()
        m["model"] = torch.ao.quantization.quantize_dynamic(
            m["model"], {torch.nn.Linear}, dtype=torch.qint8
        )
    return src


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--modes", default="float32,bfloat16")
    ap.add_argument("--size", choices=("full", "tiny"), default="full")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    modes = args.modes.split(",")
    folder = model_folder(args.size)
    img = photo()
    view = View("photo.jpg", Path("photo.jpg"), np.eye(4), np.eye(3), W, H)
    sources, load_s = {}, {}
    for mode in modes:
        t = time.perf_counter()
        sources[mode] = make_source(folder, mode)
        sources[mode].load()
        sources[mode]._text_embeds()
        load_s[mode] = time.perf_counter() - t
        print(f"{mode}: loaded in {load_s[mode]:.1f} s", flush=True)
    times: dict[str, list[float]] = {m: [] for m in modes}
    logits: dict[str, torch.Tensor] = {}
    for r in range(args.repeats):
        for mode in modes:
            t = time.perf_counter()
            (lg,) = sources[mode].union_logits([img], [view])
            times[mode].append(time.perf_counter() - t)
            logits[mode] = lg
            print(f"repeat {r + 1}: {mode} {times[mode][-1]:.1f} s", flush=True)
    base = statistics.median(times[modes[0]])
    rows = {}
    for mode in modes:
        med = statistics.median(times[mode])
        a, b = logits[modes[0]].flatten().double(), logits[mode].flatten().double()
        corr = float(torch.corrcoef(torch.stack([a, b]))[0, 1])
        ma, mb = a > 0, b > 0
        iou = float((ma & mb).sum() / max(int((ma | mb).sum()), 1))
        rows[mode] = {"median_s": med, "times_s": times[mode], "ratio_to_first": base / med,
                      "load_s": load_s[mode], "logit_corr": corr, "mask_iou": iou}  # fmt: skip
        print(f"{mode:9s} median {med:7.2f} s  x{base / med:.2f}  corr {corr:.4f}  IoU {iou:.4f}")
    if args.json:
        out = {
            "benchmark": "bench_sam3", "size": args.size, "image": f"{W}x{H}", "prompts": 5,
            "threads": torch.get_num_threads(), "native_bf16": cpu_has_native_bf16(),
            "machine": platform.processor() or platform.machine(), "modes": rows,
        }  # fmt: skip
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
