"""The full chain in one executor on simulated time: driver (sim) → estimator → heading, whose
yaw must lie within 3σ of the simulator's true yaw in at least 99 % of the cycles."""
from __future__ import annotations

import math
from pathlib import Path

from conftest import spin_until
from geometry_msgs.msg import QuaternionStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu

from polsun_common.stamps import nanoseconds
from polsun_core.geometry import matrix_from_quaternion
from polsun_driver.driver_node import DriverNode
from polsun_estimator.estimator_node import EstimatorNode
from polsun_estimator.heading_node import HeadingNode

CONFIG = Path(__file__).resolve().parents[2] / "config" / "polsun.yaml"
SITE = {"latitude_deg": 34.144722, "longitude_deg": 108.546667, "altitude_m": 400.0}
TILT = {"head_roll_deg": -2.0, "head_pitch_deg": 3.0}
# 03:00Z at the seed's site: the sun at 63°, inside the compass's default 5°-80° limits.
DRIVER = {"source": "sim", "rate_hz": 20.0, "playback_rate": 1.0,
          "sim_start_time": "2015-07-07T03:00:00Z", "publish_clock": True,
          "head_yaw_deg": 35.0, **TILT, **SITE, "voltage_noise_stddev": [0.002], "sim_seed": 5}
HEADING = {**SITE, "roll_deg": TILT["head_roll_deg"], "pitch_deg": TILT["head_pitch_deg"],
           "tilt_stddev_deg": 0.1}
CYCLES = 150


def yaw_of(q) -> float:
    r = matrix_from_quaternion((q.x, q.y, q.z, q.w))
    return math.atan2(r[1, 0], r[0, 0])


def test_driver_estimator_heading_recover_the_true_yaw(ros_context, executor):
    def overrides(values: dict) -> list[Parameter]:
        return [Parameter("use_sim_time", value=True)] + [
            Parameter(k, value=v) for k, v in values.items()]

    args = ["--ros-args", "--params-file", str(CONFIG)]
    listener = Node("chain_listener", context=ros_context,
                    parameter_overrides=overrides({}))
    headings: list[Imu] = []
    truth: dict[int, float] = {}
    listener.create_subscription(Imu, "heading", headings.append, 1000)
    listener.create_subscription(
        QuaternionStamped, "head_orientation",
        lambda m: truth.__setitem__(nanoseconds(m.header.stamp), yaw_of(m.quaternion)), 1000)
    heading = HeadingNode(context=ros_context, cli_args=args,
                          parameter_overrides=overrides(HEADING))
    estimator = EstimatorNode(context=ros_context, cli_args=args,
                              parameter_overrides=overrides({}))
    for node in (listener, heading, estimator):
        executor.add_node(node)
    # The driver last, so the others are listening when the first cycles go out.
    driver = DriverNode(context=ros_context, cli_args=args, parameter_overrides=overrides(DRIVER))
    executor.add_node(driver)
    try:
        assert spin_until(executor, lambda: len(headings) >= CYCLES, timeout_s=60.0)
    finally:
        driver.close()
        for node in (driver, estimator, heading, listener):
            node.destroy_node()

    matched = [(h, truth[nanoseconds(h.header.stamp)]) for h in headings
               if nanoseconds(h.header.stamp) in truth]
    assert len(matched) >= CYCLES - 5
    within = [abs(math.remainder(yaw_of(h.orientation) - true, 2 * math.pi))
              <= 3.0 * math.sqrt(h.orientation_covariance[8]) for h, true in matched]
    assert sum(within) >= 0.99 * len(within), f"{sum(within)} of {len(within)} within 3σ"
    assert math.isclose(truth[nanoseconds(matched[0][0].header.stamp)], math.radians(35.0),
                        abs_tol=1e-9)
    assert all(h.header.frame_id == "polsun_head" for h, _ in matched)
