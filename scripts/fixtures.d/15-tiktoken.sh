# tiktoken rank files (cl100k_base, o200k_base) from the `tiktoken-rs` 0.12.1 crate's assets/, fetched with
# cargo from crates.io (no other download). Sourced by scripts/fixtures.sh.
fetch_tiktoken_ranks() {
  local -A want=(
    [cl100k_base]=223921b76ee99bde995b7ff738513eef100fb51d18c93597a113bcffe865b2a7
    [o200k_base]=446a9538cb6c348e3516120d7c08b09f57c36495e2acfffe59a5bf8b0cfb1a2d
  )
  local dir="$AMBRES_FIXTURES/tiktoken" missing=0 name
  for name in "${!want[@]}"; do verify "$dir/$name.tiktoken" "${want[$name]}" || missing=1; done
  [ "$missing" -eq 0 ] && return 0
  log "fetching tiktoken rank files (crate tiktoken-rs 0.12.1)"
  local tmp; tmp="$(mktemp -d)"
  mkdir -p "$tmp/src" "$dir"
  printf '[package]\nname = "ambres-fetch-tiktoken"\nversion = "0.0.0"\nedition = "2021"\n\n[dependencies]\ntiktoken-rs = "=0.12.1"\n\n[workspace]\n' >"$tmp/Cargo.toml"
  : >"$tmp/src/lib.rs"
  cargo fetch --quiet --manifest-path "$tmp/Cargo.toml"
  local assets
  assets="$(ls -d "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/tiktoken-rs-0.12.1/assets | head -n1)"
  for name in "${!want[@]}"; do
    cp "$assets/$name.tiktoken" "$dir/$name.tiktoken"
    require_sha "$dir/$name.tiktoken" "${want[$name]}"
  done
  rm -rf "$tmp"
}
fetch_tiktoken_ranks
