"""Every input checked at the door: the checks themselves, the hostile messages that used to
take a node down or reach a navigation stack, and a failure injected into every subscription of
every node, through the executor, which the node survives."""
from __future__ import annotations

import math

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from conftest import spin_until
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Quaternion, QuaternionStamped, Vector3, Vector3Stamped
from harness import non_finite
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Imu, NavSatFix, NavSatStatus
from std_msgs.msg import Header
from test_estimator_node import CONFIG, STAMP, voltages_for
from test_heading_node import SEED_SITE, estimate_msg, truth_sun

from polsun_common import inputs
from polsun_common.bags import BagWriter
from polsun_core import geometry
from polsun_core.geometry import quaternion_from_matrix, rotation_from_ypr
from polsun_driver.record_bag import Recorder
from polsun_estimator.estimator_node import EstimatorNode
from polsun_estimator.heading_node import HeadingNode
from polsun_estimator.monitor_node import MonitorNode
from polsun_msgs.msg import SensorVoltages, SunEstimate

HEADING_STAMP = Time(sec=1436238000)
SUN = geometry.from_azimuth_elevation(0.3, 0.8)


# -- the checks ------------------------------------------------------------------------------

def q(x: float, y: float, z: float, w: float) -> Quaternion:
    return Quaternion(x=x, y=y, z=z, w=w)


def test_a_quaternion_near_unit_is_renormalised_and_any_other_rejected():
    assert inputs.quaternion(q(0.0, 0.0, 0.6, 0.8 * 1.005)) == pytest.approx(
        np.array([0.0, 0.0, 0.6, 0.804]) / math.hypot(0.6, 0.804))
    for bad, reason in ((q(math.nan, 0, 0, 1), "not_finite"), (q(0, 0, math.inf, 1), "not_finite"),
                        (q(0, 0, 0, 0), "not_unit"), (q(1e308, 0, 0, 1), "not_unit"),
                        (q(0, 0, 0, 1.2), "not_unit")):
        with pytest.raises(inputs.Rejected) as rejected:
            inputs.quaternion(bad)
        assert rejected.value.reason == f"quaternion_{reason}"


def test_a_covariance_must_be_finite_symmetric_and_positive_semidefinite():
    good = np.diag([1e-4, 2e-4, 3e-4])
    np.testing.assert_array_equal(inputs.covariance(good.ravel()), good)
    assert inputs.covariance([-1.0] + [0.0] * 8) is None  # REP-145: not reported
    np.testing.assert_array_equal(inputs.covariance([0.0] * 9), np.zeros((3, 3)))  # unknown
    unit = np.eye(3) - np.outer(SUN, SUN)  # rank 2, one eigenvalue 0 to rounding
    assert inputs.covariance(unit.ravel()) is not None
    coupled = np.full((3, 3), 1.0) - np.eye(3) * (1.0 - 1e-6)  # the issue's: 1e-6 diagonal, 1 off
    for bad, reason in ((np.full(9, math.nan), "not_finite"),
                        (np.diag([1e-4, -1e-4, 1e-4]).ravel(), "not_positive_semidefinite"),
                        (coupled.ravel(), "not_positive_semidefinite"),
                        ((good + np.triu(np.full((3, 3), 1e-5), 1)).ravel(), "not_symmetric"),
                        (np.zeros(4), "size"), (np.diag([1e308, 1.0, 1.0]).ravel(), "too_large")):
        with pytest.raises(inputs.Rejected) as rejected:
            inputs.covariance(bad)
        assert rejected.value.reason == f"covariance_{reason}"


def test_stamps_must_be_set_and_not_far_ahead_of_the_clock():
    now = 1_700_000_000 * 10**9
    assert inputs.stamp(Time(sec=1_700_000_010), now) == 1_700_000_010 * 10**9
    assert inputs.stamp(Time(sec=2_000_000_000), 0) == 2_000_000_000 * 10**9  # no clock yet
    for bad, reason in ((Time(), "stamp_zero"), (Time(sec=1_700_000_100), "stamp_in_future")):
        with pytest.raises(inputs.Rejected) as rejected:
            inputs.stamp(bad, now)
        assert rejected.value.reason == reason


def fix_msg(latitude: float = SEED_SITE[0], longitude: float = SEED_SITE[1],
            altitude: float = SEED_SITE[2], status: int = NavSatStatus.STATUS_FIX) -> NavSatFix:
    return NavSatFix(header=Header(stamp=HEADING_STAMP), status=NavSatStatus(status=status),
                     latitude=latitude, longitude=longitude, altitude=altitude)


def test_a_fix_needs_a_position_on_the_earth():
    assert inputs.fix(fix_msg()) == SEED_SITE
    assert math.isnan(inputs.fix(fix_msg(altitude=math.nan))[2])  # a 2-D fix
    for bad, reason in ((fix_msg(latitude=1e308), "latitude"), (fix_msg(latitude=math.nan), "latitude"),
                        (fix_msg(longitude=-181.0), "longitude"), (fix_msg(altitude=math.inf), "altitude"),
                        (fix_msg(altitude=1e7), "altitude"),
                        (fix_msg(status=NavSatStatus.STATUS_NO_FIX), "no_fix")):
        with pytest.raises(inputs.Rejected) as rejected:
            inputs.fix(bad)
        assert rejected.value.reason == reason


def test_a_sun_estimate_needs_a_unit_direction_and_a_covariance():
    direction, _ = inputs.sun_estimate(estimate_msg(SUN))
    np.testing.assert_allclose(direction, SUN)
    for change, reason in (({"x": math.nan}, "direction_not_finite"), ({"x": 2.0}, "direction_not_unit"),
                           ({"x": 0.0, "y": 0.0, "z": 0.0}, "direction_not_unit")):
        msg = estimate_msg(SUN)
        for axis, value in change.items():
            setattr(msg.direction, axis, value)
        with pytest.raises(inputs.Rejected) as rejected:
            inputs.sun_estimate(msg)
        assert rejected.value.reason == reason
    msg = estimate_msg(SUN)
    msg.covariance = [math.nan] * 9
    with pytest.raises(inputs.Rejected, match="not finite"):
        inputs.sun_estimate(msg)


# -- the hostile messages that took a node down or reached a navigation stack ---------------

class Probe:
    """Publishers into and subscriptions out of the node under test, through DDS."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self.received: dict[str, list] = {}
        self._publishers: dict[str, object] = {}

    def listen(self, msg_type, topic: str) -> list:
        self.received[topic] = []
        self.node.create_subscription(msg_type, topic, self.received[topic].append, 100)
        return self.received[topic]

    def publish(self, msg_type, topic: str, msg) -> None:
        if topic not in self._publishers:
            self._publishers[topic] = self.node.create_publisher(msg_type, topic, QoSProfile(depth=100))
        self._publishers[topic].publish(msg)

    def diagnostics(self, name: str) -> dict[str, str]:
        statuses = [s for a in self.received.get("/diagnostics", []) for s in a.status if name in s.name]
        return {kv.key: kv.value for kv in statuses[-1].values} if statuses else {}


@pytest.fixture
def probe(ros_context, executor):
    node = Node("inputs_probe", context=ros_context)
    executor.add_node(node)
    rig = Probe(node)
    rig.listen(DiagnosticArray, "/diagnostics")
    yield rig
    node.destroy_node()


def start(executor, node: Node) -> Node:
    executor.add_node(node)
    return node


def orientation_msg(stamp: Time, quaternion: Quaternion) -> QuaternionStamped:
    return QuaternionStamped(header=Header(stamp=stamp, frame_id="enu"), quaternion=quaternion)


IDENTITY = q(0.0, 0.0, 0.0, 1.0)


@pytest.mark.parametrize("bad", [q(math.nan, 0.0, 0.0, 1.0), q(0.0, 0.0, 0.0, 0.0),
                                 q(math.inf, 0.0, 0.0, 1.0), q(1e308, 0.0, 0.0, 1.0)],
                         ids=["nan", "zero", "inf", "huge"])
def test_the_windowed_estimator_survives_a_bad_head_orientation(ros_context, executor, probe, bad):
    estimator = start(executor, EstimatorNode(context=ros_context, cli_args=[
        "--ros-args", "--params-file", str(CONFIG), "-p", "window_cycles:=5",
        "-p", "diagnostics_period_s:=0.1"]))
    estimates = probe.listen(SunEstimate, "sun_estimate")
    cycles = 12
    for k in range(cycles):
        stamp = Time(sec=STAMP.sec + k)
        voltages = voltages_for(SUN)
        voltages.header.stamp = stamp
        # every cycle's orientation comes twice: the good one, and a hostile one of the same stamp
        probe.publish(QuaternionStamped, "head_orientation", orientation_msg(stamp, IDENTITY))
        probe.publish(QuaternionStamped, "head_orientation", orientation_msg(stamp, bad))
        probe.publish(SensorVoltages, "voltages", voltages)
        assert spin_until(executor, lambda n=k: len(estimates) > n, timeout_s=10.0), k

    assert [e.status for e in estimates] == [SunEstimate.STATUS_OK] * cycles
    assert max(e.header.stamp.sec for e in estimates) == STAMP.sec + cycles - 1
    assert not non_finite(estimates)
    reason = "quaternion_not_finite" if not all(map(math.isfinite, (bad.x, bad.y, bad.z, bad.w))) \
        else "quaternion_not_unit"
    assert spin_until(executor, lambda: int(probe.diagnostics("sun estimate").get(
        f"input_rejected.head_orientation.{reason}", 0)) == cycles), probe.diagnostics("sun estimate")
    assert estimator.context.ok()


def imu_msg(covariance, stamp: Time = HEADING_STAMP, roll: float = 0.02, pitch: float = -0.01) -> Imu:
    x, y, z, w = (float(c) for c in quaternion_from_matrix(rotation_from_ypr(1.0, pitch, roll)))
    return Imu(header=Header(stamp=stamp, frame_id="polsun_head"), orientation=q(x, y, z, w),
               orientation_covariance=[float(c) for c in np.asarray(covariance).ravel()])


def heading_node(ros_context, executor, **overrides) -> HeadingNode:
    params = {"latitude_deg": SEED_SITE[0], "longitude_deg": SEED_SITE[1], "altitude_m": SEED_SITE[2],
              "diagnostics_period_s": 0.1, **overrides}
    return start(executor, HeadingNode(context=ros_context, parameter_overrides=[
        Parameter(k, value=v) for k, v in params.items()]))


GOOD_IMU = np.diag([1e-6, 1e-6, 1e-2])
COUPLED = np.full((3, 3), 1.0) - np.eye(3) * (1.0 - 1e-6)


@pytest.mark.parametrize(("covariance", "reason"), [
    (COUPLED, "orientation_covariance_not_positive_semidefinite"),
    (np.full((3, 3), math.nan), "orientation_covariance_not_finite"),
    (np.diag([1e-6, -1e-6, 1e-2]), "orientation_covariance_not_positive_semidefinite")],
    ids=["not_psd", "all_nan", "negative_variance"])
def test_the_compass_neither_dies_nor_publishes_from_a_bad_imu_covariance(
        ros_context, executor, probe, covariance, reason):
    heading_node(ros_context, executor, use_imu_tilt=True)
    headings = probe.listen(Imu, "heading")
    sun = truth_sun(SEED_SITE, HEADING_STAMP, 1.0, -0.01, 0.02)

    def hostile() -> bool:
        probe.publish(Imu, "imu", imu_msg(covariance))
        probe.publish(SunEstimate, "sun_estimate", estimate_msg(sun, HEADING_STAMP))
        return int(probe.diagnostics("sun compass").get(f"input_rejected.imu.{reason}", 0)) > 3

    assert spin_until(executor, hostile, timeout_s=10.0)
    # no tilt from the hostile imu: no heading at all, once the estimates have waited for one
    assert spin_until(executor, lambda: int(probe.diagnostics("sun compass").get(
        "rejected.no_imu_tilt.empty", 0)) > 0, timeout_s=10.0)
    assert headings == []

    def good() -> bool:
        probe.publish(Imu, "imu", imu_msg(GOOD_IMU))
        probe.publish(SunEstimate, "sun_estimate", estimate_msg(sun, HEADING_STAMP))
        return bool(headings)

    assert spin_until(executor, good, timeout_s=10.0)
    assert not non_finite(headings)


def test_a_fix_off_the_earth_keeps_the_last_good_site(ros_context, executor, probe):
    node = heading_node(ros_context, executor)
    headings = probe.listen(Imu, "heading")
    sun = truth_sun(SEED_SITE, HEADING_STAMP, 1.0)

    def counted() -> bool:
        probe.publish(NavSatFix, "fix", fix_msg(latitude=1e308))
        return int(probe.diagnostics("sun compass").get("input_rejected.fix.latitude", 0)) > 0

    assert spin_until(executor, counted, timeout_s=10.0)
    assert node._compass.site == SEED_SITE
    assert probe.diagnostics("sun compass")["position_source"] == "parameters"

    def answered() -> bool:
        probe.publish(SunEstimate, "sun_estimate", estimate_msg(sun, HEADING_STAMP))
        return bool(headings)

    assert spin_until(executor, answered, timeout_s=10.0)
    o = headings[0].orientation
    r = geometry.matrix_from_quaternion((o.x, o.y, o.z, o.w))
    assert abs(math.remainder(math.atan2(r[1, 0], r[0, 0]) - 1.0, 2 * math.pi)) < 1e-6


# -- a failure injected into every subscription of every node --------------------------------

def _failing(msg) -> None:
    raise RuntimeError("injected")


def voltages_stamped(k: int) -> SensorVoltages:
    msg = voltages_for(SUN)
    msg.header.stamp = Time(sec=STAMP.sec + k)
    return msg


# node factory, topic, message type, a valid message, what the node publishes when it works
SUBSCRIPTIONS = {
    "estimator:voltages": (
        lambda c: EstimatorNode(context=c, cli_args=["--ros-args", "--params-file", str(CONFIG)]),
        "voltages", SensorVoltages, voltages_stamped, (SunEstimate, "sun_estimate")),
    "estimator:head_orientation": (
        lambda c: EstimatorNode(context=c, cli_args=["--ros-args", "--params-file", str(CONFIG),
                                                     "-p", "window_cycles:=3"]),
        "head_orientation", QuaternionStamped,
        lambda k: orientation_msg(Time(sec=STAMP.sec + k), IDENTITY), None),
    "heading:sun_estimate": (
        lambda c: HeadingNode(context=c, parameter_overrides=[
            Parameter("latitude_deg", value=SEED_SITE[0]), Parameter("longitude_deg", value=SEED_SITE[1])]),
        "sun_estimate", SunEstimate,
        lambda k: estimate_msg(truth_sun((*SEED_SITE[:2], 0.0), HEADING_STAMP, 1.0), HEADING_STAMP),
        (Imu, "heading")),
    "heading:fix": (
        lambda c: HeadingNode(context=c, parameter_overrides=[
            Parameter("latitude_deg", value=0.0), Parameter("longitude_deg", value=0.0)]),
        "fix", NavSatFix, lambda k: fix_msg(), None),
    "heading:imu": (
        lambda c: HeadingNode(context=c, parameter_overrides=[
            Parameter("latitude_deg", value=SEED_SITE[0]), Parameter("longitude_deg", value=SEED_SITE[1]),
            Parameter("use_imu_tilt", value=True)]),
        "imu", Imu, lambda k: imu_msg(GOOD_IMU), None),
    "monitor:sun_estimate": (
        lambda c: MonitorNode(context=c), "sun_estimate", SunEstimate, lambda k: estimate_msg(SUN), None),
    "monitor:sun_vector_truth": (
        lambda c: MonitorNode(context=c), "sun_vector_truth", Vector3Stamped,
        lambda k: Vector3Stamped(header=Header(stamp=STAMP), vector=Vector3(
            x=float(SUN[0]), y=float(SUN[1]), z=float(SUN[2]))), None),
}


@pytest.mark.parametrize("which", sorted(SUBSCRIPTIONS))
def test_a_failure_while_handling_one_message_costs_that_message(ros_context, executor, probe, which):
    make, topic, msg_type, valid, output = SUBSCRIPTIONS[which]
    node = start(executor, make(ros_context))
    assert topic in node._inputs.handlers, f"{which}: not subscribed through the guard"
    handler = node._inputs.handlers[topic]
    node._inputs.handlers[topic] = _failing
    sent = iter(range(1000))

    def failed() -> bool:
        probe.publish(msg_type, topic, valid(next(sent)))
        return node._inputs.failed[topic] >= 3

    # spin_once would raise the injected error here if it went through the executor
    assert spin_until(executor, failed, timeout_s=10.0), which
    node._inputs.handlers[topic] = handler
    if output is not None:
        received = probe.listen(*output)

        def answered() -> bool:
            probe.publish(msg_type, topic, valid(next(sent)))
            return bool(received)

        assert spin_until(executor, answered, timeout_s=10.0), which
    assert node._inputs.values()[f"input_failed.{topic}"] >= 3
    assert node.context.ok()


def test_every_subscription_of_every_node_is_guarded(ros_context):
    """The table above covers each subscription a node makes (and each one is the guard's)."""
    covered: dict[str, set[str]] = {}
    for key in SUBSCRIPTIONS:
        name, topic = key.split(":")
        covered.setdefault(name, set()).add(topic)
    for name, node in (("estimator", SUBSCRIPTIONS["estimator:head_orientation"][0](ros_context)),
                       ("heading", SUBSCRIPTIONS["heading:imu"][0](ros_context)),
                       ("monitor", MonitorNode(context=ros_context))):
        try:
            subscribed = {s.topic_name.lstrip("/") for s in node.subscriptions} - {"parameter_events"}
            assert subscribed == set(node._inputs.handlers) == covered[name], name
        finally:
            node.destroy_node()


def test_malformed_voltages_bytes_are_rejected_by_reason(ros_context, executor, probe):
    start(executor, EstimatorNode(context=ros_context, cli_args=[
        "--ros-args", "--params-file", str(CONFIG), "-p", "diagnostics_period_s:=0.1"]))
    good = serialize_message(voltages_for(SUN))

    def counted() -> bool:
        probe.publish(SensorVoltages, "voltages", good[:-9])
        return int(probe.diagnostics("sun estimate").get("input_rejected.voltages.size", 0)) > 0

    assert spin_until(executor, counted, timeout_s=10.0)


def test_the_recorder_survives_a_failure_while_writing_one_message(ros_context, executor, probe, tmp_path):
    writer = BagWriter(tmp_path / "bag", "mcap")
    recorder = start(executor, Recorder(writer, ["voltages"], context=ros_context))
    try:
        assert spin_until(executor, lambda: probe.publish(SensorVoltages, "voltages", voltages_stamped(0))
                          or "/voltages" in recorder._inputs.handlers, timeout_s=10.0)
        handler = recorder._inputs.handlers["/voltages"]
        recorder._inputs.handlers["/voltages"] = _failing

        def failed() -> bool:
            probe.publish(SensorVoltages, "voltages", voltages_stamped(1))
            return recorder._inputs.failed["/voltages"] >= 3

        assert spin_until(executor, failed, timeout_s=10.0)
        recorder._inputs.handlers["/voltages"] = handler
        before = writer.count

        def recorded() -> bool:
            probe.publish(SensorVoltages, "voltages", voltages_stamped(2))
            return writer.count > before

        assert spin_until(executor, recorded, timeout_s=10.0)
    finally:
        writer.close()
