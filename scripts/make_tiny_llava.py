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
  tiny-llava-hf/              the same numbers as a Hugging Face `LlavaForConditionalGeneration` folder in the
                              llava-hf naming (for the candle backend): config.json, model.safetensors,
                              tokenizer.json (the same vocabulary plus an added `<image>` token),
                              tokenizer_config.json (the same chat template), preprocessor_config.json
                              (CLIPImageProcessor: shortest edge 32, bicubic, centre crop 32x32, CLIP mean/std)
  preprocess-input.png        a seeded 45x37 random RGB image (not square: exercises resize and crop)
  preprocess-expected.safetensors   its `pixel_values` [1, 3, 32, 32] as the reference preprocessing computes
                              them (PIL bicubic resize of the shortest edge, centre crop, rescale, normalize, the
                              steps of transformers' CLIPImageProcessor), and `bilinear_256x210` [210, 256, 3]:
                              PIL's bilinear resize to 256x210 (SAM's ResizeLongestSide for a 256 input)

Key and tensor names follow llama.cpp's `tools/mtmd/clip-impl.h` and `src/llama-arch.cpp`. The safetensors
copy renames them to llava-hf's and undoes llama.cpp's rotary permutation of the query and key rows, as
`convert_hf_to_gguf.py` applies it. The `<image>` token is one extra row (id 49152) of the embedding and the output
head; its head row carries a large negative bias, so it is never a greedy choice. The vision tower has two
layers and `vision_feature_layer: -2`, which is what llama.cpp's llava graph evaluates for this mmproj (all
layers but the last).

The text model's output head is built so that generation terminates: one residual dimension is a large
constant in every token embedding, so after the final RMSNorm it is ~sqrt(width) at every position, and the
output row of each token carries a per-token weight on that dimension. That acts as a per-token bias: the
structural tokens `"`, `]`, `<` and `<|im_end|>` are favoured, so schema-guided strings, arrays and point
labels close after a few tokens. Everything else is random.

Usage: make_tiny_llava.py SMOLLM2_GGUF OUT_DIR [--seed N]
"""

import argparse
import json
import struct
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


def text_tensors(tokens: list, seed: int) -> list:
    """The text model's tensors as (GGUF name, array), in file order."""
    rng = np.random.default_rng(seed)
    n_vocab = len(tokens)
    out = []
    embd = normal(rng, n_vocab, TEXT_WIDTH, scale=0.5)
    embd[:, 0] = CONSTANT
    out.append(("token_embd.weight", embd))
    for il in range(TEXT_LAYERS):
        p = f"blk.{il}"
        out.append((f"{p}.attn_norm.weight", np.ones(TEXT_WIDTH, dtype=np.float32)))
        out.append((f"{p}.attn_q.weight", normal(rng, TEXT_WIDTH, TEXT_WIDTH)))
        out.append((f"{p}.attn_k.weight", normal(rng, TEXT_WIDTH, TEXT_WIDTH)))
        out.append((f"{p}.attn_v.weight", normal(rng, TEXT_WIDTH, TEXT_WIDTH)))
        out.append((f"{p}.attn_output.weight", normal(rng, TEXT_WIDTH, TEXT_WIDTH)))
        out.append((f"{p}.ffn_norm.weight", np.ones(TEXT_WIDTH, dtype=np.float32)))
        out.append((f"{p}.ffn_gate.weight", normal(rng, TEXT_FF, TEXT_WIDTH)))
        out.append((f"{p}.ffn_up.weight", normal(rng, TEXT_FF, TEXT_WIDTH)))
        out.append((f"{p}.ffn_down.weight", normal(rng, TEXT_WIDTH, TEXT_FF)))
    out.append(("output_norm.weight", np.ones(TEXT_WIDTH, dtype=np.float32)))
    head = normal(rng, n_vocab, TEXT_WIDTH, scale=0.5)
    head[:, 0] = normal(rng, n_vocab, scale=0.3)
    index = {t: i for i, t in enumerate(tokens)}
    for text, weight in FAVOURED.items():
        if text not in index:
            sys.exit(f"token {text!r} is not in the vocabulary")
        head[index[text], 0] = weight
    out.append(("output.weight", head))
    return out


def token_list(reader: gguf.GGUFReader) -> list:
    return reader.fields["tokenizer.ggml.tokens"].contents()


def write_text_model(source: Path, out: Path, seed: int, with_template: bool) -> None:
    reader = gguf.GGUFReader(str(source))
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
    for name, array in text_tensors(tokens, seed):
        writer.add_tensor(name, array)

    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()


def vision_tensors(seed: int) -> list:
    """The mmproj's tensors as (GGUF name, array), in file order."""
    rng = np.random.default_rng(seed + 1)
    out = []
    n_patches = (IMAGE_SIZE // PATCH_SIZE) ** 2
    out.append(("v.patch_embd.weight", normal(rng, VISION_WIDTH, 3, PATCH_SIZE, PATCH_SIZE)))
    out.append(("v.class_embd", normal(rng, VISION_WIDTH)))
    out.append(("v.position_embd.weight", normal(rng, n_patches + 1, VISION_WIDTH)))
    out.append(("v.pre_ln.weight", np.ones(VISION_WIDTH, dtype=np.float32)))
    out.append(("v.pre_ln.bias", np.zeros(VISION_WIDTH, dtype=np.float32)))
    for il in range(VISION_LAYERS):
        p = f"v.blk.{il}"
        for name in ("attn_q", "attn_k", "attn_v", "attn_out"):
            out.append((f"{p}.{name}.weight", normal(rng, VISION_WIDTH, VISION_WIDTH)))
            out.append((f"{p}.{name}.bias", np.zeros(VISION_WIDTH, dtype=np.float32)))
        for name in ("ln1", "ln2"):
            out.append((f"{p}.{name}.weight", np.ones(VISION_WIDTH, dtype=np.float32)))
            out.append((f"{p}.{name}.bias", np.zeros(VISION_WIDTH, dtype=np.float32)))
        out.append((f"{p}.ffn_up.weight", normal(rng, VISION_FF, VISION_WIDTH)))
        out.append((f"{p}.ffn_up.bias", np.zeros(VISION_FF, dtype=np.float32)))
        out.append((f"{p}.ffn_down.weight", normal(rng, VISION_WIDTH, VISION_FF)))
        out.append((f"{p}.ffn_down.bias", np.zeros(VISION_WIDTH, dtype=np.float32)))
    out.append(("mm.0.weight", normal(rng, PROJ_HIDDEN, VISION_WIDTH)))
    out.append(("mm.0.bias", np.zeros(PROJ_HIDDEN, dtype=np.float32)))
    out.append(("mm.2.weight", normal(rng, TEXT_WIDTH, PROJ_HIDDEN)))
    out.append(("mm.2.bias", np.zeros(TEXT_WIDTH, dtype=np.float32)))

    return out


def write_projector(out: Path, seed: int) -> None:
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

    for name, array in vision_tensors(seed):
        writer.add_tensor(name, array)

    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()


IMAGE_TOKEN = "<image>"
CLIP_MEAN = [0.48145466, 0.4578275, 0.40821073]
CLIP_STD = [0.26862954, 0.26130258, 0.27577711]
PREPROCESS_INPUT_SIZE = (45, 37)  # width, height


def write_safetensors(path: Path, tensors: dict) -> None:
    """A safetensors file (F32 only), tensors in name order, so the bytes are reproducible."""
    header = {}
    blobs = []
    offset = 0
    for name in sorted(tensors):
        array = np.ascontiguousarray(tensors[name], dtype="<f4")
        data = array.tobytes()
        header[name] = {"dtype": "F32", "shape": list(array.shape), "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    text = json.dumps(header, separators=(",", ":"), sort_keys=True).encode()
    text += b" " * (-len(text) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for data in blobs:
            f.write(data)


def unpermute(w: np.ndarray, n_head: int) -> np.ndarray:
    """Undoes convert_hf_to_gguf.py's rotary permutation of query/key rows (GGUF order -> Hugging Face)."""
    rows = w.shape[0]
    return w.reshape(n_head, rows // n_head // 2, 2, *w.shape[1:]).swapaxes(1, 2).reshape(w.shape)


def hf_tokenizer(reader: gguf.GGUFReader) -> dict:
    """tokenizer.json for the GGUF's byte-level BPE vocabulary (SmolLM2's `smollm` pre-tokenizer) plus `<image>`."""
    tokens = token_list(reader)
    merges = reader.fields["tokenizer.ggml.merges"].contents()
    types = reader.fields["tokenizer.ggml.token_type"].contents()
    vocab = {}
    added = []
    for i, (token, kind) in enumerate(zip(tokens, types)):
        if kind in (3, 4):  # control, user-defined
            added.append({"id": i, "content": token, "single_word": False, "lstrip": False, "rstrip": False,
                          "normalized": False, "special": kind == 3})
        vocab.setdefault(token, i)
    image_id = len(tokens)
    vocab[IMAGE_TOKEN] = image_id
    added.append({"id": image_id, "content": IMAGE_TOKEN, "single_word": False, "lstrip": False, "rstrip": False,
                  "normalized": False, "special": True})
    split = r"'s|'t|'re|'ve|'m|'ll|'d| ?\p{L}+| ?\p{N}+| ?[^\s\p{L}\p{N}]+|\s+(?!\S)|\s+"
    return {
        "version": "1.0",
        "truncation": None,
        "padding": None,
        "added_tokens": added,
        "normalizer": None,
        "pre_tokenizer": {"type": "Sequence", "pretokenizers": [
            {"type": "Digits", "individual_digits": True},
            {"type": "Split", "pattern": {"Regex": split}, "behavior": "Isolated", "invert": False},
            {"type": "ByteLevel", "add_prefix_space": False, "trim_offsets": True, "use_regex": False},
        ]},
        "post_processor": None,
        "decoder": {"type": "ByteLevel", "add_prefix_space": True, "trim_offsets": True, "use_regex": True},
        "model": {"type": "BPE", "dropout": None, "unk_token": None, "continuing_subword_prefix": None,
                  "end_of_word_suffix": None, "fuse_unk": False, "byte_fallback": False, "ignore_merges": False,
                  "vocab": vocab, "merges": merges},
    }


def write_llava_hf(source: Path, out: Path, seed: int) -> None:
    """The text model and the mmproj, same numbers, as a llava-hf `LlavaForConditionalGeneration` folder."""
    reader = gguf.GGUFReader(str(source))
    tokens = token_list(reader)
    n_vocab = len(tokens) + 1
    text = dict(text_tensors(tokens, seed))
    vision = dict(vision_tensors(seed))
    rng = np.random.default_rng(seed + 2)
    image_embd = normal(rng, 1, TEXT_WIDTH, scale=0.5)
    image_embd[0, 0] = CONSTANT
    image_head = normal(rng, 1, TEXT_WIDTH, scale=0.5)
    image_head[0, 0] = -10.0

    t = {}
    lm = "language_model"
    t[f"{lm}.model.embed_tokens.weight"] = np.concatenate([text["token_embd.weight"], image_embd])
    t[f"{lm}.lm_head.weight"] = np.concatenate([text["output.weight"], image_head])
    t[f"{lm}.model.norm.weight"] = text["output_norm.weight"]
    for il in range(TEXT_LAYERS):
        g, h = f"blk.{il}", f"{lm}.model.layers.{il}"
        t[f"{h}.input_layernorm.weight"] = text[f"{g}.attn_norm.weight"]
        t[f"{h}.self_attn.q_proj.weight"] = unpermute(text[f"{g}.attn_q.weight"], TEXT_HEADS)
        t[f"{h}.self_attn.k_proj.weight"] = unpermute(text[f"{g}.attn_k.weight"], TEXT_HEADS)
        t[f"{h}.self_attn.v_proj.weight"] = text[f"{g}.attn_v.weight"]
        t[f"{h}.self_attn.o_proj.weight"] = text[f"{g}.attn_output.weight"]
        t[f"{h}.post_attention_layernorm.weight"] = text[f"{g}.ffn_norm.weight"]
        t[f"{h}.mlp.gate_proj.weight"] = text[f"{g}.ffn_gate.weight"]
        t[f"{h}.mlp.up_proj.weight"] = text[f"{g}.ffn_up.weight"]
        t[f"{h}.mlp.down_proj.weight"] = text[f"{g}.ffn_down.weight"]
    vm = "vision_tower.vision_model"
    t[f"{vm}.embeddings.patch_embedding.weight"] = vision["v.patch_embd.weight"]
    t[f"{vm}.embeddings.class_embedding"] = vision["v.class_embd"]
    t[f"{vm}.embeddings.position_embedding.weight"] = vision["v.position_embd.weight"]
    t[f"{vm}.pre_layrnorm.weight"] = vision["v.pre_ln.weight"]
    t[f"{vm}.pre_layrnorm.bias"] = vision["v.pre_ln.bias"]
    t[f"{vm}.post_layernorm.weight"] = np.ones(VISION_WIDTH, dtype=np.float32)
    t[f"{vm}.post_layernorm.bias"] = np.zeros(VISION_WIDTH, dtype=np.float32)
    names = {"attn_q": "self_attn.q_proj", "attn_k": "self_attn.k_proj", "attn_v": "self_attn.v_proj",
             "attn_out": "self_attn.out_proj", "ln1": "layer_norm1", "ln2": "layer_norm2",
             "ffn_up": "mlp.fc1", "ffn_down": "mlp.fc2"}
    for il in range(VISION_LAYERS):
        for g, h in names.items():
            for kind in ("weight", "bias"):
                t[f"{vm}.encoder.layers.{il}.{h}.{kind}"] = vision[f"v.blk.{il}.{g}.{kind}"]
    for g, h in (("mm.0", "linear_1"), ("mm.2", "linear_2")):
        for kind in ("weight", "bias"):
            t[f"multi_modal_projector.{h}.{kind}"] = vision[f"{g}.{kind}"]

    out.mkdir(parents=True, exist_ok=True)
    write_safetensors(out / "model.safetensors", t)
    field = lambda key: reader.fields[key].contents()
    bos, eos = int(field("tokenizer.ggml.bos_token_id")), int(field("tokenizer.ggml.eos_token_id"))
    config = {
        "architectures": ["LlavaForConditionalGeneration"],
        "model_type": "llava",
        "image_token_index": len(tokens),
        "projector_hidden_act": "gelu",
        "vision_feature_layer": -2,
        "vision_feature_select_strategy": "default",
        "tie_word_embeddings": False,
        "torch_dtype": "float32",
        "text_config": {
            "model_type": "llama", "hidden_size": TEXT_WIDTH, "intermediate_size": TEXT_FF,
            "num_hidden_layers": TEXT_LAYERS, "num_attention_heads": TEXT_HEADS,
            "num_key_value_heads": TEXT_HEADS, "rms_norm_eps": 1e-5, "rope_theta": 10000.0,
            "max_position_embeddings": 2048, "vocab_size": n_vocab, "tie_word_embeddings": False,
            "bos_token_id": bos, "eos_token_id": eos,
        },
        "vision_config": {
            "model_type": "clip_vision_model", "hidden_size": VISION_WIDTH, "intermediate_size": VISION_FF,
            "num_hidden_layers": VISION_LAYERS, "num_attention_heads": VISION_HEADS, "image_size": IMAGE_SIZE,
            "patch_size": PATCH_SIZE, "hidden_act": "quick_gelu", "layer_norm_eps": 1e-5,
            "projection_dim": TEXT_WIDTH,
        },
    }
    tokenizer_config = {
        "tokenizer_class": "GPT2Tokenizer",
        "bos_token": tokens[bos],
        "eos_token": tokens[eos],
        "model_max_length": 2048,
        "chat_template": field("tokenizer.chat_template"),
    }
    preprocessor = {
        "image_processor_type": "CLIPImageProcessor",
        "processor_class": "LlavaProcessor",
        "do_resize": True, "size": {"shortest_edge": IMAGE_SIZE}, "resample": 3,
        "do_center_crop": True, "crop_size": {"height": IMAGE_SIZE, "width": IMAGE_SIZE},
        "do_rescale": True, "rescale_factor": 1 / 255,
        "do_normalize": True, "image_mean": CLIP_MEAN, "image_std": CLIP_STD,
        "do_convert_rgb": True,
    }
    for name, value in (("config.json", config), ("tokenizer.json", hf_tokenizer(reader)),
                        ("tokenizer_config.json", tokenizer_config),
                        ("preprocessor_config.json", preprocessor)):
        with open(out / name, "w", encoding="utf-8") as f:
            json.dump(value, f, indent=1, ensure_ascii=False, sort_keys=True)
            f.write("\n")


def write_preprocess_reference(out_dir: Path, seed: int) -> None:
    """A random non-square image and its pixel values by CLIPImageProcessor's steps (PIL bicubic, as there)."""
    from PIL import Image

    rng = np.random.default_rng(seed + 3)
    width, height = PREPROCESS_INPUT_SIZE
    pixels = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    image = Image.fromarray(pixels, "RGB")
    image.save(out_dir / "preprocess-input.png", optimize=False, compress_level=6)
    # resize: the shortest edge to IMAGE_SIZE, the other by the ratio, truncated (get_resize_output_image_size)
    short, long = min(width, height), max(width, height)
    new_long = int(IMAGE_SIZE * long / short)
    size = (IMAGE_SIZE, new_long) if width <= height else (new_long, IMAGE_SIZE)
    resized = np.asarray(image.resize(size, resample=Image.BICUBIC, reducing_gap=None))
    h, w = resized.shape[:2]
    top, left = (h - IMAGE_SIZE) // 2, (w - IMAGE_SIZE) // 2
    crop = resized[top:top + IMAGE_SIZE, left:left + IMAGE_SIZE]
    values = (crop.astype(np.float64) * (1 / 255)).astype(np.float32)
    values = (values - np.array(CLIP_MEAN, dtype=np.float32)) / np.array(CLIP_STD, dtype=np.float32)
    # SAM's ResizeLongestSide on a 256 input: PIL bilinear to 256x210 (the values, 0-255, as F32).
    sam = np.asarray(image.resize((256, 210), resample=Image.BILINEAR, reducing_gap=None)).astype(np.float32)
    write_safetensors(out_dir / "preprocess-expected.safetensors",
                      {"pixel_values": values.transpose(2, 0, 1)[None].astype(np.float32),
                       "bilinear_256x210": sam})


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
    write_llava_hf(args.smollm2, args.out_dir / "tiny-llava-hf", args.seed)
    write_preprocess_reference(args.out_dir, args.seed)


if __name__ == "__main__":
    main()
