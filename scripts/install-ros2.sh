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
. scripts/zenohd-plugins.sh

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

# --- zenohd and the plugin -----------------------------------------------------------------------
install_zenohd "$cache"
bridge="$cache/ros2dds"
lib="$bridge/lib/libzenoh_plugin_ros2dds.so"
build_zenohd_plugin zenoh-plugin-ros2dds libzenoh_plugin_ros2dds.so "$bridge"

# A wrapper: zenohd with the plugin's folder, and the environment the bridge needs on loopback
# unless the caller sets it (see config/ros2dds-bridge.json5 for why each one).
mkdir -p "$bridge/bin"
cat > "$bridge/bin/zenoh-bridge-ros2dds.tmp" <<EOF
#!/usr/bin/env bash
# Written by kfml's scripts/install-ros2.sh. Usage: $bridge/bin/zenoh-bridge-ros2dds -c CONFIG -l ENDPOINT [zenohd options]
: "\${CYCLONEDDS_URI=<CycloneDDS><Domain><General><Interfaces><NetworkInterface address=\"127.0.0.1\"/></Interfaces></General></Domain></CycloneDDS>}"
: "\${ROS_DISTRO=kilted}"
export CYCLONEDDS_URI ROS_DISTRO
exec "$ZENOHD" --plugin-search-dir "$bridge/lib" "\$@"
EOF
chmod +x "$bridge/bin/zenoh-bridge-ros2dds.tmp"
mv "$bridge/bin/zenoh-bridge-ros2dds.tmp" "$bridge/bin/zenoh-bridge-ros2dds"

# Load check: zenohd must accept the plugin (same rustc, same zenoh). DDS discovery OFF, so the
# check sends nothing on any network.
CYCLONEDDS_URI='<CycloneDDS><Domain><General><Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces></General></Domain></CycloneDDS>' \
ROS_DISTRO=kilted ROS_DOMAIN_ID=231 check_zenohd_plugin ros2dds "$bridge/lib" \
    'plugins/ros2dds:{ros_automatic_discovery_range:"OFF",__required__:true}'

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
"$ZENOHD" --version 2>/dev/null | grep -v INFO || true
echo "$(cat "$bridge/BUILD_INFO") -> $lib ($(du -h "$lib" | cut -f1))"
"$py" -c 'import importlib.metadata as m
for p in ["ros-rclpy", "ros-rmw-fastrtps-cpp", "ros-fastdds", "ros-sensor-msgs", "ros-diagnostic-msgs", "eclipse-zenoh"]:
    print(p, m.version(p))'
echo "venv: $venv ($(du -sh "$venv" | cut -f1))"
echo "bridge: $bridge/bin/zenoh-bridge-ros2dds -c config/ros2dds-bridge.json5 -l tcp/127.0.0.1:PORT  (with ROS_DOMAIN_ID set)"
echo "nodes:  RMW_IMPLEMENTATION=rmw_fastrtps_cpp ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=... $py ..."
