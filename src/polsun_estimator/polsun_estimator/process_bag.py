"""`ros2 run polsun_estimator process_bag IN OUT [--params-file F] [--storage mcap|sqlite3]`.

Runs a recording's `voltages` (and `head_orientation`) through the estimator offline: the same
core, the same parameters (read from the same YAML by a node named like the live one) and the
same message conversion as the live node, so OUT holds what the live estimator would have
published. Every output keeps its input's log time; header stamps are the voltages' stamps.

Cycles go through `SunEstimator.estimate_batch` in blocks; only when the head orientation is
recorded and the window fuses several cycles does the window need the per-cycle path.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from geometry_msgs.msg import QuaternionStamped
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.utilities import remove_ros_args
from std_msgs.msg import Header

from polsun_common.bags import EXIT_BAG_ERROR, STORAGES, BagError, BagReader, BagWriter
from polsun_common.calibration_parameters import CALIBRATION_PARAMETERS, calibration
from polsun_common.messages import estimate_messages
from polsun_common.parameters import HEAD_PARAMETERS, ConfigError, read_files
from polsun_common.runner import EXIT_BAD_CONFIG
from polsun_common.stamps import StampBuffer, nanoseconds
from polsun_core.calibrated_head import estimator_for
from polsun_core.estimate import Estimate, SensorOrder
from polsun_core.head import HeadGeometry, status_label
from polsun_estimator.estimator_parameters import ESTIMATOR_PARAMETERS, NODE_NAME, estimator_config
from polsun_msgs.msg import SensorVoltages

NAME = "process_bag"
EXIT_INTERRUPTED = 130
VOLTAGES = ("/voltages", "polsun_msgs/msg/SensorVoltages")
ORIENTATION = ("/head_orientation", "geometry_msgs/msg/QuaternionStamped")
POLARIZATION = ("/polarization", "polsun_msgs/msg/PolarizationArray")
SUN_ESTIMATE = ("/sun_estimate", "polsun_msgs/msg/SunEstimate")
SUN_VECTOR = ("/sun_vector", "geometry_msgs/msg/Vector3Stamped")
# The live estimator's publishers: reliable, volatile, keep last 10.
OUTPUT_QOS = QoSProfile(depth=10)
ORIENTATION_BUFFER = 256
BLOCK_CYCLES = 4096
"""Cycles per estimate_batch call: large enough for numpy to pay off, small enough for progress."""

Progress = Callable[[int, int], None]


def load_parameters(params_files: list[str], args: list[str] | None) -> tuple[dict, dict]:
    """Head and estimator parameters (with a calibration's, when a file gives them) exactly as
    the live node gets them from the same files.

    Raises ConfigError naming a bad parameter.
    """
    head, estimator, calibrated = read_files(
        NODE_NAME, params_files, (HEAD_PARAMETERS, ESTIMATOR_PARAMETERS, CALIBRATION_PARAMETERS), args)
    return head, {**head, **estimator, **calibrated}


@dataclass
class Summary:
    """What was processed: cycles read and written, and estimates by status name."""

    cycles: int = 0
    total: int = 0
    statuses: Counter[str] = field(default_factory=Counter)

    def __str__(self) -> str:
        counts = ", ".join(f"{name} {count}" for name, count in sorted(self.statuses.items()))
        return f"{self.cycles} of {self.total} cycles ({counts or 'none'})"


class BagProcessor:
    """Voltages messages in, the estimator's three outputs into a bag writer."""

    def __init__(self, head: dict, values: dict) -> None:
        """Raises ValueError naming a bad head or estimator setting."""
        self._frame_id = head["frame_id"]
        self._geometry = HeadGeometry.from_degrees(
            head["sensor_ids"], head["mount_azimuth_deg"], head["mount_elevation_deg"],
            head["unit_angle_deg"])
        known = calibration(head, {spec.name: values[spec.name] for spec in CALIBRATION_PARAMETERS
                                   if spec.name in values})
        self._estimator = estimator_for(self._geometry, estimator_config(values), known)
        self._window = values["window_cycles"] > 1
        self._per_cycle = False
        self._order = SensorOrder(self._geometry.sensor_ids)
        self._orientations: StampBuffer[tuple[float, float, float, float]] = \
            StampBuffer(ORIENTATION_BUFFER)
        self._pending: list[tuple[int, SensorVoltages]] = []
        self._writer: BagWriter | None = None
        self.summary = Summary()

    @property
    def needs_orientation(self) -> bool:
        """The window fuses several cycles, so it needs the head orientation of each."""
        return self._window

    def start(self, writer: BagWriter, per_cycle: bool) -> None:
        """Write into writer, per cycle or in batches."""
        self._writer, self._per_cycle = writer, per_cycle
        for topic, type_name in (POLARIZATION, SUN_ESTIMATE, SUN_VECTOR):
            writer.add_topic(topic, type_name, [OUTPUT_QOS])

    def orientation(self, msg: QuaternionStamped) -> None:
        if self._per_cycle:
            q = msg.quaternion
            self._orientations.add(nanoseconds(msg.header.stamp), (q.x, q.y, q.z, q.w))

    def voltages(self, log_time: int, msg: SensorVoltages) -> None:
        if not self._per_cycle:
            self._pending.append((log_time, msg))
            if len(self._pending) >= BLOCK_CYCLES:
                self.flush()
            return
        sensors = msg.sensors
        # As the live node: the window gets the orientation only when it fuses several cycles.
        orientation = (self._orientations.at(nanoseconds(msg.header.stamp))
                       if self.needs_orientation else None)
        estimate = self._estimator.estimate(
            [c.sensor_id for c in sensors], [c.u1 for c in sensors], [c.u2 for c in sensors],
            [c.status for c in sensors], orientation)
        self._write(log_time, msg, estimate)

    def flush(self) -> None:
        """Estimate and write the cycles waiting for a batch."""
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        # SensorOrder: the mapping of SunEstimator.estimate (geometry order, absent sensors
        # MISSING, unknown ones counted as ignored), for the whole block.
        batch = self._estimator.estimate_batch(*self._order.batch(
            ([c.sensor_id for c in s], [c.u1 for c in s], [c.u2 for c in s], [c.status for c in s])
            for s in (msg.sensors for _, msg in pending)))
        for k, (log_time, msg) in enumerate(pending):
            self._write(log_time, msg, batch.cycle(k))

    def _write(self, log_time: int, msg: SensorVoltages, estimate: Estimate) -> None:
        header = Header(stamp=msg.header.stamp, frame_id=msg.header.frame_id or self._frame_id)
        polarization, sun_estimate, sun_vector = estimate_messages(estimate, header)
        self._writer.write(POLARIZATION[0], log_time, serialize_message(polarization))
        self._writer.write(SUN_ESTIMATE[0], log_time, serialize_message(sun_estimate))
        if sun_vector is not None:
            self._writer.write(SUN_VECTOR[0], log_time, serialize_message(sun_vector))
        self.summary.cycles += 1
        self.summary.statuses[status_label(estimate.status)] += 1


def process_bag(source: str | Path, target: str | Path, head: dict, values: dict,
                storage: str = "mcap", per_cycle: bool = False,
                progress: Progress | None = None) -> Summary:
    """Process the bag at source into a new bag at target; return what was done.

    Raises ValueError on bad settings (before any file is touched), BagError naming the file
    on an unreadable or corrupt input; then the cycles read before the failure are processed
    and target is closed, so it stays a readable bag.
    """
    processor = BagProcessor(head, values)
    summary = processor.summary
    with BagReader(source) as reader:
        topics = reader.topics()
        if topics.get(VOLTAGES[0], ("", 0))[0] != VOLTAGES[1]:
            found = ", ".join(f"{t} ({ty})" for t, (ty, _) in sorted(topics.items())) or "none"
            raise BagError(f"{reader.path}: no {VOLTAGES[0]} topic of type {VOLTAGES[1]} "
                           f"(topics: {found})")
        with_orientation = topics.get(ORIENTATION[0], ("", 0))[0] == ORIENTATION[1]
        summary.total = topics[VOLTAGES[0]][1]
        wanted = [VOLTAGES[0]] + ([ORIENTATION[0]] if with_orientation else [])
        with BagWriter(target, storage) as writer:
            # Only the per-cycle path gives the window the orientation of every cycle.
            processor.start(writer, per_cycle or (with_orientation and processor.needs_orientation))
            read = 0
            try:
                for topic, _, log_time, data in reader.messages(wanted):
                    if topic == ORIENTATION[0]:
                        processor.orientation(_deserialize(reader, data, QuaternionStamped, topic))
                        continue
                    processor.voltages(log_time,
                                       _deserialize(reader, data, SensorVoltages, topic, read))
                    read += 1
                    if progress is not None:
                        progress(read, summary.total)
            except BagError as error:
                processor.flush()
                raise BagError(f"{error}; processed {summary}, written to {writer.path}") from None
            except KeyboardInterrupt:
                processor.flush()  # the cycles read so far go into the output before it closes
                raise
            processor.flush()
    return summary


def _deserialize(reader: BagReader, data: bytes, msg_type: type, topic: str, index: int = -1):
    try:
        return deserialize_message(data, msg_type)
    except RuntimeError as error:  # rmw's deserialisation failure (RMWError)
        which = f"message {index + 1} on {topic}" if index >= 0 else f"a message on {topic}"
        raise BagError(f"{reader.path}: {which} cannot be deserialized: {error}") from None


def terminal_progress(stream=sys.stdout) -> Progress | None:
    """A carriage-return progress line when stream is a terminal, else None."""
    if not stream.isatty():
        return None
    last = [0.0]

    def show(done: int, total: int) -> None:
        now = time.monotonic()
        if done < total and now - last[0] < 0.1:
            return
        last[0] = now
        percent = f" ({100.0 * done / total:5.1f} %)" if total else ""
        stream.write(f"\r{NAME}: {done}/{total} cycles{percent}")
        stream.flush()
    return show


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    parser = argparse.ArgumentParser(
        prog=NAME, description="Run a recorded bag's voltages through the sun estimator.")
    parser.add_argument("input", help="bag to read: a rosbag2 directory, .mcap or .db3")
    parser.add_argument("output", help="bag to write (must not exist)")
    parser.add_argument("--params-file", action="append", default=[],
                        help="parameter YAML, as for the estimator node (repeatable)")
    parser.add_argument("--storage", choices=sorted(STORAGES), default="mcap",
                        help="storage of the output bag (default mcap)")
    parser.add_argument("--per-cycle", action="store_true",
                        help="estimate cycle by cycle instead of in batches (same results, slower)")
    args = parser.parse_args(remove_ros_args(argv)[1:])
    progress = terminal_progress()
    # After a progress line, the closing message starts on a line of its own.
    newline = "\n" if progress is not None else ""
    try:
        head, values = load_parameters(args.params_file, argv)
        summary = process_bag(args.input, args.output, head, values, args.storage,
                              args.per_cycle, progress)
    except (ConfigError, ValueError) as error:
        # ValueError: polsun_core's validation of the head and estimator settings.
        print(f"{NAME}: {error}", file=sys.stderr, flush=True)
        return EXIT_BAD_CONFIG
    except BagError as error:
        print(f"{newline}{NAME}: {error}", file=sys.stderr, flush=True)
        return EXIT_BAG_ERROR
    except KeyboardInterrupt:
        print(f"{newline}{NAME}: interrupted; {args.output} holds the cycles processed so far",
              file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED
    print(f"{newline}{NAME}: {args.input} -> {args.output}: {summary}", flush=True)
    return 0
