# Shared settings for scripts/test.sh and .ci/run (sourced): caches outside the clone.
export AMBRES_CACHE="${AMBRES_CACHE:-$HOME/.cache/ambres}"
export AMBRES_FIXTURES="$AMBRES_CACHE/fixtures"
# llama.cpp's cmake build picks up ccache; these make hits work across clone folders.
export CCACHE_DIR="${CCACHE_DIR:-$AMBRES_CACHE/ccache}"
export CCACHE_BASEDIR="${CCACHE_BASEDIR:-$PWD}"
export CCACHE_NOHASHDIR=1
