#!/usr/bin/env bash
# Installs what the ROS 2 tests use, under ${KFML_CACHE:-$HOME/.cache/kfml}, reusing what is there:
#   - zenohd 1.10.2 (zenohd-linger1/, the same build as .ci/run's) as the bridge's host;
#   - zenoh-plugin-ros2dds 1.10.2 (ros2dds/lib/libzenoh_plugin_ros2dds.so), the ROS 2 <-> Zenoh
#     bridge loaded into it, and a wrapper ros2dds/bin/zenoh-bridge-ros2dds;
#   - a venv ros-venv/ with rclpy (the Kilted wheels on PyPI), Fast DDS (rmw_fastrtps_cpp),
#     sensor_msgs, diagnostic_msgs and eclipse-zenoh 1.10.2.
# The bridge binary zenoh-bridge-ros2dds is not on crates.io, only the plugin crate is; the plugin
# must be built by the same rustc as zenohd (the loader refuses it otherwise), so it is rebuilt when
# the toolchain changes. Cold: about 10 min for the plugin on 2 cores (plus zenohd if missing),
# well under a minute for the venv. Needs root for apt-get on a fresh Debian machine.
#
#   scripts/install-ros2.sh            # then see the lines it prints last
set -euo pipefail
cd "$(dirname "$0")/.."
cache="${KFML_CACHE:-$HOME/.cache/kfml}"
mkdir -p "$cache"
zenoh_version=1.10.2

# --- Debian packages, only those missing ---------------------------------------------------------
# cmake, make and a C/C++ compiler build CycloneDDS inside the cyclors crate; bindgen there loads
# libclang; python3-venv gives the venv its pip.
need=()
command -v cmake >/dev/null || need+=(cmake)
command -v make >/dev/null || need+=(make)
command -v cc >/dev/null || need+=(gcc)
command -v c++ >/dev/null || need+=(g++)
# (grep without -q reads all of ldconfig's output: no SIGPIPE under pipefail)
ldconfig -p 2>/dev/null | grep -E 'libclang(-[0-9.]+)?\.so' >/dev/null || need+=(libclang-dev)
python3 -c 'import ensurepip' 2>/dev/null || need+=(python3-venv)
if [ ${#need[@]} -gt 0 ]; then
    echo "apt-get install ${need[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
fi

# --- zenohd, the host of the plugin (same build and place as .ci/run) -----------------------------
zenohd_root="$cache/zenohd-linger1"
zenohd="$zenohd_root/bin/zenohd"
if [ ! -x "$zenohd" ]; then
    TCP_LINGER_TIMEOUT=1 CARGO_TARGET_DIR="$cache/zenohd-build" \
        cargo install zenohd --version "$zenoh_version" --locked --root "$zenohd_root"
    rm -rf "$cache/zenohd-build"
fi

# --- the plugin ----------------------------------------------------------------------------------
bridge="$cache/ros2dds"
lib="$bridge/lib/libzenoh_plugin_ros2dds.so"
stamp="zenoh-plugin-ros2dds $zenoh_version, $(rustc --version)"
if [ ! -f "$lib" ] || [ "$(cat "$bridge/BUILD_INFO" 2>/dev/null)" != "$stamp" ]; then
    build="$cache/ros2dds-build"
    rm -rf "$build"
    mkdir -p "$build/fetch/src"
    # cargo brings the crate's source into its registry through a throwaway package depending on it
    cat > "$build/fetch/Cargo.toml" <<EOF
[package]
name = "ros2dds-fetch"
version = "0.0.0"
edition = "2021"
publish = false

[dependencies]
zenoh-plugin-ros2dds = { version = "=$zenoh_version", default-features = false }
EOF
    : > "$build/fetch/src/lib.rs"
    cargo fetch --quiet --manifest-path "$build/fetch/Cargo.toml"
    src=$(cargo metadata --format-version 1 --manifest-path "$build/fetch/Cargo.toml" |
        python3 -c 'import json, sys, os
m = json.load(sys.stdin)
print(next(os.path.dirname(p["manifest_path"]) for p in m["packages"] if p["name"] == "zenoh-plugin-ros2dds"))')
    # built from a copy with the crate's own Cargo.lock (the versions its authors tested)
    cp -r "$src" "$build/src"
    start=$SECONDS
    CARGO_TARGET_DIR="$build/target" cargo build --release --locked --lib --manifest-path "$build/src/Cargo.toml"
    echo "built the plugin in $((SECONDS - start)) s"
    mkdir -p "$bridge/lib"
    cp "$build/target/release/libzenoh_plugin_ros2dds.so" "$lib.tmp"
    mv "$lib.tmp" "$lib"
    echo "$stamp" > "$bridge/BUILD_INFO"
    rm -rf "$build"
fi

# A wrapper: zenohd with the plugin's folder, and the environment the bridge needs on loopback
# unless the caller sets it (see config/ros2dds-bridge.json5 for why each one).
mkdir -p "$bridge/bin"
cat > "$bridge/bin/zenoh-bridge-ros2dds.tmp" <<EOF
#!/usr/bin/env bash
# Written by kfml's scripts/install-ros2.sh. Usage: $bridge/bin/zenoh-bridge-ros2dds -c CONFIG -l ENDPOINT [zenohd options]
: "\${CYCLONEDDS_URI=<CycloneDDS><Domain><General><Interfaces><NetworkInterface address=\"127.0.0.1\"/></Interfaces></General></Domain></CycloneDDS>}"
: "\${ROS_DISTRO=kilted}"
export CYCLONEDDS_URI ROS_DISTRO
exec "$zenohd" --plugin-search-dir "$bridge/lib" "\$@"
EOF
chmod +x "$bridge/bin/zenoh-bridge-ros2dds.tmp"
mv "$bridge/bin/zenoh-bridge-ros2dds.tmp" "$bridge/bin/zenoh-bridge-ros2dds"

# Load check: zenohd must accept the plugin (same rustc, same zenoh). DDS discovery OFF, so the
# check sends nothing on any network.
check_log=$(mktemp)
set +e
CYCLONEDDS_URI='<CycloneDDS><Domain><General><Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces></General></Domain></CycloneDDS>' \
ROS_DISTRO=kilted ROS_DOMAIN_ID=231 RUST_LOG=info timeout 10 "$zenohd" --plugin-search-dir "$bridge/lib" -P ros2dds \
    --no-multicast-scouting -l tcp/127.0.0.1:0 \
    --cfg 'plugins/ros2dds:{ros_automatic_discovery_range:"OFF",__required__:true}' >"$check_log" 2>&1 &
check_pid=$!
for _ in $(seq 50); do
    grep -q 'Successfully started plugin ros2dds' "$check_log" && break
    kill -0 "$check_pid" 2>/dev/null || break
    sleep 0.2
done
loaded=$(grep -c 'Successfully started plugin ros2dds' "$check_log")
kill "$check_pid" 2>/dev/null
wait "$check_pid" 2>/dev/null
set -e
if [ "$loaded" = 0 ]; then
    echo "zenohd did not load the ros2dds plugin:" >&2
    sed 's/\x1b\[[0-9;]*m//g' "$check_log" | tail -20 >&2
    rm -f "$check_log"
    exit 1
fi
rm -f "$check_log"

# --- the Python venv with rclpy ------------------------------------------------------------------
venv="$cache/ros-venv"
py="$venv/bin/python"
if ! "$py" -c 'import rclpy, rmw_fastrtps_cpp, sensor_msgs.msg, diagnostic_msgs.msg, zenoh' 2>/dev/null; then
    rm -rf "$venv"
    python3 -m venv "$venv"
    "$py" -m pip install --quiet --disable-pip-version-check \
        ros-rclpy==9.1.2 ros-rmw-fastrtps-cpp==9.3.3 ros-sensor-msgs==5.5.1 ros-diagnostic-msgs==5.5.1 \
        "eclipse-zenoh==$zenoh_version"
fi
# rclpy from wheels needs no sourced setup.bash; a smoke check that a node can be made
RMW_IMPLEMENTATION=rmw_fastrtps_cpp ROS_AUTOMATIC_DISCOVERY_RANGE=OFF ROS_DOMAIN_ID=231 "$py" -c '
import rclpy
rclpy.init()
node = rclpy.create_node("kfml_install_check")
node.destroy_node()
rclpy.shutdown()'

# --- versions ------------------------------------------------------------------------------------
"$zenohd" --version 2>/dev/null | grep -v INFO || true
echo "$(cat "$bridge/BUILD_INFO") -> $lib ($(du -h "$lib" | cut -f1))"
"$py" -c 'import importlib.metadata as m
for p in ["ros-rclpy", "ros-rmw-fastrtps-cpp", "ros-fastdds", "ros-sensor-msgs", "ros-diagnostic-msgs", "eclipse-zenoh"]:
    print(p, m.version(p))'
echo "venv: $venv ($(du -sh "$venv" | cut -f1))"
echo "bridge: $bridge/bin/zenoh-bridge-ros2dds -c config/ros2dds-bridge.json5 -l tcp/127.0.0.1:PORT  (with ROS_DOMAIN_ID set)"
echo "nodes:  RMW_IMPLEMENTATION=rmw_fastrtps_cpp ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=... $py ..."
