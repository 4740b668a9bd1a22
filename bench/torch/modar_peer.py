"""The ModAR network of modar-core's `paper` preset, written in PyTorch: the peer that
`scripts/bench-vs-torch` times against `modar`.

Same architecture, layer for layer, as core/src/model and core/src/nn: per-stream input
projections and modality embeddings, track query tokens in the observation, a timestep
MLP + proprio + task condition applied through adaLN-Zero, a 6-block shared DiT trunk
with axial RoPE, one expert stack and adaLN final layer per stream. Training runs the
ModAR sequence (observation, a context copy and a prediction copy of every modality,
actions) under the block-causal mask with the x-prediction loss; inference runs the
modality-autoregressive sampler (tracks -> dino -> depth -> rgb -> actions, 8 Euler steps
each) with a KV cache of the observation and finished streams. Weights are random and the
flow times are drawn from one logit-normal (0, 1) for every stream: only shapes and FLOPs
matter for timing. Parameters: 35,750,305, exactly `modar info --preset paper`'s (checked
2026-12-16 with torch 2.x: `sum(p.numel() for p in ModAR(Cfg()).parameters())`).

Any other shape comes from `modar info --config F --json` ([`Cfg.from_modar`]): the
predicted modalities and observation, sizes, trunk and experts of that config; bench.py
checks that the parameter count is modar's.
"""
import math
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

@dataclass
class Cfg:
    height: int = 168
    width_px: int = 224
    patch: int = 14
    futures: tuple = (8, 16)
    horizon: int = 16
    action_dim: int = 14
    proprio_dim: int = 14
    n_tasks: int = 8
    dino_dim: int = 384
    width: int = 384
    depth: int = 6
    heads: int = 6
    mlp_ratio: int = 4
    rope_split: tuple = (16, 24, 24)
    rope_theta: float = 1e4
    observation: tuple = ("rgb", "depth", "dino")
    # (blocks, width) per stream
    experts: dict = field(
        default_factory=lambda: {"tracks": (1, 128), "dino": (2, 384), "depth": (2, 384), "rgb": (2, 384), "actions": (2, 128)}
    )
    delta: float = 0.05
    steps: int = 8
    # predicted modalities, in generation order
    modalities: tuple = ("tracks", "dino", "depth", "rgb")
    context_beta: float = 0.5

    @classmethod
    def from_modar(cls, info):
        """The shape of `modar info --json`'s resolved config."""
        m, o = info["config"]["model"], info["config"]["objective"]
        return cls(
            height=m["image_height"], width_px=m["image_width"], patch=m["patch"], futures=tuple(m["future_times"]),
            horizon=m["horizon"], action_dim=m["action_dim"], proprio_dim=m["proprio_dim"], n_tasks=m["n_tasks"],
            dino_dim=m["dino_dim"], width=m["width"], depth=m["depth"], heads=m["heads"], mlp_ratio=m["mlp_ratio"],
            rope_split=tuple(m["rope_split"]), rope_theta=m["rope_theta"], observation=tuple(m["observation"]),
            experts={s: (e["blocks"], e["width"]) for s, e in m["experts"].items()}, delta=o["delta"],
            steps=info["config"]["sampling"]["steps_per_stream"], modalities=tuple(m["modalities"]),
            context_beta=o["context_noise_beta"],
        )

    @property
    def rows(self):
        return self.height // self.patch

    @property
    def cols(self):
        return self.width_px // self.patch

    @property
    def patches(self):
        return self.rows * self.cols

    def token_dim(self, s):
        return {"rgb": 3 * self.patch**2, "depth": self.patch**2, "dino": self.dino_dim, "tracks": 3, "actions": self.action_dim}[s]

    def stream_tokens(self, s):
        return self.horizon if s == "actions" else self.patches * len(self.futures)

    @property
    def streams(self):
        return list(self.modalities) + ["actions"]


def rope_tables(positions, split, theta):
    """cos/sin [N, head_dim/2] for (time, row, col) positions, axis channels in order."""
    cos, sin = [], []
    for pos in positions:
        c, s = [], []
        for axis, ch in enumerate(split):
            for i in range(ch // 2):
                a = pos[axis] * theta ** (-(2.0 * i) / ch)
                c.append(math.cos(a))
                s.append(math.sin(a))
        cos.append(c)
        sin.append(s)
    return torch.tensor(cos), torch.tensor(sin)


def apply_rope(x, cos, sin):
    """Rotates interleaved pairs of x [B, H, N, D] by the tables [N, D/2]."""
    x0, x1 = x[..., 0::2], x[..., 1::2]
    return torch.stack([x0 * cos - x1 * sin, x0 * sin + x1 * cos], dim=-1).flatten(-2)


def grid(cfg, t):
    return [(t, r, c) for r in range(cfg.rows) for c in range(cfg.cols)]


class Block(nn.Module):
    """adaLN-Zero DiT block with RoPE attention; modulation per token from `cond`."""

    def __init__(self, width, heads, cond_dim, mlp_ratio):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.fc1 = nn.Linear(width, mlp_ratio * width)
        self.fc2 = nn.Linear(mlp_ratio * width, width)
        self.ada = nn.Linear(cond_dim, 6 * width)

    def forward(self, x, cond, cos, sin, mask=None, prefix=None):
        b, n, w = x.shape
        sh1, sc1, g1, sh2, sc2, g2 = self.ada(cond).chunk(6, dim=-1)
        y = F.layer_norm(x, (w,), eps=1e-6) * (1 + sc1) + sh1
        q, k, v = self.qkv(y).view(b, n, 3, self.heads, w // self.heads).permute(2, 0, 3, 1, 4)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        ka, va = (k, v) if prefix is None else (torch.cat([prefix[0], k], 2), torch.cat([prefix[1], v], 2))
        a = F.scaled_dot_product_attention(q, ka, va, attn_mask=mask)
        x = x + g1 * self.proj(a.transpose(1, 2).reshape(b, n, w))
        y = F.layer_norm(x, (w,), eps=1e-6) * (1 + sc2) + sh2
        x = x + g2 * self.fc2(F.gelu(self.fc1(y), approximate="tanh"))
        return x, (k, v)


class FinalLayer(nn.Module):
    def __init__(self, width, cond_dim, out_dim):
        super().__init__()
        self.ada = nn.Linear(cond_dim, 2 * width)
        self.out = nn.Linear(width, out_dim)

    def forward(self, x, cond):
        sh, sc = self.ada(cond).chunk(2, dim=-1)
        return self.out(F.layer_norm(x, (x.shape[-1],), eps=1e-6) * (1 + sc) + sh)


class Expert(nn.Module):
    def __init__(self, cfg, blocks, ewidth, out_dim):
        super().__init__()
        head_dim = cfg.width // cfg.heads
        self.inp = nn.Linear(cfg.width, ewidth) if ewidth != cfg.width else None
        self.blocks = nn.ModuleList(Block(ewidth, ewidth // head_dim, cfg.width, cfg.mlp_ratio) for _ in range(blocks))
        self.head = FinalLayer(ewidth, cfg.width, out_dim)

    def forward(self, h, cond, cos, sin):
        x = self.inp(h) if self.inp is not None else h
        for blk in self.blocks:
            x, _ = blk(x, cond, cos, sin)
        return self.head(x, cond)


class ModAR(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        embedded = list(cfg.observation) + [s for s in cfg.streams if s not in cfg.observation]
        self.inp = nn.ModuleDict({s: nn.Linear(cfg.token_dim(s), w) for s in embedded})
        self.memb = nn.ParameterDict({s: nn.Parameter(torch.randn(w) * 0.02) for s in embedded})
        self.track_query = nn.Linear(2, w) if "tracks" in cfg.modalities else None
        qy, qx = torch.meshgrid(torch.arange(cfg.rows), torch.arange(cfg.cols), indexing="ij")
        self.register_buffer("query_grid", torch.stack([qx, qy], -1).reshape(-1, 2).float(), persistent=False)
        self.t_fc1, self.t_fc2 = nn.Linear(256, w), nn.Linear(w, w)
        self.proprio = nn.Linear(cfg.proprio_dim, w)
        self.null_proprio = nn.Parameter(torch.randn(w) * 0.02)
        self.task = nn.Parameter(torch.randn(cfg.n_tasks, w) * 0.02)
        self.trunk = nn.ModuleList(Block(w, cfg.heads, w, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.experts = nn.ModuleDict(
            {s: Expert(cfg, cfg.experts[s][0], cfg.experts[s][1], cfg.token_dim(s)) for s in cfg.streams}
        )
        obs_pos = grid(cfg, 0.0) * (len(cfg.observation) + ("tracks" in cfg.modalities))
        self.rope_obs = rope_tables(obs_pos, cfg.rope_split, cfg.rope_theta)
        self.rope = {}
        for s in cfg.streams:
            pos = [(h, 0, 0) for h in range(cfg.horizon)] if s == "actions" else [p for t in cfg.futures for p in grid(cfg, float(t))]
            self.rope[s] = rope_tables(pos, cfg.rope_split, cfg.rope_theta)

    # ---- conditioning and embeddings ----
    def t_emb(self, tau):
        half = 128
        freqs = torch.exp(-math.log(1e4) * torch.arange(half) / half)
        a = (tau[..., None] * 1000.0) * freqs
        return self.t_fc2(F.silu(self.t_fc1(torch.cat([a.cos(), a.sin()], -1))))

    def base(self, proprio, task):
        return self.proprio(proprio) + self.task[task]

    def cond(self, base, taus):
        """SiLU(base + t_emb(tau)) per segment: [B, S, D]."""
        return F.silu(base[:, None] + self.t_emb(taus))

    def embed(self, s, tokens):
        return self.inp[s](tokens) + self.memb[s]

    def embed_obs(self, obs):
        b = next(iter(obs.values())).shape[0]
        parts = [self.embed(m, obs[m]) for m in self.cfg.observation]
        if "tracks" in self.cfg.modalities:
            q = self.track_query(self.query_grid) + self.memb["tracks"]
            parts.append(q[None].expand(b, -1, -1))
        return torch.cat(parts, 1)

    # ---- training ----
    def visible(self, q, k):
        """ModAR's block-causal rule over roles ('obs' | ('ctx', m) | ('pred', s))."""
        rank = self.cfg.modalities.index
        if k == "obs":
            return True
        if q == "obs":
            return False
        if q == k:
            return True
        if q[0] == "ctx" and k[0] == "ctx":
            return rank(k[1]) < rank(q[1])
        if q[0] == "pred" and k[0] == "ctx":
            return q[1] == "actions" or rank(k[1]) < rank(q[1])
        return False

    def mask(self, q_roles, k_roles):
        """Token-level bool mask [Nq, Nk] (True: may attend) from the segment rule."""
        seg = torch.tensor([[self.visible(q, k) for k, _ in k_roles] for q, _ in q_roles])
        ql = torch.tensor([n for _, n in q_roles])
        kl = torch.tensor([n for _, n in k_roles])
        return seg.repeat_interleave(ql, 0).repeat_interleave(kl, 1)

    def training_loss(self, batch):
        cfg = self.cfg
        b = batch["proprio"].shape[0]
        base = self.base(batch["proprio"], batch["task"])
        segs = [("obs", self.embed_obs(batch["obs"]), torch.ones(b), self.rope_obs)]
        for m in cfg.modalities:  # context copies, noised with tau_ctx ~ U(1 - beta, 1)
            tc = 1 - cfg.context_beta * torch.rand(b)
            x = tc[:, None, None] * batch["targets"][m] + (1 - tc[:, None, None]) * torch.randn_like(batch["targets"][m])
            segs.append((("ctx", m), self.embed(m, x), tc, self.rope[m]))
        taus = {}
        for s in cfg.streams:  # prediction copies, each stream its own logit-normal tau
            tau = torch.sigmoid(torch.randn(b))
            taus[s] = tau
            x = tau[:, None, None] * batch["targets"][s] + (1 - tau[:, None, None]) * torch.randn_like(batch["targets"][s])
            segs.append((("pred", s), self.embed(s, x), tau, self.rope[s]))
        roles = [(r, t.shape[1]) for r, t, _, _ in segs]
        x = torch.cat([t for _, t, _, _ in segs], 1)
        c = self.cond(base, torch.stack([tau for _, _, tau, _ in segs], 1))
        idx = torch.cat([torch.full((l,), i) for i, (_, l) in enumerate(roles)])
        ct = c[:, idx]
        cos = torch.cat([r[0] for _, _, _, r in segs])
        sin = torch.cat([r[1] for _, _, _, r in segs])
        mask = self.mask(roles, roles)
        for blk in self.trunk:
            x, _ = blk(x, ct, cos, sin, mask)
        loss, start = 0.0, 0
        for i, (role, n) in enumerate(roles):
            if role != "obs" and role[0] == "pred":
                s = role[1]
                cos_s, sin_s = self.rope[s]
                xh = self.experts[s](x[:, start : start + n], c[:, i : i + 1], cos_s, sin_s)
                wgt = 1.0 / torch.clamp(1 - taus[s], min=cfg.delta) ** 2
                loss = loss + (((xh - batch["targets"][s]) ** 2).mean((1, 2)) * wgt).mean()
            start += n
        return loss

    # ---- inference ----
    @torch.no_grad()
    def sample(self, obs, proprio, task):
        cfg = self.cfg
        b = proprio.shape[0]
        base = self.base(proprio, task)
        cache = [None] * cfg.depth  # per layer (k, v) of the prefix
        roles = []

        def push(role, tokens, tau, rope):
            c = self.cond(base, torch.full((b, 1), tau))
            x = tokens
            mask = self.mask([(role, tokens.shape[1])], roles + [(role, tokens.shape[1])]) if roles else None
            for i, blk in enumerate(self.trunk):
                x, kv = blk(x, c, rope[0], rope[1], mask, cache[i])
                cache[i] = kv if cache[i] is None else (torch.cat([cache[i][0], kv[0]], 2), torch.cat([cache[i][1], kv[1]], 2))
            roles.append((role, tokens.shape[1]))

        push("obs", self.embed_obs(obs), 1.0, self.rope_obs)
        out = {}
        for s in cfg.streams:
            x = torch.randn(b, cfg.stream_tokens(s), cfg.token_dim(s))
            cos, sin = self.rope[s]
            role = ("pred", s)
            mask = self.mask([(role, x.shape[1])], roles + [(role, x.shape[1])])
            for i in range(cfg.steps):
                tau = i / cfg.steps
                c = self.cond(base, torch.full((b, 1), tau))
                h = self.embed(s, x)
                for li, blk in enumerate(self.trunk):
                    h, _ = blk(h, c, cos, sin, mask, cache[li])
                xh = self.experts[s](h, c, cos, sin)
                x = x + (xh - x) / (1 - tau) / cfg.steps
            out[s] = x
            if s != "actions":
                push(("ctx", s), self.embed(s, x), 1.0, self.rope[s])
        return out


def random_inputs(cfg, b):
    obs = {m: torch.randn(b, cfg.patches, cfg.token_dim(m)) for m in cfg.observation}
    targets = {s: torch.randn(b, cfg.stream_tokens(s), cfg.token_dim(s)) for s in cfg.streams}
    return {"obs": obs, "targets": targets, "proprio": torch.randn(b, cfg.proprio_dim), "task": torch.zeros(b, dtype=torch.long)}
