#!/usr/bin/env bash
# Installs everything the test suite needs, outside the clone, each file checked by sha256.
#
#   AMBRES_CACHE      where fixtures and build caches live (default: ~/.cache/ambres)
#   AMBRES_FIXTURES   = $AMBRES_CACHE/fixtures (exported for the tests)
#
# Each part lives in scripts/fixtures.d/NN-name.sh and is sourced in order; a part only does work when its
# outputs are missing or fail their checksum, so a second run takes seconds.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
export AMBRES_CACHE="${AMBRES_CACHE:-$HOME/.cache/ambres}"
export AMBRES_FIXTURES="$AMBRES_CACHE/fixtures"
mkdir -p "$AMBRES_FIXTURES" "$AMBRES_CACHE/downloads"

log() { printf '[fixtures] %s\n' "$*" >&2; }

# verify FILE SHA256: true when FILE exists and has that digest.
verify() { [ -f "$1" ] && [ "$(sha256sum "$1" | cut -d' ' -f1)" = "$2" ]; }

# require_sha FILE SHA256: fail loudly unless FILE has that digest.
require_sha() {
  if ! verify "$1" "$2"; then
    log "checksum mismatch for $1 (expected $2, got $(sha256sum "$1" 2>/dev/null | cut -d' ' -f1))"
    exit 1
  fi
}

# apt_install PKG...: installs the Debian packages that are missing.
apt_install() {
  local missing=()
  for p in "$@"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
  [ ${#missing[@]} -eq 0 ] && return 0
  log "installing Debian packages: ${missing[*]}"
  if [ "$(id -u)" -eq 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  fi
}

# venv_install PKG==VERSION...: makes sure the shared Python venv ($AMBRES_CACHE/venv) exists and holds exactly
# these pinned packages (a package given as a wheel file is installed from it), and sets $venv.
venv="$AMBRES_CACHE/venv"
venv_install() {
  if [ ! -x "$venv/bin/python" ]; then
    python3 -c 'import venv, ensurepip' 2>/dev/null || apt_install python3-venv
    python3 -m venv "$venv"
  fi
  # The specs not installed at their version (one Python start for all of them).
  local want=()
  mapfile -t want < <("$venv/bin/python" - "$@" <<'PY'
import importlib.metadata as meta, os, sys
for spec in sys.argv[1:]:
    if spec.endswith(".whl"):
        name, version = os.path.basename(spec).split("-")[:2]
    else:
        name, version = spec.split("==")
    try:
        ok = meta.version(name) == version
    except meta.PackageNotFoundError:
        ok = False
    if not ok:
        print(spec)
PY
  )
  [ ${#want[@]} -eq 0 ] && return 0
  log "installing ${want[*]} into $venv"
  "$venv/bin/pip" install --quiet "${want[@]}"
}

# venv_generate [--fresh] WHAT DIR FILES PINS SCRIPT ARG...: the fixture set named by the array FILES under
# DIR, each entry "NAME SHA256" (or just "NAME" for a file recomputed from the others, like a reference output,
# that only has to exist). When every file is there with its digest, nothing happens. Otherwise the venv gets
# the pinned packages of the array PINS, DIR is emptied first with --fresh (for a folder the set owns alone),
# scripts/SCRIPT writes the set with the venv's Python, and every digest is then required (a mismatch or a
# missing file stops the run).
venv_generate() {
  local fresh=0
  if [ "$1" = --fresh ]; then fresh=1 && shift; fi
  local what=$1 dir=$2
  local -n files=$3 pins=$4
  local script=$5
  shift 5
  local entry name sha ok=1
  for entry in "${files[@]}"; do
    read -r name sha <<<"$entry"
    if [ -n "$sha" ]; then verify "$dir/$name" "$sha" || ok=0; else [ -f "$dir/$name" ] || ok=0; fi
  done
  [ "$ok" = 1 ] && return 0
  [ ${#pins[@]} -eq 0 ] || venv_install "${pins[@]}"
  log "generating $what in $dir"
  if [ "$fresh" = 1 ]; then rm -rf "$dir"; fi
  "$venv/bin/python" "$here/$script" "$@"
  for entry in "${files[@]}"; do
    read -r name sha <<<"$entry"
    if [ -n "$sha" ]; then
      require_sha "$dir/$name" "$sha"
    elif [ ! -f "$dir/$name" ]; then
      log "$script did not write $dir/$name"
      exit 1
    fi
  done
}

fixtures_start=$SECONDS
for part in "$here"/fixtures.d/*.sh; do
  part_start=$SECONDS
  # shellcheck source=/dev/null
  source "$part"
  # The parts that did work say how long it took (a second run prints only the total).
  if ((SECONDS - part_start > 1)); then log "$(basename "$part" .sh): $((SECONDS - part_start)) s"; fi
done
log "fixtures ready in $AMBRES_FIXTURES ($((SECONDS - fixtures_start)) s)"
