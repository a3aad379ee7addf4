"""The seed's dusk run end to end: driver (sim) → estimator in one executor, against the core.

The driver simulates the 19 turntable positions of scripts/reproduce_seed.py with noise of a
fixed seed; the estimator fuses a window of 3 positions with the head orientation. Its
`sun_estimate`s must have the core run's statuses and accuracy, equal the core's SunEstimator
on the same voltages and orientations, and agree with the core's own run of the simulator
(which skips the DBC's 0.1 mV quantisation).
"""
from __future__ import annotations

import math
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from conftest import load_script, spin_until
from geometry_msgs.msg import QuaternionStamped, Vector3Stamped
from rclpy.node import Node
from rclpy.parameter import Parameter

from polsun_core.head import EstimateStatus
from polsun_core.head_sim import HeadSimulator
from polsun_core.pipeline import SunEstimator
from polsun_driver.driver_node import DriverNode
from polsun_estimator.estimator_node import EstimatorNode
from polsun_estimator.estimator_parameters import ESTIMATOR_PARAMETERS, estimator_config
from polsun_msgs.msg import SensorVoltages, SunEstimate

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "polsun.yaml"
NOISE_V = 0.0005
SIM_SEED = 7
WINDOW = 3


rs = load_script("scripts/reproduce_seed.py")
RUN = rs.RUNS[0]
HEAD = {"sensor_ids": list(rs.SENSOR_IDS), "mount_azimuth_deg": list(rs.MOUNT_AZIMUTH_DEG),
        "mount_elevation_deg": list(rs.MOUNT_ELEVATION_DEG), "unit_angle_deg": [rs.UNIT_ANGLE_DEG]}


def _utc(iso: str) -> str:
    return datetime.fromisoformat(iso).astimezone(UTC).isoformat()


def driver_parameters() -> dict:
    cfg = rs.sim_config(RUN, NOISE_V, SIM_SEED)
    return {**HEAD, "source": "sim", "rate_hz": cfg.rate_hz, "sim_start_time": _utc(RUN.start),
            # Ends between the 19th and a 20th cycle.
            "sim_duration_s": (rs.POSITIONS - 0.5) * rs.SPACING_S,
            # 100x real time: 0.13 s between cycles, so no best-effort message is dropped.
            "playback_rate": 100.0,
            # In simulated time: at 100x the default 0.05 s is 0.5 ms of wall time, too short
            # for the frames of one cycle to arrive together.
            "cycle_timeout": 1.0,
            "latitude_deg": cfg.latitude_deg, "longitude_deg": cfg.longitude_deg,
            "altitude_m": cfg.altitude_m, "head_yaw_deg": cfg.head_yaw_deg,
            "turntable_step_deg": cfg.turntable_step_deg,
            "turntable_dwell_s": cfg.turntable_dwell_s,
            "turntable_max_deg": cfg.turntable_max_deg, "sky_model": cfg.sky_model,
            "max_degree_of_polarization": cfg.max_degree_of_polarization,
            "voltage_noise_stddev": [NOISE_V], "sim_seed": SIM_SEED}


def estimator_parameters() -> dict:
    # the seed reproduction's `ml` method: the single-scattering estimator
    return {**HEAD, "solver": "ml", "fit_sky_model": "", "window_cycles": WINDOW,
            "voltage_noise_stddev": [NOISE_V]}


def _node(cls, ros_context, values: dict):
    return cls(context=ros_context, cli_args=["--ros-args", "--params-file", str(CONFIG)],
               parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])


@pytest.fixture
def chain(ros_context, executor):
    got = {"voltages": [], "orientation": [], "truth": [], "estimate": []}
    probe = Node("seed_chain_probe", context=ros_context)
    probe.create_subscription(SensorVoltages, "voltages", got["voltages"].append, 100)
    probe.create_subscription(QuaternionStamped, "head_orientation", got["orientation"].append,
                              100)
    probe.create_subscription(Vector3Stamped, "sun_vector_truth", got["truth"].append, 100)
    probe.create_subscription(SunEstimate, "sun_estimate", got["estimate"].append, 100)
    executor.add_node(probe)
    estimator = _node(EstimatorNode, ros_context, estimator_parameters())
    executor.add_node(estimator)
    driver = _node(DriverNode, ros_context, driver_parameters())
    executor.add_node(driver)
    spin_until(executor, lambda: len(got["estimate"]) >= rs.POSITIONS, timeout_s=30)
    yield got, estimator
    driver.close()
    for node in (driver, estimator, probe):
        node.destroy_node()


def _seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def _core_run(values: dict):
    """The core's own run of the simulator (same seed, no CAN quantisation) and its estimates."""
    batch = HeadSimulator(rs.sim_config(RUN, NOISE_V, SIM_SEED),
                          rs.GEOMETRY).simulate_batch(rs.POSITIONS)
    core = SunEstimator(rs.GEOMETRY, estimator_config(values))
    return batch, [core.estimate(rs.GEOMETRY.sensor_ids, batch.u1[k], batch.u2[k],
                                 batch.status[k], batch.attitude[k])
                   for k in range(rs.POSITIONS)]


def _values(estimator) -> dict:
    # Every estimator parameter, from the one table, and the head's noise.
    return {name: estimator.get_parameter(name).value
            for name in [spec.name for spec in ESTIMATOR_PARAMETERS] + ["voltage_noise_stddev"]}


def _direction(msg: SunEstimate) -> np.ndarray:
    return np.array([msg.direction.x, msg.direction.y, msg.direction.z])


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, float(a @ b))))


def test_the_chain_runs_the_seeds_dusk_experiment_like_the_core(chain):
    got, estimator = chain
    voltages, estimates = got["voltages"], got["estimate"]
    assert len(voltages) == len(estimates) == rs.POSITIONS
    assert [e.header.stamp for e in estimates] == [v.header.stamp for v in voltages]
    assert _seconds(voltages[0].header.stamp) == pytest.approx(
        datetime.fromisoformat(RUN.start).timestamp(), abs=1e-6)
    assert all(c.status == 0 for v in voltages for c in v.sensors)
    batch, expected = _core_run(_values(estimator))
    truth = np.array([[t.vector.x, t.vector.y, t.vector.z] for t in got["truth"]])
    np.testing.assert_allclose(truth, batch.sun_head, atol=1e-12)
    for k, e in enumerate(estimates):
        assert e.status == expected[k].status == EstimateStatus.OK
        sigma = math.degrees(math.hypot(e.azimuth_stddev, e.elevation_stddev))
        assert _angle_deg(_direction(e), batch.sun_head[k]) < 3.0 * sigma


def test_the_nodes_give_the_cores_estimates_on_the_same_cycles(chain):
    got, estimator = chain
    voltages, estimates = got["voltages"], got["estimate"]
    orientation = {_seconds(q.header.stamp): q.quaternion for q in got["orientation"]}
    values = _values(estimator)
    # The same voltages and orientations through the core: what the node must compute.
    core = SunEstimator(rs.GEOMETRY, estimator_config(values))
    for v, e in zip(voltages, estimates):
        q = orientation[_seconds(v.header.stamp)]
        expected = core.estimate([c.sensor_id for c in v.sensors], [c.u1 for c in v.sensors],
                                 [c.u2 for c in v.sensors], [c.status for c in v.sensors],
                                 (q.x, q.y, q.z, q.w))
        assert e.status == expected.status
        np.testing.assert_allclose(_direction(e), expected.direction, atol=1e-12)
        np.testing.assert_allclose(e.covariance, expected.covariance, atol=1e-15)
    # And the core's own run, which skips the DBC's 0.1 mV quantisation: a small part of 1σ.
    _, reference = _core_run(values)
    for e, r in zip(estimates, reference):
        sigma = math.degrees(math.hypot(r.azimuth_stddev, r.elevation_stddev))
        assert _angle_deg(_direction(e), r.direction) < 0.25 * sigma
