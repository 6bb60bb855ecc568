# A tiny random-weight SAM checkpoint in the official key naming (ViT encoder with windowed and global
# attention, prompt encoder, mask decoder), as safetensors, for the candle backend's SAM segmenter tests.
# Written by scripts/make_tiny_sam.py (seeded, numpy; it borrows make_tiny_llava.py's safetensors writer,
# which imports gguf) and checked by sha256. Sourced by scripts/fixtures.sh.
sam_dir="$AMBRES_FIXTURES/models/tiny-sam"
sam_files=("tiny-sam-vit.safetensors 1b0b11a701e5d221a56f6f4b30acd37df2e437b39ce4afea875a0e5292ec74c1")
sam_pins=(gguf==0.19.0 numpy==2.4.6)
venv_generate "the tiny SAM checkpoint" "$sam_dir" sam_files sam_pins make_tiny_sam.py "$sam_dir"
