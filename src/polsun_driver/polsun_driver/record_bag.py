"""`ros2 run polsun_driver record_bag OUT [TOPIC ...]`: record live topics into an mcap bag.

What `ros2 bag record -s mcap TOPIC ...` does, for machines without rosbag2: each message's
serialized bytes are written as received, with the receive time (the node clock, so sim time
under use_sim_time:=true) as log time; the types come from the ROS graph, their definitions
and hashes go into the bag. Topics that appear later are picked up. Without topics every topic
is recorded except rclpy's own chatter. SIGINT or SIGTERM ends the recording with a complete,
readable bag.

A crash (SIGKILL, power cut) loses at most `--max-loss-s` of the recording (its own time): the
bag is flushed to disk at least that often (mcap chunks closed and fsynced, sqlite3 committed),
and `recover_bag` turns what is on disk into a bag. A write that fails (disk full, I/O error)
stops the recording with the bag cut back to what was flushed and closed if there is room: one
ERROR line, ERROR on /diagnostics, exit code 1.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from functools import partial
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args
from std_msgs.msg import Header

from polsun_common import diagnostics
from polsun_common.bags import EXIT_BAG_ERROR, STORAGES, BagError, BagWriteError, BagWriter, message_class
from polsun_common.inputs import InputGuard
from polsun_common.runner import destroyed_on_failure, run

NAME = "record_bag"
NODE_NAME = "polsun_record_bag"
NOT_RECORDED_BY_DEFAULT = frozenset({"/rosout", "/parameter_events"})
DISCOVERY_PERIOD_S = 0.2
# Deep enough that a slow write does not make the reader's history drop samples.
DEPTH = 1000
DEFAULT_MAX_LOSS_S = 1.0
DIAGNOSTICS_PERIOD_S = 1.0
# How long the last /diagnostics status gets to reach its subscribers before the node goes.
DIAGNOSTICS_ACK = Duration(seconds=1)
DIAGNOSTICS_REPEATS = 5


def subscription_qos(offered: list[QoSProfile]) -> QoSProfile:
    """rosbag2's adaptation to the publishers: reliable / transient local only if all offer it."""
    reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(
        depth=DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


class Recorder(Node):
    @destroyed_on_failure
    def __init__(self, writer: BagWriter, topics: list[str], max_loss_s: float = 0.0,
                 **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self._writer = writer
        self.exit_code = 0
        self._failure: str | None = None
        # Names resolve as for any node: relative ones in its namespace, remaps applied.
        self._wanted = {self.resolve_topic_name(t) for t in topics}
        self._skipped: set[str] = set()
        self._diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # Every callback guarded: a message recorded is its bytes as they came, whatever they hold.
        self._inputs = InputGuard(self)
        self._inputs.timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics, "diagnostics")
        if max_loss_s > 0.0:
            # On the node's clock (the log time's), so a quiet topic is flushed in time too;
            # with the flush at half the bound on write, the oldest message is on disk by 3/4.
            self._inputs.timer(max_loss_s / 4, self._flush_due, "flush")
        self._inputs.timer(DISCOVERY_PERIOD_S, self._discover, "discovery")
        self._discover()
        if self._wanted:
            self.get_logger().info(f"waiting for {', '.join(sorted(self._wanted))}")

    def _discover(self) -> None:
        if self._failure is not None:
            return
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
            except BagWriteError as error:
                self._fail(error)
                return
            except BagError as error:
                self._skipped.add(topic)
                self.get_logger().error(f"not recording {topic}: {error}")
                continue
            self._inputs.subscribe(msg_type, topic, partial(self._on_message, topic),
                                   subscription_qos(offered), raw=True)
            self.get_logger().info(f"recording {topic} ({types[0]})")

    def _on_message(self, topic: str, data: bytes) -> None:
        if self._failure is not None:
            return  # callbacks still queued after the failure
        try:
            self._writer.write(topic, self.get_clock().now().nanoseconds, data)
        except BagWriteError as error:
            self._fail(error)

    def _flush_due(self) -> None:
        if self._failure is not None:
            return
        try:
            self._writer.flush_due(self.get_clock().now().nanoseconds)
        except BagWriteError as error:
            self._fail(error)

    def _fail(self, error: BagWriteError) -> None:
        """Stop recording: one ERROR line, ERROR on /diagnostics, exit code 1."""
        self._failure = str(error)
        self.exit_code = EXIT_BAG_ERROR
        self.get_logger().error(self._failure)
        # Said a few times over a second, so a monitor still being matched by discovery hears it.
        for _ in range(DIAGNOSTICS_REPEATS):
            self._publish_diagnostics()
            self._diagnostics.wait_for_all_acked(DIAGNOSTICS_ACK)
            time.sleep(DIAGNOSTICS_ACK.nanoseconds * 1e-9 / DIAGNOSTICS_REPEATS)
        self.context.try_shutdown()

    def _publish_diagnostics(self) -> None:
        level, message = ((diagnostics.ERROR, self._failure) if self._failure is not None
                          else (diagnostics.OK, "recording"))
        self._diagnostics.publish(diagnostics.array(
            Header(stamp=self.get_clock().now().to_msg()),
            [diagnostics.status(f"{self.get_name()}: recorder", str(self._writer.path), level,
                                message, {"messages": self._writer.count,
                                          "flushes": self._writer.flushes,
                                          **self._inputs.values()})]))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    parser = argparse.ArgumentParser(prog=NAME, description=__doc__.splitlines()[0])
    parser.add_argument("output", type=Path, help="bag directory to create (must not exist)")
    parser.add_argument("topics", nargs="*", help="topics to record (default: all)")
    parser.add_argument("--storage", choices=sorted(STORAGES), default="mcap",
                        help="storage of the bag (default mcap)")
    parser.add_argument("--max-loss-s", type=float, default=DEFAULT_MAX_LOSS_S,
                        metavar="SECONDS",
                        help="most of the recording (its time) a crash may lose: flush to disk "
                             f"at least this often (default {DEFAULT_MAX_LOSS_S}; 0 = only when "
                             "an mcap chunk is full, 1 MiB, or at the end)")
    args = parser.parse_args(remove_ros_args(argv)[1:])
    if not 0.0 <= args.max_loss_s < math.inf:
        parser.error(f"--max-loss-s must be >= 0 and finite, got {args.max_loss_s}")
    try:
        writer = BagWriter(args.output, args.storage, max_loss_s=args.max_loss_s or None)
    except BagError as error:
        print(f"{NAME}: {error}", file=sys.stderr, flush=True)
        return EXIT_BAG_ERROR
    code = EXIT_BAG_ERROR
    try:
        code = run(NAME, lambda: Recorder(writer, args.topics, args.max_loss_s), argv)
    finally:
        # After spinning ends (SIGINT, SIGTERM or an error): index and metadata make it readable.
        try:
            writer.close()
        except BagWriteError as error:
            if code == 0:  # not reported yet: the disk filled while writing the index
                print(f"{NAME}: {error}", file=sys.stderr, flush=True)
            code = EXIT_BAG_ERROR
        print(f"{NAME}: {writer.count} messages in {args.output}", flush=True)
    return code
