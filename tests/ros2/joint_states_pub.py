"""An rclpy node that plays a recorded run (a kfml data CSV) as sensor_msgs/msg/JointState on
/joint_states, one message per row at the run's own rate, stamped with the row's time.

Joint `joint1`: position = encoder, velocity = tacho / 260.6 (the tachometer reads the motor
side, N = 260.6 times the joint's velocity), effort = i_c (the drive's current command), as
config/kfml-ros2.json maps them back. After every publish it prints a JSON line
{"k", "t", "wall"} on stdout; it starts once a subscriber (the bridge) has matched.

Usage: python joint_states_pub.py DATA.csv [--joint NAME]
Environment: RMW_IMPLEMENTATION, ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE (set by the test).
"""

import argparse
import csv
import json
import sys
import time

import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy, HistoryPolicy
from sensor_msgs.msg import JointState

VELOCITY_DIV = 260.6
EFFORT_MUL = 1.0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("--joint", default="joint1")
    ap.add_argument("--match-timeout", type=float, default=30.0)
    args = ap.parse_args()
    with open(args.data) as f:
        rows = list(csv.DictReader(f))

    rclpy.init()
    node = rclpy.create_node("kfml_case_a_player")
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                     history=HistoryPolicy.KEEP_LAST)
    pub = node.create_publisher(JointState, "/joint_states", qos)
    deadline = time.monotonic() + args.match_timeout
    while pub.get_subscription_count() == 0:
        if time.monotonic() > deadline:
            print(json.dumps({"error": "no subscriber matched"}), flush=True)
            sys.exit(2)
        time.sleep(0.05)
    # The bridge's reader has matched; give its route to Zenoh a moment (a loaded host is slower).
    time.sleep(2.0)
    print(json.dumps({"matched": pub.get_subscription_count()}), flush=True)

    dt = float(rows[1]["t"]) - float(rows[0]["t"])
    start = time.monotonic()
    for k, row in enumerate(rows):
        target = start + k * dt
        now = time.monotonic()
        if target > now:
            time.sleep(target - now)
        t = float(row["t"])
        msg = JointState()
        sec = int(t // 1)
        msg.header.stamp.sec = sec
        msg.header.stamp.nanosec = int(round((t - sec) * 1e9))
        msg.header.frame_id = "base_link"
        msg.name = [args.joint]
        msg.position = [float(row["encoder"])]
        msg.velocity = [float(row["tacho"]) / VELOCITY_DIV]
        msg.effort = [float(row["i_c"]) * EFFORT_MUL]
        pub.publish(msg)
        print(json.dumps({"k": k, "t": t, "wall": time.time()}), flush=True)
    # Keep the writer alive until the last samples are acknowledged.
    time.sleep(1.0)
    print(json.dumps({"done": len(rows)}), flush=True)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
