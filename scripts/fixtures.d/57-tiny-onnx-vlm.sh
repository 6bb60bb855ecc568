# A tiny vision-language model in the ONNX export layout (vision_encoder / embed_tokens /
# decoder_model_merged with past_key_values; the Mistral tokenizer fixture plus an `<image>` token; an [INST]
# template; a preprocessor config with CLIP's mean and std; four bad graphs) and the greedy tokens of a
# Python onnxruntime loop over it, written by scripts/make_tiny_onnx_vlm.py (seeded; the graphs and the
# preprocessor config are checked by sha256, the reference is recomputed with them). Needs the venv of
# 50-onnxruntime.sh (plus Python `tokenizers`) and the tokenizer of 10-tokenizers.sh.
# Sourced by scripts/fixtures.sh.
vlm_dir="$AMBRES_FIXTURES/onnx/tiny-vlm"
vlm_files=(
  "onnx/vision_encoder.onnx b29d1b44115afbc59311972b51c1515d5e9d6b6bc70d95c2e816bd070b0ce737"
  "onnx/embed_tokens.onnx 6e067e23acebf1b4c9911dc2143a3264450440e9ec06f8b5c3cd08028d649acc"
  "onnx/decoder_model_merged.onnx 937f06f230688ba8cedcc27aacd94a8cdf3e376feaabc767bcf61a84bd38610e"
  "bad/embed-dim.onnx 8b876752b32d6b464e1e7226ad168c44a058cbafc02d59295d56125b2ed46521"
  "bad/past-rank.onnx 811c6d958daf3efe77e4098d17a93556b843491c1e875655c9fb293aa2bd1382"
  "bad/vision-mask.onnx 082ee234ce8f0f7f4fcc2d831504965386ee14b937cf78e251b910daf7e190b1"
  "bad/vision-5d.onnx a7391778482838de3060604de9a8e344ebbcb4a063ce33630c9927e541d4f71c"
  "image.png 6654383997a2cdc2531388b5814b8ba84845b8623895c720d72fa08b0faeba66"
  "tokenizer.json 2875d4209a3dbf14abeadee022faeccc567bb2bdb129646594fcb7cbb48df3ba"
  "preprocessor_config.json 1f4c79acb3eeee994e08238055ec232780e2ffa43bb7f2fd96761ad168a3f1ac"
  reference.json config.json tokenizer_config.json
)
vlm_pins=(tokenizers==0.23.2)
venv_generate --fresh "the tiny ONNX VLM and its reference tokens" "$vlm_dir" vlm_files vlm_pins \
  make_tiny_onnx_vlm.py "$vlm_dir" "$AMBRES_FIXTURES/tokenizers/mistral/tokenizer.json"
