# Tiny LoRA adapters (GGUF) for the tiny LLaVA text model: a zero adapter, one that raises a single logit by a
# predictable amount, and two that do not fit the model (another architecture, wrong shapes), for the llama.cpp
# backend's LoRA tests. Written by scripts/make_tiny_lora.py, deterministic, checked by sha256.
# Needs the tiny LLaVA pair (30-tiny-llava.sh). Sourced by scripts/fixtures.sh.
lora_dir="$AMBRES_FIXTURES/models/tiny-lora"
lora_files=(
  "tiny-lora-zero.gguf 892a6eb9bba675db1b41ecc9ea7eba307b01eb1a00aca3deb5b638c1efd54237"
  "tiny-lora-bracket.gguf 4de771b00f783e962ede9dd4ca5d390352e7f8df432a74161b05827189f56229"
  "tiny-lora-wrong-arch.gguf fee716864ce4ce20fc6419bb1c5a66eae0979ab371ee5b78f645e6d09002cec7"
  "tiny-lora-wrong-shape.gguf b8f82e33ecafc9acc8ba3ccd4a70440f4cf53b6b0103b06f3087e3665766f27d"
)
lora_pins=(gguf==0.19.0 numpy==2.4.6)
venv_generate "the tiny LoRA adapters" "$lora_dir" lora_files lora_pins \
  make_tiny_lora.py "$tiny_dir/tiny-llava-text.gguf" "$lora_dir"
