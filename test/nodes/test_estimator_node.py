"""The estimator node in-process: voltages in, the four outputs out with the voltages' stamp."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from builtin_interfaces.msg import Time
from conftest import spin_until
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import QuaternionStamped, Vector3Stamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from rclpy.serialization import serialize_message
from std_msgs.msg import Header

from polsun_core import geometry, sensor_model
from polsun_core.ephemeris import sun_direction_enu
from polsun_core.head import HeadGeometry
from polsun_core.pipeline import EstimatorConfig, SunEstimator
from polsun_estimator.estimator_node import EstimatorNode
from polsun_msgs.msg import PolarizationArray, SensorChannels, SensorVoltages, SunEstimate

CONFIG = Path(__file__).resolve().parents[2] / "config" / "polsun.yaml"
HEAD = yaml.safe_load(CONFIG.read_text())["/**"]["ros__parameters"]
STAMP = Time(sec=1436225718, nanosec=250_000_000)


def voltages_for(sun: np.ndarray, degree: float = 0.6) -> SensorVoltages:
    """Noise-free voltages of the configured head for a sun (head frame), seed eqs. 1-2."""
    az = np.radians(HEAD["mount_azimuth_deg"])
    el = np.radians(HEAD["mount_elevation_deg"])
    phi = geometry.phi_from_sun(sun, az, el)
    u1, u2 = sensor_model.forward(phi, np.full(phi.shape, degree),
                                  np.radians(np.broadcast_to(HEAD["unit_angle_deg"], phi.shape)))
    return SensorVoltages(
        header=Header(stamp=STAMP, frame_id="polsun_head"), cycle=7,
        sensors=[SensorChannels(sensor_id=i, u1=float(a), u2=float(b),
                                status=SensorChannels.STATUS_OK)
                 for i, a, b in zip(HEAD["sensor_ids"], u1, u2)])


@pytest.fixture
def estimator(ros_context, executor):
    node = EstimatorNode(context=ros_context,
                         cli_args=["--ros-args", "--params-file", str(CONFIG)])
    executor.add_node(node)
    yield node
    node.destroy_node()


@pytest.fixture
def probe(ros_context, executor):
    node = Node("estimator_probe", context=ros_context)
    executor.add_node(node)
    yield node
    node.destroy_node()


def test_yaml_loads_into_the_estimator_parameters(estimator):
    assert list(estimator.get_parameter("sensor_ids").value) == HEAD["sensor_ids"]
    assert list(estimator.get_parameter("mount_elevation_deg").value) == \
        HEAD["mount_elevation_deg"]
    assert estimator.get_parameter("solver").value == "ml"


def test_voltages_in_four_outputs_out_with_the_same_stamp(estimator, probe, executor):
    # Noise-free voltages of a single-scattering sky, which is the default sky fit's with δ = 0.
    assert estimator.set_parameters([Parameter("neutral_point_distance_deg", value=0.0),
                                     Parameter("fit_neutral_point_distance", value=False)])[0].successful
    sun = geometry.from_azimuth_elevation(math.radians(123.0), math.radians(35.0))
    got: dict[str, list] = {"polarization": [], "sun_estimate": [], "reliable": [],
                            "sensor_data": []}
    probe.create_subscription(PolarizationArray, "polarization", got["polarization"].append, 10)
    probe.create_subscription(SunEstimate, "sun_estimate", got["sun_estimate"].append, 10)
    probe.create_subscription(Vector3Stamped, "sun_vector", got["reliable"].append,
                              QoSProfile(depth=10))
    probe.create_subscription(Vector3Stamped, "sun_vector", got["sensor_data"].append,
                              qos_profile_sensor_data)
    publisher = probe.create_publisher(SensorVoltages, "voltages", 10)
    msg = voltages_for(sun)

    def all_arrived() -> bool:
        if not all(got.values()):
            publisher.publish(msg)
        return all(got.values())

    assert spin_until(executor, all_arrived)
    estimate = got["sun_estimate"][0]
    assert estimate.status == SunEstimate.STATUS_OK
    assert estimate.header.stamp == STAMP
    assert got["polarization"][0].header.stamp == STAMP
    for sub in ("reliable", "sensor_data"):
        vector = got[sub][0]
        assert vector.header.stamp == STAMP and vector.header.frame_id == "polsun_head"
        v = np.array([vector.vector.x, vector.vector.y, vector.vector.z])
        assert np.arccos(min(1.0, float(v @ sun))) < 1e-6
    assert list(estimate.sensors_used) == HEAD["sensor_ids"]
    assert all(m.used for m in got["polarization"][0].measurements)
    assert math.isclose(estimate.azimuth, math.radians(123.0), abs_tol=1e-6)


def test_a_burst_after_a_stall_is_estimated_whole(estimator, probe, executor):
    # After a stall of the machine the driver catches up in a burst: 0.8 s of a 1 kHz head
    # arrives while the estimator is not spinning and must wait in its queue, not be dropped.
    estimates = []
    probe.create_subscription(SunEstimate, "sun_estimate", estimates.append, 1000)
    publisher = probe.create_publisher(SensorVoltages, "voltages", 10)
    msg = voltages_for(geometry.from_azimuth_elevation(0.3, 0.8))

    def warmed_up() -> bool:  # both links matched
        if not estimates:
            publisher.publish(msg)
        return bool(estimates)

    assert spin_until(executor, warmed_up)
    spin_until(executor, lambda: False, timeout_s=0.2)
    estimates.clear()
    burst = 800
    for k in range(burst):
        msg.header.stamp = Time(sec=STAMP.sec + 1 + k // 1000, nanosec=(k % 1000) * 1_000_000)
        msg.cycle = k
        publisher.publish(msg)
    assert spin_until(executor, lambda: len(estimates) >= burst, timeout_s=20.0), len(estimates)
    stamps = {(e.header.stamp.sec, e.header.stamp.nanosec) for e in estimates}
    assert len(stamps) == burst
    assert all(e.status == SunEstimate.STATUS_OK for e in estimates)


def test_missing_sensors_give_insufficient_and_no_sun_vector(estimator, probe, executor):
    estimates, vectors = [], []
    probe.create_subscription(SunEstimate, "sun_estimate", estimates.append, 10)
    probe.create_subscription(Vector3Stamped, "sun_vector", vectors.append, 10)
    publisher = probe.create_publisher(SensorVoltages, "voltages", 10)
    msg = voltages_for(geometry.from_azimuth_elevation(0.3, 0.8))
    for channel in msg.sensors[1:]:
        channel.status = SensorChannels.STATUS_MISSING
        channel.u1 = channel.u2 = math.nan

    def arrived() -> bool:
        if not estimates:
            publisher.publish(msg)
        return bool(estimates)

    assert spin_until(executor, arrived)
    spin_until(executor, lambda: False, timeout_s=0.3)
    assert estimates[0].status == SunEstimate.STATUS_INSUFFICIENT
    assert vectors == []


def test_malformed_voltages_are_counted_on_diagnostics_and_the_next_is_estimated(
        estimator, probe, executor):
    estimates, reports = [], []
    probe.create_subscription(SunEstimate, "sun_estimate", estimates.append, 10)
    probe.create_subscription(DiagnosticArray, "/diagnostics", reports.append, 10)
    publisher = probe.create_publisher(SensorVoltages, "voltages", 10)
    good = serialize_message(voltages_for(geometry.from_azimuth_elevation(0.3, 0.8)))
    bad = {"size": good[:-9], "encapsulation": b"\x00\x00" + good[2:], "frame_id": good[:16]
           + b"\xff" + good[17:]}

    def latest() -> DiagnosticStatus | None:
        found = [s for r in reports for s in r.status if s.name.endswith("sun estimate")]
        return found[-1] if found else None

    def values() -> dict[str, str]:
        status = latest()
        return {} if status is None else {v.key: v.value for v in status.values}

    def rejected_reported() -> bool:
        for data in bad.values():
            publisher.publish(data)
        return all(int(values().get(f"input_rejected.voltages.{reason}", 0)) > 0 for reason in bad)

    assert spin_until(executor, rejected_reported, timeout_s=10.0), values()
    assert int(values()["cycles"]) == 0 and estimates == []
    status = latest()
    assert status is not None and status.level == DiagnosticStatus.ERROR, status

    def estimated() -> bool:
        if not estimates:
            publisher.publish(good)  # the bytes rclpy serialized, published as such
        return bool(estimates)

    assert spin_until(executor, estimated)
    assert estimates[0].status == SunEstimate.STATUS_OK and estimates[0].header.stamp == STAMP
    rejected = estimator._inputs.rejected
    assert sum(rejected.values()) >= len(bad) and set(rejected) == {f"voltages.{r}" for r in bad}


def test_rejected_runtime_parameter_keeps_the_old_value(estimator):
    result = estimator.set_parameters([Parameter("solver", value="newton")])[0]
    assert not result.successful and "solver" in result.reason
    assert estimator.get_parameter("solver").value == "ml"
    result = estimator.set_parameters([Parameter("solver", value="eigen")])[0]
    assert result.successful
    assert estimator.get_parameter("solver").value == "eigen"


def test_structural_parameters_are_read_only(estimator):
    result = estimator.set_parameters([Parameter("sensor_ids", value=[1, 2])])[0]
    assert not result.successful
    assert list(estimator.get_parameter("sensor_ids").value) == HEAD["sensor_ids"]


def test_the_sky_fit_is_a_parameter_and_its_state_is_on_diagnostics(estimator, probe, executor):
    result = estimator.set_parameters([Parameter("fit_sky_model", value="mie")])[0]
    assert not result.successful and "sky_model" in result.reason
    assert estimator.set_parameters([Parameter("fit_sky_model", value="berry")])[0].successful
    estimates, reports = [], []
    probe.create_subscription(SunEstimate, "sun_estimate", estimates.append, 10)
    probe.create_subscription(DiagnosticArray, "/diagnostics", reports.append, 10)
    publisher = probe.create_publisher(SensorVoltages, "voltages", 10)
    sun = geometry.from_azimuth_elevation(math.radians(40.0), math.radians(30.0))
    msg = voltages_for(sun)  # a Rayleigh sky, i.e. Berry's with no neutral-point split

    def latest() -> dict[str, str]:
        return {v.key: v.value for s in reports[-1].status for v in s.values} if reports else {}

    def sky_reported() -> bool:
        publisher.publish(msg)
        return "sky.covariance_inflation" in latest() and int(latest()["cycles"]) >= 20

    assert spin_until(executor, sky_reported, timeout_s=10.0)
    values = latest()
    assert float(values["sky.covariance_inflation"]) >= 1.0
    # The neutral-point fit moves from its start of 20° towards this sky's 0.
    assert 0.0 <= float(values["sky.neutral_point_distance_deg"]) < 15.0
    assert 0.0 < float(values["sky.neutral_point_distance_stddev_deg"]) < 5.0
    assert estimates and estimates[-1].status in (SunEstimate.STATUS_OK, SunEstimate.STATUS_AMBIGUOUS)


def test_the_model_error_check_is_a_parameter_and_its_state_is_on_diagnostics(estimator, probe, executor):
    # The single-scattering estimator's check
    assert estimator.set_parameters([Parameter("fit_sky_model", value="")])[0].successful
    result = estimator.set_parameters([Parameter("model_error", value="sometimes")])[0]
    assert not result.successful and "model_error" in result.reason
    reports = []
    probe.create_subscription(DiagnosticArray, "/diagnostics", reports.append, 10)
    publisher = probe.create_publisher(SensorVoltages, "voltages", 10)
    # The same degree at every sensor: not the pattern of single scattering, which the check
    # sees on the first cycle (its degree test).
    msg = voltages_for(geometry.from_azimuth_elevation(math.radians(40.0), math.radians(30.0)))

    def latest() -> dict[str, str]:
        return {v.key: v.value for s in reports[-1].status for v in s.values} if reports else {}

    def reported() -> bool:
        publisher.publish(msg)
        return "model_error.active" in latest() and int(latest()["cycles"]) >= 5

    assert spin_until(executor, reported, timeout_s=10.0)
    values = latest()
    assert values["model_error.active"] == "true"
    assert float(values["model_error.degree_chi2_per_dof"]) > 10.0
    assert float(values["model_error.covariance_inflation"]) >= 1.0
    assert estimator.set_parameters([Parameter("model_error", value="never")])[0].successful
    reports.clear()
    assert spin_until(executor, lambda: reported() and latest()["model_error.active"] == "false",
                      timeout_s=10.0)


def test_the_sign_from_the_ephemeris_given_the_head_orientation(ros_context, executor, probe):
    # The seed's site at STAMP (sun ~21° up), the head tilted 40° away from the sun: in the head
    # frame the sun is below the head's horizon, where the hemisphere prior (head +z) would
    # confidently take the wrong sign.  With ephemeris_sign the node takes the ephemeris sun's
    # elevation at the stamp and the orientation's tilt as the evidence: the right sign, OK.
    site = (34.144722, 108.546667, 400.0)
    sun_enu = sun_direction_enu(STAMP.sec + STAMP.nanosec * 1e-9, *site)
    away = math.atan2(sun_enu[1], sun_enu[0]) + math.pi  # tilt the head's +z away from the sun
    tilt = np.array([math.cos(away), math.sin(away), 0.0])
    axis = np.cross([0.0, 0.0, 1.0], tilt)  # rotating +z towards `tilt` by 40°
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    r = np.eye(3) + math.sin(math.radians(40.0)) * k + (1.0 - math.cos(math.radians(40.0))) * k @ k
    sun_head = r.T @ sun_enu
    assert sun_head[2] < -0.2  # below the head's horizon
    q = geometry.quaternion_from_matrix(r)

    node = EstimatorNode(context=ros_context, cli_args=[
        "--ros-args", "--params-file", str(CONFIG), "-p", "ephemeris_sign:=true",
        "-p", f"latitude_deg:={site[0]}", "-p", f"longitude_deg:={site[1]}",
        "-p", f"altitude_m:={site[2]}",
        # noise-free voltages of a single-scattering sky: the default sky fit's with δ = 0
        "-p", "neutral_point_distance_deg:=0.0", "-p", "fit_neutral_point_distance:=false"])
    executor.add_node(node)
    try:
        estimates, reports = [], []
        probe.create_subscription(SunEstimate, "sun_estimate", estimates.append, 10)
        probe.create_subscription(DiagnosticArray, "/diagnostics", reports.append, 10)
        attitude = probe.create_publisher(QuaternionStamped, "head_orientation", QoSProfile(depth=10))
        publisher = probe.create_publisher(SensorVoltages, "voltages", 10)
        msg = voltages_for(sun_head)
        orientation = QuaternionStamped(header=Header(stamp=STAMP, frame_id="enu"))
        orientation.quaternion.x, orientation.quaternion.y, orientation.quaternion.z, \
            orientation.quaternion.w = (float(c) for c in q)

        def arrived() -> bool:
            if not estimates:
                attitude.publish(orientation)
                publisher.publish(msg)
            return bool(estimates) and bool(reports)

        assert spin_until(executor, arrived, timeout_s=10.0)
        estimate = estimates[0]
        assert estimate.status == SunEstimate.STATUS_OK
        direction = np.array([estimate.direction.x, estimate.direction.y, estimate.direction.z])
        assert float(direction @ sun_head) > 1.0 - 1e-9
        values = {v.key: v.value for s in reports[-1].status for v in s.values}
        assert int(values["attitude.ok"]) >= 1  # the sign from the ephemeris, given the attitude
    finally:
        node.destroy_node()

    # The same cycle through the estimator without the ephemeris (the prior): the wrong sign, as
    # claimed above.
    head = HeadGeometry.from_degrees(HEAD["sensor_ids"], HEAD["mount_azimuth_deg"],
                                     HEAD["mount_elevation_deg"], HEAD["unit_angle_deg"])
    config = EstimatorConfig(neutral_point_distance_deg=0.0, fit_neutral_point_distance=False)
    prior = SunEstimator(head, config).estimate([c.sensor_id for c in msg.sensors],
                                                [c.u1 for c in msg.sensors],
                                                [c.u2 for c in msg.sensors], [0] * len(msg.sensors))
    assert float(np.dot(prior.direction, sun_head)) < -1.0 + 1e-9
