"""An rclpy node subscribed to /diagnostics (diagnostic_msgs/msg/DiagnosticArray): prints every
array as a JSON line {"wall", "status": [{"level", "name", "message", "hardware_id",
"values": {key: value}}]} on stdout, until stdin closes or SIGTERM.

Environment: RMW_IMPLEMENTATION, ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE (set by the test).
"""

import json
import signal
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import QoSProfile, ReliabilityPolicy, HistoryPolicy


def main():
    rclpy.init()
    node = rclpy.create_node("kfml_diagnostics_listener")

    def on_array(msg):
        wall = time.time()
        out = {
            "wall": wall,
            "stamp": msg.header.stamp.sec + msg.header.stamp.nanosec / 1e9,
            "status": [
                {
                    "level": int.from_bytes(s.level, "little") if isinstance(s.level, bytes) else int(s.level),
                    "name": s.name,
                    "message": s.message,
                    "hardware_id": s.hardware_id,
                    "values": {kv.key: kv.value for kv in s.values},
                }
                for s in msg.status
            ],
        }
        print(json.dumps(out), flush=True)

    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                     history=HistoryPolicy.KEEP_LAST)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_array, qos)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    print(json.dumps({"ready": True}), flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, SystemExit):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
