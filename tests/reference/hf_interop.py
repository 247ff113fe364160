#!/usr/bin/env python3
"""The Hugging Face side of tests/hf.rs, written with HF's own Python packages.

    hf_interop.py tokenizer --out tokenizer.json --vocab-size N
        trains a byte-level BPE (the `tokenizers` package) on driving phrases; prints its size.
    hf_interop.py make --out DIR --hidden 64 --layers 2 --heads 4 --kv 2 --inter 176 \
        --latent-dim 256 --latent-hidden 128 --specials 16 --language L --visual 64 --action 256 \
        --extra 37 --seed 1
        an HF Llama directory: config.json from transformers.LlamaConfig.save_pretrained, random
        weights in three shards (f32, bf16 and f16 tensors) with model.safetensors.index.json,
        the latent query/head under our names, and vocab_map.json for a source vocabulary that
        is bigger than ours (`extra` unused ids first) and ordered [junk | visual | language |
        action | specials].
    hf_interop.py check-export --dir EXPORT --model CKPT/model.safetensors [--tokenizer T]
        reads an export back with transformers.AutoConfig and the safetensors package and
        requires every tensor to equal the checkpoint's bit for bit; prints one JSON line.
"""

import argparse
import json
import os
import sys

import numpy as np

PHRASES = [
    "go left", "go straight", "go right", "unknown", "turn left at the junction",
    "keep the lane and follow the car ahead", "stop for the parked car", "a curve to the right",
    "oncoming traffic on a two lane road", "slow down before the intersection",
]


def cmd_tokenizer(args):
    from tokenizers import Tokenizer, models, pre_tokenizers, decoders, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=args.vocab_size, initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False
    )
    tok.train_from_iterator(PHRASES * 20, trainer=trainer)
    tok.save(args.out)
    print(json.dumps({"vocab_size": tok.get_vocab_size(with_added_tokens=True)}))


def to_bf16_bits(x):
    """Round-to-nearest-even f32 -> bf16 bit patterns, and the f32 values they stand for."""
    u = np.ascontiguousarray(x, dtype=np.float32).view(np.uint32).astype(np.uint64)
    bits = ((u + 0x7FFF + ((u >> 16) & 1)) >> 16).astype(np.uint16)
    return bits, (bits.astype(np.uint32) << 16).view(np.float32)


def write_safetensors(path, tensors):
    """tensors: {name: (dtype string, shape, raw bytes)}; the safetensors layout by hand."""
    header, offset, blobs = {"__metadata__": {"format": "pt"}}, 0, []
    for name in sorted(tensors):
        dtype, shape, raw = tensors[name]
        header[name] = {"dtype": dtype, "shape": list(shape), "data_offsets": [offset, offset + len(raw)]}
        offset += len(raw)
        blobs.append(raw)
    text = json.dumps(header).encode()
    text += b" " * ((8 - len(text) % 8) % 8)
    with open(path, "wb") as f:
        f.write(len(text).to_bytes(8, "little"))
        f.write(text)
        for b in blobs:
            f.write(b)


def cmd_make(args):
    from transformers import LlamaConfig

    rng = np.random.default_rng(args.seed)
    ours = args.specials + args.language + args.visual + args.action
    source = args.extra + ours
    d, hd = args.hidden, args.hidden // args.heads
    os.makedirs(args.out, exist_ok=True)
    LlamaConfig(
        hidden_size=d, num_hidden_layers=args.layers, num_attention_heads=args.heads,
        num_key_value_heads=args.kv, intermediate_size=args.inter, vocab_size=source,
        rms_norm_eps=1e-5, rope_theta=10000.0, max_position_embeddings=256, tie_word_embeddings=False,
    ).save_pretrained(args.out)

    def normal(*shape, std=0.3):
        return (rng.standard_normal(shape) * std).astype(np.float32)

    weights = {"model.embed_tokens.weight": normal(source, d), "lm_head.weight": normal(source, d),
               "model.norm.weight": 1 + normal(d, std=0.1)}
    for i in range(args.layers):
        p = f"model.layers.{i}"
        weights[f"{p}.self_attn.q_proj.weight"] = normal(args.heads * hd, d)
        weights[f"{p}.self_attn.k_proj.weight"] = normal(args.kv * hd, d)
        weights[f"{p}.self_attn.v_proj.weight"] = normal(args.kv * hd, d)
        weights[f"{p}.self_attn.o_proj.weight"] = normal(d, args.heads * hd)
        weights[f"{p}.mlp.gate_proj.weight"] = normal(args.inter, d)
        weights[f"{p}.mlp.up_proj.weight"] = normal(args.inter, d)
        weights[f"{p}.mlp.down_proj.weight"] = normal(d, args.inter)
        weights[f"{p}.input_layernorm.weight"] = 1 + normal(d, std=0.1)
        weights[f"{p}.post_attention_layernorm.weight"] = 1 + normal(d, std=0.1)
    weights["latent_query"] = normal(d)
    weights["latent_head.fc1.weight"] = normal(args.latent_hidden, d)
    weights["latent_head.fc1.bias"] = normal(args.latent_hidden, std=0.1)
    weights["latent_head.fc2.weight"] = normal(args.latent_dim, args.latent_hidden)
    weights["latent_head.fc2.bias"] = normal(args.latent_dim, std=0.1)
    # Unused tensors a real checkpoint carries: never read.
    weights["model.rotary_emb.inv_freq"] = normal(hd // 2)

    # Layer 0 in bf16, layer 1 in f16, the rest f32; three shards.
    shards = [{}, {}, {}]
    for n, name in enumerate(sorted(weights)):
        x = weights[name]
        if ".layers.0." in name:
            bits, _ = to_bf16_bits(x)
            entry = ("BF16", x.shape, bits.tobytes())
        elif ".layers.1." in name:
            entry = ("F16", x.shape, x.astype(np.float16).tobytes())
        else:
            entry = ("F32", x.shape, x.tobytes())
        shards[n % 3][name] = entry
    weight_map = {}
    for i, shard in enumerate(shards):
        file = f"model-{i + 1:05}-of-00003.safetensors"
        write_safetensors(os.path.join(args.out, file), shard)
        weight_map.update({name: file for name in shard})
    with open(os.path.join(args.out, "model.safetensors.index.json"), "w") as f:
        json.dump({"metadata": {"total_size": 0}, "weight_map": weight_map}, f, indent=2)

    j = args.extra
    spans = [
        {"range": "visual", "source_start": j, "len": args.visual},
        {"range": "language", "source_start": j + args.visual, "len": args.language},
        {"range": "action", "source_start": j + args.visual + args.language, "len": args.action},
        {"range": "specials", "source_start": j + args.visual + args.language + args.action, "len": args.specials},
    ]
    with open(os.path.join(args.out, "vocab_map.json"), "w") as f:
        json.dump({"source_vocab_size": source, "spans": spans}, f, indent=2)
    print(json.dumps({"source_vocab_size": source, "tensors": len(weights)}))


def cmd_check_export(args):
    from safetensors.numpy import load_file
    from transformers import AutoConfig

    config = AutoConfig.from_pretrained(args.dir)
    ours = load_file(args.model)
    with open(os.path.join(args.dir, "model.safetensors.index.json")) as f:
        weight_map = json.load(f)["weight_map"]
    exported = {}
    for file in sorted(set(weight_map.values())):
        exported.update(load_file(os.path.join(args.dir, file)))
    problems = []
    if set(exported) != set(ours):
        problems.append(f"tensor names differ: only ours {sorted(set(ours) - set(exported))}, "
                        f"only exported {sorted(set(exported) - set(ours))}")
    for name in sorted(set(exported) & set(ours)):
        a, b = ours[name], exported[name]
        if a.shape != b.shape or a.dtype != b.dtype or a.tobytes() != b.tobytes():
            problems.append(f"{name}: {a.dtype}{a.shape} vs {b.dtype}{b.shape}, equal bits: {a.tobytes() == b.tobytes()}")
    for name, file in weight_map.items():
        if name not in exported:
            problems.append(f"index lists {name} in {file}, which lacks it")
    embed = ours["model.embed_tokens.weight"]
    checks = {
        "hidden_size": embed.shape[1], "vocab_size": embed.shape[0],
        "num_hidden_layers": sum(1 for n in ours if n.endswith(".input_layernorm.weight")),
    }
    for key, want in checks.items():
        if getattr(config, key) != want:
            problems.append(f"config.{key} is {getattr(config, key)}, the tensors say {want}")
    tokenizer_equal = None
    if args.tokenizer:
        path = os.path.join(args.dir, "tokenizer.json")
        tokenizer_equal = os.path.exists(path) and open(path, "rb").read() == open(args.tokenizer, "rb").read()
        if not tokenizer_equal:
            problems.append("tokenizer.json is missing or differs from the one the data used")
    print(json.dumps({"model_type": config.model_type, "architectures": config.architectures,
                      "tensors": len(exported), "files": len(set(weight_map.values())),
                      "tokenizer_equal": tokenizer_equal, "problems": problems}))
    sys.exit(1 if problems else 0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("tokenizer")
    t.add_argument("--out", required=True)
    t.add_argument("--vocab-size", type=int, required=True)
    m = sub.add_parser("make")
    m.add_argument("--out", required=True)
    for flag in ["hidden", "layers", "heads", "kv", "inter", "latent-dim", "latent-hidden", "specials", "language",
                 "visual", "action", "extra", "seed"]:
        m.add_argument(f"--{flag}", type=int, required=True)
    c = sub.add_parser("check-export")
    c.add_argument("--dir", required=True)
    c.add_argument("--model", required=True)
    c.add_argument("--tokenizer")
    args = ap.parse_args()
    {"tokenizer": cmd_tokenizer, "make": cmd_make, "check-export": cmd_check_export}[args.cmd](args)


if __name__ == "__main__":
    main()
