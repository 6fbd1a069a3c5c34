#!/usr/bin/env bash
# The test suite. Tests that need the real face data find it at ../shared/data or
# $FACECOMPOSE_DATA and say SKIPPED when it is absent.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
cargo test --locked
# Once more with the portable loops forced, so that on a machine with AVX2 (where the run
# above takes the vector loops) the portable ones run the element and the fits too.
FACECOMPOSE_PORTABLE=1 cargo test --locked --lib --test element --test fitting --test no_alloc
