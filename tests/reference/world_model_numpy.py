#!/usr/bin/env python3
"""Independent numpy reference for the HyWorldVLA world-model forward pass and pre-training loss.

Written from the model description (HF Llama backbone + latent head), not from the Rust code, so
that `hyworld debug eval-loss` can be cross-checked against a second implementation. Everything is
computed in float64 from the float32 checkpoint weights.

Usage:
    world_model_numpy.py --model DIR/model.safetensors --batch BATCH.safetensors \
        --specials 16 --language 32 --visual 64 --action 256 --lambda-latent 0.1
    world_model_numpy.py --hf-dir HF_DIR [--vocab-map MAP.json] --batch … (the same flags)
        a Hugging Face directory instead (config.json, shards listed by
        model.safetensors.index.json, F32/F16/BF16 decoded here), its token rows put in our
        order by the vocabulary map, which must map every one of our ids.

Prints one JSON line with the keys ce, ce_language, ce_action, ce_vision, latent_mse, total.
"""

import argparse
import json
import math
import os
import sys

import numpy as np
from safetensors import safe_open

Q_TOKEN = 7  # the latent query token: its embedding is replaced by `latent_query`
BOA, EOA = 5, 6  # begin/end of action: their CE counts towards the action term
IGNORE = -100


def load_model(path):
    """Returns (config dict from the `config` metadata, {name: float64 array})."""
    with safe_open(path, framework="np") as f:
        meta = f.metadata() or {}
        if "config" not in meta:
            sys.exit(f"{path}: no `config` metadata key")
        config = json.loads(meta["config"])
        weights = {name: f.get_tensor(name).astype(np.float64) for name in f.keys()}
    return config, weights


def read_safetensors(path):
    """{name: float64 array} of F32/F16/BF16 tensors, parsed by hand (numpy has no bf16)."""
    with open(path, "rb") as f:
        raw = f.read()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8:8 + n])
    out = {}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        a, b = t["data_offsets"]
        data = raw[8 + n + a:8 + n + b]
        if t["dtype"] == "F32":
            x = np.frombuffer(data, dtype="<f4")
        elif t["dtype"] == "F16":
            x = np.frombuffer(data, dtype="<f2")
        elif t["dtype"] == "BF16":
            x = (np.frombuffer(data, dtype="<u2").astype(np.uint32) << 16).view(np.float32)
        else:
            sys.exit(f"{path}: {name} has dtype {t['dtype']}")
        out[name] = x.astype(np.float64).reshape(t["shape"])
    return out


def load_hf_dir(path, vocab_map, vocab):
    """Returns (config dict as load_model's, weights) of an HF model directory."""
    with open(os.path.join(path, "config.json")) as f:
        hf = json.load(f)
    rope = hf.get("rope_theta") or (hf.get("rope_parameters") or {}).get("rope_theta", 10000.0)
    config = {k: hf[k] for k in ["hidden_size", "num_hidden_layers", "num_attention_heads", "rms_norm_eps"]}
    config["num_key_value_heads"] = hf.get("num_key_value_heads", hf["num_attention_heads"])
    config["rope_theta"] = rope
    index = os.path.join(path, "model.safetensors.index.json")
    files = sorted(set(json.load(open(index))["weight_map"].values())) if os.path.exists(index) else ["model.safetensors"]
    weights = {}
    for file in files:
        weights.update(read_safetensors(os.path.join(path, file)))
    ours = sum(vocab)
    rows = list(range(ours))
    if vocab_map:
        with open(vocab_map) as f:
            m = json.load(f)
        starts = {"specials": 0, "language": vocab[0], "visual": vocab[0] + vocab[1], "action": sum(vocab[:3])}
        rows = [None] * ours
        for span in m["spans"]:
            for k in range(span["len"]):
                rows[starts[span["range"]] + span.get("offset", 0) + k] = span["source_start"] + k
        if any(r is None for r in rows):
            sys.exit(f"{vocab_map} leaves some of our ids unmapped; the reference needs every row")
    for name in ["model.embed_tokens.weight", "lm_head.weight"]:
        weights[name] = weights[name][np.array(rows)]
    config["vocab_size"] = ours
    return config, weights


def load_batch(path):
    with safe_open(path, framework="np") as f:
        return {name: f.get_tensor(name) for name in f.keys()}


def rms_norm(x, weight, eps):
    return x / np.sqrt(np.mean(x * x, axis=-1, keepdims=True) + eps) * weight


def linear(x, w, b=None):
    # Weights are stored [out, in], as torch.nn.Linear does.
    y = x @ w.T
    return y if b is None else y + b


def silu(x):
    return x / (1.0 + np.exp(-x))


_erf = np.vectorize(math.erf, otypes=[np.float64])


def gelu_erf(x):
    return 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0)))


def rotate_half(x):
    half = x.shape[-1] // 2
    return np.concatenate([-x[..., half:], x[..., :half]], axis=-1)


def rope_tables(seq_len, head_dim, theta):
    """cos/sin [S, hd] in the HF convention: frequencies repeated over both halves."""
    inv_freq = theta ** (-np.arange(0, head_dim // 2, dtype=np.float64) * 2.0 / head_dim)
    angles = np.arange(seq_len, dtype=np.float64)[:, None] * inv_freq[None, :]
    emb = np.concatenate([angles, angles], axis=-1)
    return np.cos(emb), np.sin(emb)


def softmax(x, axis=-1):
    x = x - np.max(x, axis=axis, keepdims=True)
    e = np.exp(x)
    return e / np.sum(e, axis=axis, keepdims=True)


def log_softmax(x, axis=-1):
    m = np.max(x, axis=axis, keepdims=True)
    return x - m - np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True))


def attention(h, w, prefix, cfg, cos, sin):
    batch, seq, d = h.shape
    n_heads = cfg["num_attention_heads"]
    n_kv = cfg["num_key_value_heads"]
    hd = d // n_heads
    q = linear(h, w[f"{prefix}.q_proj.weight"]).reshape(batch, seq, n_heads, hd)
    k = linear(h, w[f"{prefix}.k_proj.weight"]).reshape(batch, seq, n_kv, hd)
    v = linear(h, w[f"{prefix}.v_proj.weight"]).reshape(batch, seq, n_kv, hd)
    # [B, heads, S, hd]
    q, k, v = (t.transpose(0, 2, 1, 3) for t in (q, k, v))
    q = q * cos + rotate_half(q) * sin
    k = k * cos + rotate_half(k) * sin
    # Grouped-query: kv head j serves query heads j*g .. (j+1)*g - 1.
    group = n_heads // n_kv
    k = np.repeat(k, group, axis=1)
    v = np.repeat(v, group, axis=1)
    scores = q @ k.transpose(0, 1, 3, 2) / math.sqrt(hd)
    causal = np.tril(np.ones((seq, seq), dtype=bool))
    scores = np.where(causal, scores, -np.inf)
    out = softmax(scores, axis=-1) @ v  # [B, H, S, hd]
    out = out.transpose(0, 2, 1, 3).reshape(batch, seq, d)
    return linear(out, w[f"{prefix}.o_proj.weight"])


def forward(cfg, w, input_ids, q_positions):
    """Returns (logits [B,S,V], z2_hat [B,Z])."""
    eps = cfg["rms_norm_eps"]
    x = w["model.embed_tokens.weight"][input_ids]
    x = np.where((input_ids == Q_TOKEN)[..., None], w["latent_query"], x)
    seq = input_ids.shape[1]
    hd = cfg["hidden_size"] // cfg["num_attention_heads"]
    cos, sin = rope_tables(seq, hd, cfg["rope_theta"])
    for i in range(cfg["num_hidden_layers"]):
        p = f"model.layers.{i}"
        h = rms_norm(x, w[f"{p}.input_layernorm.weight"], eps)
        x = x + attention(h, w, f"{p}.self_attn", cfg, cos, sin)
        h2 = rms_norm(x, w[f"{p}.post_attention_layernorm.weight"], eps)
        gate = linear(h2, w[f"{p}.mlp.gate_proj.weight"])
        up = linear(h2, w[f"{p}.mlp.up_proj.weight"])
        x = x + linear(silu(gate) * up, w[f"{p}.mlp.down_proj.weight"])
    hidden = rms_norm(x, w["model.norm.weight"], eps)
    logits = linear(hidden, w["lm_head.weight"])
    q_hidden = hidden[np.arange(hidden.shape[0]), q_positions]
    z = gelu_erf(linear(q_hidden, w["latent_head.fc1.weight"], w["latent_head.fc1.bias"]))
    z2_hat = linear(z, w["latent_head.fc2.weight"], w["latent_head.fc2.bias"])
    return logits, z2_hat


def losses(logits, z2_hat, batch, vocab, lambda_latent):
    labels = batch["labels"].astype(np.int64)
    weights = batch["loss_weights"].astype(np.float64)
    z2 = batch["z2"].astype(np.float64)
    mask = labels != IGNORE
    logp = log_softmax(logits, axis=-1)
    safe_labels = np.where(mask, labels, 0)
    ce_all = -np.take_along_axis(logp, safe_labels[..., None], axis=-1)[..., 0]
    ce_tok = ce_all[mask]
    w_tok = weights[mask]
    lab = labels[mask]

    specials, language, visual, action = vocab
    lang_lo = specials
    vis_lo = lang_lo + language
    act_lo = vis_lo + visual
    act_hi = act_lo + action
    is_language = (lab >= lang_lo) & (lab < vis_lo)
    is_visual = (lab >= vis_lo) & (lab < act_lo)
    is_action = ((lab >= act_lo) & (lab < act_hi)) | (lab == BOA) | (lab == EOA)

    def mean(sel):
        return float(np.mean(ce_tok[sel])) if np.any(sel) else 0.0

    ce = float(np.sum(w_tok * ce_tok) / np.sum(w_tok))
    latent_mse = float(np.mean((z2_hat - z2) ** 2))
    return {
        "ce": ce,
        "ce_language": mean(is_language),
        "ce_action": mean(is_action),
        "ce_vision": mean(is_visual),
        "latent_mse": latent_mse,
        "total": ce + lambda_latent * latent_mse,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", help="path to model.safetensors")
    ap.add_argument("--hf-dir", help="a Hugging Face model directory instead of --model")
    ap.add_argument("--vocab-map", help="with --hf-dir: the source vocabulary's ids mapped onto ours")
    ap.add_argument("--batch", required=True, help="batch file from `hyworld debug dump-batch`")
    ap.add_argument("--specials", type=int, required=True)
    ap.add_argument("--language", type=int, required=True)
    ap.add_argument("--visual", type=int, required=True)
    ap.add_argument("--action", type=int, required=True)
    ap.add_argument("--lambda-latent", type=float, required=True)
    args = ap.parse_args()

    vocab = (args.specials, args.language, args.visual, args.action)
    if args.hf_dir:
        cfg, weights = load_hf_dir(args.hf_dir, args.vocab_map, vocab)
    elif args.model:
        cfg, weights = load_model(args.model)
    else:
        sys.exit("give --model or --hf-dir")
    batch = load_batch(args.batch)
    if sum(vocab) != cfg["vocab_size"]:
        sys.exit(f"vocab layout {vocab} sums to {sum(vocab)}, model vocab_size is {cfg['vocab_size']}")
    input_ids = batch["input_ids"].astype(np.int64)
    q_positions = batch["q_positions"].astype(np.int64)
    logits, z2_hat = forward(cfg, weights, input_ids, q_positions)
    print(json.dumps(losses(logits, z2_hat, batch, vocab, args.lambda_latent)))


if __name__ == "__main__":
    main()
