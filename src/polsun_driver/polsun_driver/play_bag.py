"""`ros2 run polsun_driver play_bag BAG [--rate R] [--loop] [--topics T ...]`: replay a bag.

What `ros2 bag play --clock BAG` does, for machines without rosbag2: the recorded messages go
out unchanged (the serialized bytes, so their stamps are the recorded ones) at the recorded
pace, and /clock follows the bag's log times, so nodes with use_sim_time:=true run on the
recording's time.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from rosgraph_msgs.msg import Clock

from polsun_common.bags import EXIT_BAG_ERROR, BagError, BagReader, message_class, topic_name
from polsun_common.shutdown import StopRequest, stop_request
from polsun_common.stamps import NS_PER_S, time_msg

NAME = "play_bag"
CLOCK = "/clock"
# Reliable with a deep history, so a subscriber that falls behind for a moment loses nothing.
PLAYBACK_QOS = QoSProfile(depth=1000)
# As rclcpp::ClockQoS (and rosbag2's clock publisher): the latest time is all that matters.
CLOCK_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
POLL_S = 0.05
ACK_TIMEOUT = Duration(seconds=5)
BEST_EFFORT_LINGER_S = 0.5


class Player:
    """Publishers for a bag's topics and the loop that plays them."""

    def __init__(self, node: Node, reader: BagReader, topics: list[str] | None,
                 clock: bool, stop: StopRequest) -> None:
        self._stop = stop
        self._reader = reader
        recorded = reader.topics()
        wanted = [topic_name(t) for t in topics] if topics else sorted(recorded)
        if missing := [t for t in wanted if t not in recorded]:
            raise BagError(f"{reader.path}: no topic {', '.join(missing)} in the bag "
                           f"(topics: {', '.join(sorted(recorded)) or 'none'})")
        if clock:
            # Our /clock replaces a recorded one; two clocks would make time jump about.
            wanted = [t for t in wanted if t != CLOCK]
        self._publishers = {
            topic: node.create_publisher(message_class(recorded[topic][0]), topic, PLAYBACK_QOS)
            for topic in wanted}
        self._clock = node.create_publisher(Clock, CLOCK, CLOCK_QOS) if clock else None
        self.published = 0

    def wait_for_subscribers(self, count: int) -> bool:
        """Until every played topic has `count` subscribers; False if stopped first."""
        while not self._stop.requested:
            if all(p.get_subscription_count() >= count for p in self._publishers.values()):
                return True
            time.sleep(POLL_S)
        return False

    def play(self, rate: float) -> int:
        """One pass through the bag at `rate` times the recorded pace; messages published."""
        start_wall, first, published = time.monotonic(), None, 0
        for topic, _, log_time, data in self._reader.messages(self._publishers):
            first = log_time if first is None else first
            if not _sleep_until(self._stop, start_wall + (log_time - first) / NS_PER_S / rate):
                break
            if self._clock is not None:
                self._clock.publish(Clock(clock=time_msg(log_time)))
            self._publishers[topic].publish(data)
            published += 1
        self.published += published
        return published

    def drain(self) -> None:
        """Let reliable subscribers take what is still queued before the publishers go."""
        for publisher in self._publishers.values():
            publisher.wait_for_all_acked(ACK_TIMEOUT)
        # Best-effort subscribers (SensorData QoS) send no acks: give the last samples a
        # moment to leave before the participant goes.
        _sleep_until(self._stop, time.monotonic() + BEST_EFFORT_LINGER_S)


def _sleep_until(stop: StopRequest, deadline: float) -> bool:
    """Sleep in short steps, so a stop (SIGINT, SIGTERM) is seen; False if stopped."""
    while (remaining := deadline - time.monotonic()) > 0.0:
        if stop.requested:
            return False
        time.sleep(min(remaining, POLL_S))
    return not stop.requested


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    parser = argparse.ArgumentParser(prog=NAME, description=__doc__.splitlines()[0])
    parser.add_argument("bag", type=Path, help="a rosbag2 directory, .mcap or .db3")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="playback speed relative to the recording (default 1)")
    parser.add_argument("--loop", action="store_true", help="play again from the start")
    parser.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    parser.add_argument("--no-clock", dest="clock", action="store_false",
                        help="do not publish /clock")
    parser.add_argument("--wait-for-subscribers", type=int, default=0, metavar="N",
                        help="start once every played topic has N subscribers")
    parser.add_argument("--delay", type=float, default=0.0, metavar="SECONDS",
                        help="wait this long before playing (after any wait for subscribers)")
    args = parser.parse_args(remove_ros_args(argv)[1:])
    if not args.rate > 0.0:
        parser.error(f"--rate must be positive, got {args.rate}")

    # SIGINT and SIGTERM set `stop`, which every wait and the playing loop look at.
    with stop_request() as stop:
        return _play(args, argv, stop)


def _play(args: argparse.Namespace, argv: list[str], stop: StopRequest) -> int:
    try:
        reader = BagReader(args.bag)
    except BagError as error:
        print(f"{NAME}: {error}", file=sys.stderr, flush=True)
        return EXIT_BAG_ERROR
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    node = Node("polsun_play_bag")
    player = None
    try:
        player = Player(node, reader, args.topics, args.clock, stop)
        if args.wait_for_subscribers and not player.wait_for_subscribers(
                args.wait_for_subscribers):
            return 0
        if not _sleep_until(stop, time.monotonic() + args.delay):
            return 0
        # An empty pass ends a loop too: nothing to wait for.
        while player.play(args.rate) and args.loop and not stop.requested:
            pass
        if not stop.requested:
            player.drain()
        return 0
    except BagError as error:
        print(f"{NAME}: {error}", file=sys.stderr, flush=True)
        return EXIT_BAG_ERROR
    finally:
        if player is not None:
            print(f"{NAME}: played {player.published} messages from {args.bag}", flush=True)
        reader.close()
        node.destroy_node()
        rclpy.try_shutdown()
