"""Faults a field head meets, through the real nodes: sensors dropping out and coming back,
all sensors gone, cloud, a stuck channel, bus errors, a damaged log, garbage frames."""
from __future__ import annotations

import math
import random
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
import yaml
from conftest import spin_until
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Header

from polsun_core import geometry, sensor_model
from polsun_driver import driver_node
from polsun_driver.can_protocol import HeadProtocol
from polsun_driver.driver_node import DriverNode
from polsun_driver.errors import SourceUnavailable
from polsun_estimator.estimator_node import EstimatorNode
from polsun_msgs.msg import SensorChannels, SensorVoltages, SunEstimate

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "polsun.yaml"
DBC = ROOT / "config" / "polsun.dbc"
HEAD = yaml.safe_load(CONFIG.read_text())["/**"]["ros__parameters"]
IDS = HEAD["sensor_ids"]
RATE = 40.0
SIM = {"source": "sim", "rate_hz": RATE, "playback_rate": 1.0,
       "sim_start_time": "2015-07-07T00:00:00Z", "voltage_noise_stddev": [0.002],
       "diagnostics_period_s": 0.1}


def node_args(**overrides):
    return {"cli_args": ["--ros-args", "--params-file", str(CONFIG)],
            "parameter_overrides": [Parameter(k, value=v) for k, v in overrides.items()]}


def seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


class Probe:
    """Collects the estimator's outputs and everyone's diagnostics."""

    def __init__(self, ros_context, executor):
        self.node = Node("fault_probe", context=ros_context)
        executor.add_node(self.node)
        self.estimates: list[SunEstimate] = []
        self.vectors: list[Vector3Stamped] = []
        self.diagnostics: list[DiagnosticStatus] = []
        self.node.create_subscription(SunEstimate, "sun_estimate", self.estimates.append, 1000)
        self.node.create_subscription(Vector3Stamped, "sun_vector", self.vectors.append, 1000)
        self.node.create_subscription(
            DiagnosticArray, "/diagnostics",
            lambda msg: self.diagnostics.extend(msg.status), 1000)

    def diagnostic(self, name_part: str, level: bytes) -> DiagnosticStatus | None:
        return next((s for s in reversed(self.diagnostics)
                     if name_part in s.name and s.level == level), None)


@pytest.fixture
def probe(ros_context, executor):
    probe = Probe(ros_context, executor)
    yield probe
    probe.node.destroy_node()


def run_chain(ros_context, executor, probe, until_s: float, estimator_overrides=None,
              **driver_overrides):
    """Driver (sim) → estimator until an estimate stamped until_s after the start arrives."""
    driver = DriverNode(context=ros_context, **node_args(**{**SIM, **driver_overrides}))
    estimator = EstimatorNode(context=ros_context, **node_args(diagnostics_period_s=0.1,
                                                               input_timeout_s=0.5,
                                                               **(estimator_overrides or {})))
    executor.add_node(driver)
    executor.add_node(estimator)
    start = 1436227200.0
    assert spin_until(executor, lambda: bool(probe.estimates) and
                      seconds(probe.estimates[-1].header.stamp) >= start + until_s,
                      timeout_s=until_s + 20)
    driver.close()
    return start


def test_sensor_dropping_out_and_coming_back(ros_context, executor, probe):
    start = run_chain(ros_context, executor, probe, 2.5, sensor_dropout=[2.0, 1.0, 2.0])
    during = [e for e in probe.estimates if 1.0 <= seconds(e.header.stamp) - start < 2.0]
    after = [e for e in probe.estimates if seconds(e.header.stamp) - start >= 2.0]
    before = [e for e in probe.estimates if seconds(e.header.stamp) - start < 1.0]
    assert during and after and before
    # From the first cycle without it, the estimator goes on with the other five.
    assert all(2 not in e.sensors_used and len(e.sensors_used) == 5 for e in during)
    assert all(e.status == SunEstimate.STATUS_OK for e in during)
    assert all(2 in e.sensors_used for e in before + after)
    warning = probe.diagnostic("sun estimate", DiagnosticStatus.WARN)
    assert warning is not None
    assert any(kv.key == "dropped.2:missing" and int(kv.value) > 0 for kv in warning.values)
    driver_warning = probe.diagnostic("sensor head", DiagnosticStatus.WARN)
    assert driver_warning is not None
    assert any(kv.key == "sensor_2.MISSING" and int(kv.value) > 0
               for kv in driver_warning.values)


def test_one_sensor_left_gives_insufficient_and_no_stale_vector(ros_context, executor, probe):
    dropout = [v for sid in IDS[1:] for v in (float(sid), 0.5, 1.5)]
    start = run_chain(ros_context, executor, probe, 2.0, sensor_dropout=dropout)
    alone = [e for e in probe.estimates if 0.5 <= seconds(e.header.stamp) - start < 1.5]
    assert alone and all(e.status == SunEstimate.STATUS_INSUFFICIENT for e in alone)
    assert all(list(e.sensors_used) == IDS[:1] for e in alone)
    vector_times = [seconds(v.header.stamp) - start for v in probe.vectors]
    assert vector_times and not any(0.5 <= t < 1.5 for t in vector_times)
    assert any(t >= 1.5 for t in vector_times)  # and it comes back


def test_all_sensors_gone_is_reported_and_nothing_stale_published(ros_context, executor,
                                                                   probe):
    # A silent head sends no frames at all: no cycle, no estimate, and the diagnostics say so.
    dropout = [v for sid in IDS for v in (float(sid), 0.5, 2.0)]
    start = run_chain(ros_context, executor, probe, 2.5, sensor_dropout=dropout)
    stamps = [seconds(e.header.stamp) - start for e in probe.estimates + probe.vectors]
    assert not any(0.5 <= t < 2.0 for t in stamps) and any(t >= 2.0 for t in stamps)
    lost = probe.diagnostic("sun estimate", DiagnosticStatus.ERROR)
    assert lost is not None and lost.message.startswith("no voltages for")


def test_clouded_sensor_is_dropped_for_low_degree(ros_context, executor, probe):
    run_chain(ros_context, executor, probe, 1.0, clouded_sensors=[4])
    assert probe.estimates
    assert all(4 not in e.sensors_used and e.status == SunEstimate.STATUS_OK
               for e in probe.estimates)
    warning = probe.diagnostic("sun estimate", DiagnosticStatus.WARN)
    assert any(kv.key == "dropped.4:low_degree" for kv in warning.values)


def test_clouded_sensor_is_caught_by_the_sky_fit_without_a_constant_degree_gate(ros_context, executor,
                                                                                   probe):
    # The sky fit has no constant degree gate: a cloud's degree far below what the model
    # predicts at the sensor (its cloud test), or its random E-vector (the χ² test), must be
    # caught; it does not make it into the sun.
    run_chain(ros_context, executor, probe, 2.0, estimator_overrides={"fit_sky_model": "rayleigh"},
              clouded_sensors=[4], cloud_degree_range=[0.02, 0.1])
    assert len(probe.estimates) >= 40
    ok = [e for e in probe.estimates if e.status == SunEstimate.STATUS_OK]
    assert len(ok) >= 0.9 * len(probe.estimates)
    # Kept only where it is harmless: a random angle near the true one, or weighted to nothing
    # (d = 0.02 gives it ~10°): those estimates agree with the ones without it.
    without = [e for e in ok if 4 not in e.sensors_used]
    assert len(without) >= 0.7 * len(ok)
    reference = sum(np.array([e.direction.x, e.direction.y, e.direction.z]) for e in without)
    reference /= np.linalg.norm(reference)
    for e in ok:
        d = np.array([e.direction.x, e.direction.y, e.direction.z])
        sigma = math.sqrt(e.covariance[0] + e.covariance[4] + e.covariance[8])
        assert math.acos(min(1.0, float(d @ reference))) < 4.0 * sigma + 0.002
    warning = probe.diagnostic("sun estimate", DiagnosticStatus.WARN)
    assert any(kv.key in ("dropped.4:low_degree", "dropped.4:outlier") for kv in warning.values)


def voltages(sun, stuck: dict[int, tuple[float, float]] | None = None,
             saturated: int | None = None, stamp_s: int = 1) -> SensorVoltages:
    az = [math.radians(a) for a in HEAD["mount_azimuth_deg"]]
    el = [math.radians(e) for e in HEAD["mount_elevation_deg"]]
    phi = geometry.phi_from_sun(sun, az, el)
    u1, u2 = sensor_model.forward(phi, 0.6 + 0 * phi, math.radians(45.0) + 0 * phi)
    channels = []
    for i, sid in enumerate(IDS):
        a, b = (stuck or {}).get(sid, (float(u1[i]), float(u2[i])))
        status = SensorChannels.STATUS_OK
        if sid == saturated:
            a, status = sensor_model.RAIL_VOLTAGE, SensorChannels.STATUS_SATURATED
        channels.append(SensorChannels(sensor_id=sid, u1=a, u2=b, status=status))
    return SensorVoltages(header=Header(frame_id="polsun_head"), cycle=stamp_s,
                          sensors=channels)


def estimate_from(executor, probe, estimator_overrides, messages):
    estimator = EstimatorNode(context=probe.node.context, **node_args(**estimator_overrides))
    executor.add_node(estimator)
    publisher = probe.node.create_publisher(SensorVoltages, "voltages", 1000)
    assert spin_until(executor, lambda: publisher.get_subscription_count() > 0)
    for k, msg in enumerate(messages):
        msg.header.stamp.sec = 1000 + k
        publisher.publish(msg)
    assert spin_until(executor, lambda: len(probe.estimates) >= len(messages))
    return estimator


def test_stuck_channel_and_saturated_sensor_are_dropped(executor, probe):
    sun = geometry.from_azimuth_elevation(math.radians(40.0), math.radians(50.0))
    # Sensor 3 stuck at the voltages of another sun: its E-vector is wrong → χ² outlier.
    other = geometry.from_azimuth_elevation(math.radians(200.0), math.radians(20.0))
    stuck_u = voltages(other).sensors[IDS.index(3)]
    messages = [voltages(sun, stuck={3: (stuck_u.u1, stuck_u.u2)}), voltages(sun, saturated=1)]
    # noise-free voltages of a single-scattering sky: the default sky fit's with δ = 0
    estimate_from(executor, probe, {"voltage_noise_stddev": [0.002], "neutral_point_distance_deg": 0.0,
                                    "fit_neutral_point_distance": False}, messages)
    stuck, sat = probe.estimates[:2]
    assert 3 not in stuck.sensors_used and len(stuck.sensors_used) == 5
    assert 1 not in sat.sensors_used and len(sat.sensors_used) == 5
    for e in (stuck, sat):
        assert e.status == SunEstimate.STATUS_OK
        d = e.direction
        assert math.acos(min(1.0, d.x * sun[0] + d.y * sun[1] + d.z * sun[2])) < 1e-6


def test_bus_error_is_reported_once_and_the_driver_reconnects(ros_context, executor, probe,
                                                              monkeypatch):
    channel = f"polsun-fault-{uuid.uuid4().hex}"
    driver = DriverNode(context=ros_context, **node_args(
        source="can", can_interface="virtual", can_channel=channel,
        diagnostics_period_s=0.05, reconnect_max_backoff_s=0.2))
    executor.add_node(driver)
    got: list[SensorVoltages] = []
    probe.node.create_subscription(SensorVoltages, "voltages", got.append, 100)
    errors = []
    monkeypatch.setattr(driver.get_logger(), "error", errors.append, raising=False)
    protocol = HeadProtocol.from_dbc(DBC)

    def send_cycle(bus, counter):
        for sid in IDS:
            bus.send(protocol.encode(sid, 0.01 * sid, 0.02, counter, 0, 0.0))

    real_open = driver_node.open_source
    outage = {"left": 3}

    def flaky_open(*args, **kwargs):  # the interface is gone for three attempts
        if outage["left"]:
            outage["left"] -= 1
            raise SourceUnavailable(f"cannot open CAN virtual:{channel}: no such device")
        return real_open(*args, **kwargs)

    with can.Bus(interface="virtual", channel=channel) as bus:
        send_cycle(bus, 0)
        assert spin_until(executor, lambda: len(got) >= 1)
        monkeypatch.setattr(driver_node, "open_source", flaky_open)

        def broken_recv(timeout):
            raise can.CanOperationError("Network is down")
        monkeypatch.setattr(driver._source._bus, "recv", broken_recv)
        assert spin_until(executor, lambda: probe.diagnostic("sensor head",
                                                             DiagnosticStatus.ERROR) is not None)
        assert spin_until(executor, lambda: outage["left"] == 0 and driver._source is not None)
        send_cycle(bus, 1)
        assert spin_until(executor, lambda: len(got) >= 2)
    assert got[1].cycle == 1
    assert len(errors) == 1 and "Network is down" in errors[0]
    assert any("Network is down" in s.message for s in probe.diagnostics
               if s.level == DiagnosticStatus.ERROR)
    # Resumed: the report after the cycle may still be in flight when the cycle arrives.
    assert spin_until(executor, lambda: probe.diagnostics[-1].level == DiagnosticStatus.OK)
    driver.close()


def test_truncated_log_publishes_the_cycles_before_the_damage(ros_context, executor, probe,
                                                              tmp_path):
    protocol = HeadProtocol.from_dbc(DBC)
    log = tmp_path / "cut.log"
    with can.Logger(str(log)) as writer:
        for k in range(10):
            for sid in IDS:
                writer.on_message_received(protocol.encode(sid, 0.1, -0.1, k, 0, 100.0 + 0.1 * k))
    text = log.read_text()
    cut = text.index(text.splitlines()[45])  # cycles 0-6 whole, cycle 7 half, then garbage
    log.write_text(text[:cut] + "(100.8) can0 30")
    got: list[SensorVoltages] = []
    probe.node.create_subscription(SensorVoltages, "voltages", got.append, 100)
    driver = DriverNode(context=ros_context, **node_args(source="log", log_file=str(log),
                                                         playback_rate=0.0))
    executor.add_node(driver)
    spin_until(executor, lambda: False, timeout_s=5)  # until the driver stops itself
    assert not ros_context.ok()
    assert driver.exit_code == driver_node.EXIT_SOURCE_FAILED
    assert [v.cycle for v in got] == list(range(8))
    assert all(c.status == SensorChannels.STATUS_OK for c in got[6].sensors)
    assert sum(c.status == SensorChannels.STATUS_MISSING for c in got[7].sensors) == 3


def test_garbage_frames_are_counted_by_reason_on_diagnostics(ros_context, executor, probe):
    channel = f"polsun-fuzz-{uuid.uuid4().hex}"
    driver = DriverNode(context=ros_context, **node_args(
        source="can", can_interface="virtual", can_channel=channel, diagnostics_period_s=0.05))
    executor.add_node(driver)
    rng = random.Random(7)
    sent = 0
    with can.Bus(interface="virtual", channel=channel) as bus:
        for _ in range(2000):
            frame_id = 0x300 + rng.randrange(0, 64)
            data = bytes(rng.randrange(256) for _ in range(rng.choice([2, 8, 8, 8])))
            bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
            sent += 1

        def counted():
            stats = driver._assembler.stats()
            return stats["received"] == sent
        assert spin_until(executor, counted, timeout_s=20)
    stats = driver._assembler.stats()
    assert stats["received"] == stats["accepted"] + stats["rejected_total"]
    assert stats["rejected"]["bad_dlc"] > 0 and stats["rejected"]["bad_checksum"] > 0

    def diagnosed():
        status = probe.diagnostic("sensor head", DiagnosticStatus.WARN)
        return status is not None and int(
            {kv.key: kv.value for kv in status.values}["frames_received"]) == sent
    assert spin_until(executor, diagnosed)
    values = {kv.key: kv.value for kv in probe.diagnostic("sensor head",
                                                          DiagnosticStatus.WARN).values}
    for reason, count in stats["rejected"].items():
        assert int(values[f"rejected.{reason}"]) == count
    assert int(values["frames_accepted"]) + int(values["frames_rejected"]) == sent
    driver.close()
