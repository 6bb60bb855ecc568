# A tiny random-weight Qwen3-VL folder (Hugging Face `Qwen3VLForConditionalGeneration` layout, the real Qwen
# vocabulary and Qwen3's chat template) for the candle backend's Qwen-VL tests, plus a preprocessing reference
# (two random images and their pixel values and grids by Qwen2VLImageProcessor's steps, numpy + PIL bicubic) and a
# logits reference (the model's forward pass written again in numpy, float64: a second implementation; only
# required to exist, as BLAS may round its last bits differently on another machine).
# No VLM weights can be downloaded here, so scripts/make_tiny_qwen3_vl.py writes them, seeded, with pinned
# `numpy`, `pillow`, `tokenizers` (the reference's prompt ids) and `gguf` (imported by the module of the shared
# safetensors writer) in the venv under $AMBRES_CACHE/venv; the outputs are checked by sha256. Needs the Qwen3
# tokenizer and its tokenizer_config.json (10-tokenizers.sh). Sourced by scripts/fixtures.sh.
qwen_vl_dir="$AMBRES_FIXTURES/models/tiny-qwen3-vl"
qwen_vl_files=(
  "tiny-qwen3-vl/config.json 5603a673d2136f72d9764fd2e2ccd1267d75920fd62d7c56029a0e9985c38eaf"
  "tiny-qwen3-vl/model.safetensors 3109155f9918b228040b04e76e6dd50df9cd293df8e8c9ae3e042f03bd36ec40"
  "tiny-qwen3-vl/preprocessor_config.json aa54ac1e01710abb77d57d648566611b69f0a3d2b02f90c7395517a6afa67ad5"
  "tiny-qwen3-vl/tokenizer.json aeb13307a71acd8fe81861d94ad54ab689df773318809eed3cbe794b4492dae4"
  "tiny-qwen3-vl/tokenizer_config.json 5a7303fcb1a27ede63134a2cbd61d5282c247ca6d769ce4746d4ffa124aedd63"
  "qwen-preprocess-large.png 4db4c4ddb0011c3f077f7dd5f18b44e5ed877d1fe01e44ec09208754f6fcc9f6"
  "qwen-preprocess-small.png 5f80c279536039d3b7348cedd0b0e8f7cadad5d4306ec0255a282a5331498fc6"
  "qwen-preprocess-expected.safetensors ac0b497ae637a0d19451e51e07ac595241bd63318f239538c2533c7aadf6d2ee"
  "qwen-logits-expected.safetensors"
)
qwen_vl_pins=(gguf==0.19.0 numpy==2.4.6 pillow==13.0.0 tokenizers==0.23.3)
venv_generate "the tiny random Qwen3-VL" "$qwen_vl_dir" qwen_vl_files qwen_vl_pins \
  make_tiny_qwen3_vl.py "$AMBRES_FIXTURES/tokenizers/qwen3" "$qwen_vl_dir"
