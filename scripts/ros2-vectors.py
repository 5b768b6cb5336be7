#!/usr/bin/env python3
"""ROS 2 test vectors from two independent encoders: CDR bytes and RIHS01 type hashes.

Builds sensor_msgs/msg/JointState and diagnostic_msgs/msg/DiagnosticArray messages, serializes
each with rosbags (pure Python, its ROS 2 Kilted typestore, little-endian CDR) and with rclpy
(rclpy.serialization.serialize_message, i.e. the Fast-CDR type support that rmw_fastrtps_cpp and
rmw_zenoh_cpp use), asserts that the two byte strings agree (identical but for the value of
alignment padding and junk after the message's end, see below) and writes them to
tests/data/ros2/cdr-vectors.json. The "cdr" hex is the whole serialized message, including the
4-byte encapsulation header (00 01 00 00 = CDR little-endian).

Alignment padding: Fast-CDR skips padding bytes without writing them, so rclpy's output holds
whatever was in its (uninitialized) buffer there, while rosbags writes zeros. A third encoder
below (`CdrWriter`, a minimal one for these types) marks where the padding lies; the script
asserts that rosbags equals it byte for byte, that rclpy equals it on every byte that is not
padding, that each side decodes the other's bytes (rclpy deserializes rosbags' bytes back to
the message and rosbags deserializes rclpy's bytes to re-serialize the same bytes). The vectors
keep rosbags' bytes, i.e. zero padding; a decoder must ignore the padding's value.

Trailing bytes: rclpy's serialize_message can return more bytes than the message holds, since
rmw_serialize reports the type support's size estimate, not the serialized length (the estimate
counts alignment before an empty sequence of doubles). Those bytes are junk; the comparison
stops at the message's end. A decoder must accept trailing bytes after the message (rmw_zenoh's
publish_serialized_message forwards a serialized message's buffer_length as is).

It also copies the RIHS01 hash and type description that the interface wheels ship
(share/<pkg>/msg/<Type>.json) for every type used into tests/data/ros2/type-hashes.json, and
checks each shipped hash against `rihs01()` below, a re-implementation of rosidl's
calculate_type_hash (rosidl_generator_type_description/__init__.py) written the way a port would
do it (canonical JSON built by hand, references collected and sorted), against rosidl's own
calculate_type_hash (the wheel ros-rosidl-generator-type-description comes with rclpy) and
against rosbags' Typestore.hash_rihs01.

Run it in a virtual environment of its own (Python 3.11; keep the environment outside the
repository). The outputs go to tests/data/ros2/ beside this script's folder:

    python3 -m venv ros2-vec-venv && . ros2-vec-venv/bin/activate
    pip install 'rosbags>=0.11,<0.12' ros-rclpy ros-rmw-fastrtps-cpp ros-sensor-msgs \
        ros-diagnostic-msgs
    python scripts/ros2-vectors.py
"""
import hashlib
import json
import os
import sys
from pathlib import Path

# rclpy loads an RMW implementation for some imports; the wheels ship Fast DDS.
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")

import numpy as np  # noqa: E402  (a rosbags dependency)
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
OUT_DIR = ROOT / "tests" / "data" / "ros2"

TYPES = [
    "sensor_msgs/msg/JointState",
    "diagnostic_msgs/msg/DiagnosticArray",
    "diagnostic_msgs/msg/DiagnosticStatus",
    "diagnostic_msgs/msg/KeyValue",
    "std_msgs/msg/Header",
    "builtin_interfaces/msg/Time",
]

# ---------------------------------------------------------------------------------------------
# RIHS01


def _json_str(s):
    # json.dumps(ensure_ascii=True) of one string: '"' and '\\' escaped, control characters as
    # \n, \t, ... or \u00XX, every non-ASCII code point as \uXXXX (UTF-16 surrogate pairs).
    return json.dumps(s, ensure_ascii=True)


def _type_description_repr(td):
    fields = []
    for f in td["fields"]:
        t = f["type"]
        fields.append(
            '{"name": %s, "type": {"type_id": %d, "capacity": %d, "string_capacity": %d, '
            '"nested_type_name": %s}}'
            % (
                _json_str(f["name"]),
                t["type_id"],
                t["capacity"],
                t["string_capacity"],
                _json_str(t["nested_type_name"]),
            )
        )
    return '{"type_name": %s, "fields": [%s]}' % (_json_str(td["type_name"]), ", ".join(fields))


def rihs01_repr(main, known):
    """The exact text that RIHS01 hashes, for the type description `main`.

    `known` maps type names to individual type descriptions ({"type_name", "fields"}); the
    referenced types of `main` are its nested types, transitively, sorted by name. Field
    default values play no part (rosidl deletes them before hashing).
    """
    refs = set()
    queue = [f["type"]["nested_type_name"] for f in main["fields"] if f["type"]["nested_type_name"]]
    while queue:
        name = queue.pop()
        if name in refs:
            continue
        refs.add(name)
        queue.extend(
            f["type"]["nested_type_name"]
            for f in known[name]["fields"]
            if f["type"]["nested_type_name"]
        )
    referenced = ", ".join(_type_description_repr(known[n]) for n in sorted(refs))
    return '{"type_description": %s, "referenced_type_descriptions": [%s]}' % (
        _type_description_repr(main),
        referenced,
    )


def rihs01(type_description_msg):
    """RIHS01 hash string ("RIHS01_" + 64 lowercase hex digits) of a shipped type_description_msg."""
    main = type_description_msg["type_description"]
    known = {td["type_name"]: td for td in type_description_msg["referenced_type_descriptions"]}
    known[main["type_name"]] = main
    text = rihs01_repr(main, known)
    return "RIHS01_" + hashlib.sha256(text.encode("utf-8")).hexdigest()


# ---------------------------------------------------------------------------------------------
# Shipped type descriptions


def share_dir():
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("std_msgs")).parent
    except Exception:  # pragma: no cover - the wheels install share/ under the prefix
        return Path(sys.prefix) / "share"


def type_hashes(typestore):
    share = share_dir()
    out = {}
    for name in TYPES:
        pkg, _, typ = name.split("/")
        shipped = json.loads((share / pkg / "msg" / f"{typ}.json").read_text(encoding="utf-8"))
        desc = shipped["type_description_msg"]
        assert desc["type_description"]["type_name"] == name, name
        ship_hash = next(h["hash_string"] for h in shipped["type_hashes"] if h["type_name"] == name)
        ours = rihs01(desc)
        assert ours == ship_hash, (name, ours, ship_hash)
        assert typestore.hash_rihs01(name) == ship_hash, (name, typestore.hash_rihs01(name))
        try:
            from rosidl_generator_type_description import calculate_type_hash

            assert calculate_type_hash(desc) == ship_hash, name
        except ImportError:  # pragma: no cover - not a dependency of the message wheels
            pass
        out[name] = {"rihs01": ship_hash, "type_description_msg": desc}
    return out


# ---------------------------------------------------------------------------------------------
# Messages

JOINT_STATES = [
    {
        "name": "one_joint",
        "header": {"sec": 1700000000, "nanosec": 123456789, "frame_id": "base_link"},
        "name_": ["j1"],
        "position": [0.5],
        "velocity": [0.0],
        "effort": [-1.25],
    },
    {
        "name": "three_joints_name_lengths_1_2_3",
        "header": {"sec": 1, "nanosec": 2, "frame_id": "world"},
        "name_": ["a", "bb", "ccc"],
        "position": [-0.0, 1e-300, 1.7976931348623157e308],
        "velocity": [1e300, -2.5, 3.0],
        "effort": [0.1, -0.2, 5e-324],
    },
    {
        "name": "empty_velocity_and_effort",
        "header": {"sec": 42, "nanosec": 999999999, "frame_id": ""},
        "name_": ["x", "y"],
        "position": [1.0, -2.0],
        "velocity": [],
        "effort": [],
    },
    {
        "name": "empty_velocity_only",
        "header": {"sec": 2147483647, "nanosec": 0, "frame_id": "odom"},
        "name_": ["wheel_left", "wheel_right"],
        "position": [3.141592653589793, -3.141592653589793],
        "velocity": [],
        "effort": [0.25, 1234567.875],
    },
    {
        "name": "all_empty",
        "header": {"sec": 0, "nanosec": 0, "frame_id": ""},
        "name_": [],
        "position": [],
        "velocity": [],
        "effort": [],
    },
    {
        "name": "negative_sec",
        "header": {"sec": -1, "nanosec": 500000000, "frame_id": "ab"},
        "name_": ["abcd", "abcde"],
        "position": [-1e-12, 6.02214076e23],
        "velocity": [-0.0, 0.0],
        "effort": [1.5, -1.5],
    },
]

DIAGNOSTIC_ARRAYS = [
    {
        "name": "no_status",
        "header": {"sec": 1700000000, "nanosec": 1, "frame_id": ""},
        "status": [],
    },
    {
        "name": "one_status_two_values",
        "header": {"sec": 1700000001, "nanosec": 250000000, "frame_id": "base_link"},
        "status": [
            {
                "level": 0,
                "name": "kfml",
                "message": "OK",
                "hardware_id": "hw-1",
                "values": [{"key": "a", "value": "1"}, {"key": "bb", "value": "two"}],
            }
        ],
    },
    {
        "name": "three_statuses_levels_0_1_2",
        "header": {"sec": 1700000002, "nanosec": 999999999, "frame_id": "map"},
        "status": [
            {
                "level": 0,
                "name": "kfml/robot-7",
                "message": "all parameters nominal",
                "hardware_id": "",
                "values": [
                    {"key": "theta", "value": "θ = 0.5 rad"},
                    {"key": "window", "value": "200"},
                ],
            },
            {
                "level": 1,
                "name": "kfml/robot-7/joint 2",
                "message": "friction drift: 12 % above baseline",
                "hardware_id": "",
                "values": [],
            },
            {
                "level": 2,
                "name": "kfml/robot-8",
                "message": "fault detected (p < 0.001)",
                "hardware_id": "serial:0042",
                "values": [{"key": "", "value": ""}, {"key": "µ", "value": "Δθ=−3°"}],
            },
        ],
    },
    {
        # The body ends 2 bytes past a multiple of 4: rclpy and rosbags add no final padding.
        "name": "body_not_a_multiple_of_4",
        "header": {"sec": 0, "nanosec": 0, "frame_id": ""},
        "status": [
            {"level": 0, "name": "a", "message": "", "hardware_id": "",
             "values": [{"key": "k", "value": "v"}]}
        ],
    },
    {
        "name": "stale_status",
        "header": {"sec": 0, "nanosec": 0, "frame_id": "x"},
        "status": [
            {"level": 3, "name": "kfml/robot-9", "message": "", "hardware_id": "h", "values": []}
        ],
    },
]


def joint_state_json(c):
    return {
        "header": {
            "stamp": {"sec": c["header"]["sec"], "nanosec": c["header"]["nanosec"]},
            "frame_id": c["header"]["frame_id"],
        },
        "name": c["name_"],
        "position": c["position"],
        "velocity": c["velocity"],
        "effort": c["effort"],
    }


def diagnostic_array_json(c):
    return {
        "header": {
            "stamp": {"sec": c["header"]["sec"], "nanosec": c["header"]["nanosec"]},
            "frame_id": c["header"]["frame_id"],
        },
        "status": c["status"],
    }


def rclpy_header(h):
    return Header(stamp=Time(sec=h["sec"], nanosec=h["nanosec"]), frame_id=h["frame_id"])


def rosbags_header(ts, h):
    return ts.types["std_msgs/msg/Header"](
        stamp=ts.types["builtin_interfaces/msg/Time"](sec=h["sec"], nanosec=h["nanosec"]),
        frame_id=h["frame_id"],
    )


def f64(values):
    return np.array(values, dtype=np.float64)


class CdrWriter:
    """Minimal little-endian CDR (XCDR1) writer that records which bytes are alignment padding.

    Alignment is relative to the end of the 4-byte encapsulation header.
    """

    def __init__(self):
        self.buf = bytearray(b"\x00\x01\x00\x00")
        self.pad = [False] * 4

    def _align(self, n):
        while (len(self.buf) - 4) % n:
            self.buf.append(0)
            self.pad.append(True)

    def _put(self, data):
        self.buf += data
        self.pad += [False] * len(data)

    def u8(self, v):
        self._put(int(v).to_bytes(1, "little"))

    def i32(self, v):
        self._align(4)
        self._put(int(v).to_bytes(4, "little", signed=True))

    def u32(self, v):
        self._align(4)
        self._put(int(v).to_bytes(4, "little"))

    def f64_seq(self, values):
        self.u32(len(values))
        if values:
            self._align(8)
            self._put(np.array(values, dtype="<f8").tobytes())

    def string(self, s):
        data = s.encode("utf-8") + b"\x00"
        self.u32(len(data))
        self._put(data)

    def header(self, h):
        self.i32(h["sec"])
        self.u32(h["nanosec"])
        self.string(h["frame_id"])


def walk_joint_state(c):
    w = CdrWriter()
    w.header(c["header"])
    w.u32(len(c["name_"]))
    for n in c["name_"]:
        w.string(n)
    for key in ("position", "velocity", "effort"):
        w.f64_seq(c[key])
    return w


def walk_diagnostic_array(c):
    w = CdrWriter()
    w.header(c["header"])
    w.u32(len(c["status"]))
    for s in c["status"]:
        w.u8(s["level"])
        w.string(s["name"])
        w.string(s["message"])
        w.string(s["hardware_id"])
        w.u32(len(s["values"]))
        for v in s["values"]:
            w.string(v["key"])
            w.string(v["value"])
    return w


def check_same(name, ours, theirs, walk):
    """rosbags == CdrWriter exactly; rclpy == CdrWriter on every byte but padding.

    rclpy may return more bytes than the message holds: rmw_serialize sets the length to the
    type support's estimate, which counts alignment before the elements of an empty sequence of
    8-byte values too. The bytes after the message are junk and are not compared.
    """
    assert bytes(walk.buf) == ours, (name, "rosbags", ours.hex(), bytes(walk.buf).hex())
    assert len(ours) <= len(theirs) <= len(ours) + 8 * 8, (name, ours.hex(), theirs.hex())
    diff = [i for i in range(len(ours)) if ours[i] != theirs[i] and not walk.pad[i]]
    assert not diff, (name, diff, ours.hex(), theirs.hex())


def encode_joint_state(ts, c):
    ours = ts.serialize_cdr(
        ts.types["sensor_msgs/msg/JointState"](
            header=rosbags_header(ts, c["header"]),
            name=list(c["name_"]),
            position=f64(c["position"]),
            velocity=f64(c["velocity"]),
            effort=f64(c["effort"]),
        ),
        "sensor_msgs/msg/JointState",
    )
    msg = JointState(
        header=rclpy_header(c["header"]),
        name=list(c["name_"]),
        position=list(c["position"]),
        velocity=list(c["velocity"]),
        effort=list(c["effort"]),
    )
    return bytes(ours), bytes(serialize_message(msg)), msg


def encode_diagnostic_array(ts, c):
    KV = ts.types["diagnostic_msgs/msg/KeyValue"]
    DS = ts.types["diagnostic_msgs/msg/DiagnosticStatus"]
    ours = ts.serialize_cdr(
        ts.types["diagnostic_msgs/msg/DiagnosticArray"](
            header=rosbags_header(ts, c["header"]),
            status=[
                DS(
                    level=s["level"],
                    name=s["name"],
                    message=s["message"],
                    hardware_id=s["hardware_id"],
                    values=[KV(key=v["key"], value=v["value"]) for v in s["values"]],
                )
                for s in c["status"]
            ],
        ),
        "diagnostic_msgs/msg/DiagnosticArray",
    )
    msg = DiagnosticArray(
        header=rclpy_header(c["header"]),
        status=[
            DiagnosticStatus(
                # `byte` is a bytes object of length 1 in rclpy
                level=bytes([s["level"]]),
                name=s["name"],
                message=s["message"],
                hardware_id=s["hardware_id"],
                values=[KeyValue(key=v["key"], value=v["value"]) for v in s["values"]],
            )
            for s in c["status"]
        ],
    )
    return bytes(ours), bytes(serialize_message(msg)), msg


def cdr_vectors(ts):
    out = []
    cases = [
        ("sensor_msgs/msg/JointState", JointState, c, encode_joint_state, walk_joint_state,
         joint_state_json)
        for c in JOINT_STATES
    ] + [
        ("diagnostic_msgs/msg/DiagnosticArray", DiagnosticArray, c, encode_diagnostic_array,
         walk_diagnostic_array, diagnostic_array_json)
        for c in DIAGNOSTIC_ARRAYS
    ]
    padded = longer = 0
    for typename, rclpy_type, c, encode, walk, to_json in cases:
        ours, theirs, msg = encode(ts, c)
        check_same(c["name"], ours, theirs, walk(c))
        padded += ours != theirs[: len(ours)]
        longer += len(theirs) > len(ours)
        # Each decodes the other's bytes.
        assert deserialize_message(ours, rclpy_type) == msg, c["name"]
        theirs = theirs[: len(ours)]
        again = bytes(ts.serialize_cdr(ts.deserialize_cdr(theirs, typename), typename))
        assert again == ours, (c["name"], again.hex(), ours.hex())
        out.append({"type": typename, "name": c["name"], "message": to_json(c), "cdr": ours.hex()})
    print(f"{len(cases)} cases: rclpy's bytes differ from rosbags' (in padding only) in {padded}, "
          f"and run on past the message's end in {longer}")
    for v in out:
        assert v["cdr"].startswith("00010000"), v["name"]  # CDR_LE encapsulation, options 0
    return out


def write_json(path, value):
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(value, indent=1, ensure_ascii=False) + "\n"
    # Floats must come back bit for bit (repr round-trips; -0.0 stays "-0.0").
    assert json.loads(text) == value
    path.write_text(text, encoding="utf-8")
    print(f"wrote {path.relative_to(ROOT)}")


def main():
    ts = get_typestore(Stores.ROS2_KILTED)
    vectors = cdr_vectors(ts)
    for v in vectors:  # -0.0 survives the JSON text, not only ==
        for key in ("position", "velocity", "effort"):
            for x in v["message"].get(key, []):
                assert str(x) == repr(x)
    write_json(OUT_DIR / "cdr-vectors.json", vectors)
    write_json(OUT_DIR / "type-hashes.json", type_hashes(ts))
    print(f"{len(vectors)} CDR vectors agree between rosbags, rclpy and CdrWriter; "
          f"{len(TYPES)} shipped RIHS01 hashes recomputed")


if __name__ == "__main__":
    main()
