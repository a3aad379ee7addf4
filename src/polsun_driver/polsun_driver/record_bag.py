"""`ros2 run polsun_driver record_bag OUT [TOPIC ...]`: record live topics into an mcap bag.

What `ros2 bag record -s mcap TOPIC ...` does, for machines without rosbag2: each message's
serialized bytes are written as received, with the receive time (the node clock, so sim time
under use_sim_time:=true) as log time; the types come from the ROS graph, their definitions
and hashes go into the bag. Topics that appear later are picked up. Without topics every topic
is recorded except rclpy's own chatter. SIGINT or SIGTERM ends the recording with a complete,
readable bag.
"""
from __future__ import annotations

import argparse
import sys
from functools import partial
from pathlib import Path

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args

from polsun_common.bags import EXIT_BAG_ERROR, STORAGES, BagError, BagWriter, message_class
from polsun_common.runner import run

NAME = "record_bag"
NODE_NAME = "polsun_record_bag"
NOT_RECORDED_BY_DEFAULT = frozenset({"/rosout", "/parameter_events"})
DISCOVERY_PERIOD_S = 0.2
# Deep enough that a slow write does not make the reader's history drop samples.
DEPTH = 1000


def subscription_qos(offered: list[QoSProfile]) -> QoSProfile:
    """rosbag2's adaptation to the publishers: reliable / transient local only if all offer it."""
    reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(
        depth=DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


class Recorder(Node):
    def __init__(self, writer: BagWriter, topics: list[str], **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self._writer = writer
        # Names resolve as for any node: relative ones in its namespace, remaps applied.
        self._wanted = {self.resolve_topic_name(t) for t in topics}
        self._skipped: set[str] = set()
        self.create_timer(DISCOVERY_PERIOD_S, self._discover)
        self._discover()
        if self._wanted:
            self.get_logger().info(f"waiting for {', '.join(sorted(self._wanted))}")

    def _discover(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if self._writer.has_topic(topic) or topic in self._skipped:
                continue
            if self._wanted and topic not in self._wanted:
                continue
            if not self._wanted and topic in NOT_RECORDED_BY_DEFAULT:
                continue
            offered = [info.qos_profile for info in self.get_publishers_info_by_topic(topic)]
            if not offered:
                continue  # a subscriber alone: the publishers' QoS decides, wait for one
            if len(types) > 1:
                self.get_logger().warning(
                    f"{topic} has several types {types}; recording {types[0]}")
            try:
                msg_type = message_class(types[0])
                self._writer.add_topic(topic, types[0], offered)
            except BagError as error:
                self._skipped.add(topic)
                self.get_logger().error(f"not recording {topic}: {error}")
                continue
            self.create_subscription(msg_type, topic, partial(self._on_message, topic),
                                     subscription_qos(offered), raw=True)
            self.get_logger().info(f"recording {topic} ({types[0]})")

    def _on_message(self, topic: str, data: bytes) -> None:
        self._writer.write(topic, self.get_clock().now().nanoseconds, data)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    parser = argparse.ArgumentParser(prog=NAME, description=__doc__.splitlines()[0])
    parser.add_argument("output", type=Path, help="bag directory to create (must not exist)")
    parser.add_argument("topics", nargs="*", help="topics to record (default: all)")
    parser.add_argument("--storage", choices=sorted(STORAGES), default="mcap",
                        help="storage of the bag (default mcap)")
    args = parser.parse_args(remove_ros_args(argv)[1:])
    try:
        writer = BagWriter(args.output, args.storage)
    except BagError as error:
        print(f"{NAME}: {error}", file=sys.stderr, flush=True)
        return EXIT_BAG_ERROR
    try:
        return run(NAME, lambda: Recorder(writer, args.topics), argv)
    finally:
        # After spinning ends (SIGINT, SIGTERM or an error): index and metadata make it readable.
        writer.close()
        print(f"{NAME}: {writer.count} messages in {args.output}", flush=True)
