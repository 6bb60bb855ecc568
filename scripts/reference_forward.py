#!/usr/bin/env python3
"""A third implementation for the candle <-> llama.cpp parity work: a float64 numpy forward pass of a GGUF
text model (llama and gemma3 architectures) over given prompt tokens, printing the last position's logits.

Weights are dequantized with the `gguf` package (exact: every quantized value is a small integer times an
f16 scale). What the two Rust backends add on top of the exact model can be switched on one at a time, so
the figures show which side deviates and why:
  q8      round each matrix product's input the way ggml's CPU kernels do (to the weight type's
          `vec_dot_type`: Q8_0, Q8_1 or Q8_K blocks) before the product; the product itself stays exact;
  kv16    round keys and values to f16 as they enter the cache (llama.cpp's default KV cache type);
  gelu16  GELU as ggml's CPU computes it (GGML_GELU_FP16: input rounded to f16, the value read from an
          f16 table of GELU, exact outside -10..10);
  r32     round each matrix product's output to f32 (a perturbation of about 6e-8 relative: how much
          float32 rounding alone moves the logits).

Usage (the venv of scripts/fixtures.sh has numpy and gguf):
  python scripts/reference_forward.py MODEL.gguf OUT_DIR NAME.tokens.json... [--variants=exact,q8,...]
Each NAME.tokens.json is a JSON list of prompt token ids (BOS included where the backends add it), as the
parity bench's `--dump DIR` writes them; OUT_DIR/NAME.VARIANT.f32 receives the logits of the last position
(little-endian f32) for each variant: exact, q8, q8-kv16, q8-gelu16, q8-kv16-gelu16 (default: all),
q8-r32, exact-r32.
"""

import json
import os
import sys

import numpy as np
from gguf import GGMLQuantizationType as T
from gguf import GGUFReader
from gguf.quants import dequantize

# ggml's vec_dot_type of each weight type on the CPU (ggml-cpu.c type_traits_cpu).
VEC_DOT = {
    T.Q4_0: "q8_0", T.Q5_0: "q8_0", T.Q8_0: "q8_0",
    T.Q4_1: "q8_1", T.Q5_1: "q8_1",
    T.Q2_K: "q8_k", T.Q3_K: "q8_k", T.Q4_K: "q8_k", T.Q5_K: "q8_k", T.Q6_K: "q8_k",
}


def round_half_away(x):
    return np.sign(x) * np.floor(np.abs(x) + 0.5)


def quantize_q8(x, kind):
    """x (rows, n) as ggml's CPU quantizes a matmul input for `kind`, returned dequantized (float64)."""
    x32 = x.astype(np.float32)
    if kind in ("q8_0", "q8_1"):
        b = x32.reshape(-1, 32)
        amax = np.abs(b).max(axis=1, keepdims=True)
        d = (amax / 127.0).astype(np.float32)
        inv = np.where(d > 0, 1.0 / np.where(d > 0, d, 1), 0).astype(np.float32)
        q = np.clip(round_half_away(b * inv), -128, 127)
        d16 = d.astype(np.float16).astype(np.float64)
        return (q * d16).reshape(x.shape)
    # q8_K: blocks of 256, scale from the signed largest magnitude, f32 scale.
    b = x32.reshape(-1, 256)
    idx = np.abs(b).argmax(axis=1)
    mx = b[np.arange(b.shape[0]), idx][:, None]
    iscale = np.where(mx != 0, np.float32(-127.0) / np.where(mx != 0, mx, 1), 0).astype(np.float32)
    q = np.minimum(127, round_half_away(b * iscale))
    d = np.where(iscale != 0, np.float32(1.0) / np.where(iscale != 0, iscale, 1), 0).astype(np.float32)
    return (q * d.astype(np.float64)).reshape(x.shape)


class Model:
    def __init__(self, path, q8):
        self.r = GGUFReader(path)
        self.q8 = q8
        self.r32 = False
        self.cache = {}
        self.tensors = {t.name: t for t in self.r.tensors}
        self.arch = self.field("general.architecture")

    def field(self, key, default=None):
        f = self.r.fields.get(key)
        return default if f is None else f.contents()

    def meta(self, key, default=None):
        return self.field(f"{self.arch}.{key}", default)

    def weight(self, name):
        w = self.cache.get(name)
        if w is None:
            t = self.tensors[name]
            w = dequantize(t.data, t.tensor_type).astype(np.float64)
            if len(t.shape) > 1:
                w = w.reshape([int(n) for n in reversed(t.shape)])
            self.cache[name] = w
        return w

    def matmul(self, x, name):
        t = self.tensors[name]
        w = self.weight(name)
        kind = VEC_DOT.get(t.tensor_type)
        if self.q8 and kind is not None:
            x = quantize_q8(x, kind)
        y = x @ w.T
        return y.astype(np.float32).astype(np.float64) if self.r32 else y


def rms_norm(x, w, eps):
    return x / np.sqrt((x * x).mean(axis=-1, keepdims=True) + eps) * w


def rope(x, positions, base, neox):
    """x (tokens, heads, dim): ggml's rope, NORM (adjacent pairs) or NEOX (halves)."""
    d = x.shape[-1]
    inv = base ** (-np.arange(0, d, 2, dtype=np.float64) / d)
    ang = positions[:, None] * inv[None, :]
    cos, sin = np.cos(ang)[:, None, :], np.sin(ang)[:, None, :]
    if neox:
        a, b = x[..., : d // 2], x[..., d // 2 :]
        return np.concatenate([a * cos - b * sin, a * sin + b * cos], axis=-1)
    a, b = x[..., 0::2], x[..., 1::2]
    out = np.empty_like(x)
    out[..., 0::2] = a * cos - b * sin
    out[..., 1::2] = a * sin + b * cos
    return out


def attention(q, k, v, scale, kv16, window=None):
    """q (n, h, d), k/v (n, hkv, d): causal softmax attention, grouped heads."""
    if kv16:
        k = k.astype(np.float16).astype(np.float64)
        v = v.astype(np.float16).astype(np.float64)
    n, h, _ = q.shape
    group = h // k.shape[1]
    k = np.repeat(k, group, axis=1)
    v = np.repeat(v, group, axis=1)
    s = np.einsum("ihd,jhd->hij", q, k) * scale
    i, j = np.arange(n)[:, None], np.arange(n)[None, :]
    mask = j > i
    if window is not None:
        mask |= (i - j) >= window
    s = np.where(mask[None], -np.inf, s)
    s = s - s.max(axis=-1, keepdims=True)
    p = np.exp(s)
    p /= p.sum(axis=-1, keepdims=True)
    return np.einsum("hij,jhd->ihd", p, v)


def gelu_tanh(x):
    return 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x**3)))


def gelu_f16_table(x):
    x16 = x.astype(np.float16).astype(np.float64)
    table = gelu_tanh(x16).astype(np.float16).astype(np.float64)
    return np.where(x <= -10, 0.0, np.where(x >= 10, x, table))


GELU = gelu_tanh


def forward_llama(m, tokens, kv16):
    n_layer = m.meta("block_count")
    n_head = m.meta("attention.head_count")
    n_kv = m.meta("attention.head_count_kv")
    eps = m.meta("attention.layer_norm_rms_epsilon")
    base = m.meta("rope.freq_base", 10000.0)
    emb = m.weight("token_embd.weight")
    x = emb[tokens]
    n, dim = x.shape
    hd = dim // n_head
    pos = np.arange(n, dtype=np.float64)
    for layer in range(n_layer):
        p = f"blk.{layer}."
        h = rms_norm(x, m.weight(p + "attn_norm.weight"), eps)
        q = m.matmul(h, p + "attn_q.weight").reshape(n, n_head, hd)
        k = m.matmul(h, p + "attn_k.weight").reshape(n, n_kv, hd)
        v = m.matmul(h, p + "attn_v.weight").reshape(n, n_kv, hd)
        q, k = rope(q, pos, base, False), rope(k, pos, base, False)
        a = attention(q, k, v, 1 / np.sqrt(hd), kv16).reshape(n, dim)
        x = x + m.matmul(a, p + "attn_output.weight")
        h = rms_norm(x, m.weight(p + "ffn_norm.weight"), eps)
        g = m.matmul(h, p + "ffn_gate.weight")
        u = m.matmul(h, p + "ffn_up.weight")
        x = x + m.matmul(g / (1 + np.exp(-g)) * u, p + "ffn_down.weight")
    x = rms_norm(x[-1:], m.weight("output_norm.weight"), eps)
    out = "output.weight" if "output.weight" in m.tensors else "token_embd.weight"
    return m.matmul(x, out)[0]


def forward_gemma3(m, tokens, kv16):
    n_layer = m.meta("block_count")
    n_head = m.meta("attention.head_count")
    n_kv = m.meta("attention.head_count_kv")
    hd = m.meta("attention.key_length")
    eps = m.meta("attention.layer_norm_rms_epsilon")
    base = m.meta("rope.freq_base", 1000000.0)
    window = m.meta("attention.sliding_window")
    emb = m.weight("token_embd.weight")
    dim = emb.shape[1]
    x = emb[tokens] * np.sqrt(dim)
    n = x.shape[0]
    pos = np.arange(n, dtype=np.float64)
    for layer in range(n_layer):
        p = f"blk.{layer}."
        local = (layer + 1) % 6 != 0
        h = rms_norm(x, m.weight(p + "attn_norm.weight"), eps)
        q = m.matmul(h, p + "attn_q.weight").reshape(n, n_head, hd)
        k = m.matmul(h, p + "attn_k.weight").reshape(n, n_kv, hd)
        v = m.matmul(h, p + "attn_v.weight").reshape(n, n_kv, hd)
        q = rms_norm(q, m.weight(p + "attn_q_norm.weight"), eps)
        k = rms_norm(k, m.weight(p + "attn_k_norm.weight"), eps)
        b = 10000.0 if local else base
        q, k = rope(q, pos, b, True), rope(k, pos, b, True)
        a = attention(q, k, v, 1 / np.sqrt(hd), kv16, window if local else None)
        a = m.matmul(a.reshape(n, n_head * hd), p + "attn_output.weight")
        x = x + rms_norm(a, m.weight(p + "post_attention_norm.weight"), eps)
        h = rms_norm(x, m.weight(p + "ffn_norm.weight"), eps)
        g = m.matmul(h, p + "ffn_gate.weight")
        u = m.matmul(h, p + "ffn_up.weight")
        f = m.matmul(GELU(g) * u, p + "ffn_down.weight")
        x = x + rms_norm(f, m.weight(p + "post_ffw_norm.weight"), eps)
    x = rms_norm(x[-1:], m.weight("output_norm.weight"), eps)
    out = "output.weight" if "output.weight" in m.tensors else "token_embd.weight"
    return m.matmul(x, out)[0]


VARIANTS = {
    "exact": set(),
    "q8": {"q8"},
    "q8-kv16": {"q8", "kv16"},
    "q8-gelu16": {"q8", "gelu16"},
    "q8-kv16-gelu16": {"q8", "kv16", "gelu16"},
    "q8-r32": {"q8", "r32"},
    "exact-r32": {"r32"},
}


def main():
    global GELU
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    variants = [a[len("--variants="):] for a in sys.argv[1:] if a.startswith("--variants=")]
    variants = variants[0].split(",") if variants else list(VARIANTS)
    if len(args) < 3 or any(v not in VARIANTS for v in variants):
        sys.exit(__doc__)
    model_path, out_dir, token_files = args[0], args[1], args[2:]
    m = Model(model_path, False)
    forward = {"llama": forward_llama, "gemma3": forward_gemma3}.get(m.arch)
    if forward is None:
        sys.exit(f"architecture {m.arch} is not implemented here")
    for path in token_files:
        tokens = np.array(json.load(open(path)), dtype=np.int64)
        stem = os.path.basename(path).removesuffix(".tokens.json")
        for variant in variants:
            flags = VARIANTS[variant]
            m.q8 = "q8" in flags
            m.r32 = "r32" in flags
            GELU = gelu_f16_table if "gelu16" in flags else gelu_tanh
            logits = forward(m, tokens, "kv16" in flags)
            logits.astype("<f4").tofile(os.path.join(out_dir, f"{stem}.{variant}.f32"))
            print(stem, variant, "top-1", int(logits.argmax()), flush=True)


if __name__ == "__main__":
    main()
