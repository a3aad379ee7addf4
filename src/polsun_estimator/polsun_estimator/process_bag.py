"""`ros2 run polsun_estimator process_bag IN [IN ...] OUT [--params-file F] [--jobs N]
[--storage mcap|sqlite3] [--per-cycle] [--heading]`.

Runs recordings' `voltages` (and `head_orientation`) through the estimator offline: the same
core, the same parameters (read from the same YAML by a node named like the live one) and the
same messages as the live node, so OUT holds what the live estimator would have published.
Every output keeps its input's log time; header stamps are the voltages' stamps.

Bag in → core → bag out, a block of 4096 cycles at a time: the raw CDR of a chunk of the input
(`BagReader.message_blocks`) → arrays (`cdr.decode_voltages`) → `SunEstimator.estimate_batch`
→ CDR (`cdr.encode_*`) → the output (`BagWriter.write_block`), with no message object on the
way. When the head orientation is recorded and the window fuses several cycles, and for the
sun compass (`--heading`), the cycles go one by one (rclpy messages, as the nodes): through
polsun_core.moving_head, the attitude at each stamp from the recording's `head_orientation`
(and the compass's tilt from its `imu`, its site from its `fix`), each cycle waiting for the
sample after its stamp by the recording's log time as the live nodes wait by the wall clock.
The sky fit's batch fits each cycle at the δ the cycles before it leave, as the live node does:
its suns are the live node's within a thousandth of their 1σ (Gauss-Newton's stop and the
batch's δ tolerance); `--per-cycle` gives the live node's to the last bit.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import functools
import math
import multiprocessing
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from geometry_msgs.msg import QuaternionStamped
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import Imu, NavSatFix
from std_msgs.msg import Header

from polsun_common import cdr, inputs
from polsun_common.attitude_parameters import ATTITUDE_PARAMETERS, attitude_config
from polsun_common.bags import EXIT_BAG_ERROR, STORAGES, BagError, BagReader, BagWriter
from polsun_common.calibration_parameters import CALIBRATION_PARAMETERS, calibration
from polsun_common.messages import batch_fields, estimate_messages, heading_message
from polsun_common.parameters import HEAD_PARAMETERS, ConfigError, read_files
from polsun_common.runner import EXIT_BAD_CONFIG
from polsun_common.shutdown import stop_request
from polsun_common.stamps import nanoseconds
from polsun_core.attitude import AttitudeBuffer, AttitudeStatus
from polsun_core.calibrated_head import estimator_for
from polsun_core.estimate import Estimate, SensorOrder
from polsun_core.head import EstimateStatus, HeadGeometry, status_label
from polsun_core.heading import HeadingStatus
from polsun_core.moving_head import NS, CycleEstimate, CycleHeading, Waiting, estimate_cycle
from polsun_estimator.estimator_parameters import ESTIMATOR_PARAMETERS, NODE_NAME, estimator_config
from polsun_estimator.heading_parameters import COMPASS_TABLES, compass
from polsun_estimator.heading_parameters import NODE_NAME as HEADING_NODE
from polsun_msgs.msg import SensorVoltages, SunEstimate

NAME = "process_bag"
VOLTAGES = ("/voltages", "polsun_msgs/msg/SensorVoltages")
ORIENTATION = ("/head_orientation", "geometry_msgs/msg/QuaternionStamped")
IMU = ("/imu", "sensor_msgs/msg/Imu")
FIX = ("/fix", "sensor_msgs/msg/NavSatFix")
HEADING = ("/heading", "sensor_msgs/msg/Imu")
POLARIZATION = ("/polarization", "polsun_msgs/msg/PolarizationArray")
SUN_ESTIMATE = ("/sun_estimate", "polsun_msgs/msg/SunEstimate")
SUN_VECTOR = ("/sun_vector", "geometry_msgs/msg/Vector3Stamped")
OUTPUT_TOPICS = (POLARIZATION[0], SUN_ESTIMATE[0], SUN_VECTOR[0])
# The live estimator's publishers: reliable, volatile, keep last 10.
OUTPUT_QOS = QoSProfile(depth=10)
UNKNOWN_COVARIANCE = [0.0] * 9
"""head_orientation's covariance: QuaternionStamped has none (as the estimator node takes it)."""
BLOCK_CYCLES = 4096
"""Cycles per estimate_batch call: large enough for numpy to pay off, small enough for progress."""

Progress = Callable[[int, int], None]


def load_parameters(params_files: list[str], args: list[str] | None) -> tuple[dict, dict]:
    """Head and estimator parameters (with a calibration's, when a file gives them, and the
    attitude source's) exactly as the live node gets them from the same files.

    Raises ConfigError naming a bad parameter.
    """
    head, estimator, calibrated, attitude = read_files(
        NODE_NAME, params_files,
        (HEAD_PARAMETERS, ESTIMATOR_PARAMETERS, CALIBRATION_PARAMETERS, ATTITUDE_PARAMETERS), args)
    return head, {**head, **estimator, **calibrated, **attitude}


def load_heading(params_files: list[str], args: list[str] | None) -> dict:
    """The compass's parameters as the heading node gets them; raises ConfigError."""
    return {key: value for table in read_files(HEADING_NODE, params_files, COMPASS_TABLES, args)
            for key, value in table.items()}


@dataclass
class Summary:
    """What was processed: cycles read and written, and estimates by status name."""

    cycles: int = 0
    total: int = 0
    statuses: Counter[str] = field(default_factory=Counter)
    rejected: Counter[str] = field(default_factory=Counter)
    """Input messages not used, by `topic.reason` (as the live node counts them)."""
    headings: int = 0
    """Headings written (with the compass)."""
    dropped: int = 0
    """Cycles whose sun_estimate failed its check and was not written."""
    stopped: bool = False

    def __str__(self) -> str:
        counts = ", ".join(f"{name} {count}" for name, count in sorted(self.statuses.items()))
        text = f"{self.cycles} of {self.total} cycles ({counts or 'none'})"
        if self.rejected:
            text += "; rejected " + ", ".join(f"{k} {n}" for k, n in sorted(self.rejected.items()))
        if self.dropped:
            text += f"; {self.dropped} sun_estimate not written (not finite)"
        if self.headings:
            text += f"; {self.headings} headings"
        return text


class Voltage(NamedTuple):
    """A recorded voltages message waiting for the head orientation of its stamp."""

    log_time: int
    msg: SensorVoltages


class Estimated(NamedTuple):
    """An OK estimate waiting for the compass's tilt at its stamp."""

    log_time: int
    header: Header
    stamp: int
    direction: np.ndarray
    covariance: np.ndarray


class BagProcessor:
    """Voltages messages in, the estimator's three outputs (and the compass's heading) into a
    bag writer."""

    def __init__(self, head: dict, values: dict, heading: dict | None = None) -> None:
        """heading: the compass's parameters (heading_parameters.compass), or None for none.
        Raises ValueError naming a bad head, estimator or compass setting."""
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
        self._attitudes = AttitudeBuffer(attitude_config(values))
        self._with_orientation = False
        self._waiting: Waiting[Voltage] = Waiting(values["attitude_wait_s"])
        self._compass = None if heading is None else compass(heading)
        self._imu_frame_id = "" if heading is None else heading["imu_frame_id"] or heading["frame_id"]
        self._compass_waiting: Waiting[Estimated] = Waiting(
            0.0 if heading is None else heading["attitude_wait_s"])
        self._pending: list[tuple[int, bytes]] = []
        self._writer: BagWriter | None = None
        self.summary = Summary()

    @property
    def needs_orientation(self) -> bool:
        """The window fuses several cycles, so it needs the head orientation of each."""
        return self._window

    @property
    def heading(self) -> bool:
        return self._compass is not None

    @property
    def needs_imu(self) -> bool:
        return self._compass is not None and self._compass.attitudes is not None

    def start(self, writer: BagWriter, per_cycle: bool, with_orientation: bool = False) -> None:
        """Write into writer, per cycle or in batches; with_orientation: the bag has it."""
        self._writer, self._per_cycle = writer, per_cycle
        self._with_orientation = with_orientation and self.needs_orientation
        for topic, type_name in (POLARIZATION, SUN_ESTIMATE, SUN_VECTOR):
            writer.add_topic(topic, type_name, [OUTPUT_QOS])
        if self.heading:
            writer.add_topic(*HEADING, [OUTPUT_QOS])

    def _reject(self, topic: tuple[str, str], rejection: inputs.Rejected | cdr.CdrError) -> None:
        self.summary.rejected[f"{topic[0].lstrip('/')}.{rejection.reason}"] += 1

    def orientation(self, log_time: int, data: bytes) -> None:
        """One recorded head_orientation message (CDR bytes); only the window uses them, and
        only those that pass the live node's checks."""
        if not self._with_orientation:
            return
        try:
            msg = _deserialize(data, QuaternionStamped)
            stamp = inputs.stamp(msg.header.stamp, 0)
            self._attitudes.add(stamp, inputs.quaternion(msg.quaternion), UNKNOWN_COVARIANCE)
        except (inputs.Rejected, cdr.CdrError) as rejection:
            self._reject(ORIENTATION, rejection)
        self._release(log_time)

    def imu(self, log_time: int, data: bytes) -> None:
        """One recorded imu message, into the compass's attitude source (as the heading node)."""
        try:
            msg = _deserialize(data, Imu)
            if msg.header.frame_id != self._imu_frame_id:
                raise inputs.Rejected("frame_id", f"frame_id '{msg.header.frame_id}'")
            stamp = inputs.stamp(msg.header.stamp, 0)
            cov = inputs.covariance(msg.orientation_covariance, "orientation_covariance")
            if cov is None:
                raise inputs.Rejected("no_orientation", "no orientation")
            orientation = inputs.quaternion(msg.orientation, "orientation")
            rate_cov = inputs.covariance(msg.angular_velocity_covariance, "angular_velocity_covariance")
            w = msg.angular_velocity
            rate = None if rate_cov is None else (float(w.x), float(w.y), float(w.z))
            if rate is not None and not inputs.finite(rate):
                raise inputs.Rejected("angular_velocity_not_finite", "not finite")
            assert self._compass is not None and isinstance(self._compass.attitudes, AttitudeBuffer)
            self._compass.attitudes.add(stamp, orientation, cov.ravel().tolist(), rate,
                                        None if rate_cov is None else rate_cov.ravel().tolist())
        except (inputs.Rejected, cdr.CdrError) as rejection:
            self._reject(IMU, rejection)
        self._release_headings(log_time)

    def fix(self, data: bytes) -> None:
        """One recorded fix: the compass's site from then on (as the heading node)."""
        try:
            latitude, longitude, altitude = inputs.fix(_deserialize(data, NavSatFix))
        except (inputs.Rejected, cdr.CdrError) as rejection:
            self._reject(FIX, rejection)
            return
        assert self._compass is not None
        self._compass.move_to(latitude, longitude,
                              self._compass.site[2] if math.isnan(altitude) else altitude)

    def block(self, topic: np.ndarray, log_times: np.ndarray, data: list[bytes]) -> None:
        """Recorded messages in log-time order: topic 0 voltages, 1 head_orientation, 2 imu,
        3 fix."""
        if not self._per_cycle:
            # The batch path has no use for the orientation.
            chosen = np.flatnonzero(topic == 0).tolist()
            self._pending += zip(log_times[chosen].tolist(), [data[i] for i in chosen])
            while len(self._pending) >= BLOCK_CYCLES:
                rest = self._pending[BLOCK_CYCLES:]
                self._pending = self._pending[:BLOCK_CYCLES]
                self.flush()
                self._pending = rest
            return
        for which, log_time, payload in zip(topic.tolist(), log_times.tolist(), data):
            if which == 0:
                self.voltages(log_time, payload)
            elif which == 1:
                self.orientation(log_time, payload)
            elif which == 2:
                self.imu(log_time, payload)
            else:
                self.fix(payload)

    def voltages(self, log_time: int, data: bytes) -> None:
        """One recorded voltages message (CDR bytes), on the per-cycle path."""
        try:
            # the batch path's checks first: rclpy takes bytes they reject (trailing bytes,
            # another encapsulation), and both paths must take the same messages
            cdr.unpack_voltages(data)
            msg = _deserialize(data, SensorVoltages, self.summary.cycles)
        except cdr.CdrError as error:
            self._reject(VOLTAGES, error)
            return
        self._waiting.add(Voltage(log_time, msg), log_time * NS)
        self._release(log_time)

    def _release(self, log_time: float) -> None:
        """The cycles whose head orientation is in (or never will be), in order, as the
        estimator node releases them, on the recording's log time."""
        attitudes = self._attitudes if self._with_orientation else None

        def attempt(item: Voltage, waited: bool) -> CycleEstimate | AttitudeStatus:
            sensors = item.msg.sensors
            return estimate_cycle(
                self._estimator, nanoseconds(item.msg.header.stamp), [c.sensor_id for c in sensors],
                [c.u1 for c in sensors], [c.u2 for c in sensors], [c.status for c in sensors],
                attitudes, None, waited)

        for item, cycle in self._waiting.release(log_time * NS, attempt):
            assert isinstance(cycle, CycleEstimate)
            self._write(item.log_time, item.msg, cycle.estimate)

    def _release_headings(self, log_time: float) -> None:
        """The estimates whose tilt is in (or never will be), as the heading node releases them."""
        if self._compass is None:
            return
        compass_ = self._compass

        def attempt(item: Estimated, waited: bool) -> CycleHeading | AttitudeStatus:
            return compass_.heading(item.direction, item.covariance, item.stamp, waited)

        assert self._writer is not None
        for item, found in self._compass_waiting.release(log_time * NS, attempt):
            if isinstance(found, CycleHeading) and found.heading.status == HeadingStatus.OK:
                msg = heading_message(item.header, *found)
                if msg is not None:
                    self._writer.write(HEADING[0], item.log_time, serialize_message(msg))
                    self.summary.headings += 1

    def finish(self) -> None:
        """What still waits at the end of the recording, released (it has waited enough)."""
        if self._per_cycle:
            self._release(math.inf)
            self._release_headings(math.inf)
        self.flush()

    def flush(self) -> None:
        """Estimate and write the block of cycles waiting: CDR in, arrays through the core's
        batch path, CDR out, with no message object on the way.

        Raises cdr.CdrError naming the message (counted from the start of the bag)."""
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        first = self.summary.cycles
        try:
            voltages = cdr.decode_voltages([data for _, data in pending], first)
        except cdr.CdrError as error:
            # A malformed message costs that message, as in the live node: counted, skipped,
            # and the block processed without it.
            self.summary.rejected[f"voltages.{error.reason}"] += 1
            bad = error.index - first
            self._pending = pending[:bad]
            self.flush()
            self._pending = pending[bad + 1:]
            self.flush()
            return
        # SensorOrder: the mapping of SunEstimator.estimate (geometry order, absent sensors
        # MISSING, unknown ones left out), for the whole block at once.
        u1, u2, status, _ = self._order.padded(voltages.sensor_id, voltages.u1, voltages.u2,
                                               voltages.status, voltages.count)
        batch = self._estimator.estimate_batch(u1, u2, status)

        # An empty frame_id takes the configured one, as the live node's headers do.
        headers = dataclasses.replace(voltages, frame_ids=tuple(
            f or self._frame_id for f in voltages.frame_ids)).headers()
        ids = self._geometry.sensor_ids
        fields = batch_fields(batch)
        polarization = cdr.encode_polarization(
            headers, sensor_ids=ids, angle=fields["angle"], angle_stddev=fields["angle_stddev"],
            degree=fields["degree"], e_vector=fields["e_vector"], used=batch.used)
        publishable = fields["publishable"]
        estimated = headers.headers(publishable)
        sun_estimate = cdr.encode_sun_estimates(
            estimated, **{name: fields[name][publishable] for name in (
                "direction", "covariance", "azimuth", "elevation", "azimuth_stddev",
                "elevation_stddev", "chi2")},
            used=batch.used[publishable], sensor_ids=ids, solver=self._estimator.config.solver,
            status=batch.status[publishable])
        ok = (batch.status == EstimateStatus.OK) & publishable
        assert self._writer is not None
        sun_vector = cdr.encode_vectors(headers.headers(ok), fields["direction"][ok])
        # Per cycle, as the node publishes: polarization, sun_estimate if it passes its check,
        # sun_vector if OK too.
        count = len(pending)
        data = np.empty(3 * count, dtype=object)
        data[0::3] = polarization
        data[3 * np.flatnonzero(publishable) + 1] = sun_estimate
        data[3 * np.flatnonzero(ok) + 2] = sun_vector
        keep = np.ones(3 * count, dtype=bool)
        keep[1::3], keep[2::3] = publishable, ok
        self.summary.dropped += int(count - np.count_nonzero(publishable))
        log_times = np.repeat(np.fromiter((t for t, _ in pending), np.int64, count), 3)
        self._writer.write_block(OUTPUT_TOPICS, np.tile(np.arange(3), count)[keep],
                                 log_times[keep], data[keep].tolist())
        self.summary.cycles += count
        codes, tallies = np.unique(batch.status, return_counts=True)
        for code, tally in zip(codes.tolist(), tallies.tolist()):
            self.summary.statuses[status_label(code)] += tally

    def _write(self, log_time: int, msg: SensorVoltages, estimate: Estimate) -> None:
        assert self._writer is not None
        header = Header(stamp=msg.header.stamp, frame_id=msg.header.frame_id or self._frame_id)
        polarization, sun_estimate, sun_vector = estimate_messages(estimate, header)
        self._writer.write(POLARIZATION[0], log_time, serialize_message(polarization))
        if sun_estimate is None:
            self.summary.dropped += 1
        else:
            self._writer.write(SUN_ESTIMATE[0], log_time, serialize_message(sun_estimate))
        if sun_vector is not None:
            self._writer.write(SUN_VECTOR[0], log_time, serialize_message(sun_vector))
        self.summary.cycles += 1
        self.summary.statuses[status_label(estimate.status)] += 1
        if sun_estimate is not None and self._compass is not None \
                and sun_estimate.status == SunEstimate.STATUS_OK:
            # What the heading node takes from the published sun_estimate, checked as it checks it.
            direction, covariance = inputs.sun_estimate(sun_estimate)
            self._compass_waiting.add(Estimated(log_time, header, nanoseconds(header.stamp), direction,
                                                covariance), log_time * NS)
            self._release_headings(log_time)


def process_bag(source: str | Path, target: str | Path, head: dict, values: dict,
                storage: str = "mcap", per_cycle: bool = False,
                progress: Progress | None = None,
                stop: Callable[[], bool] | None = None, heading: dict | None = None) -> Summary:
    """Process the bag at source into a new bag at target; return what was done. heading: the
    compass's parameters, to write its `heading` too (its `imu` and `fix` from the bag).

    `stop`, asked between blocks of messages, ends the run early (summary.stopped) with the
    cycles read so far processed and target closed.

    Raises ValueError on bad settings (before any file is touched), BagError naming the file
    on an unreadable or corrupt input; then the cycles read before the failure are processed
    and target is closed, so it stays a readable bag.
    """
    processor = BagProcessor(head, values, heading)
    summary = processor.summary
    with BagReader(source) as reader:
        topics = reader.topics()
        if topics.get(VOLTAGES[0], ("", 0))[0] != VOLTAGES[1]:
            found = ", ".join(f"{t} ({ty})" for t, (ty, _) in sorted(topics.items())) or "none"
            raise BagError(f"{reader.path}: no {VOLTAGES[0]} topic of type {VOLTAGES[1]} "
                           f"(topics: {found})")

        def recorded(topic: tuple[str, str]) -> bool:
            return topics.get(topic[0], ("", 0))[0] == topic[1]

        with_orientation = recorded(ORIENTATION)
        summary.total = topics[VOLTAGES[0]][1]
        # The kinds BagProcessor.block takes: 0 voltages, 1 head_orientation, 2 imu, 3 fix.
        inputs_ = [(VOLTAGES, 0), (ORIENTATION, 1)] + (
            [(IMU, 2)] * processor.needs_imu + [(FIX, 3)] * processor.heading)
        present = [(topic, kind) for topic, kind in inputs_ if recorded(topic)]
        wanted = [topic[0] for topic, _ in present]
        kinds = np.array([kind for _, kind in present])
        with BagWriter(target, storage) as writer:
            # Only the per-cycle path gives the window the orientation of every cycle, and the
            # compass the estimates in order with its imu and fix.
            one_by_one = processor.heading or (with_orientation and processor.needs_orientation)
            processor.start(writer, per_cycle or one_by_one, with_orientation)
            read = 0
            try:
                for topic, log_times, data in reader.message_blocks(wanted):
                    if stop is not None and stop():
                        summary.stopped = True
                        break
                    processor.block(kinds[topic], log_times, data)
                    read += int(np.count_nonzero(topic == 0))
                    if progress is not None:
                        progress(read, summary.total)
                processor.finish()
            except cdr.CdrError as error:
                raise BagError(f"{reader.path}: {error}; processed {summary}, written to "
                               f"{writer.path}") from None
            except BagError as error:
                processor.finish()
                raise BagError(f"{error}; processed {summary}, written to {writer.path}") from None
            except KeyboardInterrupt:
                processor.finish()  # the cycles read so far go into the output before it closes
                raise
            if progress is not None:
                progress(read, summary.total)
    return summary


def _deserialize(data: bytes, msg_type: type, index: int = -1) -> Any:
    """rclpy's deserialization, its failure (an RMWError) as a CdrError naming the message."""
    try:
        return deserialize_message(data, msg_type)
    except RuntimeError as error:
        which = f"{msg_type.__name__} message {index + 1}" if index >= 0 else msg_type.__name__
        raise cdr.CdrError(f"{which} cannot be deserialized: {error}", index) from None


def terminal_progress(stream: Any = sys.stdout, clock: Callable[[], float] = time.monotonic
                      ) -> Progress | None:
    """A carriage-return progress line (cycles, rate, time left) when stream is a terminal,
    else None."""
    if not stream.isatty():
        return None
    start, last = clock(), [-math.inf]

    def show(done: int, total: int) -> None:
        now = clock()
        if done < total and now - last[0] < 0.1:
            return
        last[0] = now
        rate = done / (now - start) if now > start else 0.0
        line = f"\r{NAME}: {done}/{total} cycles"
        if total:
            line += f" ({100.0 * done / total:5.1f} %)"
        if rate > 0:
            left = round(max(total - done, 0) / rate)
            line += f", {rate:,.0f} cycles/s, ETA {left // 3600}:{left // 60 % 60:02}:{left % 60:02}"
        stream.write(line)
        stream.flush()
    return show


def output_paths(inputs: list[str], output: str) -> list[Path]:
    """Where each input goes: OUT itself for one input; for several, OUT/<input's name>, the name
    without a .mcap or .db3 suffix. Raises ValueError when two inputs would share an output."""
    if len(inputs) == 1:
        return [Path(output)]
    names = [Path(i).stem if Path(i).suffix in (".mcap", ".db3") else Path(i).name
             for i in inputs]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"several inputs are named {', '.join(repeated)}; their outputs in "
                         f"{output} would collide")
    return [Path(output) / name for name in names]


_queue: Any = None
"""A worker's channel for progress reports (set by _init_worker), in parallel runs."""
_stopping: Any = None
"""The parent's stop request as a multiprocessing Event (set by _init_worker)."""


def _init_worker(queue: Any, stopping: Any) -> None:
    global _queue, _stopping
    _queue, _stopping = queue, stopping
    # A terminal's Ctrl-C reaches the workers too: it is a stop request here as in the parent,
    # which also passes on a signal sent to it alone (the Event).
    stop_request().install()


def _worker(index: int, source: str, target: Path, head: dict, values: dict, storage: str,
            per_cycle: bool, heading: dict | None) -> tuple[int, Summary | str]:
    """One bag in a worker process: its summary, or the one-line error."""
    def report(done: int, total: int) -> None:
        _queue.put((index, done, total))

    def stop() -> bool:
        return stop_request().requested or _stopping.is_set()
    try:
        return index, process_bag(source, target, head, values, storage, per_cycle, report,
                                  stop, heading)
    except BagError as error:
        return index, str(error)


def run_all(inputs: list[str], targets: list[Path], head: dict, values: dict, storage: str,
            per_cycle: bool, jobs: int, progress: Progress | None,
            done: Callable[[int, Summary | str], None],
            stop: Callable[[], bool] = lambda: False, heading: dict | None = None) -> None:
    """Process each input into its target, `jobs` bags at a time in worker processes (in this
    process for one job); done(index, summary or error text) as each bag finishes. Once
    `stop()`, the bags being processed end early with what they hold and no other starts.
    heading: the compass's parameters, for its heading too."""
    totals = [0] * len(inputs)
    finished = [0] * len(inputs)

    def update(index: int, cycles: int, total: int) -> None:
        finished[index], totals[index] = cycles, total
        if progress is not None:
            progress(sum(finished), sum(totals))

    if jobs == 1:
        for index, (source, target) in enumerate(zip(inputs, targets)):
            if stop():
                break
            try:
                done(index, process_bag(source, target, head, values, storage, per_cycle,
                                        functools.partial(update, index), stop, heading))
            except BagError as error:
                done(index, str(error))
        return
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    stopping = context.Event()
    with concurrent.futures.ProcessPoolExecutor(jobs, context, _init_worker,
                                                (queue, stopping)) as pool:
        pending = {pool.submit(_worker, i, s, t, head, values, storage, per_cycle, heading)
                   for i, (s, t) in enumerate(zip(inputs, targets))}
        while pending:
            if stop() and not stopping.is_set():
                # Bags not started are not started; the running ones close what they wrote.
                stopping.set()
                for future in pending:
                    future.cancel()
            ready, pending = concurrent.futures.wait(pending, timeout=0.1)
            while not queue.empty():
                update(*queue.get())
            for future in ready:
                if not future.cancelled():
                    done(*future.result())


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    parser = argparse.ArgumentParser(
        prog=NAME, description="Run recorded bags' voltages through the sun estimator.")
    parser.add_argument("input", nargs="+",
                        help="bags to read: rosbag2 directories, .mcap or .db3 files")
    parser.add_argument("output", help="bag to write (must not exist); with several inputs a "
                        "directory that gets one bag per input, named after it")
    parser.add_argument("--params-file", action="append", default=[],
                        help="parameter YAML, as for the estimator node (repeatable)")
    parser.add_argument("--storage", choices=sorted(STORAGES), default="mcap",
                        help="storage of the output bag (default mcap)")
    parser.add_argument("--per-cycle", action="store_true",
                        help="estimate cycle by cycle instead of in batches (same results, slower)")
    parser.add_argument("--jobs", type=int, default=1,
                        help="bags processed at once, each in a process of its own (default 1)")
    parser.add_argument("--heading", action="store_true",
                        help="the sun compass too: heading from the estimates, the bag's imu "
                             "(with use_imu_tilt) and fix, with the heading node's parameters")
    args = parser.parse_args(remove_ros_args(argv)[1:])
    progress = terminal_progress()
    # After a progress line, the closing messages start on a line of their own.
    newline = "\n" if progress is not None else ""
    failed = []

    def done(index: int, result: Summary | str) -> None:
        if isinstance(result, str):
            failed.append(index)
            print(f"{newline}{NAME}: {result}", file=sys.stderr, flush=True)
        elif result.stopped:
            print(f"{newline}{NAME}: stopped by a signal; {targets[index]} holds {result}",
                  flush=True)
        else:
            print(f"{newline}{NAME}: {args.input[index]} -> {targets[index]}: {result}",
                  flush=True)

    try:
        if args.jobs < 1:
            raise ValueError(f"--jobs {args.jobs}: must be at least 1")
        targets = output_paths(args.input, args.output)
        with stop_request() as stop:
            head, values = load_parameters(args.params_file, argv)
            heading = load_heading(args.params_file, argv) if args.heading else None
            # Settings are checked here, before any file is touched (a worker would fail per bag).
            BagProcessor(head, values, heading)
            if len(targets) > 1:
                Path(args.output).mkdir(parents=True, exist_ok=True)
            run_all(args.input, targets, head, values, args.storage, args.per_cycle, args.jobs,
                    progress, done, lambda: stop.requested, heading)
    except (ConfigError, ValueError) as error:
        # ValueError: polsun_core's validation of the head and estimator settings.
        print(f"{NAME}: {error}", file=sys.stderr, flush=True)
        return EXIT_BAD_CONFIG
    # Asked to stop (SIGINT, SIGTERM) is a normal end: each output says what it holds.
    return EXIT_BAG_ERROR if failed else 0
