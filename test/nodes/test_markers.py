"""sun_markers: the geometry of the markers of a real estimate, checked against oracles written
out here (view directions from the mount angles by seed eq. 10, the cone's Mahalanobis distance
from the pseudo-inverse of the published covariance), and the estimator publishing them only
to a subscriber, at most once per markers_period_s."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import spin_until
from rclpy.node import Node
from rclpy.serialization import serialize_message
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray

from polsun_common import cdr
from polsun_common.markers import E_VECTOR_HALF_LENGTH, VIEW_LENGTH, sun_markers
from polsun_core import geometry, sensor_model
from polsun_core.head import ChannelStatus, EstimateStatus, HeadGeometry
from polsun_core.pipeline import EstimatorConfig, SunEstimator

CONFIG = Path(__file__).resolve().parents[2] / "config" / "polsun.yaml"
HEAD = yaml.safe_load(CONFIG.read_text())["/**"]["ros__parameters"]
GEOMETRY = HeadGeometry.from_degrees(HEAD["sensor_ids"], HEAD["mount_azimuth_deg"],
                                     HEAD["mount_elevation_deg"], HEAD["unit_angle_deg"])
SUN = geometry.from_azimuth_elevation(np.array(math.radians(40.0)), np.array(math.radians(35.0)))
HEADER = Header(frame_id="polsun_head")


def estimate_of(status: list[int], noise: float = 0.002, seed: int = 0):
    phi = geometry.phi_from_sun(SUN, GEOMETRY.mount_azimuth, GEOMETRY.mount_elevation)
    u1, u2 = sensor_model.forward(phi, np.full(phi.shape, 0.5), GEOMETRY.unit_angle)
    rng = np.random.default_rng(seed)
    # A missing sensor's channels are NaN, as the driver sends them.
    missing = np.array(status) == ChannelStatus.MISSING
    u1 = np.where(missing, np.nan, u1 + noise * rng.standard_normal(u1.shape))
    u2 = np.where(missing, np.nan, u2 + noise * rng.standard_normal(u2.shape))
    estimator = SunEstimator(GEOMETRY, EstimatorConfig(voltage_noise_stddev=noise))
    return estimator.estimate(GEOMETRY.sensor_ids, u1.tolist(), u2.tolist(), status)


def by_namespace(array: MarkerArray) -> dict[str, list[Marker]]:
    found: dict[str, list[Marker]] = {}
    for marker in array.markers[1:]:
        found.setdefault(marker.ns, []).append(marker)
    return found


def xyz(point) -> np.ndarray:
    return np.array([point.x, point.y, point.z])


def test_markers_of_an_ok_estimate():
    status = [ChannelStatus.OK] * 6
    status[3] = ChannelStatus.SATURATED
    estimate = estimate_of(status)
    assert estimate.status == EstimateStatus.OK
    array = sun_markers(estimate, GEOMETRY, HEADER)
    assert array.markers[0].action == Marker.DELETEALL
    assert all(m.header.frame_id == "polsun_head" for m in array.markers)
    found = by_namespace(array)
    # The sun: a unit arrow from the origin along the estimate, within 1 degree of the truth.
    (arrow,) = found["sun"]
    origin, tip = (xyz(p) for p in arrow.points)
    assert np.allclose(origin, 0.0) and np.linalg.norm(tip) == pytest.approx(1.0)
    assert np.allclose(tip, estimate.direction)
    assert math.degrees(math.acos(min(1.0, tip @ SUN))) < 1.0
    # Cones: triangles apex-rim-rim whose rims sit at Mahalanobis distance 1 and 3.
    covariance_pinv = np.linalg.pinv(np.reshape(estimate.covariance, (3, 3)), rcond=1e-12)
    for k in (1, 3):
        (cone,) = found[f"sun_{k}sigma"]
        assert cone.type == Marker.TRIANGLE_LIST and len(cone.points) % 3 == 0
        rim = np.array([xyz(p) for i, p in enumerate(cone.points) if i % 3])
        assert np.allclose([xyz(p) for i, p in enumerate(cone.points) if i % 3 == 0], 0.0)
        assert np.allclose(np.linalg.norm(rim, axis=1), 1.0)
        g = rim / (rim @ tip)[:, None] - tip
        assert np.allclose(np.einsum("ni,ij,nj->n", g, covariance_pinv, g), k * k, rtol=1e-6)
    # The 1-sigma cone's widest half-angle is of the order of the published 1-sigma errors.
    widest = max(math.acos(min(1.0, p @ tip)) for p in rim) / 3.0
    published = max(estimate.azimuth_stddev * math.cos(estimate.elevation),
                    estimate.elevation_stddev)
    assert published <= widest * 1.0001 <= 2.0 * published
    # Per sensor: the view arrow along seed eq. 10's z_A, the E-vector across its tip,
    # perpendicular to it, green if used and red (with the reason) if not.
    views = {m.id: m for m in found["sensor_view"]}
    lines = {m.id: m for m in found["e_vector"]}
    labels = {m.id: m for m in found["sensor_label"]}
    assert set(views) == set(lines) == set(labels) == set(HEAD["sensor_ids"])
    for sid, lam_deg, theta_deg in zip(HEAD["sensor_ids"], HEAD["mount_azimuth_deg"],
                                       HEAD["mount_elevation_deg"]):
        lam, theta = math.radians(lam_deg), math.radians(theta_deg)
        z_a = np.array([math.cos(theta) * math.cos(lam), math.cos(theta) * math.sin(lam),
                        math.sin(theta)])
        view_tip = xyz(views[sid].points[1])
        assert np.allclose(view_tip, VIEW_LENGTH * z_a)
        a, b = (xyz(p) for p in lines[sid].points)
        assert np.allclose((a + b) / 2.0, view_tip)
        assert np.linalg.norm(b - a) == pytest.approx(2.0 * E_VECTOR_HALF_LENGTH)
        assert abs((b - a) @ z_a) < 1e-9
        used = sid != HEAD["sensor_ids"][3]
        assert (lines[sid].color.g > 0.5) == used and (lines[sid].color.r > 0.5) != used
        assert labels[sid].text == (str(sid) if used else f"{sid}: saturated")


def test_no_sun_and_no_cones_without_an_ok_estimate():
    status = [ChannelStatus.OK] + [ChannelStatus.MISSING] * 5
    estimate = estimate_of(status)
    assert estimate.status == EstimateStatus.INSUFFICIENT
    found = by_namespace(sun_markers(estimate, GEOMETRY, HEADER))
    assert not {"sun", "sun_1sigma", "sun_3sigma"} & set(found)
    assert len(found["sensor_view"]) == 6
    # A missing sensor has no E-vector to draw.
    assert [m.id for m in found["e_vector"]] == [HEAD["sensor_ids"][0]]


def test_estimator_publishes_markers_only_to_a_subscriber_at_their_period(ros_context, executor):
    from test_estimator_node import voltages_for

    from polsun_estimator.estimator_node import EstimatorNode
    estimator = EstimatorNode(context=ros_context, cli_args=[
        "--ros-args", "--params-file", str(CONFIG), "-p", "markers_period_s:=0.5"])
    probe = Node("markers_probe", context=ros_context)
    for node in (estimator, probe):
        executor.add_node(node)
    try:
        received: list[MarkerArray] = []
        probe.create_subscription(MarkerArray, "sun_markers", received.append, 10)
        assert spin_until(executor, lambda: bool(estimator._markers_listeners))  # its matched event
        sun = np.array([0.5, 0.3, 0.81]) / np.linalg.norm([0.5, 0.3, 0.81])
        for k in range(10):  # 10 cycles 0.1 s apart: markers at 0.0 and 0.5 s
            msg = voltages_for(sun)
            msg.header.stamp.nanosec = k * 100_000_000
            estimator.on_voltages(cdr.unpack_voltages(serialize_message(msg)))
        assert spin_until(executor, lambda: len(received) >= 2, 5.0)
        spin_until(executor, lambda: len(received) > 2, 0.5)
        assert len(received) == 2
        assert [m.markers[0].header.stamp.nanosec for m in received] == [0, 500_000_000]
    finally:
        for node in (estimator, probe):
            node.destroy_node()


@pytest.mark.parametrize("yaw_deg", [0.0, 30.0, -120.0])
def test_heading_markers_point_north_and_east_from_the_head(yaw_deg):
    from polsun_common.markers import COMPASS_LENGTH, heading_markers
    yaw = math.radians(yaw_deg)
    rotation = geometry.rotation_from_ypr(yaw, 0.0, 0.0)
    found = by_namespace(heading_markers(rotation, yaw, math.radians(0.5), HEADER))
    arrows = {ns: next(m for m in found[ns] if m.type == Marker.ARROW) for ns in ("north", "east")}
    # A level head turned by yaw (counter-clockwise from east): north, the ENU y axis, is at
    # (sin yaw, cos yaw, 0) in the head frame, east at (cos yaw, -sin yaw, 0).
    north = xyz(arrows["north"].points[1])
    east = xyz(arrows["east"].points[1])
    assert np.allclose(north, COMPASS_LENGTH * np.array([math.sin(yaw), math.cos(yaw), 0.0]))
    assert np.allclose(east, COMPASS_LENGTH * np.array([math.cos(yaw), -math.sin(yaw), 0.0]))
    texts = [m.text for m in found["north"] if m.type == Marker.TEXT_VIEW_FACING]
    assert f"yaw {yaw_deg:.2f}° ± 0.50°" in texts


def test_marker_throttle_keeps_one_per_period_and_restarts_on_a_jump_back():
    from polsun_common.markers import MarkerThrottle
    throttle = MarkerThrottle(0.5)
    stamps = [0, 100, 499, 500, 900, 1000, 1100, 200, 300, 700]  # ms; replay restarts at 200
    kept = [t for t in stamps if throttle.due(t * 1_000_000)]
    assert kept == [0, 500, 1000, 200, 700]
