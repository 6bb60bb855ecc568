#!/usr/bin/env python3
"""The Python onnxruntime side of `cargo run --release -p ambres-ort --example bench_vs_python`: times the same
graphs on the same images with the same threads, with the SAM2 reference pre/post-processing of
make_tiny_sam2.py (resize, ImageNet normalisation, point transform, mask upsampling) and, for DINOv2, the
resize, normalisation and graph run (our click-to-mask step has no Python counterpart), and the DINOv2 graph
alone.

Reads MANIFEST (JSON: threads, images [{file, width, height, click, second}], graphs) and opens one session
per graph (intra-op threads as given, one inter-op thread, everything else onnxruntime's defaults). Then, for
each line on stdin: `hello` prints "ready"; `sam2 I`, `dinov2 I` and `graph I` time image I and print its
milliseconds as one JSON line: `sam2` {first: encoder + decoder, second: decoder only on the same
features}, `dinov2` {first: resize, normalisation and graph}, `graph` {first: the graph alone on an input
prepared beforehand}; anything else ends it. The Rust side alternates its images with these, so both see the
same machine load.
"""

import json
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

sys.path.insert(0, str(Path(__file__).parent))
from make_tiny_sam2 import LOW, MEAN, SIZE, STD, bilinear, preprocess  # noqa: E402

DINO_SIDE = 224


def session(path, threads):
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])


def main():
    manifest = json.loads(Path(sys.argv[1]).read_text())
    threads = manifest["threads"]
    images = []
    for item in manifest["images"]:
        raw = Path(item["file"]).read_bytes()
        item = dict(item, index=len(images))
        images.append((np.frombuffer(raw, np.uint8).reshape(item["height"], item["width"], 3), item))
    g = manifest["graphs"]
    enc, dec = session(g["sam2_encoder"], threads), session(g["sam2_decoder"], threads)
    dino = session(g["dinov2"], threads)
    dino_input = dino.get_inputs()[0].name

    def sam2_decode(feats, point, h, w):
        coords = np.array([[point]], dtype=np.float32) * np.array([SIZE / w, SIZE / h], dtype=np.float32)
        masks, scores = dec.run(
            ["masks", "iou_predictions"],
            {
                "image_embed": feats[0],
                "high_res_feats_0": feats[1],
                "high_res_feats_1": feats[2],
                "point_coords": coords,
                "point_labels": np.ones((1, 1), dtype=np.float32),
                "mask_input": np.zeros((1, 1, LOW, LOW), dtype=np.float32),
                "has_mask_input": np.zeros(1, dtype=np.float32),
            },
        )
        full = bilinear(masks[0], h, w) > 0
        return full[int(np.argmax(scores[0]))]

    def dino_input_of(rgb):
        planar = rgb.astype(np.float32).transpose(2, 0, 1) / 255.0
        small = bilinear(planar, DINO_SIDE, DINO_SIDE)
        return ((small - MEAN[:, None, None]) / STD[:, None, None])[None].astype(np.float32)

    ms = lambda t: 1000 * (time.perf_counter() - t)

    def sam2_image(rgb, item):
        h, w = rgb.shape[:2]
        t = time.perf_counter()
        feats = enc.run(["image_embed", "high_res_feats_0", "high_res_feats_1"], {"image": preprocess(rgb)})
        sam2_decode(feats, item["click"], h, w)
        first = ms(t)
        t = time.perf_counter()
        sam2_decode(feats, item["second"], h, w)
        return {"first": first, "second": ms(t)}

    def dinov2_image(rgb, _item):
        t = time.perf_counter()
        dino.run(None, {dino_input: dino_input_of(rgb)})
        return {"first": ms(t)}

    graph_inputs = [dino_input_of(rgb) for rgb, _item in images]

    def graph_image(rgb, item):
        x = graph_inputs[item["index"]]
        t = time.perf_counter()
        dino.run(None, {dino_input: x})
        return {"first": ms(t)}

    phases = {"sam2": sam2_image, "dinov2": dinov2_image, "graph": graph_image}
    for line in sys.stdin:
        words = line.split()
        if words == ["hello"]:
            print(json.dumps("ready"), flush=True)
        elif len(words) == 2 and words[0] in phases:
            rgb, item = images[int(words[1])]
            print(json.dumps(phases[words[0]](rgb, item)), flush=True)
        else:
            break


if __name__ == "__main__":
    main()
