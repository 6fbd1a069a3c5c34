#!/usr/bin/env bash
# Fuzzes the bundle loader for SECONDS (default 300) with cargo-fuzz, seeded with the
# regression corpus and a valid bundle. A crash leaves its input in
# fuzz/artifacts/bundle_load/: add it to tests/corpus/bundle/ once fixed.
set -euo pipefail
cd "$(dirname "$0")"
seconds="${1:-300}"
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
mkdir -p corpus/bundle_load
cp ../tests/corpus/bundle/* seeds/* corpus/bundle_load/
# cargo-fuzz needs nightly flags; the stable toolchain accepts them this way.
RUSTC_BOOTSTRAP=1 cargo fuzz run bundle_load corpus/bundle_load -- \
  -max_total_time="$seconds" -rss_limit_mb=2048 -max_len=262144
