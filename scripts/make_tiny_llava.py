#!/usr/bin/env python3
"""Writes a tiny random-weight LLaVA-style model pair for the llama.cpp backend's vision tests.

No vision-language weights can be downloaded here, so the tests use a model whose *structure* is real and
whose weights are random (seeded, so the files are byte-for-byte reproducible with the pinned gguf/numpy):

  tiny-llava-text.gguf        llama architecture, 2 layers, width 64, with the real 49,152-token vocabulary,
                              merges and ChatML template copied from SmolLM2-135M-Instruct
  tiny-llava-text-notemplate.gguf   the same model without `tokenizer.chat_template` (tests the override)
  tiny-llava-mmproj.gguf      a CLIP vision tower (32x32 images, 8x8 patches, 2 layers, width 32) with the
                              LLaVA-1.5 `mlp` projector (mm.0 -> GELU -> mm.2) to width 64
  unknown-arch.gguf           a valid GGUF whose architecture llama.cpp does not know (a typed-error test)

Key and tensor names follow llama.cpp's `tools/mtmd/clip-impl.h` and `src/llama-arch.cpp`.

The text model's output head is built so that generation terminates: one residual dimension is a large
constant in every token embedding, so after the final RMSNorm it is ~sqrt(width) at every position, and the
output row of each token carries a per-token weight on that dimension. That acts as a per-token bias: the
structural tokens `"`, `]`, `<` and `<|im_end|>` are favoured, so schema-guided strings, arrays and point
labels close after a few tokens. Everything else is random.

Usage: make_tiny_llava.py SMOLLM2_GGUF OUT_DIR [--seed N]
"""

import argparse
import sys
from pathlib import Path

import numpy as np
import gguf

TEXT_WIDTH = 64
TEXT_LAYERS = 2
TEXT_HEADS = 4
TEXT_FF = 128
VISION_WIDTH = 32
VISION_LAYERS = 2
VISION_HEADS = 2
VISION_FF = 48
IMAGE_SIZE = 32
PATCH_SIZE = 8
PROJ_HIDDEN = 64

# token text -> bias weight on the constant dimension (logit ~ 8 * weight)
FAVOURED = {'"': 6.0, "]": 5.0, "<": 4.0, "<|im_end|>": 7.0}
CONSTANT = 20.0


def copy_tokenizer(reader: gguf.GGUFReader, writer: gguf.GGUFWriter, with_template: bool) -> list:
    """Copies every `tokenizer.*` key; returns the token list."""
    tokens = None
    for key, field in reader.fields.items():
        if not key.startswith("tokenizer."):
            continue
        if key == "tokenizer.chat_template" and not with_template:
            continue
        value = field.contents()
        vtype = field.types[0]
        if vtype == gguf.GGUFValueType.ARRAY:
            writer.add_key_value(key, value, vtype, sub_type=field.types[1])
        else:
            writer.add_key_value(key, value, vtype)
        if key == "tokenizer.ggml.tokens":
            tokens = value
    if tokens is None:
        sys.exit("the source GGUF has no tokenizer.ggml.tokens")
    return tokens


def normal(rng: np.random.Generator, *shape: int, scale: float = 0.02) -> np.ndarray:
    return (rng.standard_normal(shape) * scale).astype(np.float32)


def write_text_model(source: Path, out: Path, seed: int, with_template: bool) -> None:
    reader = gguf.GGUFReader(str(source))
    rng = np.random.default_rng(seed)
    writer = gguf.GGUFWriter(str(out), "llama")
    writer.add_name("tiny-llava-random")
    writer.add_context_length(2048)
    writer.add_embedding_length(TEXT_WIDTH)
    writer.add_block_count(TEXT_LAYERS)
    writer.add_feed_forward_length(TEXT_FF)
    writer.add_head_count(TEXT_HEADS)
    writer.add_head_count_kv(TEXT_HEADS)
    writer.add_layer_norm_rms_eps(1e-5)
    writer.add_rope_freq_base(10000.0)
    writer.add_rope_dimension_count(TEXT_WIDTH // TEXT_HEADS)
    writer.add_file_type(gguf.LlamaFileType.ALL_F32)
    tokens = copy_tokenizer(reader, writer, with_template)
    n_vocab = len(tokens)

    embd = normal(rng, n_vocab, TEXT_WIDTH, scale=0.5)
    embd[:, 0] = CONSTANT
    writer.add_tensor("token_embd.weight", embd)
    for il in range(TEXT_LAYERS):
        p = f"blk.{il}"
        writer.add_tensor(f"{p}.attn_norm.weight", np.ones(TEXT_WIDTH, dtype=np.float32))
        writer.add_tensor(f"{p}.attn_q.weight", normal(rng, TEXT_WIDTH, TEXT_WIDTH))
        writer.add_tensor(f"{p}.attn_k.weight", normal(rng, TEXT_WIDTH, TEXT_WIDTH))
        writer.add_tensor(f"{p}.attn_v.weight", normal(rng, TEXT_WIDTH, TEXT_WIDTH))
        writer.add_tensor(f"{p}.attn_output.weight", normal(rng, TEXT_WIDTH, TEXT_WIDTH))
        writer.add_tensor(f"{p}.ffn_norm.weight", np.ones(TEXT_WIDTH, dtype=np.float32))
        writer.add_tensor(f"{p}.ffn_gate.weight", normal(rng, TEXT_FF, TEXT_WIDTH))
        writer.add_tensor(f"{p}.ffn_up.weight", normal(rng, TEXT_FF, TEXT_WIDTH))
        writer.add_tensor(f"{p}.ffn_down.weight", normal(rng, TEXT_WIDTH, TEXT_FF))
    writer.add_tensor("output_norm.weight", np.ones(TEXT_WIDTH, dtype=np.float32))
    head = normal(rng, n_vocab, TEXT_WIDTH, scale=0.5)
    head[:, 0] = normal(rng, n_vocab, scale=0.3)
    index = {t: i for i, t in enumerate(tokens)}
    for text, weight in FAVOURED.items():
        if text not in index:
            sys.exit(f"token {text!r} is not in the vocabulary")
        head[index[text], 0] = weight
    writer.add_tensor("output.weight", head)

    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()


def write_projector(out: Path, seed: int) -> None:
    rng = np.random.default_rng(seed + 1)
    writer = gguf.GGUFWriter(str(out), "clip")
    writer.add_name("tiny-llava-random-mmproj")
    writer.add_bool("clip.has_vision_encoder", True)
    writer.add_bool("clip.has_text_encoder", False)
    writer.add_bool("clip.has_llava_projector", True)
    writer.add_string("clip.projector_type", "mlp")
    writer.add_uint32("clip.vision.image_size", IMAGE_SIZE)
    writer.add_uint32("clip.vision.patch_size", PATCH_SIZE)
    writer.add_uint32("clip.vision.embedding_length", VISION_WIDTH)
    writer.add_uint32("clip.vision.feed_forward_length", VISION_FF)
    writer.add_uint32("clip.vision.block_count", VISION_LAYERS)
    writer.add_uint32("clip.vision.projection_dim", TEXT_WIDTH)
    writer.add_uint32("clip.vision.attention.head_count", VISION_HEADS)
    writer.add_float32("clip.vision.attention.layer_norm_epsilon", 1e-5)
    writer.add_array("clip.vision.image_mean", [0.48145466, 0.4578275, 0.40821073])
    writer.add_array("clip.vision.image_std", [0.26862954, 0.26130258, 0.27577711])
    writer.add_bool("clip.use_gelu", False)
    writer.add_file_type(gguf.LlamaFileType.ALL_F32)

    n_patches = (IMAGE_SIZE // PATCH_SIZE) ** 2
    writer.add_tensor("v.patch_embd.weight", normal(rng, VISION_WIDTH, 3, PATCH_SIZE, PATCH_SIZE))
    writer.add_tensor("v.class_embd", normal(rng, VISION_WIDTH))
    writer.add_tensor("v.position_embd.weight", normal(rng, n_patches + 1, VISION_WIDTH))
    writer.add_tensor("v.pre_ln.weight", np.ones(VISION_WIDTH, dtype=np.float32))
    writer.add_tensor("v.pre_ln.bias", np.zeros(VISION_WIDTH, dtype=np.float32))
    for il in range(VISION_LAYERS):
        p = f"v.blk.{il}"
        for name in ("attn_q", "attn_k", "attn_v", "attn_out"):
            writer.add_tensor(f"{p}.{name}.weight", normal(rng, VISION_WIDTH, VISION_WIDTH))
            writer.add_tensor(f"{p}.{name}.bias", np.zeros(VISION_WIDTH, dtype=np.float32))
        for name in ("ln1", "ln2"):
            writer.add_tensor(f"{p}.{name}.weight", np.ones(VISION_WIDTH, dtype=np.float32))
            writer.add_tensor(f"{p}.{name}.bias", np.zeros(VISION_WIDTH, dtype=np.float32))
        writer.add_tensor(f"{p}.ffn_up.weight", normal(rng, VISION_FF, VISION_WIDTH))
        writer.add_tensor(f"{p}.ffn_up.bias", np.zeros(VISION_FF, dtype=np.float32))
        writer.add_tensor(f"{p}.ffn_down.weight", normal(rng, VISION_WIDTH, VISION_FF))
        writer.add_tensor(f"{p}.ffn_down.bias", np.zeros(VISION_WIDTH, dtype=np.float32))
    writer.add_tensor("mm.0.weight", normal(rng, PROJ_HIDDEN, VISION_WIDTH))
    writer.add_tensor("mm.0.bias", np.zeros(PROJ_HIDDEN, dtype=np.float32))
    writer.add_tensor("mm.2.weight", normal(rng, TEXT_WIDTH, PROJ_HIDDEN))
    writer.add_tensor("mm.2.bias", np.zeros(TEXT_WIDTH, dtype=np.float32))

    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()


def write_unknown_arch(out: Path) -> None:
    writer = gguf.GGUFWriter(str(out), "ambres-unknown-arch")
    writer.add_name("not a model llama.cpp knows")
    writer.add_tensor("token_embd.weight", np.zeros((4, 4), dtype=np.float32))
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("smollm2", type=Path, help="SmolLM2-135M-Instruct GGUF (the vocabulary source)")
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--seed", type=int, default=20251214)
    args = parser.parse_args()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    write_text_model(args.smollm2, args.out_dir / "tiny-llava-text.gguf", args.seed, True)
    write_text_model(args.smollm2, args.out_dir / "tiny-llava-text-notemplate.gguf", args.seed, False)
    write_projector(args.out_dir / "tiny-llava-mmproj.gguf", args.seed)
    write_unknown_arch(args.out_dir / "unknown-arch.gguf")


if __name__ == "__main__":
    main()
