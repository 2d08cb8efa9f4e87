"""Where SAM 3's CPU time goes: PyTorch's profiler over the image encoder or over what follows
it for the prompts of one photo, on the full-size architecture with random weights and the image
encoder cut to fewer layers (so a run takes a minute; per layer the cost is the full model's).

    .venv/bin/python benchmarks/profile_sam3.py encoder [--layers 8] [--mode float32|int8]
    .venv/bin/python benchmarks/profile_sam3.py prompts [--prompts 5]

`encoder`: the vision encoder (ViT + neck) on one 1008x1008 input, with one global-attention
layer per eight as in the full model (its layers 7, 15, 23, 31). `prompts`: the DETR encoder,
DETR decoder and mask decoder for P prompts on one image's features (broadcast, as
sharpsplat/edges/sam3.py runs them), with each part's wall time from forward hooks. Prints the
profiler's table by self CPU time; threads as torch is told (OMP_NUM_THREADS).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def build(layers: int):
    """A random-weight Sam3Model whose image encoder has ``layers`` layers."""
    from transformers import Sam3Config, Sam3Model

    cfg = Sam3Config()
    vit = cfg.vision_config.backbone_config
    vit.num_hidden_layers = layers
    vit.global_attn_indexes = [i for i in range(layers) if i % 8 == 7] or [layers - 1]
    torch.manual_seed(0)
    return Sam3Model(cfg).eval()


def part_times(model: torch.nn.Module, call) -> dict[str, float]:
    """Wall seconds of each top-level submodule during one ``call()``."""
    spent: dict[str, float] = {}
    started: dict[str, float] = {}
    hooks = []
    for name, mod in model.named_children():

        def pre(_m, _i, name=name):
            started[name] = time.perf_counter()

        def post(_m, _i, _o, name=name):
            spent[name] = spent.get(name, 0.0) + time.perf_counter() - started[name]

        hooks += [mod.register_forward_pre_hook(pre), mod.register_forward_hook(post)]
    try:
        call()
    finally:
        for h in hooks:
            h.remove()
    return spent


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("part", choices=("encoder", "prompts"))
    ap.add_argument("--layers", type=int, default=8, help="image encoder layers (full: 32)")
    ap.add_argument("--mode", choices=("float32", "int8"), default="float32")
    ap.add_argument("--prompts", type=int, default=5)
    args = ap.parse_args()
    if args.layers < 1 or args.prompts < 1:
        raise SystemExit("error: --layers and --prompts must be at least 1")
    from torch.profiler import ProfilerActivity, profile
    from transformers.modeling_outputs import BaseModelOutputWithPooling

    from sharpsplat.edges.sam3 import prompt_batch, quantize_vision_int8

    model = build(args.layers if args.part == "encoder" else 1)
    pixels = torch.randn(1, 3, 1008, 1008)
    with torch.inference_mode():
        if args.part == "encoder":
            enc = model.vision_encoder
            if args.mode == "int8":
                enc = quantize_vision_int8(enc)

            def call():
                return enc(pixel_values=pixels)
        else:
            p = args.prompts
            ids = torch.randint(0, 1000, (p, 32))
            att = torch.ones(p, 32, dtype=torch.long)
            text = model.get_text_features(input_ids=ids, attention_mask=att).pooler_output
            shared = prompt_batch(model.get_vision_features(pixel_values=pixels), 0, p)
            text_out = BaseModelOutputWithPooling(pooler_output=text)

            def call():
                return model(vision_embeds=shared, text_embeds=text_out, attention_mask=att)

        call()  # warm-up
        t0 = time.perf_counter()
        call()
        print(f"{args.part} ({args.mode}, {torch.get_num_threads()} thread(s)): "
              f"{time.perf_counter() - t0:.1f} s")  # fmt: skip
        if args.part == "prompts":
            parts = part_times(model, call)
            print("  " + ", ".join(f"{k} {v:.1f} s" for k, v in parts.items() if v > 0.05))
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            call()
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
