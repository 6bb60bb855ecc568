#!/usr/bin/env bash
# Prints `--features` for every feature of every workspace package except the GPU back ends of llama.cpp
# (cuda, metal, vulkan), which need their toolkits at build time and cannot build on a CPU-only machine.
# Used by scripts/test.sh and .ci/run in place of --all-features.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
cargo metadata --format-version 1 --no-deps --offline 2>/dev/null | python3 -c '
import json, sys
meta = json.load(sys.stdin)
members = set(meta["workspace_members"])
gpu = {"cuda", "metal", "vulkan"}
feats = []
for pkg in meta["packages"]:
    if pkg["id"] not in members:
        continue
    for name in sorted(pkg["features"]):
        if name == "default" or name in gpu:
            continue
        feats.append(pkg["name"] + "/" + name)
print("--features", ",".join(feats))
'
