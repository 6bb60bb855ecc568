# Shared settings for scripts/test.sh and .ci/run (sourced): caches outside the clone.
export AMBRES_CACHE="${AMBRES_CACHE:-$HOME/.cache/ambres}"
export AMBRES_FIXTURES="$AMBRES_CACHE/fixtures"
# llama.cpp's cmake build picks up ccache; these make hits work across clone folders.
export CCACHE_DIR="${CCACHE_DIR:-$AMBRES_CACHE/ccache}"
export CCACHE_BASEDIR="${CCACHE_BASEDIR:-$PWD}"
export CCACHE_NOHASHDIR=1
# The JSON-Schema-Test-Suite is read from beside the repository (../shared/json-schema-test-suite, never
# copied in); a clone made elsewhere (e.g. under /tmp) finds it beside the checkout it was cloned from.
if [ -z "${AMBRES_JSON_SCHEMA_TEST_SUITE:-}" ] && [ ! -d "$PWD/../shared/json-schema-test-suite" ]; then
  ambres_origin=$(git config --get remote.origin.url 2>/dev/null || true)
  if [ -n "$ambres_origin" ] && [ -d "$ambres_origin/../shared/json-schema-test-suite" ]; then
    AMBRES_JSON_SCHEMA_TEST_SUITE="$(cd "$ambres_origin/../shared/json-schema-test-suite" && pwd)"
    export AMBRES_JSON_SCHEMA_TEST_SUITE
  fi
  unset ambres_origin
fi
