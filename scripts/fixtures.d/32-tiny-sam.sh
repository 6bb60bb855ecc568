# A tiny random-weight SAM checkpoint in the official key naming (ViT encoder with windowed and global
# attention, prompt encoder, mask decoder), as safetensors, for the candle backend's SAM segmenter tests.
# Written by scripts/make_tiny_sam.py (seeded, numpy only) and checked by sha256. Sourced by
# scripts/fixtures.sh.
sam_dir="$AMBRES_FIXTURES/models/tiny-sam"
sam_sha=1b0b11a701e5d221a56f6f4b30acd37df2e437b39ce4afea875a0e5292ec74c1
if ! verify "$sam_dir/tiny-sam-vit.safetensors" "$sam_sha"; then
  venv_install gguf==0.19.0 numpy==2.4.6
  log "generating the tiny SAM checkpoint in $sam_dir"
  "$venv/bin/python" "$here/make_tiny_sam.py" "$sam_dir"
  require_sha "$sam_dir/tiny-sam-vit.safetensors" "$sam_sha"
fi
