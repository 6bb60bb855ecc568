# A tiny random-weight LLaVA-style pair (text GGUF with SmolLM2's real vocabulary + a CLIP `mlp` mmproj), plus
# a no-template variant and an unknown-architecture GGUF, for the llama.cpp backend's vision and error tests;
# the same numbers as a llava-hf safetensors folder (tiny-llava-hf/) for the candle backend, and a preprocessing
# reference (a random image and its pixel values by CLIPImageProcessor's steps with PIL's bicubic).
# No VLM weights can be downloaded here, so scripts/make_tiny_llava.py writes them, seeded, with pinned
# `gguf`, `numpy` and `pillow` in a venv under $AMBRES_CACHE/venv; the outputs are checked by sha256.
# Needs the SmolLM2 GGUF (20-smollm2.sh). Sourced by scripts/fixtures.sh.
tiny_dir="$AMBRES_FIXTURES/models/tiny-llava"
tiny_files=(
  "tiny-llava-text.gguf 6b942ca983cfb75f1400a7e7923351f8846d3d2bd9a7ed1ca41ae9c3c3588528"
  "tiny-llava-text-notemplate.gguf 882fa24cd5c0cc7db5c346f74ceb3b897e784926badd74c4c8e5a8a5cba9ec36"
  "tiny-llava-mmproj.gguf acf15628ede43dba85023a7485361d1f48ddf45ac6274f76070d151f4b58ed62"
  "unknown-arch.gguf b1940ffabdc7cd74d9796a13458440da4f53ebb9a113b692d27fbd407284cf12"
  "tiny-llava-hf/config.json 0c4ca0dfc0e0514dbf3048e042a9c4c28c814e4369791ae0489147cdb81c49e0"
  "tiny-llava-hf/model.safetensors 83acad4f43a5e35181459578f7fd93f4ae17a6badfc8ed1e7329db2f9a6ee19b"
  "tiny-llava-hf/preprocessor_config.json dc072f94683f0f67a7fb8947de8fed70c22417a3fd0dd21844aa256f42024ad6"
  "tiny-llava-hf/tokenizer.json 839cdcf018de02d689a90b7f2e841ad5c71a88872760feb177c180fc966caeb8"
  "tiny-llava-hf/tokenizer_config.json 4747cfaa8732810b06b570be732bc7d0a92d79e0a254fb4a36a415d702ae1ef6"
  "preprocess-input.png 6bcb16e693d00aeb388024afcb309bcf334e5af9337dd810017b8391b511110d"
  "preprocess-expected.safetensors aa110b3c9fbfba5663ef396c6200ed8c87e8d4e3d0b320ba0a29bc418dcc6fd9"
)
tiny_pins=(gguf==0.19.0 numpy==2.4.6 pillow==13.0.0)
venv_generate "the tiny random LLaVA pair" "$tiny_dir" tiny_files tiny_pins \
  make_tiny_llava.py "$smollm2" "$tiny_dir"
