#!/usr/bin/env bash
# The test suite. Tests that need the real face data find it at ../shared/data or
# $FACECOMPOSE_DATA and say SKIPPED when it is absent.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
cargo test --locked
