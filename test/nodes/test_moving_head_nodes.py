"""A head on a moving vehicle through the nodes: the compass's tilt and the estimator's window
at each cycle's stamp from an IMU that does not line up with the head; an IMU of the wrong
frame, whose stamps go backwards or that stops; and the compass offline in process_bag, equal
to the live nodes."""
from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Quaternion, QuaternionStamped, Vector3
from harness import Harness
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Imu, NavSatFix, NavSatStatus
from std_msgs.msg import Header

from polsun_common.bags import BagReader, BagWriter
from polsun_common.stamps import time_msg
from polsun_core.head import HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator, parse_utc_iso8601
from polsun_core.vehicle_sim import ImuSimConfig, bumpy_road, simulate_imu
from polsun_estimator.estimator_node import EstimatorNode
from polsun_estimator.heading_node import HeadingNode
from polsun_estimator.process_bag import load_heading, load_parameters, process_bag
from polsun_msgs.msg import SensorChannels, SensorVoltages, SunEstimate

SITE = (34.144722, 108.546667, 400.0)
START = "2015-07-06T02:00:00Z"  # the sun 51° up at the seed's site
HEAD = {"frame_id": "polsun_head", "sensor_ids": [0, 1, 2, 3, 4],
        "mount_azimuth_deg": [0.0, 0.0, 90.0, 180.0, 270.0],
        "mount_elevation_deg": [90.0, 60.0, 60.0, 60.0, 60.0], "unit_angle_deg": 45.0,
        "voltage_noise_stddev": 0.002, "latitude_deg": SITE[0], "longitude_deg": SITE[1],
        "altitude_m": SITE[2], "use_imu_tilt": True, "imu_frame_id": "imu"}
HEAD_HZ = 50.0


def drive_messages(seconds: float) -> list[tuple[int, str, object]]:
    """A bumpy road: the head's voltages at 50 Hz, a 100 Hz IMU 4 ms off its cycles, a fix a second."""
    drive = bumpy_road(duration=seconds + 1.0, seed=4)
    geometry = HeadGeometry.from_degrees(HEAD["sensor_ids"], HEAD["mount_azimuth_deg"],
                                         HEAD["mount_elevation_deg"], HEAD["unit_angle_deg"])
    batch = HeadSimulator(HeadSimConfig(sim_start_time=START, rate_hz=HEAD_HZ, seed=4,
                                        voltage_noise_stddev=HEAD["voltage_noise_stddev"],
                                        latitude_deg=SITE[0], longitude_deg=SITE[1], altitude_m=SITE[2]),
                          geometry, drive.quaternion).simulate_batch(round(seconds * HEAD_HZ))
    start_ns = round(parse_utc_iso8601(START) * 1e9)
    imu = simulate_imu(drive, ImuSimConfig(rate_hz=100.0, phase_s=0.004, seed=6), start_ns).samples
    out: list[tuple[int, str, object]] = []
    for k in range(len(batch)):
        stamp = round(batch.time[k] * 1e9)
        out.append((stamp, "voltages", SensorVoltages(
            header=Header(stamp=time_msg(stamp), frame_id="polsun_head"), cycle=k % 256,
            sensors=[SensorChannels(sensor_id=i, u1=float(a), u2=float(b), status=int(s)) for i, a, b, s
                     in zip(batch.sensor_ids, batch.u1[k], batch.u2[k], batch.status[k])])))
    for k in range(imu.stamp.size):
        q, w = imu.orientation[k], imu.angular_velocity[k]
        out.append((int(imu.stamp[k]), "imu", Imu(
            header=Header(stamp=time_msg(int(imu.stamp[k])), frame_id="imu"),
            orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
            orientation_covariance=imu.orientation_covariance[k].tolist(),
            angular_velocity=Vector3(x=w[0], y=w[1], z=w[2]),
            angular_velocity_covariance=imu.angular_velocity_covariance[k].tolist())))
    for second in range(int(seconds)):
        stamp = start_ns + second * 1_000_000_000 + 1
        out.append((stamp, "fix", NavSatFix(header=Header(stamp=time_msg(stamp)),
                                            status=NavSatStatus(status=NavSatStatus.STATUS_FIX),
                                            latitude=SITE[0] + 1e-4 * second, longitude=SITE[1],
                                            altitude=SITE[2])))
    return sorted(out, key=lambda m: m[0])


@pytest.fixture(scope="module")
def drive():
    return drive_messages(6.0)


def nodes(ros_context, tmp_path):
    params = tmp_path / "head.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": HEAD}}))
    args = ["--ros-args", "--params-file", str(params)]
    return params, EstimatorNode(context=ros_context, cli_args=args), HeadingNode(context=ros_context,
                                                                                   cli_args=args)


def test_the_compass_offline_is_the_live_compass(ros_context, tmp_path, drive):
    params, estimator, heading = nodes(ros_context, tmp_path)
    live_estimator, live_heading = Harness(estimator), Harness(heading)
    try:
        for _, topic, msg in drive:
            if topic == "voltages":
                before = len(live_estimator.published["sun_estimate"])
                live_estimator.feed("voltages", serialize_message(msg))
                for estimate in live_estimator.published["sun_estimate"][before:]:
                    live_heading.feed("sun_estimate", estimate)
            else:
                live_heading.feed(topic, msg)
    finally:
        estimator.destroy_node()
        heading.destroy_node()
    live = live_heading.published["heading"]

    bag = tmp_path / "drive"
    with BagWriter(bag, "mcap") as writer:
        for topic, type_name in (("/voltages", "polsun_msgs/msg/SensorVoltages"),
                                 ("/imu", "sensor_msgs/msg/Imu"), ("/fix", "sensor_msgs/msg/NavSatFix")):
            writer.add_topic(topic, type_name)
        for stamp, topic, msg in drive:
            writer.write(f"/{topic}", stamp, serialize_message(msg))
    head, values = load_parameters([str(params)], [])
    summary = process_bag(bag, tmp_path / "out", head, values, heading=load_heading([str(params)], []))
    with BagReader(tmp_path / "out") as reader:
        offline = [deserialize_message(d, Imu) for _, _, _, d in reader.messages(["/heading"])]
    assert summary.headings == len(offline) and len(live) > 0.95 * 6.0 * HEAD_HZ
    # Live, the last estimates still wait for the imu sample after their stamp; offline they
    # are released at the end of the recording.
    assert len(live) <= len(offline) <= len(live) + 2
    for got, want in zip(offline, live):
        assert got.header == want.header
        g, w = got.orientation, want.orientation
        np.testing.assert_allclose([g.x, g.y, g.z, g.w], [w.x, w.y, w.z, w.w], rtol=0, atol=1e-9)
        np.testing.assert_allclose(got.orientation_covariance, want.orientation_covariance, rtol=1e-9,
                                   atol=1e-15)


def test_a_bad_imu_never_levels_a_heading(ros_context, tmp_path, drive):
    _, estimator, heading = nodes(ros_context, tmp_path)
    estimator.destroy_node()
    live = Harness(heading)
    try:
        imu = [m for _, topic, m in drive if topic == "imu"]
        estimates = [m for _, topic, m in drive if topic == "voltages"][:3]
        assert estimates
        # another frame: rejected with its reason, never used
        wrong = Imu()
        wrong.header = Header(stamp=imu[0].header.stamp, frame_id="imu_link")
        wrong.orientation = imu[0].orientation
        live.feed("imu", wrong)
        assert heading._inputs.rejected["imu.frame_id"] == 1 and len(heading._compass.attitudes) == 0
        # stamps going backwards: the source restarted, counted
        live.feed("imu", imu[5])
        live.feed("imu", imu[4])
        assert heading._compass.attitudes.restarts == 1
        # an imu that stopped: an estimate a second after its last sample gets no (stale) tilt
        later = Header(stamp=Time(sec=imu[4].header.stamp.sec + 1), frame_id="polsun_head")
        sun = SunEstimate(header=later, direction=Vector3(x=0.0, y=0.6, z=0.8),
                          covariance=[1e-6, 0, 0, 0, 1e-6, 0, 0, 0, 1e-6], solver="ml",
                          status=SunEstimate.STATUS_OK)
        heading._waiting.wait_s = 0.0  # no wall-clock wait in this test
        live.feed("sun_estimate", sun)
        assert live.published["heading"] == [] and heading._rejected["no_imu_tilt.stale"] == 1
    finally:
        heading.destroy_node()


def test_the_windowed_estimator_on_a_moving_head_takes_the_interpolated_attitude(ros_context, tmp_path):
    """head_orientation 4 ms off the cycles (as from an IMU): the window's epochs rotated with the
    attitude interpolated at each stamp, every cycle OK, no wrong sign."""
    drive = bumpy_road(duration=4.0, seed=2)
    geometry = HeadGeometry.from_degrees(HEAD["sensor_ids"], HEAD["mount_azimuth_deg"],
                                         HEAD["mount_elevation_deg"], HEAD["unit_angle_deg"])
    batch = HeadSimulator(HeadSimConfig(sim_start_time=START, rate_hz=HEAD_HZ, seed=2,
                                        voltage_noise_stddev=0.002), geometry,
                          drive.quaternion).simulate_batch(150)
    start_ns = round(parse_utc_iso8601(START) * 1e9)
    node = EstimatorNode(context=ros_context, parameter_overrides=[
        Parameter(k, value=v) for k, v in {**{k: HEAD[k] for k in ("sensor_ids", "mount_azimuth_deg",
                                                                      "mount_elevation_deg")},
                                           "voltage_noise_stddev": 0.002, "window_cycles": 10}.items()])
    live = Harness(node)
    try:
        samples = start_ns + np.arange(0, 4_000_000_000, 10_000_000) + 4_000_000
        quaternions = drive.quaternion((samples - start_ns) * 1e-9)
        events = [(int(t), "head_orientation", QuaternionStamped(
            header=Header(stamp=time_msg(int(t)), frame_id="enu"),
            quaternion=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))) for t, q in zip(samples, quaternions)]
        events += [(round(batch.time[k] * 1e9), "voltages", serialize_message(SensorVoltages(
            header=Header(stamp=time_msg(round(batch.time[k] * 1e9)), frame_id="polsun_head"),
            sensors=[SensorChannels(sensor_id=i, u1=float(a), u2=float(b)) for i, a, b in
                     zip(batch.sensor_ids, batch.u1[k], batch.u2[k])]))) for k in range(len(batch))]
        for _, topic, msg in sorted(events, key=lambda e: e[0]):
            live.feed(topic, msg)
    finally:
        node.destroy_node()
    estimates = live.published["sun_estimate"]
    assert len(estimates) >= 149
    assert all(e.status == SunEstimate.STATUS_OK for e in estimates)
    truth = batch.sun_head[:len(estimates)]
    direction = np.array([[e.direction.x, e.direction.y, e.direction.z] for e in estimates])
    error = np.degrees(np.arccos(np.clip(np.sum(direction * truth, axis=1), -1.0, 1.0)))
    assert error.max() < 1.0 and math.sqrt(np.mean(error[20:] ** 2)) < 0.25  # the window's gain
    # the first cycle comes before the first orientation sample (and no publisher of one is
    # known in this test): estimated without one
    assert node._attitude_lookups == {"ok": len(estimates) - 1}
