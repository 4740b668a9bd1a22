#!/usr/bin/env python3
"""Writes the DINOv2 parity fixture that `core/tests/dino.rs` checks the candle encoder against.

The reference is the `transformers` package's DINOv2 (`Dinov2Model` and
`Dinov2WithRegistersModel`), at a small random configuration with a fixed seed, saved with
`save_pretrained` so the weights are in the Hugging Face hub layout
(`encoder.layer.N.attention.attention.query.weight`, ...) that `facebook/dinov2-small` and
`-base` publish. For each variant the fixture holds `model.safetensors`, `config.json` and
`expected.safetensors` (the patch features of `image.safetensors`, `[C, rows, cols]`).

It also writes `layouts.json`: every tensor name and shape of the full-size checkpoints
(ViT-S/14 and ViT-B/14, with and without registers) as `save_pretrained` writes them, so
the Rust test checks the loader accepts each one without the 90-350 MB files.

    python3 scripts/dino-fixture.py [OUT]            # default OUT: tests/fixtures/dino
    python3 scripts/dino-fixture.py --full-size DIR  # also keep random full-size ViT-S/14
                                                     # weights in DIR (for benchmarks)

Needs `torch` and `transformers` (fixtures were made with torch 2.15, transformers 5.27.1),
e.g. in the venv scripts/bench-vs-torch makes:
    ~/.cache/modar-torch-venv/bin/pip install transformers==5.27.1
    ~/.cache/modar-torch-venv/bin/python scripts/dino-fixture.py
"""

import argparse
import json
import os
import shutil
import struct
import tempfile

import torch
from safetensors.torch import save_file
from transformers import (
    Dinov2Config,
    Dinov2Model,
    Dinov2WithRegistersConfig,
    Dinov2WithRegistersModel,
)

# 168x224 is the model's observation (a 12x16 patch grid); the configs' 518 px gives the
# published 37x37 position grid, so the positional embeddings are interpolated as they are
# for the real checkpoints (bicubic; antialiased in the register variant).
HEIGHT, WIDTH = 168, 224
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)

SMALL = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=4, mlp_ratio=4,
             image_size=518, patch_size=14, layer_norm_eps=1e-6)
FULL = {
    "vits14": dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6),
    "vitb14": dict(hidden_size=768, num_hidden_layers=12, num_attention_heads=12),
}


def randomise(model, gen):
    """Weights far from the init's near-identity (std 0.02, unit layer scales and norms), so
    a missing layer scale, a swapped q/k or a wrong interpolation shows in the output."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("lambda1") or ("norm" in name and name.endswith("weight")):
                p.copy_(0.5 + torch.rand(p.shape, generator=gen))
            elif "position_embeddings" in name or "cls_token" in name or "register_tokens" in name:
                p.copy_(0.5 * torch.randn(p.shape, generator=gen))
            else:
                fan_in = p.shape[1] if p.dim() == 2 else (p[0].numel() if p.dim() > 1 else 1)
                p.copy_(torch.randn(p.shape, generator=gen) / max(fan_in, 1) ** 0.5)


def features(model, image_u8, registers):
    x = image_u8.permute(2, 0, 1).float().unsqueeze(0) / 255.0
    x = (x - torch.tensor(MEAN).view(1, 3, 1, 1)) / torch.tensor(STD).view(1, 3, 1, 1)
    with torch.no_grad():
        out = model(pixel_values=x).last_hidden_state[0]
    rows, cols = HEIGHT // 14, WIDTH // 14
    patches = out[1 + registers:]
    return patches.reshape(rows, cols, -1).permute(2, 0, 1).contiguous()


def safetensors_layout(path):
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
    return {k: v["shape"] for k, v in sorted(header.items()) if k != "__metadata__"}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out", nargs="?", default="tests/fixtures/dino")
    ap.add_argument("--full-size", metavar="DIR", help="keep random full-size ViT-S/14 weights here")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    image = torch.randint(0, 256, (HEIGHT, WIDTH, 3), dtype=torch.uint8, generator=gen)
    # Smooth structure on top of the noise, so neighbouring patches differ systematically.
    yy, xx = torch.meshgrid(torch.arange(HEIGHT), torch.arange(WIDTH), indexing="ij")
    image[..., 0] = (image[..., 0].int() // 2 + (xx * 127 // WIDTH)).to(torch.uint8)
    image[..., 1] = (image[..., 1].int() // 2 + (yy * 127 // HEIGHT)).to(torch.uint8)
    save_file({"image": image.contiguous()}, os.path.join(args.out, "image.safetensors"))

    variants = {
        "small": Dinov2Model(Dinov2Config(**SMALL)),
        "small-reg4": Dinov2WithRegistersModel(Dinov2WithRegistersConfig(num_register_tokens=4, **SMALL)),
    }
    for name, model in variants.items():
        model.eval()
        randomise(model, gen)
        d = os.path.join(args.out, name)
        model.save_pretrained(d)
        regs = getattr(model.config, "num_register_tokens", 0)
        save_file({"features": features(model, image, regs)}, os.path.join(d, "expected.safetensors"))
        print(f"{d}: {sum(p.numel() for p in model.parameters())} parameters, {regs} registers")

    layouts = {}
    for name, cfg in FULL.items():
        for regs in (0, 4):
            common = dict(image_size=518, patch_size=14, **cfg)
            model = (Dinov2WithRegistersModel(Dinov2WithRegistersConfig(num_register_tokens=regs, **common))
                     if regs else Dinov2Model(Dinov2Config(**common)))
            key = f"{name}-reg{regs}" if regs else name
            with tempfile.TemporaryDirectory() as tmp:
                model.save_pretrained(tmp)
                layouts[key] = {
                    "config": json.load(open(os.path.join(tmp, "config.json"))),
                    "tensors": safetensors_layout(os.path.join(tmp, "model.safetensors")),
                }
                if args.full_size and key == "vits14":
                    os.makedirs(args.full_size, exist_ok=True)
                    for f in ("model.safetensors", "config.json"):
                        shutil.copy(os.path.join(tmp, f), os.path.join(args.full_size, f))
                    print(f"{args.full_size}: random ViT-S/14 weights")
            print(f"layout {key}: {len(layouts[key]['tensors'])} tensors")
    with open(os.path.join(args.out, "layouts.json"), "w") as f:
        json.dump(layouts, f, indent=1, sort_keys=True)


if __name__ == "__main__":
    main()
