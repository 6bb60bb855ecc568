# Tiny SAM2-signature ONNX graphs (encoder, decoder, the orig_im_size variant, three bad graphs) and the
# expected masks and scores of the Python onnxruntime reference over them, written by
# scripts/make_tiny_sam2.py (seeded; the graphs are checked by sha256, the reference is recomputed with them).
# Needs the venv of 50-onnxruntime.sh. Sourced by scripts/fixtures.sh.
sam2_dir="$AMBRES_FIXTURES/onnx/tiny-sam2"
sam2_files=(
  "encoder.onnx 779c57030993510aa795a53f742b91fd619da4baf004f84ddb4e549182f92ee0"
  "decoder.onnx 0846382a4a8f46c2de0c21c2250c79ee9c562a38865d33cffd36d28714902434"
  "decoder-orig-size.onnx f11dc2c6f19a33e6add0b645db647d07b0caf59f2ecd80701861235fefb2edcd"
  "bad-missing-input.onnx 027da3ae89e21ea01d9517731086bf3d175f94cb013a421afbf292dcd6e50712"
  "bad-wrong-shape.onnx 2e33bfd059c32dafc7cf2d794b32816802a5d674b3997dc1ec081e34b12a2462"
  "bad-embed-size.onnx 4042adec25c9ae88951b2be0ba9dc370818197be30a6f0a4f8e007edf84e73df"
  "reference.json"
)
sam2_pins=()
venv_generate --fresh "the tiny SAM2 graphs and their reference outputs" "$sam2_dir" sam2_files sam2_pins \
  make_tiny_sam2.py "$sam2_dir"
