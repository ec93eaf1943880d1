#!/usr/bin/env python3
"""Baseline for the workers benchmark: the same 1-D DiT as hdmi's (workers/src/models/dit.rs), the
same loss, Adam, batch and thread count, in PyTorch eager Python. Prints training steps/s and
sampling latency like `cargo bench -p hdmi-workers --bench dit`, and a BENCH_JSON line.
"""
import json
import math
import os
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

THREADS = int(os.environ.get("HDMI_BENCH_THREADS", "2"))
torch.set_num_threads(THREADS)
torch.set_num_interop_threads(1)
torch.manual_seed(0)


def modulate(x, shift, scale):
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class Block(nn.Module):
    def __init__(self, d, heads, mlp, dropout):
        super().__init__()
        self.adaln = nn.Linear(d, 6 * d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.fc1 = nn.Linear(d, mlp)
        self.fc2 = nn.Linear(mlp, d)
        self.d, self.heads, self.dropout = d, heads, dropout

    def attention(self, x):
        b, t, _ = x.shape
        dh = self.d // self.heads
        qkv = self.qkv(x).view(b, t, 3, self.heads, dh).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        # As timm's Attention (DiT's) does with fused_attn on.
        att = F.scaled_dot_product_attention(q, k, v)
        return self.proj(att.transpose(1, 2).reshape(b, t, self.d))

    def forward(self, x, c):
        sm, cm, gm, sl, cl, gl = self.adaln(F.silu(c)).chunk(6, -1)
        h = modulate(F.layer_norm(x, (self.d,), eps=1e-6), sm, cm)
        x = x + gm.unsqueeze(1) * F.dropout(self.attention(h), self.dropout, self.training)
        h = modulate(F.layer_norm(x, (self.d,), eps=1e-6), sl, cl)
        m = self.fc2(F.gelu(self.fc1(h), approximate="tanh"))
        return x + gl.unsqueeze(1) * F.dropout(m, self.dropout, self.training)


class Dit(nn.Module):
    def __init__(self, x_dim, horizon, d, depth, heads, mlp, dropout, freq=256):
        super().__init__()
        self.x_embed = nn.Linear(x_dim, d)
        self.t1, self.t2 = nn.Linear(freq, d), nn.Linear(d, d)
        self.y_null = nn.Parameter(torch.randn(d) * 0.02)
        self.blocks = nn.ModuleList([Block(d, heads, mlp, dropout) for _ in range(depth)])
        self.final_adaln = nn.Linear(d, 2 * d)
        self.final = nn.Linear(d, x_dim)
        half = d // 2
        omega = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float64) / half)
        out = torch.arange(horizon, dtype=torch.float64)[:, None] * omega[None]
        self.register_buffer("pos", torch.cat([out.sin(), out.cos()], 1).float())
        self.freq, self.d = freq, d

    def forward(self, x, k):
        b, l, _ = x.shape
        half = self.freq // 2
        f = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
        args = k.float()[:, None] * f[None]
        t = self.t2(F.silu(self.t1(torch.cat([args.cos(), args.sin()], 1))))
        y = self.y_null[None].expand(b, self.d)
        c = t + y
        tok = torch.cat([self.x_embed(x) + self.pos[:l][None], t[:, None], y[:, None]], 1)
        for blk in self.blocks:
            tok = blk(tok, c)
        sh, sc = self.final_adaln(F.silu(c)).chunk(2, -1)
        return self.final(modulate(F.layer_norm(tok[:, :l], (self.d,), eps=1e-6), sh, sc))


def cosine(steps, s=0.008):
    f = lambda k: math.cos((k / steps + s) / (1 + s) * math.pi / 2) ** 2
    betas = torch.tensor([min(1 - f(k + 1) / f(k), 0.999) for k in range(steps)], dtype=torch.float64)
    abar = torch.cumprod(1 - betas, 0)
    abar_prev = torch.cat([torch.ones(1, dtype=torch.float64), abar[:-1]])
    post_var = betas * (1 - abar_prev) / (1 - abar)
    return dict(betas=betas, abar=abar, abar_prev=abar_prev,
                logvar=torch.log(torch.cat([post_var[1:2], post_var[1:]]).clamp(min=1e-20)),
                c1=betas * abar_prev.sqrt() / (1 - abar), c2=(1 - abar_prev) * (1 - betas).sqrt() / (1 - abar))


SCH = cosine(100)
ABAR = SCH["abar"].float()


def loss_fn(model, x0):
    k = torch.randint(0, 100, (x0.shape[0],))
    noise = torch.randn_like(x0)
    a = ABAR[k].view(-1, 1, 1)
    xk = x0 * a.sqrt() + noise * (1 - a).sqrt()
    return ((noise - model(xk, k)) ** 2).mean()


@torch.no_grad()
def sample(model, shape, method):
    x = torch.randn(shape)
    b = shape[0]
    if method == "ddpm100":
        for k in reversed(range(100)):
            eps = model(x, torch.full((b,), k))
            abar = SCH["abar"][k].item()
            x0 = (x * math.sqrt(1 / abar) - eps * math.sqrt(1 / abar - 1)).clamp(-1, 1)
            mean = x0 * SCH["c1"][k].item() + x * SCH["c2"][k].item()
            x = mean + (math.exp(0.5 * SCH["logvar"][k].item()) * torch.randn(shape) if k > 0 else 0)
    else:
        ks = [round(i * 99 / 9) for i in range(10)]
        for i in reversed(range(10)):
            k = ks[i]
            eps = model(x, torch.full((b,), k))
            abar = SCH["abar"][k].item()
            abar_prev = SCH["abar"][ks[i - 1]].item() if i > 0 else 1.0
            x0 = (x * math.sqrt(1 / abar) - eps * math.sqrt(1 / abar - 1)).clamp(-1, 1)
            eps = (x * math.sqrt(1 / abar) - x0) / math.sqrt(1 / abar - 1)
            x = x0 * math.sqrt(abar_prev) + eps * math.sqrt(1 - abar_prev)
    return x


def main():
    out = {}
    for name, (d, depth, mlp) in {"paper": (128, 3, 512), "laptop": (64, 2, 256)}.items():
        model = Dit(4, 20, d, depth, 1, mlp, 0.1)
        opt = torch.optim.Adam(model.parameters(), lr=2e-4)
        x0 = torch.rand(32, 20, 4) * 2 - 1

        def step():
            opt.zero_grad()
            loss_fn(model, x0).backward()
            opt.step()

        model.train()
        for _ in range(10):
            step()
        rates = []
        for _ in range(5):
            t = time.perf_counter()
            for _ in range(40):
                step()
            rates.append(40 / (time.perf_counter() - t))
        rate = statistics.median(rates)
        params = sum(p.numel() for p in model.parameters())
        print(f"{name:<7} DiT ({params} params): {rate:7.1f} training steps/s (batch 32, 20 states, {THREADS} threads)")
        out[f"train_{name}"] = rate
        model.eval()
        for method in ["ddpm100", "ddim10"]:
            for b in [1, 64]:
                sample(model, (b, 20, 4), method)
                ms = []
                for _ in range(5):
                    t = time.perf_counter()
                    sample(model, (b, 20, 4), method)
                    ms.append((time.perf_counter() - t) * 1e3)
                m = statistics.median(ms)
                print(f"{name:<7} {method:<8} batch {b:>2}: {m:8.2f} ms per call")
                out[f"{name}_{method}_b{b}_ms"] = m
    print("BENCH_JSON " + json.dumps(out))


if __name__ == "__main__":
    main()
