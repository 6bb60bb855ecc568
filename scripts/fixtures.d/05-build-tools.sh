# Build tools for the llama.cpp backend: llama-cpp-sys-2 compiles llama.cpp with cmake, generates its bindings
# with libclang, and its cmake build picks up ccache (rebuilds ~30 s instead of ~6 min on 2 cores; the cache
# lives in $CCACHE_DIR, set by scripts/env.sh). Sourced by scripts/fixtures.sh.
apt_install cmake libclang-dev ccache
