#!/usr/bin/env python3
"""Writes a tiny vision-language model in the ONNX export layout and the greedy tokens of a Python
onnxruntime loop over it.

No vision-language weights can be downloaded here, so the ONNX Runtime backend's VLM tests use graphs with
the *layout* of the transformers.js / optimum exports and small seeded weights:

  onnx/vision_encoder.onnx        pixel_values f32 [b,3,32,32] -> image_features [b,16,8]
                                  (8x8 patches, a convolution, tanh)
  onnx/embed_tokens.onnx          input_ids i64 [b,s] -> inputs_embeds [b,s,8]
  onnx/decoder_model_merged.onnx  inputs_embeds [b,s,8], attention_mask i64 [b,p+s], position_ids i64 [b,s],
                                  past_key_values.{0,1}.{key,value} [b,2,p,4]
                                  -> logits [b,s,V], present.{0,1}.{key,value} [b,2,p+s,4]
                                  (two attention layers with a causal mask, learned positions, tanh MLPs)
  bad/embed-dim.onnx              an embed_tokens giving 6-wide embeddings (the decoder takes 8)
  bad/past-rank.onnx              a decoder whose past_key_values.0.key has rank 3
  bad/vision-mask.onnx            a vision encoder with a second input, pixel_attention_mask (as SmolVLM's)
  bad/vision-5d.onnx              a vision encoder taking pixel_values [b,n,3,H,W] (SmolVLM's image tiles)
  config.json, tokenizer_config.json (a Mistral-style [INST] template), preprocessor_config.json, and
  tokenizer.json: the Mistral tokenizer fixture (SentencePiece-style BPE, byte fallback, 32,000 tokens) with
  an added special token `<image>` (id 32000), as LLaVA-1.5 adds one to its Llama tokenizer: V = 32,001.
  (A small real vocabulary keeps the debug-build tests fast; Qwen's 151k tokens took 20 s to load.)

The image token is `<image>`: in a prompt, each one stands for the 16 image features of one image, which
replace the embeddings of 16 copies of that token.

`reference.json` holds, per case, the prompt token ids (rendered here by hand with the same template text and
tokenized with Python `tokenizers`) and the greedy tokens of a plain loop with Python onnxruntime: the whole
prompt in one decoder run with an empty past, then one token per run with the presents as the next past;
argmax with ties to the lowest id; the smallest top-two margin seen is recorded (the seed is chosen so
that it is far above float noise). Images: `image.png` (32x32, the encoder's size, so no resizing), scaled
by 1/255 and normalised with CLIP's mean and std (different numbers, per channel, so that a preprocessing
that swaps them or mixes channels gives other features and other tokens); `reference.json` also holds the
image's features as Python computes them.

Usage: make_tiny_onnx_vlm.py OUT_DIR TOKENIZER_JSON [--seed N]
"""

import argparse
import json
import struct
import zlib
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper
from tokenizers import Tokenizer

OPSET = 17
D = 8
HEADS = 2
HEAD_DIM = 4
LAYERS = 2
SIDE = 32
PATCH = 8
IMAGE_TOKENS = (SIDE // PATCH) ** 2
MAX_POSITIONS = 4096
IMAGE_TOKEN = "<image>"
BOS = "<s>"
EOS = ["</s>"]
CHAT_TEMPLATE = (
    "{{ bos_token }}{% for message in messages %}{% if message['role'] == 'user' %}"
    "{{ '[INST] ' + message['content'] + ' [/INST]' }}{% else %}{{ message['content'] + eos_token }}{% endif %}"
    "{% endfor %}"
)
STEPS = 24
# CLIP's image mean and std (as LLaVA's preprocessor config has them).
MEAN = [0.48145466, 0.4578275, 0.40821073]
STD = [0.26862954, 0.26130258, 0.27577711]


def const(name, array):
    return numpy_helper.from_array(np.asarray(array), name)


def save(graph, path):
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="ambres")
    model.ir_version = 8
    onnx.checker.check_model(model)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))


def vision_encoder(rng):
    init = [
        const("patch_w", rng.normal(0, 0.3, (D, 3, PATCH, PATCH)).astype(np.float32)),
        const("patch_b", rng.normal(0, 0.1, D).astype(np.float32)),
        const("flat", np.array([0, D, IMAGE_TOKENS], dtype=np.int64)),
        const("gain", np.array(2.0, dtype=np.float32)),
    ]
    nodes = [
        helper.make_node("Conv", ["pixel_values", "patch_w", "patch_b"], ["c"], strides=[PATCH, PATCH]),
        helper.make_node("Reshape", ["c", "flat"], ["r"]),
        helper.make_node("Transpose", ["r"], ["t"], perm=[0, 2, 1]),
        helper.make_node("Tanh", ["t"], ["th"]),
        helper.make_node("Mul", ["th", "gain"], ["image_features"]),
    ]
    return helper.make_graph(
        nodes,
        "vision_encoder",
        [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, ["batch", 3, SIDE, SIDE])],
        [helper.make_tensor_value_info("image_features", TensorProto.FLOAT, ["batch", IMAGE_TOKENS, D])],
        init,
    )


def embed_tokens(rng, vocab, width=D):
    init = [const("table", rng.normal(0, 1.0, (vocab, width)).astype(np.float32))]
    nodes = [helper.make_node("Gather", ["table", "input_ids"], ["inputs_embeds"], axis=0)]
    return helper.make_graph(
        nodes,
        "embed_tokens",
        [helper.make_tensor_value_info("input_ids", TensorProto.INT64, ["batch", "sequence"])],
        [helper.make_tensor_value_info("inputs_embeds", TensorProto.FLOAT, ["batch", "sequence", width])],
        init,
    )


def decoder(rng, vocab, past_rank=4):
    init = [
        const("positions", rng.normal(0, 0.5, (MAX_POSITIONS, D)).astype(np.float32)),
        const("lm_head", rng.normal(0, 1.0, (D, vocab)).astype(np.float32)),
        const("heads_shape", np.array([0, 0, HEADS, HEAD_DIM], dtype=np.int64)),
        const("model_shape", np.array([0, 0, D], dtype=np.int64)),
        const("scale", np.array(1.0 / np.sqrt(HEAD_DIM), dtype=np.float32)),
        const("neg", np.array(-1e9, dtype=np.float32)),
        const("zero", np.array(0, dtype=np.int64)),
        const("one", np.array(1, dtype=np.int64)),
        const("axis0", np.array([0], dtype=np.int64)),
        const("axis1", np.array([1], dtype=np.int64)),
        const("axes12", np.array([1, 2], dtype=np.int64)),
    ]
    nodes = [
        helper.make_node("Gather", ["positions", "position_ids"], ["pos"], axis=0),
        helper.make_node("Add", ["inputs_embeds", "pos"], ["x0"]),
        # The causal mask over past + new positions, and the attention mask: [b, 1, s, p+s].
        helper.make_node("Shape", ["inputs_embeds"], ["in_shape"]),
        helper.make_node("Gather", ["in_shape", "one"], ["s"], axis=0),
        helper.make_node("Shape", ["attention_mask"], ["am_shape"]),
        helper.make_node("Gather", ["am_shape", "one"], ["t"], axis=0),
        helper.make_node("Sub", ["t", "s"], ["p"]),
        helper.make_node("Range", ["p", "t", "one"], ["rows"]),
        helper.make_node("Range", ["zero", "t", "one"], ["cols"]),
        helper.make_node("Unsqueeze", ["rows", "axis1"], ["rows2"]),
        helper.make_node("Unsqueeze", ["cols", "axis0"], ["cols2"]),
        helper.make_node("LessOrEqual", ["cols2", "rows2"], ["causal"]),
        helper.make_node("Cast", ["attention_mask"], ["am_bool"], to=TensorProto.BOOL),
        helper.make_node("Unsqueeze", ["am_bool", "axes12"], ["am4"]),
        helper.make_node("And", ["causal", "am4"], ["allowed"]),
    ]
    inputs = [
        helper.make_tensor_value_info("inputs_embeds", TensorProto.FLOAT, ["batch", "sequence", D]),
        helper.make_tensor_value_info("attention_mask", TensorProto.INT64, ["batch", "total"]),
        helper.make_tensor_value_info("position_ids", TensorProto.INT64, ["batch", "sequence"]),
    ]
    outputs = [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["batch", "sequence", vocab])]
    x = "x0"
    for i in range(LAYERS):
        for w in ("q", "k", "v", "o", "up", "down"):
            init.append(const(f"w{w}{i}", rng.normal(0, 0.6, (D, D)).astype(np.float32)))
        for name in ("key", "value"):
            past_shape = ["batch", HEADS, "past", HEAD_DIM] if past_rank == 4 or i > 0 else ["batch", "past", D]
            inputs.append(helper.make_tensor_value_info(f"past_key_values.{i}.{name}", TensorProto.FLOAT, past_shape))
            outputs.append(
                helper.make_tensor_value_info(f"present.{i}.{name}", TensorProto.FLOAT, ["batch", HEADS, "total", HEAD_DIM])
            )
        past = {n: f"past_key_values.{i}.{n}" for n in ("key", "value")}
        if past_rank != 4 and i == 0:
            # The bad variant takes [b, p, D] and splits the heads itself, so that it still loads.
            for n in ("key", "value"):
                nodes += [
                    helper.make_node("Reshape", [past[n], "heads_shape"], [f"{n}{i}_split"]),
                    helper.make_node("Transpose", [f"{n}{i}_split"], [f"{n}{i}_past"], perm=[0, 2, 1, 3]),
                ]
                past[n] = f"{n}{i}_past"
        for w in ("q", "k", "v"):
            nodes += [
                helper.make_node("MatMul", [x, f"w{w}{i}"], [f"{w}{i}_flat"]),
                helper.make_node("Reshape", [f"{w}{i}_flat", "heads_shape"], [f"{w}{i}_heads"]),
                helper.make_node("Transpose", [f"{w}{i}_heads"], [f"{w}{i}"], perm=[0, 2, 1, 3]),
            ]
        nodes += [
            helper.make_node("Concat", [past["key"], f"k{i}"], [f"present.{i}.key"], axis=2),
            helper.make_node("Concat", [past["value"], f"v{i}"], [f"present.{i}.value"], axis=2),
            helper.make_node("Transpose", [f"present.{i}.key"], [f"kt{i}"], perm=[0, 1, 3, 2]),
            helper.make_node("MatMul", [f"q{i}", f"kt{i}"], [f"raw{i}"]),
            helper.make_node("Mul", [f"raw{i}", "scale"], [f"scaled{i}"]),
            helper.make_node("Where", ["allowed", f"scaled{i}", "neg"], [f"masked{i}"]),
            helper.make_node("Softmax", [f"masked{i}"], [f"attn{i}"], axis=-1),
            helper.make_node("MatMul", [f"attn{i}", f"present.{i}.value"], [f"ctx{i}"]),
            helper.make_node("Transpose", [f"ctx{i}"], [f"ctxt{i}"], perm=[0, 2, 1, 3]),
            helper.make_node("Reshape", [f"ctxt{i}", "model_shape"], [f"ctxf{i}"]),
            helper.make_node("MatMul", [f"ctxf{i}", f"wo{i}"], [f"out{i}"]),
            helper.make_node("Add", [x, f"out{i}"], [f"h{i}"]),
            helper.make_node("MatMul", [f"h{i}", f"wup{i}"], [f"up{i}"]),
            helper.make_node("Tanh", [f"up{i}"], [f"act{i}"]),
            helper.make_node("MatMul", [f"act{i}", f"wdown{i}"], [f"down{i}"]),
            helper.make_node("Add", [f"h{i}", f"down{i}"], [f"x{i + 1}"]),
        ]
        x = f"x{i + 1}"
    nodes.append(helper.make_node("MatMul", [x, "lm_head"], ["logits"]))
    return helper.make_graph(nodes, "decoder_model_merged", inputs, outputs, init)


def bad_vision(tiles):
    """A vision encoder that this backend refuses, with SmolVLM-style inputs: pixel_values with an axis of
    image tiles [b,n,3,H,W] (`tiles`), or a second input pixel_attention_mask."""
    graph = vision_encoder(np.random.default_rng(3))
    if tiles:
        graph.input[0].CopyFrom(
            helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, ["batch", "images", 3, SIDE, SIDE])
        )
        graph.initializer.append(const("tile_shape", np.array([-1, 3, SIDE, SIDE], dtype=np.int64)))
        graph.node[0].input[0] = "tiles"
        graph.node.insert(0, helper.make_node("Reshape", ["pixel_values", "tile_shape"], ["tiles"]))
    else:
        graph.input.append(
            helper.make_tensor_value_info("pixel_attention_mask", TensorProto.BOOL, ["batch", SIDE, SIDE])
        )
    return graph


def write_png(path, pixels):
    """A minimal RGB8 PNG writer (no Pillow in the venv)."""
    h, w, _ = pixels.shape
    raw = b"".join(b"\x00" + pixels[y].tobytes() for y in range(h))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")
    path.write_bytes(png)


def render(messages):
    """The text of CHAT_TEMPLATE, written out by hand."""
    parts = [f"[INST] {c} [/INST]" if role == "user" else c + EOS[0] for role, c in messages]
    return BOS + "".join(parts)


class Reference:
    def __init__(self, out, tokenizer):
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        load = lambda name: ort.InferenceSession(str(out / "onnx" / name), opts, providers=["CPUExecutionProvider"])
        self.vision = load("vision_encoder.onnx")
        self.embed = load("embed_tokens.onnx")
        self.decoder = load("decoder_model_merged.onnx")
        self.tokenizer = tokenizer
        self.image_id = tokenizer.token_to_id(IMAGE_TOKEN)
        self.eos = [tokenizer.token_to_id(t) for t in EOS]

    def features(self, pixels):
        x = pixels.astype(np.float32) * np.float32(1.0 / 255.0)
        x = (x - np.array(MEAN, dtype=np.float32)) / np.array(STD, dtype=np.float32)
        x = x.transpose(2, 0, 1)[None].astype(np.float32)
        return self.vision.run(None, {"pixel_values": x})[0][0]

    def greedy(self, messages, images):
        ids = self.tokenizer.encode(render(messages), add_special_tokens=False).ids
        expanded = []
        for t in ids:
            expanded += [t] * IMAGE_TOKENS if t == self.image_id else [t]
        assert expanded.count(self.image_id) == IMAGE_TOKENS * len(images)
        embeds = self.embed.run(None, {"input_ids": np.array([expanded], dtype=np.int64)})[0]
        where = [i for i, t in enumerate(expanded) if t == self.image_id]
        if images:
            feats = np.concatenate([self.features(p) for p in images])
            embeds[0, where] = feats
        past = {
            f"past_key_values.{i}.{n}": np.zeros((1, HEADS, 0, HEAD_DIM), dtype=np.float32)
            for i in range(LAYERS)
            for n in ("key", "value")
        }
        generated, margin, pos = [], float("inf"), 0
        for _ in range(STEPS):
            s = embeds.shape[1]
            feed = {
                "inputs_embeds": embeds,
                "attention_mask": np.ones((1, pos + s), dtype=np.int64),
                "position_ids": np.arange(pos, pos + s, dtype=np.int64)[None],
                **past,
            }
            outs = self.decoder.run(None, feed)
            names = [o.name for o in self.decoder.get_outputs()]
            logits = outs[0][0, -1]
            top = np.argsort(-logits, kind="stable")[:2]
            margin = min(margin, float(logits[top[0]] - logits[top[1]]))
            token = int(np.argmax(logits))
            generated.append(token)
            past = {n.replace("present", "past_key_values"): v for n, v in zip(names[1:], outs[1:])}
            pos += s
            if token in self.eos:
                break
            embeds = self.embed.run(None, {"input_ids": np.array([[token]], dtype=np.int64)})[0]
        return {"prompt": ids, "tokens": generated, "min_margin": margin}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("out", type=Path)
    parser.add_argument("tokenizer", type=Path)
    parser.add_argument("--seed", type=int, default=13)
    args = parser.parse_args()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    spec = json.loads(args.tokenizer.read_text())
    image_id = max(t["id"] for t in spec["added_tokens"]) + 1
    image_id = max(image_id, len(spec["model"]["vocab"]))
    spec["added_tokens"].append(
        {"id": image_id, "content": IMAGE_TOKEN, "single_word": False, "lstrip": False, "rstrip": False,
         "normalized": False, "special": True}
    )
    (out / "tokenizer.json").write_text(json.dumps(spec, ensure_ascii=False))
    tokenizer = Tokenizer.from_file(str(out / "tokenizer.json"))
    assert tokenizer.token_to_id(IMAGE_TOKEN) == image_id
    vocab = tokenizer.get_vocab_size(with_added_tokens=True)
    rng = np.random.default_rng(args.seed)
    save(vision_encoder(rng), out / "onnx" / "vision_encoder.onnx")
    save(embed_tokens(rng, vocab), out / "onnx" / "embed_tokens.onnx")
    save(decoder(rng, vocab), out / "onnx" / "decoder_model_merged.onnx")
    save(embed_tokens(np.random.default_rng(1), 64, width=6), out / "bad" / "embed-dim.onnx")
    save(decoder(np.random.default_rng(2), 64, past_rank=3), out / "bad" / "past-rank.onnx")
    save(bad_vision(tiles=False), out / "bad" / "vision-mask.onnx")
    save(bad_vision(tiles=True), out / "bad" / "vision-5d.onnx")
    (out / "config.json").write_text(
        json.dumps(
            {
                "model_type": "ambres-tiny-onnx-vlm",
                "image_token_id": tokenizer.token_to_id(IMAGE_TOKEN),
                "eos_token_id": [tokenizer.token_to_id(t) for t in EOS],
                "max_position_embeddings": MAX_POSITIONS,
            },
            indent=2,
        )
    )
    (out / "tokenizer_config.json").write_text(
        json.dumps({"chat_template": CHAT_TEMPLATE, "eos_token": EOS[0], "bos_token": BOS}, indent=2)
    )
    (out / "preprocessor_config.json").write_text(
        json.dumps(
            {
                "do_resize": True,
                "size": {"height": SIDE, "width": SIDE},
                "do_rescale": True,
                "rescale_factor": 1.0 / 255.0,
                "do_normalize": True,
                "image_mean": MEAN,
                "image_std": STD,
            },
            indent=2,
        )
    )
    pixels = np.random.default_rng(args.seed + 1).integers(0, 256, (SIDE, SIDE, 3), dtype=np.uint8)
    pixels[8:20, 6:18] = [220, 30, 30]
    write_png(out / "image.png", pixels)

    ref = Reference(out, tokenizer)
    marker = IMAGE_TOKEN
    first = [("user", f"{marker}TASK DESCRIPTION: Put the red block in the bowl.")]
    cases = {
        "text": ref.greedy([("user", "Hello.")], []),
        "image": ref.greedy(first, [pixels]),
        "second_turn": ref.greedy(
            first + [("assistant", '{"task_objects":["red block","bowl"]}'), ("user", "Is the task ambiguous?")],
            [pixels],
        ),
    }
    for name, case in cases.items():
        assert case["min_margin"] > 1e-3, f"case {name}: a near tie ({case['min_margin']}); pick another seed"
    features = [round(float(v), 6) for v in ref.features(pixels).reshape(-1)]
    (out / "reference.json").write_text(
        json.dumps({"image_tokens": IMAGE_TOKENS, "image_features": features, "cases": cases}, indent=2)
    )


if __name__ == "__main__":
    main()
