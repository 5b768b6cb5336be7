# Sourced (not run) by .ci/run, scripts/install-ros2.sh and scripts/install-storage.sh: zenohd and
# its plugins under one cache folder, each built once and reused when present.
#
# A zenohd plugin (.so) loads only into a zenohd built by the same rustc and zenoh version, so a
# plugin is rebuilt when the toolchain changes (its BUILD_INFO stamp names both).

zenoh_version=1.10.2

# zenohd 1.10.2 under $1/zenohd-linger1, built with a 1 s TCP linger (Zenoh's default is 10 s, a
# compile-time setting): a router that closes the link of a peer cut off the network otherwise
# blocks in close() for the linger and keeps the peer's liveliness token that long (see
# config/fleet-zenohd.json5). Sets ZENOHD to the binary.
install_zenohd() {
    local root="$1/zenohd-linger1"
    ZENOHD="$root/bin/zenohd"
    if [ ! -x "$ZENOHD" ]; then
        TCP_LINGER_TIMEOUT=1 CARGO_TARGET_DIR="$1/zenohd-build" \
            cargo install zenohd --version "$zenoh_version" --locked --root "$root"
        rm -rf "$1/zenohd-build"
    fi
}

# build_zenohd_plugin CRATE LIB DIR: the plugin crate CRATE (crates.io, $zenoh_version) built as
# DIR/lib/LIB, unless DIR/BUILD_INFO says it is there for this rustc. The source comes into
# cargo's registry through a throwaway package depending on it, and is built from a copy with the
# crate's own Cargo.lock (the versions its authors tested) and its default features (which declare
# the plugin's entry point and give zenoh the features zenohd has). The build folder is removed.
build_zenohd_plugin() {
    local crate="$1" lib="$2" dir="$3"
    local stamp="$crate $zenoh_version, $(rustc --version)"
    if [ -f "$dir/lib/$lib" ] && [ "$(cat "$dir/BUILD_INFO" 2>/dev/null)" = "$stamp" ]; then
        return
    fi
    local build="$dir-build"
    rm -rf "$build"
    mkdir -p "$build/fetch/src"
    cat > "$build/fetch/Cargo.toml" <<TOML
[package]
name = "plugin-fetch"
version = "0.0.0"
edition = "2021"
publish = false

[dependencies]
$crate = { version = "=$zenoh_version", default-features = false }
TOML
    : > "$build/fetch/src/lib.rs"
    cargo fetch --quiet --manifest-path "$build/fetch/Cargo.toml"
    local src
    src=$(cargo metadata --format-version 1 --manifest-path "$build/fetch/Cargo.toml" |
        CRATE="$crate" python3 -c 'import json, os, sys
m = json.load(sys.stdin)
print(next(os.path.dirname(p["manifest_path"]) for p in m["packages"] if p["name"] == os.environ["CRATE"]))')
    cp -r "$src" "$build/src"
    local start=$SECONDS
    CARGO_TARGET_DIR="$build/target" cargo build --release --locked --lib \
        --manifest-path "$build/src/Cargo.toml"
    echo "built $crate in $((SECONDS - start)) s"
    mkdir -p "$dir/lib"
    cp "$build/target/release/$lib" "$dir/lib/$lib.tmp"
    mv "$dir/lib/$lib.tmp" "$dir/lib/$lib"
    echo "$stamp" > "$dir/BUILD_INFO"
    rm -rf "$build"
}

# check_zenohd_plugin NAME DIR CFG: zenohd ($ZENOHD) starts plugin NAME from DIR with the
# `--cfg` value CFG, on loopback with no multicast scouting (zenohd logs to stdout); exits the
# script with zenohd's last lines if it does not. Environment set before the call reaches zenohd.
check_zenohd_plugin() {
    local name="$1" dir="$2" cfg="$3"
    local log
    log=$(mktemp)
    set +e
    RUST_LOG=info timeout 10 "$ZENOHD" --plugin-search-dir "$dir" -P "$name" \
        --no-multicast-scouting -l tcp/127.0.0.1:0 --cfg "$cfg" >"$log" 2>&1 &
    local pid=$!
    for _ in $(seq 50); do
        grep -q "Successfully started plugin $name" "$log" && break
        kill -0 "$pid" 2>/dev/null || break
        sleep 0.2
    done
    local loaded
    loaded=$(grep -c "Successfully started plugin $name" "$log")
    kill "$pid" 2>/dev/null
    wait "$pid" 2>/dev/null
    set -e
    if [ "$loaded" = 0 ]; then
        echo "zenohd did not load the $name plugin:" >&2
        sed 's/\x1b\[[0-9;]*m//g' "$log" | tail -20 >&2
        rm -f "$log"
        exit 1
    fi
    rm -f "$log"
}
