"""The heading node in-process: sun estimates in, a yaw-bearing sensor_msgs/Imu out."""
from __future__ import annotations

import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
from ament_index_python.packages import get_package_prefix
from builtin_interfaces.msg import Time
from conftest import spin_until
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Quaternion, Vector3
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu, NavSatFix, NavSatStatus
from std_msgs.msg import Header

from polsun_core.ephemeris import sun_direction_enu
from polsun_core.geometry import matrix_from_quaternion, quaternion_from_matrix, rotation_from_ypr
from polsun_core.heading import HeadingConfig, Tilt, solve_heading
from polsun_estimator.heading_node import HeadingNode
from polsun_msgs.msg import SunEstimate

SEED_SITE = (34.144722, 108.546667, 400.0)  # the seed's rooftop
JAPAN = (40.0, 140.0, 0.0)
STAMP = Time(sec=1436238000, nanosec=0)  # 2015-07-07T03:00:00Z: sun at 63° (seed), 72° (Japan)
NEAR_ZENITH = ((22.6, 0.0, 0.0), Time(sec=1436270700))  # 12:05Z: sun at 89.97°
NIGHT = Time(sec=1436270400)  # 12:00Z at the seed's site: sun at -0.7°
SUN_STDDEV = 1e-3  # rad, isotropic in the tangent plane
TILT_STDDEV_DEG = 0.5


def seconds(stamp: Time) -> float:
    return stamp.sec + 1e-9 * stamp.nanosec


def truth_sun(site, stamp: Time, yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """The sun in the head frame for the attitude: R^T e."""
    return rotation_from_ypr(yaw, pitch, roll).T @ sun_direction_enu(seconds(stamp), *site)


def estimate_msg(sun: np.ndarray, stamp: Time = STAMP,
                 status: int = SunEstimate.STATUS_OK) -> SunEstimate:
    cov = SUN_STDDEV ** 2 * (np.eye(3) - np.outer(sun, sun))
    return SunEstimate(header=Header(stamp=stamp, frame_id="polsun_head"),
                       direction=Vector3(x=float(sun[0]), y=float(sun[1]), z=float(sun[2])),
                       covariance=[float(c) for c in cov.ravel()], solver="ml", status=status)


def yaw_of(msg: Imu) -> float:
    q = msg.orientation
    r = matrix_from_quaternion((q.x, q.y, q.z, q.w))
    return math.atan2(r[1, 0], r[0, 0])


def angle_error(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2.0 * math.pi))


@pytest.fixture
def make_node(ros_context, executor):
    """Start the node at the seed's site with parameter overrides."""
    nodes: list[HeadingNode] = []

    def start(**overrides) -> HeadingNode:
        params = {"latitude_deg": SEED_SITE[0], "longitude_deg": SEED_SITE[1],
                  "altitude_m": SEED_SITE[2], "tilt_stddev_deg": TILT_STDDEV_DEG,
                  "diagnostics_period_s": 0.1, **overrides}
        node = HeadingNode(context=ros_context, parameter_overrides=[
            Parameter(k, value=v) for k, v in params.items()])
        executor.add_node(node)
        nodes.append(node)
        return node
    yield start
    for node in nodes:
        node.destroy_node()


@pytest.fixture
def probe(ros_context, executor):
    node = Node("heading_probe", context=ros_context)
    executor.add_node(node)
    yield node
    node.destroy_node()


class Rig:
    """Publishers into and subscriptions out of the node under test."""

    def __init__(self, probe: Node) -> None:
        self.headings: list[Imu] = []
        self.diagnostics: list[DiagnosticArray] = []
        probe.create_subscription(Imu, "heading", self.headings.append, 10)
        probe.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 10)
        self.estimates = probe.create_publisher(SunEstimate, "sun_estimate", 10)
        self.fixes = probe.create_publisher(NavSatFix, "fix", 10)
        self.imu = probe.create_publisher(Imu, "imu", 10)

    def values(self) -> dict[str, str]:
        statuses = [s for a in self.diagnostics for s in a.status if "sun compass" in s.name]
        return {kv.key: kv.value for kv in statuses[-1].values} if statuses else {}


def first_heading(executor, rig: Rig, publish) -> Imu:
    """Publish (discovery takes a moment) until a heading arrives."""
    def arrived() -> bool:
        if not rig.headings:
            publish()
        return bool(rig.headings)
    assert spin_until(executor, arrived), rig.values()
    return rig.headings[0]


def assert_nothing_published(executor, rig: Rig, publish, reason: str) -> None:
    """Publish until the diagnostics count more rejections for the reason; no heading."""
    before = int(rig.values().get(f"rejected.{reason}", 0))

    def counted() -> bool:
        publish()
        return int(rig.values().get(f"rejected.{reason}", 0)) > before + 3
    assert spin_until(executor, counted), rig.values()
    spin_until(executor, lambda: False, timeout_s=0.2)
    assert rig.headings == []


def test_known_attitude_gives_the_yaw_and_the_imu_fields(make_node, executor, probe):
    make_node()
    rig = Rig(probe)
    yaw = math.radians(-131.0)
    sun = truth_sun(SEED_SITE, STAMP, yaw)
    msg = first_heading(executor, rig, lambda: rig.estimates.publish(estimate_msg(sun)))
    assert msg.header.stamp == STAMP and msg.header.frame_id == "polsun_head"
    assert angle_error(yaw_of(msg), yaw) < 1e-9
    q = quaternion_from_matrix(rotation_from_ypr(yaw, 0.0, 0.0))
    assert np.allclose([msg.orientation.x, msg.orientation.y, msg.orientation.z,
                        msg.orientation.w], q, atol=1e-9)
    expected = solve_heading(sun, np.reshape(estimate_msg(sun).covariance, (3, 3)),
                             sun_direction_enu(seconds(STAMP), *SEED_SITE),
                             Tilt.from_stddev(0.0, 0.0, math.radians(TILT_STDDEV_DEG),
                                              math.radians(TILT_STDDEV_DEG)), HeadingConfig())
    np.testing.assert_allclose(msg.orientation_covariance, expected.covariance.ravel(), rtol=1e-9)
    tilt_var = math.radians(TILT_STDDEV_DEG) ** 2
    assert msg.orientation_covariance[0] == pytest.approx(tilt_var)
    assert msg.orientation_covariance[4] == pytest.approx(tilt_var)
    assert msg.orientation_covariance[8] > 0.0
    assert msg.angular_velocity_covariance[0] == -1.0
    assert msg.linear_acceleration_covariance[0] == -1.0


def test_tilt_parameters_level_the_sun_and_noise_stays_within_three_sigma(
        make_node, executor, probe):
    roll, pitch = math.radians(4.0), math.radians(-7.0)
    make_node(roll_deg=4.0, pitch_deg=-7.0, tilt_stddev_deg=0.0)
    rig = Rig(probe)
    yaw = math.radians(77.0)
    sun = truth_sun(SEED_SITE, STAMP, yaw, pitch, roll)
    msg = first_heading(executor, rig, lambda: rig.estimates.publish(estimate_msg(sun)))
    assert angle_error(yaw_of(msg), yaw) < 1e-9
    r = matrix_from_quaternion([getattr(msg.orientation, k) for k in "xyzw"])
    np.testing.assert_allclose(r, rotation_from_ypr(yaw, pitch, roll), atol=1e-9)

    rng = np.random.default_rng(2)
    basis = np.linalg.svd(np.eye(3) - np.outer(sun, sun))[0][:, :2]
    noisy = []
    for _ in range(20):
        v = sun + basis @ rng.normal(0.0, SUN_STDDEV, 2)
        noisy.append(estimate_msg(v / np.linalg.norm(v)))
    rig.headings.clear()
    for count, m in enumerate(noisy, 1):  # one by one: the SensorData queue is 5 deep
        rig.estimates.publish(m)
        assert spin_until(executor, lambda: len(rig.headings) == count)
    for h in rig.headings:
        assert angle_error(yaw_of(h), yaw) < 3.0 * math.sqrt(h.orientation_covariance[8])


def test_no_heading_with_the_sun_near_the_zenith(make_node, executor, probe):
    site, stamp = NEAR_ZENITH
    make_node(latitude_deg=site[0], longitude_deg=site[1])
    rig = Rig(probe)
    msg = estimate_msg(truth_sun(site, stamp, 0.3), stamp)
    assert_nothing_published(executor, rig, lambda: rig.estimates.publish(msg), "sun_too_high")
    assert "no heading: sun_too_high" in {s.message for a in rig.diagnostics for s in a.status}


def test_no_heading_with_the_sun_at_the_horizon_or_a_flagged_estimate(
        make_node, executor, probe):
    make_node()
    rig = Rig(probe)
    low = estimate_msg(truth_sun(SEED_SITE, NIGHT, 0.3), NIGHT)
    assert_nothing_published(executor, rig, lambda: rig.estimates.publish(low), "sun_too_low")
    flagged = estimate_msg(truth_sun(SEED_SITE, STAMP, 0.3), STAMP, SunEstimate.STATUS_AMBIGUOUS)
    assert_nothing_published(executor, rig, lambda: rig.estimates.publish(flagged),
                             "estimate_ambiguous")
    assert int(rig.values()["published"]) == 0


def test_a_fix_overrides_the_position_parameters(make_node, executor, probe):
    make_node()
    rig = Rig(probe)
    yaw = math.radians(20.0)

    def fix(site, status):
        return NavSatFix(header=Header(stamp=STAMP), status=NavSatStatus(status=status),
                         latitude=site[0], longitude=site[1], altitude=site[2])

    # A fix without a position (status -1) changes nothing: the parameters' site still holds.
    seed_sun = truth_sun(SEED_SITE, STAMP, yaw)

    def no_fix_then_estimate():
        rig.fixes.publish(fix(JAPAN, NavSatStatus.STATUS_NO_FIX))
        rig.estimates.publish(estimate_msg(seed_sun))
    first_heading(executor, rig, no_fix_then_estimate)
    assert all(angle_error(yaw_of(h), yaw) < 1e-9 for h in rig.headings)

    # The same head in Japan: the heading is right only with Japan's sun.
    japan_sun = truth_sun(JAPAN, STAMP, yaw)

    def fix_then_estimate() -> bool:
        rig.fixes.publish(fix(JAPAN, NavSatStatus.STATUS_FIX))
        rig.estimates.publish(estimate_msg(japan_sun))
        return angle_error(yaw_of(rig.headings[-1]), yaw) < 1e-9
    assert spin_until(executor, fix_then_estimate)
    assert spin_until(executor, lambda: rig.values().get("position_source") == "fix")


def imu_msg(stamp: Time, pitch: float, roll: float, variances=(1e-5, 2e-5)) -> Imu:
    # The IMU's own yaw (a drifting gyro's) must not matter: give it an arbitrary one.
    q = quaternion_from_matrix(rotation_from_ypr(2.2, pitch, roll))
    cov = np.diag([variances[0], variances[1], 1.0])
    return Imu(header=Header(stamp=stamp, frame_id="polsun_head"),
               orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
               orientation_covariance=[float(c) for c in cov.ravel()])


def test_imu_tilt_is_used_and_required(make_node, executor, probe):
    node = make_node(use_imu_tilt=True, attitude_wait_s=0.05)
    rig = Rig(probe)
    yaw, pitch, roll = math.radians(-40.0), math.radians(6.0), math.radians(-9.0)
    msg = estimate_msg(truth_sun(SEED_SITE, STAMP, yaw, pitch, roll))
    # No imu yet: no heading rather than one levelled with a guessed tilt.
    assert_nothing_published(executor, rig, lambda: rig.estimates.publish(msg), "no_imu_tilt.empty")

    def imu_in(*messages: Imu) -> None:
        """Each sample published until the node has it (the SensorData queue is 5 deep)."""
        for m in messages:
            stamp = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
            assert spin_until(executor, lambda m=m, s=stamp: rig.imu.publish(m)
                              or node._compass.attitudes.newest == s)

    # An imu tilt 2 s before the estimate's stamp is too old to be carried to it.
    imu_in(imu_msg(Time(sec=STAMP.sec - 2), pitch, roll))
    assert_nothing_published(executor, rig, lambda: rig.estimates.publish(msg), "no_imu_tilt.stale")
    # Samples 2 s apart bracket nothing: the imu stopped in between.
    imu_in(imu_msg(Time(sec=STAMP.sec, nanosec=10_000_000), pitch, roll))
    assert_nothing_published(executor, rig, lambda: rig.estimates.publish(msg), "no_imu_tilt.gap")
    # The samples around the stamp (after a restart of the imu's stamps): the tilt there.
    imu_in(*[imu_msg(Time(sec=STAMP.sec - 1, nanosec=990_000_000 + k * 10_000_000), pitch, roll)
             for k in range(3)])
    assert node._compass.attitudes.restarts == 1
    heading = first_heading(executor, rig, lambda: rig.estimates.publish(msg))
    assert angle_error(yaw_of(heading), yaw) < 1e-9
    r = matrix_from_quaternion([getattr(heading.orientation, k) for k in "xyzw"])
    np.testing.assert_allclose(r, rotation_from_ypr(yaw, pitch, roll), atol=1e-9)
    assert heading.orientation_covariance[0] == pytest.approx(1e-5)
    assert heading.orientation_covariance[4] == pytest.approx(2e-5)
    assert spin_until(executor, lambda: rig.values().get("tilt_source") == "imu")


BAD = {
    "latitude_deg": ["-p", "longitude_deg:=108.5"],
    "min_sun_elevation_deg": ["-p", "latitude_deg:=34.1", "-p", "longitude_deg:=108.5",
                              "-p", "min_sun_elevation_deg:=85.0"],
    "tilt_stddev_deg": ["-p", "latitude_deg:=34.1", "-p", "longitude_deg:=108.5",
                        "-p", "tilt_stddev_deg:=-1.0"],
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_parameters_exit_2_with_one_line(name):
    exe = Path(get_package_prefix("polsun_estimator")) / "lib" / "polsun_estimator" / "heading"
    result = subprocess.run([str(exe), "--ros-args", *BAD[name]], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and name in lines[0] and "Traceback" not in result.stderr
