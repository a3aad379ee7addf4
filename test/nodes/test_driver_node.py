"""The driver node in-process: the simulated head, a recorded CAN log and a virtual CAN bus all
come out as the same `voltages`."""
from __future__ import annotations

import math
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
import yaml
from conftest import spin_until
from geometry_msgs.msg import QuaternionStamped, Vector3Stamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data

from polsun_common.parameters import HEAD_PARAMETERS, SITE_PARAMETERS
from polsun_core.geometry import matrix_from_quaternion
from polsun_core.head import HeadGeometry
from polsun_core.head_sim import HeadSimulator
from polsun_driver.can_protocol import HeadProtocol
from polsun_driver.driver_node import DriverNode
from polsun_driver.simulated_head import SIM_PARAMETERS, sim_config
from polsun_msgs.msg import SensorChannels, SensorVoltages

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "polsun.yaml"
DBC = ROOT / "config" / "polsun.dbc"
SIMULATOR_PARAMETERS = SIM_PARAMETERS + SITE_PARAMETERS + HEAD_PARAMETERS
HEAD = yaml.safe_load(CONFIG.read_text())["/**"]["ros__parameters"]
START = "2015-07-07T00:00:00Z"
# Paced at real time: a driver flooding faster than a subscriber drains its depth-10 history
# loses cycles, and the first cycles go out before discovery has matched the test's listener.
SIM = {"source": "sim", "rate_hz": 40.0, "playback_rate": 1.0, "sim_start_time": START,
       "voltage_noise_stddev": [0.002], "sim_seed": 3}


def make_driver(ros_context, executor, remap: tuple[str, ...] = (), **overrides) -> DriverNode:
    remaps = [arg for rule in remap for arg in ("-r", rule)]
    node = DriverNode(context=ros_context,
                      cli_args=["--ros-args", "--params-file", str(CONFIG), *remaps],
                      parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
    executor.add_node(node)
    return node


@pytest.fixture
def listener(ros_context, executor):
    node = Node("driver_listener", context=ros_context)
    executor.add_node(node)
    got = {"voltages": [], "truth": [], "orientation": []}
    node.create_subscription(SensorVoltages, "voltages", got["voltages"].append, 1000)
    node.create_subscription(Vector3Stamped, "sun_vector_truth", got["truth"].append, 1000)
    node.create_subscription(QuaternionStamped, "head_orientation", got["orientation"].append,
                             qos_profile_sensor_data)
    yield got
    node.destroy_node()


def run_to_end(executor, driver, got, cycles):
    # The driver stops itself (shuts its context down) at the end of a finite source.
    spin_until(executor, lambda: len(got["voltages"]) >= cycles, timeout_s=30)
    return got["voltages"]


def test_simulated_head_publishes_voltages_truth_and_orientation(ros_context, executor,
                                                                 listener):
    driver = make_driver(ros_context, executor, **SIM)
    assert spin_until(executor, lambda: len(listener["voltages"]) >= 20
                      and len(listener["truth"]) >= 20, timeout_s=30)
    voltages = listener["voltages"][:20]
    truths = {(t.header.stamp.sec, t.header.stamp.nanosec): t for t in listener["truth"]}
    assert [v.cycle for v in voltages] == list(range(voltages[0].cycle, voltages[0].cycle + 20))
    assert all(v.header.frame_id == HEAD["frame_id"] for v in voltages)
    assert [c.sensor_id for c in voltages[0].sensors] == HEAD["sensor_ids"]
    assert all(c.status == SensorChannels.STATUS_OK for v in voltages for c in v.sensors)
    # Stamps are the simulated observation times: START + cycle / rate.
    for v in voltages:
        stamp = v.header.stamp.sec + v.header.stamp.nanosec * 1e-9
        assert stamp == pytest.approx(1436227200.0 + v.cycle / SIM["rate_hz"], abs=1e-6)
    first = voltages[0]
    truth = truths[(first.header.stamp.sec, first.header.stamp.nanosec)]
    # The truth is the simulator's own sun for that cycle; head_orientation its attitude.
    geometry = HeadGeometry.from_degrees(HEAD["sensor_ids"], HEAD["mount_azimuth_deg"],
                                         HEAD["mount_elevation_deg"], HEAD["unit_angle_deg"])
    values = {spec.name: driver.get_parameter(spec.name).value for spec in SIMULATOR_PARAMETERS}
    simulator = HeadSimulator(sim_config(values), geometry)
    if first.cycle:
        simulator.simulate_batch(first.cycle)
    expected = simulator.step()
    t = truth.vector
    assert np.allclose([t.x, t.y, t.z], expected.sun_head, atol=1e-12)
    assert spin_until(executor, lambda: bool(listener["orientation"]))
    q = listener["orientation"][0].quaternion
    assert listener["orientation"][0].header.frame_id == "enu"
    assert np.allclose(matrix_from_quaternion([q.x, q.y, q.z, q.w]), np.eye(3), atol=1e-12)
    # The simulator's voltages went through the DBC: quantised to 0.1 mV.
    u1 = np.array([c.u1 for c in first.sensors])
    assert np.allclose(u1, expected.u1, atol=0.5e-4 + 1e-12)
    driver.close()


def write_candump(path: Path, cycles: int) -> None:
    """A head's frames as python-can's candump writer records them (the sim's exact voltages)."""
    geometry = HeadGeometry.from_degrees(HEAD["sensor_ids"], HEAD["mount_azimuth_deg"],
                                         HEAD["mount_elevation_deg"], HEAD["unit_angle_deg"])
    values = {spec.name: spec.default for spec in SIMULATOR_PARAMETERS}
    values.update({k: v for k, v in {**HEAD, **SIM}.items() if k in values})
    simulator = HeadSimulator(sim_config(values), geometry)
    protocol = HeadProtocol.from_dbc(DBC)
    with can.Logger(str(path)) as writer:
        for k in range(cycles):
            cycle = simulator.step()
            for sid, u1, u2 in zip(cycle.sensor_ids, cycle.u1, cycle.u2):
                writer.on_message_received(protocol.encode(sid, u1, u2, k % 256, 0, cycle.time))


def test_candump_log_replays_to_the_same_voltages_as_the_simulated_bus(
        ros_context, executor, listener, tmp_path):
    live: list[SensorVoltages] = []
    probe = Node("live_listener", context=ros_context)
    probe.create_subscription(SensorVoltages, "live_voltages", live.append, 1000)
    executor.add_node(probe)
    sim = make_driver(ros_context, executor, remap=("voltages:=live_voltages",), **SIM)
    assert spin_until(executor, lambda: bool(live) and live[-1].cycle >= 40, timeout_s=30)
    sim.close()

    log = tmp_path / "head.log"
    write_candump(log, 40)
    driver = make_driver(ros_context, executor, source="log", log_file=str(log),
                         playback_rate=1.0)
    replayed = run_to_end(executor, driver, listener, 40)
    assert driver.exit_code == 0
    # Both runs number cycles from the head's counter; compare cycle by cycle (the first few
    # may have gone out before discovery matched the listener).
    live_by_cycle = {v.cycle: v for v in live}
    pairs = [(a, live_by_cycle[a.cycle]) for a in replayed if a.cycle in live_by_cycle]
    assert len(pairs) >= 30 and replayed[-1].cycle == 39
    for a, b in pairs:
        ta = a.header.stamp.sec + a.header.stamp.nanosec * 1e-9
        tb = b.header.stamp.sec + b.header.stamp.nanosec * 1e-9
        assert ta == pytest.approx(tb, abs=2e-6)  # candump keeps microseconds
        assert [(c.sensor_id, c.u1, c.u2, c.status) for c in a.sensors] == \
            [(c.sensor_id, c.u1, c.u2, c.status) for c in b.sensors]


def test_virtual_can_bus_frames_become_voltages_with_missing_sensors_marked(
        ros_context, executor, listener):
    channel = f"polsun-test-{uuid.uuid4().hex}"
    driver = make_driver(ros_context, executor, source="can", can_interface="virtual",
                         can_channel=channel, cycle_timeout=0.05)
    protocol = HeadProtocol.from_dbc(DBC)
    with can.Bus(interface="virtual", channel=channel) as bus:
        for counter in range(3):
            for sid in HEAD["sensor_ids"]:
                if counter == 1 and sid == 4:
                    continue  # sensor 4 misses cycle 1
                bus.send(protocol.encode(sid, 0.1 * sid, -0.05, counter, 0, 0.0))
        bus.send(can.Message(arbitration_id=0x300, data=b"\x01\x02", is_extended_id=False))
        assert spin_until(executor, lambda: len(listener["voltages"]) >= 3, timeout_s=10)
    v = listener["voltages"]
    assert [m.cycle for m in v[:3]] == [0, 1, 2]
    statuses = [c.status for c in v[1].sensors]
    assert statuses[HEAD["sensor_ids"].index(4)] == SensorChannels.STATUS_MISSING
    assert math.isnan(v[1].sensors[HEAD["sensor_ids"].index(4)].u1)
    assert v[2].sensors[2].u1 == pytest.approx(0.2, abs=1e-4)
    stats = driver._assembler.stats()
    assert stats["received"] == stats["accepted"] + stats["rejected_total"]
    assert stats["rejected"].get("bad_dlc") == 1
    driver.close()
