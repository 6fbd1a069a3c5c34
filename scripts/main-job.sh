#!/usr/bin/env bash
# The main job: build the project, then show the shipped default bundle (what it holds,
# and its pictures in target/render/). With the face data at ../shared/data (where the
# manifests in models/ look for it), it also rebuilds the default bundle from its
# manifest and measures the generic shape model on faces68/test.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release
bin=target/release/facecompose
$bin inspect models/default.fcb
$bin render models/default.fcb -o target/render
data=../shared/data
if [ -d "$data/faces68" ]; then
  $bin build models/default.toml -o target/default.fcb
  $bin eval shape target/default.fcb "$data/faces68/test"
else
  echo "face data not found at $data: skipping the rebuild and the evaluation"
fi
