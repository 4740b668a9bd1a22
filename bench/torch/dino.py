"""transformers' DINOv2 on this CPU, for the encoder benchmark in docs/benchmarks.md:
frames/s of patch features at 168x224 (12x16 patches), batch 8, 2 threads, fp32 eager.

    python bench/torch/dino.py DIR     # DIR: model.safetensors + config.json (HF layout)
"""

import sys
import time

import torch
from transformers import AutoModel

torch.set_num_threads(2)
model = AutoModel.from_pretrained(sys.argv[1]).eval()
x = torch.rand(8, 3, 168, 224)
with torch.no_grad():
    model(pixel_values=x)
    t = time.perf_counter()
    reps = 3
    for _ in range(reps):
        model(pixel_values=x)
    dt = time.perf_counter() - t
print(f"torch {torch.__version__} fp32, batch 8: {reps * 8 / dt:.1f} frames/s")
