#!/usr/bin/env python3
"""Independent reference for hdmi's diffusion core: the 1-D DiT forward pass and the DDPM / DDIM
steps in plain NumPy (float64), from the safetensors files the Rust test writes.

Usage: dit_numpy.py DIR   (DIR holds dit.safetensors, io.safetensors, config.json)
Prints the largest error per output; exit status 0 and "all match" when every one is < 1e-5.
The safetensors format is read by hand (8-byte header length, JSON header, raw little-endian data).
"""
import json
import math
import struct
import sys
from pathlib import Path

import numpy as np

DTYPES = {"F32": np.float32, "F64": np.float64, "I64": np.int64, "BOOL": np.bool_}


def read_safetensors(path):
    raw = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    body = raw[8 + n :]
    out = {}
    for name, meta in header.items():
        if name == "__metadata__":
            continue
        start, end = meta["data_offsets"]
        arr = np.frombuffer(body[start:end], dtype=DTYPES[meta["dtype"]]).reshape(meta["shape"])
        out[name] = arr.astype(np.float64) if arr.dtype != np.int64 else arr
    return out


def linear(w, prefix, x):
    return x @ w[prefix + ".weight"].T + w[prefix + ".bias"]


def silu(x):
    return x / (1.0 + np.exp(-x))


def gelu_tanh(x):
    return 0.5 * x * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x**3)))


def layer_norm(x, eps=1e-6):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps)


def modulate(x, shift, scale):
    return x * (1.0 + scale[:, None, :]) + shift[:, None, :]


def timestep_frequencies(k, dim):
    half = dim // 2
    freqs = np.exp(-math.log(10000.0) * np.arange(half) / half)
    args = k.astype(np.float64)[:, None] * freqs[None, :]
    return np.concatenate([np.cos(args), np.sin(args)], axis=1)


def positional_table(length, dim):
    half = dim // 2
    omega = 1.0 / 10000.0 ** (np.arange(half) / half)
    out = np.arange(length)[:, None] * omega[None, :]
    return np.concatenate([np.sin(out), np.cos(out)], axis=1)


def softmax(x):
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def dit_forward(w, cfg, x, k, y, keep):
    b, l, _ = x.shape
    d, heads = cfg["width"], cfg["heads"]
    h = linear(w, "x_embed", x) + positional_table(cfg["horizon"], d)[:l][None]
    t = linear(w, "t_embed.fc2", silu(linear(w, "t_embed.fc1", timestep_frequencies(k, cfg["freq_dim"]))))
    ye = linear(w, "y_embed", y)
    yt = np.where(keep[:, None] > 0.5, ye, w["y_null"][None, :])
    c = t + yt
    tok = np.concatenate([h, t[:, None, :], yt[:, None, :]], axis=1)
    for i in range(cfg["depth"]):
        p = f"blocks.{i}"
        m = np.split(linear(w, p + ".adaln", silu(c)), 6, axis=-1)
        hh = modulate(layer_norm(tok), m[0], m[1])
        n = tok.shape[1]
        dh = d // heads
        qkv = linear(w, p + ".qkv", hh).reshape(b, n, 3, heads, dh).transpose(2, 0, 3, 1, 4)
        q, kk, v = qkv[0], qkv[1], qkv[2]
        att = softmax(q @ kk.transpose(0, 1, 3, 2) * dh**-0.5)
        a = (att @ v).transpose(0, 2, 1, 3).reshape(b, n, d)
        tok = tok + m[2][:, None, :] * linear(w, p + ".proj", a)
        hh = modulate(layer_norm(tok), m[3], m[4])
        mlp = linear(w, p + ".fc2", gelu_tanh(linear(w, p + ".fc1", hh)))
        tok = tok + m[5][:, None, :] * mlp
    seq = tok[:, :l]
    m = np.split(linear(w, "final_layer.adaln", silu(c)), 2, axis=-1)
    return linear(w, "final_layer.linear", modulate(layer_norm(seq), m[0], m[1]))


def cosine_schedule(steps, s=0.008):
    f = lambda k: math.cos((k / steps + s) / (1 + s) * math.pi / 2) ** 2
    abar_raw = [f(k) / f(0) for k in range(steps + 1)]
    betas = np.array([min(max(1 - abar_raw[k + 1] / abar_raw[k], 0.0), 0.999) for k in range(steps)])
    abar = np.cumprod(1 - betas)
    abar_prev = np.concatenate([[1.0], abar[:-1]])
    post_var = betas * (1 - abar_prev) / (1 - abar)
    post_logvar = np.log(np.maximum(np.concatenate([[post_var[1]], post_var[1:]]), 1e-20))
    coef1 = betas * np.sqrt(abar_prev) / (1 - abar)
    coef2 = (1 - abar_prev) * np.sqrt(1 - betas) / (1 - abar)
    return dict(betas=betas, abar=abar, abar_prev=abar_prev, post_logvar=post_logvar, coef1=coef1, coef2=coef2)


def ddpm_step(sch, x, k, eps, v, noise, temperature, clip=True):
    x0 = np.sqrt(1 / sch["abar"][k]) * x - np.sqrt(1 / sch["abar"][k] - 1) * eps
    if clip:
        x0 = np.clip(x0, -1, 1)
    mean = sch["coef1"][k] * x0 + sch["coef2"][k] * x
    frac = (v + 1) / 2
    logvar = frac * np.log(sch["betas"][k]) + (1 - frac) * sch["post_logvar"][k]
    return mean + np.exp(0.5 * logvar) * noise * temperature


def ddim_step(sch, x, k, k_prev, eps, noise, eta, temperature, clip=True):
    abar = sch["abar"][k]
    abar_prev = 1.0 if k_prev is None else sch["abar"][k_prev]
    x0 = np.sqrt(1 / abar) * x - np.sqrt(1 / abar - 1) * eps
    if clip:
        x0 = np.clip(x0, -1, 1)
    eps = (np.sqrt(1 / abar) * x - x0) / np.sqrt(1 / abar - 1)
    sigma = eta * math.sqrt((1 - abar_prev) / (1 - abar)) * math.sqrt(1 - abar / abar_prev)
    out = np.sqrt(abar_prev) * x0 + math.sqrt(max(1 - abar_prev - sigma**2, 0.0)) * eps
    return out + sigma * temperature * noise


def main():
    d = Path(sys.argv[1])
    w = read_safetensors(d / "dit.safetensors")
    io = read_safetensors(d / "io.safetensors")
    cfg = json.loads((d / "config.json").read_text())
    out = dit_forward(w, cfg, io["x"], io["k"], io["y"], io["keep"])
    s = cfg["x_dim"]
    eps, v = out[..., :s], out[..., s:]
    sch = cosine_schedule(100)
    checks = {
        "dit forward": (out, io["out"]),
        "ddpm step k=77": (ddpm_step(sch, io["x"], 77, io["out"][..., :s], io["out"][..., s:], io["noise"], 0.7), io["ddpm_77"]),
        "ddim step 77->55": (ddim_step(sch, io["x"], 77, 55, io["out"][..., :s], io["noise"], 0.3, 0.7), io["ddim_77_55"]),
        "ddim step 11->end": (ddim_step(sch, io["x"], 11, None, io["out"][..., :s], io["noise"], 0.3, 0.7), io["ddim_11_end"]),
        "guidance": (0.5 * io["out"][..., :s] + 1.6 * (io["out"][..., :s] - 0.5 * io["out"][..., :s]), io["guided"]),
    }
    worst = 0.0
    for name, (ref, got) in checks.items():
        err = float(np.abs(ref - got).max())
        worst = max(worst, err)
        print(f"{name:<20} max |numpy - hdmi| = {err:.3g}   (max |value| {float(np.abs(ref).max()):.3g})")
    assert eps.shape == v.shape
    if worst < 1e-5:
        print("all match (tolerance 1e-5)")
        return 0
    print("MISMATCH")
    return 1


if __name__ == "__main__":
    sys.exit(main())
