"""Every polsun_msgs message survives a real rclpy publisher → subscriber hop unchanged."""
from __future__ import annotations

import math

import pytest
from builtin_interfaces.msg import Time
from conftest import spin_until
from geometry_msgs.msg import Vector3
from rclpy.node import Node
from std_msgs.msg import Header

from polsun_msgs.msg import (
    PolarizationArray,
    PolarizationMeasurement,
    SensorChannels,
    SensorVoltages,
    SunEstimate,
)


def header() -> Header:
    return Header(stamp=Time(sec=1436139628, nanosec=123456789), frame_id="polsun_head")


def channels(sensor_id: int, status: int) -> SensorChannels:
    return SensorChannels(sensor_id=sensor_id, u1=-0.123456789, u2=1.5 + sensor_id,
                          status=status)


SAMPLES = {
    "SensorChannels": channels(7, SensorChannels.STATUS_SATURATED),
    "SensorVoltages": SensorVoltages(
        header=header(), cycle=4_000_000_000,
        sensors=[channels(i, s) for i, s in enumerate(
            (SensorChannels.STATUS_OK, SensorChannels.STATUS_MISSING,
             SensorChannels.STATUS_SATURATED, SensorChannels.STATUS_INVALID))]),
    "PolarizationMeasurement": PolarizationMeasurement(
        sensor_id=3, angle=-math.pi / 2 + 1e-9, angle_stddev=1e-3, degree=0.61,
        e_vector=Vector3(x=0.6, y=0.0, z=-0.8), used=True),
    "PolarizationArray": PolarizationArray(header=header(), measurements=[
        PolarizationMeasurement(sensor_id=i, angle=0.1 * i, angle_stddev=0.01, degree=0.5,
                                e_vector=Vector3(x=1.0, y=0.0, z=0.0), used=bool(i % 2))
        for i in range(5)]),
    "SunEstimate": SunEstimate(
        header=header(), direction=Vector3(x=0.0, y=0.6, z=0.8),
        covariance=[float(i) for i in range(9)], azimuth=math.pi / 2, elevation=0.927,
        azimuth_stddev=0.002, elevation_stddev=0.004, sensors_used=[0, 2, 5], solver="ml",
        status=SunEstimate.STATUS_AMBIGUOUS, chi2=3.25),
}


def test_status_constants_match_the_contract():
    assert (SensorChannels.STATUS_OK, SensorChannels.STATUS_MISSING,
            SensorChannels.STATUS_SATURATED, SensorChannels.STATUS_INVALID) == (0, 1, 2, 3)
    assert (SunEstimate.STATUS_OK, SunEstimate.STATUS_DEGENERATE,
            SunEstimate.STATUS_INSUFFICIENT, SunEstimate.STATUS_AMBIGUOUS) == (0, 1, 2, 3)


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_message_round_trips_through_rclpy(name, ros_context, executor):
    sent = SAMPLES[name]
    node = Node(f"round_trip_{name.lower()}", context=ros_context)
    executor.add_node(node)
    received = []
    node.create_subscription(type(sent), "round_trip", received.append, 10)
    publisher = node.create_publisher(type(sent), "round_trip", 10)

    def delivered() -> bool:
        if not received:
            publisher.publish(sent)
        return bool(received)

    assert spin_until(executor, delivered), f"{name} never arrived"
    assert received[0] == sent
    node.destroy_node()
