#!/usr/bin/env bash
# Installs zenohd's storage manager plugin under ${KFML_CACHE:-$HOME/.cache/kfml}, reusing what is there:
#   - zenohd 1.10.2 (zenohd-linger1/, the same build as .ci/run's) as the plugin's host;
#   - zenoh-plugin-storage-manager 1.10.2 (storage/lib/libzenoh_plugin_storage_manager.so), which
#     includes the "memory" volume (backend) statically; other backends are separate plugins.
# The crate is a cdylib + rlib; its default features ("dynamic_plugin", which declares the plugin's
# entry point, and "zenoh/default", the same zenoh features as zenohd's) are the ones zenohd needs.
# The plugin must be built by the same rustc and zenoh as zenohd (the loader refuses it otherwise),
# so it is rebuilt when the toolchain changes. Cold: about 13 min on 2 cores (plus zenohd if missing).
#
#   scripts/install-storage.sh         # then see the lines it prints last
set -euo pipefail
cd "$(dirname "$0")/.."
cache="${KFML_CACHE:-$HOME/.cache/kfml}"
mkdir -p "$cache"
. scripts/zenohd-plugins.sh

install_zenohd "$cache"
storage="$cache/storage"
lib="$storage/lib/libzenoh_plugin_storage_manager.so"
build_zenohd_plugin zenoh-plugin-storage-manager libzenoh_plugin_storage_manager.so "$storage"
# zenohd must accept it, with one memory storage
check_zenohd_plugin storage_manager "$storage/lib" \
    'plugins/storage_manager/storages/kfml_install_check:{key_expr:"kfml/install-check/**",volume:"memory"}'

# --- versions ------------------------------------------------------------------------------------
"$ZENOHD" --version 2>/dev/null | grep -v INFO || true
echo "$(cat "$storage/BUILD_INFO") -> $lib ($(du -h "$lib" | cut -f1))"
echo "router: $ZENOHD --plugin-search-dir $storage/lib -c CONFIG --no-multicast-scouting -l tcp/127.0.0.1:PORT"
echo "        (CONFIG with plugins.storage_manager.storages.NAME: {key_expr: \"...\", volume: \"memory\"})"
