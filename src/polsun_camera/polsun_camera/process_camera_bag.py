"""`ros2 run polsun_camera process_camera_bag IN OUT [--params-file F] [--image-topic T]
[--camera-info-topic T] [--storage mcap|sqlite3]`.

Runs a recording's `image_raw` and `camera_info` through the camera head offline: the same
per-frame code (polsun_camera.frames), the same parameters (read from the same YAML by a node
named like the live one) and the same messages as the live camera node, so OUT holds what the
live node would have published: `sun_vector`, `sun_estimate`, `aolp`, `dolp`, `aolp_color` and
`polarization`, in the image topic's namespace, each at its image's log time, in the live
node's order (the sun estimate's state carried from frame to frame as the live node carries
it). The messages are
taken in log-time order, each camera info before the images that follow it, as the live node
received them; what the live node would reject is counted by the same reasons and skipped.
"""
from __future__ import annotations

import argparse
import sys
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import CameraInfo, Image

from polsun_camera.camera_node import IMAGE_QOS
from polsun_camera.camera_parameters import (
    CAMERA_PARAMETERS,
    NODE_NAME,
    SUN_ESTIMATE_PARAMETERS,
    block_estimator_config,
    camera_config,
)
from polsun_camera.frames import FrameProcessor, image_outputs, polarization_output, sun_estimate, sun_outputs
from polsun_common import inputs
from polsun_common.bags import EXIT_BAG_ERROR, STORAGES, BagError, BagReader, BagWriter, topic_name
from polsun_common.parameters import ConfigError, read_files
from polsun_common.runner import EXIT_BAD_CONFIG
from polsun_common.shutdown import stop_request
from polsun_core.block_estimator import BlockEstimator

NAME = "process_camera_bag"
IMAGE_TYPE = "sensor_msgs/msg/Image"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POLARIZATION_TYPE = "polsun_msgs/msg/PolarizationArray"
SUN_OUTPUTS = (("sun_vector", "geometry_msgs/msg/Vector3Stamped"),
               ("sun_estimate", "polsun_msgs/msg/SunEstimate"))
IMAGE_OUTPUTS = ("aolp", "dolp", "aolp_color")
POLARIZATION_QOS = QoSProfile(depth=10)
"""The live node's polarization, sun_vector and sun_estimate publishers: reliable, volatile,
keep last 10."""


def load_parameters(params_files: list[str], args: list[str] | None) -> dict[str, Any]:
    """The camera node's parameters exactly as the live node gets them from the same files.

    Raises ConfigError naming a bad parameter."""
    return read_files(NODE_NAME, params_files, (CAMERA_PARAMETERS + SUN_ESTIMATE_PARAMETERS,), args)[0]


@dataclass
class Summary:
    """What was processed: frames read and written, and what was not used, by reason."""

    frames: int = 0
    total: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    """Input messages not used, by `topic.reason` (as the live node counts them)."""
    unusable: Counter[str] = field(default_factory=Counter)
    """Frames without a measurement, by the status most of their blocks had."""
    stopped: bool = False

    def __str__(self) -> str:
        text = f"{self.frames} of {self.total} frames"
        if self.unusable:
            text += "; without a measurement " + ", ".join(
                f"{k} {n}" for k, n in sorted(self.unusable.items()))
        if self.rejected:
            text += "; rejected " + ", ".join(f"{k} {n}" for k, n in sorted(self.rejected.items()))
        return text


def _message(data: bytes, msg_type: type) -> Any:
    """rclpy's deserialization; bytes that are no such message are rejected as the node would
    never receive them."""
    try:
        return deserialize_message(data, msg_type)
    except RuntimeError as error:
        raise inputs.Rejected("malformed", f"cannot be deserialized: {error}") from None


def process_camera_bag(source: str | Path, target: str | Path, values: dict[str, Any],
                       storage: str = "mcap", image_topic: str = "image_raw",
                       camera_info_topic: str = "camera_info",
                       stop: Callable[[], bool] | None = None) -> Summary:
    """Process the bag at source into a new bag at target; return what was done.

    Raises ValueError on bad settings (before any file is touched), BagError naming the file on
    an unreadable or corrupt input (target is closed, a readable bag of the frames before it).
    """
    processor = FrameProcessor(camera_config(values), values["camera_frame_id"])
    estimator = BlockEstimator(block_estimator_config(values))
    image_topic, camera_info_topic = topic_name(image_topic), topic_name(camera_info_topic)
    namespace = image_topic.rpartition("/")[0]
    outputs = [f"{namespace}/{name}" for name in (*IMAGE_OUTPUTS, "polarization")]
    sun_topics = [f"{namespace}/{name}" for name, _ in SUN_OUTPUTS]
    summary = Summary()
    with BagReader(source) as reader:
        topics = reader.topics()
        if topics.get(image_topic, ("", 0))[0] != IMAGE_TYPE:
            found = ", ".join(f"{t} ({ty})" for t, (ty, _) in sorted(topics.items())) or "none"
            raise BagError(f"{reader.path}: no {image_topic} topic of type {IMAGE_TYPE} (topics: {found})")
        summary.total = topics[image_topic][1]
        with BagWriter(target, storage) as writer:
            for name in outputs[:3]:
                writer.add_topic(name, IMAGE_TYPE, [IMAGE_QOS])
            writer.add_topic(outputs[3], POLARIZATION_TYPE, [POLARIZATION_QOS])
            for name, (_, type_name) in zip(sun_topics, SUN_OUTPUTS):
                writer.add_topic(name, type_name, [POLARIZATION_QOS])
            try:
                for topic, _, log_time, data in reader.messages([image_topic, camera_info_topic]):
                    if stop is not None and stop():
                        summary.stopped = True
                        break
                    name = "image_raw" if topic == image_topic else "camera_info"
                    try:
                        if topic == camera_info_topic:
                            processor.camera_info(_message(data, CameraInfo), 0)
                            continue
                        frame = processor.image(_message(data, Image), 0, images=True)
                    except inputs.Rejected as rejection:
                        summary.rejected[f"{name}.{rejection.reason}"] += 1
                        continue
                    estimate_bytes, vector_bytes = sun_outputs(sun_estimate(estimator, frame), frame)
                    for output, payload in zip(sun_topics, (vector_bytes, estimate_bytes)):
                        if payload is not None:
                            writer.write(output, log_time, payload)
                    for output, payload in zip(outputs, (*image_outputs(frame), polarization_output(frame))):
                        writer.write(output, log_time, payload)
                    summary.frames += 1
                    if (why := frame.unusable()) is not None:
                        summary.unusable[why] += 1
            except BagError as error:
                raise BagError(f"{error}; processed {summary}, written to {writer.path}") from None
    return summary


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    parser = argparse.ArgumentParser(
        prog=NAME, description="Run a recording's polarization camera images through the camera head.")
    parser.add_argument("input", help="bag to read: a rosbag2 directory, .mcap or .db3 file")
    parser.add_argument("output", help="bag to write (must not exist)")
    parser.add_argument("--params-file", action="append", default=[],
                        help="parameter YAML, as for the camera node (repeatable)")
    parser.add_argument("--image-topic", default="image_raw",
                        help="the raw mosaic's topic (default image_raw); the outputs go into its "
                             "namespace")
    parser.add_argument("--camera-info-topic", default="camera_info",
                        help="the camera info's topic (default camera_info)")
    parser.add_argument("--storage", choices=sorted(STORAGES), default="mcap",
                        help="storage of the output bag (default mcap)")
    args = parser.parse_args(remove_ros_args(argv)[1:])
    try:
        with stop_request() as stop:
            values = load_parameters(args.params_file, argv)
            summary = process_camera_bag(args.input, args.output, values, args.storage,
                                         args.image_topic, args.camera_info_topic,
                                         lambda: stop.requested)
    except (ConfigError, ValueError) as error:
        # ValueError: polsun_core's validation of the camera's settings.
        print(f"{NAME}: {error}", file=sys.stderr, flush=True)
        return EXIT_BAD_CONFIG
    except BagError as error:
        print(f"{NAME}: {error}", file=sys.stderr, flush=True)
        return EXIT_BAG_ERROR
    state = "stopped by a signal; " if summary.stopped else ""
    print(f"{NAME}: {args.input} -> {args.output}: {state}{summary}", flush=True)
    return 0
