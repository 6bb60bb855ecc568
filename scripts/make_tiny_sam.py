#!/usr/bin/env python3
"""Writes a tiny random-weight SAM checkpoint in the official key naming, for the candle backend's SAM tests.

No SAM weights can be downloaded here, so the tests use a checkpoint whose *structure* and key names are those
of `segment_anything`'s `Sam` state dict (`image_encoder.*` ViT with windowed and global attention and
relative positions, `prompt_encoder.*`, `mask_decoder.*` with its two-way transformer) and whose sizes are
small and weights random (seeded, so the file is byte-for-byte reproducible with the pinned numpy):

  tiny-sam-vit.safetensors   ViT encoder: 256x256 input (16x16 patches of 16 px), width 16, 2 blocks (block 1
                             global, block 0 in 14x14 windows), 2 heads; neck and prompt width 32; mask decoder
                             width 32 with SAM's fixed two-layer two-way transformer (8 heads, MLP 2048),
                             3 multimask outputs, IoU head 3 layers of 32

A real checkpoint (SAM ViT-B: 1024 input, width 768, 12 blocks, global 2/5/8/11, prompt width 256) has the same
keys with other shapes; the loader reads every size from the shapes.

Usage: make_tiny_sam.py OUT_DIR [--seed N]
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_tiny_llava import write_safetensors  # noqa: E402

IMAGE = 256
PATCH = 16
WIDTH = 16
DEPTH = 2
HEADS = 2
GLOBAL = (1,)
WINDOW = 14
PROMPT = 32
MASK_IN = 16
DECODER_MLP = 2048
IOU_HIDDEN = 32


def tensors(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    t = {}

    def normal(*shape, scale=0.1):
        return (rng.standard_normal(shape) * scale).astype(np.float32)

    def linear(name, n_in, n_out, bias=True):
        t[f"{name}.weight"] = normal(n_out, n_in, scale=1.0 / np.sqrt(n_in))
        if bias:
            t[f"{name}.bias"] = normal(n_out, scale=0.02)

    def norm(name, n):
        t[f"{name}.weight"] = (1.0 + normal(n, scale=0.05)).astype(np.float32)
        t[f"{name}.bias"] = normal(n, scale=0.02)

    grid = IMAGE // PATCH
    e = "image_encoder"
    t[f"{e}.patch_embed.proj.weight"] = normal(WIDTH, 3, PATCH, PATCH, scale=1.0 / np.sqrt(3 * PATCH * PATCH))
    t[f"{e}.patch_embed.proj.bias"] = normal(WIDTH, scale=0.02)
    t[f"{e}.pos_embed"] = normal(1, grid, grid, WIDTH, scale=0.02)
    head = WIDTH // HEADS
    for i in range(DEPTH):
        b = f"{e}.blocks.{i}"
        norm(f"{b}.norm1", WIDTH)
        linear(f"{b}.attn.qkv", WIDTH, 3 * WIDTH)
        linear(f"{b}.attn.proj", WIDTH, WIDTH)
        size = grid if i in GLOBAL else WINDOW
        t[f"{b}.attn.rel_pos_h"] = normal(2 * size - 1, head, scale=0.02)
        t[f"{b}.attn.rel_pos_w"] = normal(2 * size - 1, head, scale=0.02)
        norm(f"{b}.norm2", WIDTH)
        linear(f"{b}.mlp.lin1", WIDTH, 4 * WIDTH)
        linear(f"{b}.mlp.lin2", 4 * WIDTH, WIDTH)
    t[f"{e}.neck.0.weight"] = normal(PROMPT, WIDTH, 1, 1, scale=1.0 / np.sqrt(WIDTH))
    norm(f"{e}.neck.1", PROMPT)
    t[f"{e}.neck.2.weight"] = normal(PROMPT, PROMPT, 3, 3, scale=1.0 / np.sqrt(9 * PROMPT))
    norm(f"{e}.neck.3", PROMPT)

    p = "prompt_encoder"
    t[f"{p}.pe_layer.positional_encoding_gaussian_matrix"] = normal(2, PROMPT // 2, scale=1.0)
    for i in range(4):
        t[f"{p}.point_embeddings.{i}.weight"] = normal(1, PROMPT, scale=0.5)
    t[f"{p}.not_a_point_embed.weight"] = normal(1, PROMPT, scale=0.5)
    t[f"{p}.no_mask_embed.weight"] = normal(1, PROMPT, scale=0.5)
    t[f"{p}.mask_downscaling.0.weight"] = normal(MASK_IN // 4, 1, 2, 2, scale=0.5)
    t[f"{p}.mask_downscaling.0.bias"] = normal(MASK_IN // 4, scale=0.02)
    norm(f"{p}.mask_downscaling.1", MASK_IN // 4)
    t[f"{p}.mask_downscaling.3.weight"] = normal(MASK_IN, MASK_IN // 4, 2, 2, scale=0.25)
    t[f"{p}.mask_downscaling.3.bias"] = normal(MASK_IN, scale=0.02)
    norm(f"{p}.mask_downscaling.4", MASK_IN)
    t[f"{p}.mask_downscaling.6.weight"] = normal(PROMPT, MASK_IN, 1, 1, scale=0.25)
    t[f"{p}.mask_downscaling.6.bias"] = normal(PROMPT, scale=0.02)

    d = "mask_decoder"

    def attention(name, downsample):
        inner = PROMPT // downsample
        linear(f"{name}.q_proj", PROMPT, inner)
        linear(f"{name}.k_proj", PROMPT, inner)
        linear(f"{name}.v_proj", PROMPT, inner)
        linear(f"{name}.out_proj", inner, PROMPT)

    for i in range(2):
        l = f"{d}.transformer.layers.{i}"
        attention(f"{l}.self_attn", 1)
        norm(f"{l}.norm1", PROMPT)
        attention(f"{l}.cross_attn_token_to_image", 2)
        norm(f"{l}.norm2", PROMPT)
        linear(f"{l}.mlp.lin1", PROMPT, DECODER_MLP)
        linear(f"{l}.mlp.lin2", DECODER_MLP, PROMPT)
        norm(f"{l}.norm3", PROMPT)
        norm(f"{l}.norm4", PROMPT)
        attention(f"{l}.cross_attn_image_to_token", 2)
    attention(f"{d}.transformer.final_attn_token_to_image", 2)
    norm(f"{d}.transformer.norm_final_attn", PROMPT)
    t[f"{d}.iou_token.weight"] = normal(1, PROMPT, scale=0.5)
    t[f"{d}.mask_tokens.weight"] = normal(4, PROMPT, scale=0.5)
    # ConvTranspose2d weights are [in, out, k, k].
    t[f"{d}.output_upscaling.0.weight"] = normal(PROMPT, PROMPT // 4, 2, 2, scale=1.0 / np.sqrt(PROMPT))
    t[f"{d}.output_upscaling.0.bias"] = normal(PROMPT // 4, scale=0.02)
    norm(f"{d}.output_upscaling.1", PROMPT // 4)
    t[f"{d}.output_upscaling.3.weight"] = normal(PROMPT // 4, PROMPT // 8, 2, 2, scale=1.0 / np.sqrt(PROMPT // 4))
    t[f"{d}.output_upscaling.3.bias"] = normal(PROMPT // 8, scale=0.02)
    for m in range(4):
        for i, (n_in, n_out) in enumerate([(PROMPT, PROMPT), (PROMPT, PROMPT), (PROMPT, PROMPT // 8)]):
            linear(f"{d}.output_hypernetworks_mlps.{m}.layers.{i}", n_in, n_out)
    for i, (n_in, n_out) in enumerate([(PROMPT, IOU_HIDDEN), (IOU_HIDDEN, IOU_HIDDEN), (IOU_HIDDEN, 4)]):
        linear(f"{d}.iou_prediction_head.layers.{i}", n_in, n_out)
    return t


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--seed", type=int, default=20251216)
    args = parser.parse_args()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    write_safetensors(args.out_dir / "tiny-sam-vit.safetensors", tensors(args.seed))


if __name__ == "__main__":
    main()
