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
zenoh_version=1.10.2

# --- zenohd, the host of the plugin (same build and place as .ci/run) -----------------------------
zenohd_root="$cache/zenohd-linger1"
zenohd="$zenohd_root/bin/zenohd"
if [ ! -x "$zenohd" ]; then
    TCP_LINGER_TIMEOUT=1 CARGO_TARGET_DIR="$cache/zenohd-build" \
        cargo install zenohd --version "$zenoh_version" --locked --root "$zenohd_root"
    rm -rf "$cache/zenohd-build"
fi

# --- the plugin ----------------------------------------------------------------------------------
storage="$cache/storage"
lib="$storage/lib/libzenoh_plugin_storage_manager.so"
stamp="zenoh-plugin-storage-manager $zenoh_version, $(rustc --version)"
if [ ! -f "$lib" ] || [ "$(cat "$storage/BUILD_INFO" 2>/dev/null)" != "$stamp" ]; then
    build="$cache/storage-build"
    rm -rf "$build"
    mkdir -p "$build/fetch/src"
    # cargo brings the crate's source into its registry through a throwaway package depending on it
    cat > "$build/fetch/Cargo.toml" <<EOF
[package]
name = "storage-fetch"
version = "0.0.0"
edition = "2021"
publish = false

[dependencies]
zenoh-plugin-storage-manager = { version = "=$zenoh_version", default-features = false }
EOF
    : > "$build/fetch/src/lib.rs"
    cargo fetch --quiet --manifest-path "$build/fetch/Cargo.toml"
    src=$(cargo metadata --format-version 1 --manifest-path "$build/fetch/Cargo.toml" |
        python3 -c 'import json, sys, os
m = json.load(sys.stdin)
print(next(os.path.dirname(p["manifest_path"]) for p in m["packages"] if p["name"] == "zenoh-plugin-storage-manager"))')
    # built from a copy with the crate's own Cargo.lock (the versions its authors tested), default
    # features (see above)
    cp -r "$src" "$build/src"
    start=$SECONDS
    CARGO_TARGET_DIR="$build/target" cargo build --release --locked --lib --manifest-path "$build/src/Cargo.toml"
    echo "built the plugin in $((SECONDS - start)) s"
    mkdir -p "$storage/lib"
    cp "$build/target/release/libzenoh_plugin_storage_manager.so" "$lib.tmp"
    mv "$lib.tmp" "$lib"
    echo "$stamp" > "$storage/BUILD_INFO"
    rm -rf "$build"
fi

# Load check: zenohd must accept the plugin (same rustc, same zenoh), with one memory storage.
# Loopback only, no multicast scouting; zenohd logs to stdout.
check_log=$(mktemp)
set +e
RUST_LOG=info timeout 10 "$zenohd" --plugin-search-dir "$storage/lib" -P storage_manager \
    --no-multicast-scouting -l tcp/127.0.0.1:0 \
    --cfg 'plugins/storage_manager/storages/kfml_install_check:{key_expr:"kfml/install-check/**",volume:"memory"}' \
    >"$check_log" 2>&1 &
check_pid=$!
for _ in $(seq 50); do
    grep -q 'Successfully started plugin storage_manager' "$check_log" && break
    kill -0 "$check_pid" 2>/dev/null || break
    sleep 0.2
done
loaded=$(grep -c 'Successfully started plugin storage_manager' "$check_log")
kill "$check_pid" 2>/dev/null
wait "$check_pid" 2>/dev/null
set -e
if [ "$loaded" = 0 ]; then
    echo "zenohd did not load the storage_manager plugin:" >&2
    sed 's/\x1b\[[0-9;]*m//g' "$check_log" | tail -20 >&2
    rm -f "$check_log"
    exit 1
fi
rm -f "$check_log"

# --- versions ------------------------------------------------------------------------------------
"$zenohd" --version 2>/dev/null | grep -v INFO || true
echo "$(cat "$storage/BUILD_INFO") -> $lib ($(du -h "$lib" | cut -f1))"
echo "router: $zenohd --plugin-search-dir $storage/lib -c CONFIG --no-multicast-scouting -l tcp/127.0.0.1:PORT"
echo "        (CONFIG with plugins.storage_manager.storages.NAME: {key_expr: \"...\", volume: \"memory\"})"
