#!/usr/bin/env bash
# Installs the facecompose GStreamer plugin so that gst-launch-1.0, gst-inspect-1.0 and
# applications find it without GST_PLUGIN_PATH:
#   bash scripts/install.sh           per user: ~/.local/share/gstreamer-1.0/plugins
#   sudo bash scripts/install.sh --system   for everyone: GStreamer's plugin directory
# (pkg-config --variable=pluginsdir gstreamer-1.0). It builds the release library first.
set -euo pipefail
cd "$(dirname "$0")/.."
case "${1:---user}" in
  --user) dir="${XDG_DATA_HOME:-$HOME/.local/share}/gstreamer-1.0/plugins" ;;
  --system) dir="$(pkg-config --variable=pluginsdir gstreamer-1.0)" ;;
  *) echo "usage: $0 [--user|--system]" >&2; exit 2 ;;
esac
cargo build --release --lib
mkdir -p "$dir"
# GStreamer names a plugin file libgst<name>.so; it finds gst_plugin_facecompose_get_desc.
# Stripped of its debug information: 22 MB, most of it the embedded default bundle.
install -m 644 -s target/release/libfacecompose.so "$dir/libgstfacecompose.so"
echo "installed $dir/libgstfacecompose.so"
# The registry is rebuilt on the next use; check that the element loads.
inspect=$(env -u GST_PLUGIN_PATH gst-inspect-1.0 facecompose)
sed -n 1,12p <<< "$inspect"
