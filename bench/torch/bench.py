"""Times the PyTorch peer the way `modar` is timed: one paper-preset inference (4 modalities
+ actions, 8 Euler steps each, KV cache, batch 1) or one training step (forward, backward,
gradient clipping, AdamW, the EMA update: modar's recipe) at a batch size; fp32 eager or
bf16 autocast. Prints one line:

    torch <what> <precision> batch <B>: <seconds> s (median of <reps> after a warm-up), peak RSS <GB> GB

python bench.py infer|train [--batch B] [--threads 2] [--reps 1] [--bf16] [--config-json F]

--config-json F: the shape of `modar info --config C --json > F` instead of the paper
preset; the peer's parameter count must equal modar's, or it stops.
"""
import argparse
import json
import resource
import sys
import statistics
import time

import torch

from modar_peer import Cfg, ModAR, random_inputs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["infer", "train"])
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=1)
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--config-json")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    info = json.load(open(a.config_json)) if a.config_json else None
    cfg = Cfg.from_modar(info) if info else Cfg()
    model = ModAR(cfg)
    if info:
        n = sum(p.numel() for p in model.parameters())
        if n != info["parameters"]:
            sys.exit(f"{a.config_json}: the peer has {n} parameters, modar {info['parameters']}: not the same shape")
    batch = random_inputs(cfg, a.batch)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.9, 0.95), weight_decay=0.1)
    # modar's recipe keeps an EMA of the weights, updated after every step.
    params = list(model.parameters())
    ema = [p.detach().clone() for p in params] if a.what == "train" else []

    def once():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=a.bf16):
            if a.what == "infer":
                model.sample(batch["obs"], batch["proprio"], batch["task"])
                return
            loss = model.training_loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(ema, params, 1.0 - 0.999)

    once()  # warm-up
    secs = []
    for _ in range(a.reps):
        t = time.perf_counter()
        once()
        secs.append(time.perf_counter() - t)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    prec = "bf16" if a.bf16 else "fp32"
    print(f"torch {a.what} {prec} batch {a.batch}: {statistics.median(secs):.2f} s "
          f"(median of {a.reps} after a warm-up), peak RSS {rss:.2f} GB", flush=True)


if __name__ == "__main__":
    main()
