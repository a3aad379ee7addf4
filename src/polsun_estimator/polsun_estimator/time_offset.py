"""`ros2 run polsun_estimator time_offset BAG`: the attitude source's time offset, measured from a drive.

The head's voltages go through the estimator (its parameters, as process_bag runs it), and the
sun vectors of its OK cycles against the IMU's rotation give the constant offset between the
IMU's stamps and the head's (polsun_core.time_offset): the value of `attitude_time_offset_s`,
printed with its 1σ. It needs a drive that turns and shakes (a still head says nothing about
time), a few minutes of it.

    time_offset BAG [--imu-topic /imu] [--params-file config/polsun.yaml ...]

Exit codes: 0 measured, 1 the bag cannot be read or lacks a topic, 2 a bad parameter, 3 the
estimate did not converge (too little motion, or no offset within the search range).
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
from rclpy.serialization import deserialize_message
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import Imu

from polsun_common import cdr
from polsun_common.attitude_parameters import ATTITUDE_PARAMETERS, attitude_config
from polsun_common.bags import EXIT_BAG_ERROR, BagError, BagReader
from polsun_common.calibration_parameters import CALIBRATION_PARAMETERS, calibration
from polsun_common.parameters import HEAD_PARAMETERS, ConfigError, read_files
from polsun_common.runner import EXIT_BAD_CONFIG
from polsun_core.attitude_arrays import ImuSamples
from polsun_core.calibrated_head import estimator_for
from polsun_core.estimate import SensorOrder
from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.time_offset import TimeOffsetConfig, estimate_time_offset
from polsun_estimator.estimator_parameters import ESTIMATOR_PARAMETERS, NODE_NAME, estimator_config

NAME = "time_offset"
EXIT_NOT_CONVERGED = 3
VOLTAGES = "/voltages"


def imu_samples(reader: BagReader, topic: str) -> ImuSamples:
    """The recording's sensor_msgs/Imu messages on `topic` as the core's arrays."""
    stamps, orientations, covariances, rates, rate_covariances = [], [], [], [], []
    for _, _, _, data in reader.messages([topic]):
        msg = deserialize_message(data, Imu)
        o, w = msg.orientation, msg.angular_velocity
        stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
        orientations.append((o.x, o.y, o.z, o.w))
        covariances.append(tuple(msg.orientation_covariance))
        rates.append((w.x, w.y, w.z))
        rate_covariances.append(tuple(msg.angular_velocity_covariance))
    if not stamps:
        raise BagError(f"{reader.path}: no sensor_msgs/Imu messages on {topic}")
    return ImuSamples(np.array(stamps, dtype=np.int64), np.array(orientations), np.array(covariances),
                      np.array(rates), np.array(rate_covariances))


def sun_vectors(reader: BagReader, head: dict, values: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stamps (ns), sun vectors (NaN where not OK) and covariances of the recording's cycles,
    through the estimator's batch path."""
    geometry = HeadGeometry.from_degrees(head["sensor_ids"], head["mount_azimuth_deg"],
                                         head["mount_elevation_deg"], head["unit_angle_deg"])
    known = calibration(head, {spec.name: values[spec.name] for spec in CALIBRATION_PARAMETERS
                               if spec.name in values})
    estimator = estimator_for(geometry, estimator_config({**values, "window_cycles": 1}), known)
    order = SensorOrder(geometry.sensor_ids)
    stamps, suns, covariances = [], [], []
    first = 0
    for _, _, data in reader.message_blocks([VOLTAGES]):
        voltages = cdr.decode_voltages(data, first)
        first += len(data)
        u1, u2, status, _ = order.padded(voltages.sensor_id, voltages.u1, voltages.u2,
                                         voltages.status, voltages.count)
        batch = estimator.estimate_batch(u1, u2, status)
        ok = batch.status == EstimateStatus.OK
        stamps.append(voltages.stamp_ns)
        suns.append(np.where(ok[:, None], batch.direction, np.nan))
        covariances.append(batch.covariance.reshape(-1, 3, 3))
    if not stamps:
        raise BagError(f"{reader.path}: no {VOLTAGES} messages")
    return np.concatenate(stamps), np.concatenate(suns), np.concatenate(covariances)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    parser = argparse.ArgumentParser(prog=NAME, description=__doc__.splitlines()[0])
    parser.add_argument("bag", help="a recording of voltages and the IMU (sqlite3 or mcap)")
    parser.add_argument("--imu-topic", default="/imu", help="the sensor_msgs/Imu topic (default /imu)")
    parser.add_argument("--params-file", action="append", default=[],
                        help="parameters files, as for the estimator (repeatable)")
    args = parser.parse_args(remove_ros_args(argv)[1:])
    try:
        head, estimator, calibrated, attitude = read_files(
            NODE_NAME, args.params_file,
            (HEAD_PARAMETERS, ESTIMATOR_PARAMETERS, CALIBRATION_PARAMETERS, ATTITUDE_PARAMETERS), argv)
        config = attitude_config(attitude)
    except (ConfigError, ValueError) as error:
        print(f"{NAME}: {error}", file=sys.stderr, flush=True)
        return EXIT_BAD_CONFIG
    try:
        with BagReader(args.bag) as reader:
            samples = imu_samples(reader, args.imu_topic)
            stamps, suns, covariances = sun_vectors(reader, head, {**head, **estimator, **calibrated})
    except (BagError, cdr.CdrError) as error:
        print(f"{NAME}: {error}", file=sys.stderr, flush=True)
        return EXIT_BAG_ERROR
    try:
        found = estimate_time_offset(stamps, suns, covariances, samples, config, TimeOffsetConfig())
    except ValueError as error:
        print(f"{NAME}: {error}", file=sys.stderr, flush=True)
        return EXIT_NOT_CONVERGED
    print(f"time offset: {found.offset * 1e3:.2f} ± {found.stddev * 1e3:.2f} ms (head clock − IMU clock) "
          f"from {found.cycles} cycles in {found.windows} windows, χ²/dof {found.chi2_per_dof:.2f}",
          flush=True)
    if not found.converged:
        print(f"{NAME}: the estimate did not converge (too little motion in the recording?)",
              file=sys.stderr, flush=True)
        return EXIT_NOT_CONVERGED
    print(f"attitude_time_offset_s: {found.offset:.4f}", flush=True)
    return 0
