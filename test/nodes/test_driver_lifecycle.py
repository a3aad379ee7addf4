"""The managed driver in-process: each transition does what a ROS 2 hardware driver's does
(configure opens the source, activate publishes, deactivate stops publishing with the source
still open and read, cleanup closes it, shutdown from any state), and a failed configure leaves
the node unconfigured and alive. Through the real `ros2 lifecycle`: test_ros2_cli.py."""
from __future__ import annotations

import uuid

import can
import pytest
from conftest import spin_until
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.node import Node
from test_faults import SIM, node_args

from polsun_driver.driver_node import DriverNode
from polsun_msgs.msg import SensorVoltages

SUCCESS = TransitionCallbackReturn.SUCCESS


@pytest.fixture
def managed(ros_context, executor):
    """A simulated driver started with autostart false, and what it publishes."""
    driver = DriverNode(context=ros_context, **node_args(**SIM, autostart=False))
    executor.add_node(driver)
    probe = Node("lifecycle_probe", context=ros_context)
    executor.add_node(probe)
    got: list[SensorVoltages] = []
    states: list[dict[str, str]] = []
    probe.create_subscription(SensorVoltages, "voltages", got.append, 100)
    probe.create_subscription(
        DiagnosticArray, "/diagnostics",
        lambda m: states.extend({v.key: v.value for v in s.values} for s in m.status
                                if s.name.startswith("polsun_driver")), 10)
    yield driver, got, states
    driver.close()
    probe.destroy_node()
    driver.destroy_node()


def count_during(executor, got: list, seconds: float) -> int:
    before = len(got)
    spin_until(executor, lambda: False, timeout_s=seconds)
    return len(got) - before


def test_transitions_open_publish_pause_close_and_reopen(managed, executor):
    driver, got, states = managed
    assert spin_until(executor, lambda: bool(states))
    assert states[-1]["lifecycle_state"] == "unconfigured"
    assert driver._source is None and count_during(executor, got, 0.5) == 0

    assert driver.trigger_configure() == SUCCESS
    assert driver._source is not None  # configure opens the source ...
    assert count_during(executor, got, 0.5) == 0  # ... and publishes nothing yet

    assert driver.trigger_activate() == SUCCESS
    assert count_during(executor, got, 1.0) > 20  # 40 Hz
    assert spin_until(executor, lambda: states[-1]["lifecycle_state"] == "active")

    assert driver.trigger_deactivate() == SUCCESS
    spin_until(executor, lambda: False, timeout_s=0.2)  # what was in flight
    assert count_during(executor, got, 1.0) == 0
    assert driver._source is not None  # still open, and still read:
    assert spin_until(executor, lambda: states[-1]["lifecycle_state"] == "inactive"
                      and int(states[-1]["cycles_dropped_inactive"]) > 10)

    assert driver.trigger_activate() == SUCCESS
    assert count_during(executor, got, 1.0) > 20
    stamps = [v.header.stamp.sec + 1e-9 * v.header.stamp.nanosec for v in got]
    assert stamps == sorted(stamps)

    assert driver.trigger_deactivate() == SUCCESS
    assert driver.trigger_cleanup() == SUCCESS
    assert driver._source is None and driver._reader is None
    assert count_during(executor, got, 0.5) == 0
    # Configured again from scratch: new source, new publishers, publishing again.
    assert driver.trigger_configure() == SUCCESS
    assert driver.trigger_activate() == SUCCESS
    assert count_during(executor, got, 1.0) > 20


@pytest.mark.parametrize("steps", [(), ("configure",), ("configure", "activate")],
                         ids=["unconfigured", "inactive", "active"])
def test_shutdown_from_any_state_closes_the_source(managed, executor, steps):
    driver, got, _ = managed
    for step in steps:
        assert getattr(driver, f"trigger_{step}")() == SUCCESS
    assert driver.trigger_shutdown() == SUCCESS
    assert driver._source is None and driver._reader is None
    spin_until(executor, lambda: False, timeout_s=0.2)  # what was in flight
    assert count_during(executor, got, 0.5) == 0


def test_a_destroyed_driver_leaves_the_graph_with_its_lifecycle_services(ros_context):
    probe = Node("graph_probe", context=ros_context)
    driver = DriverNode(context=ros_context, **node_args(**SIM, autostart=False))
    assert "/polsun_driver/get_state" in dict(probe.get_service_names_and_types())
    driver.destroy_node()
    # Gone at once, while the Python object lives on, not when it is garbage collected.
    assert probe.get_node_names() == ["graph_probe"]
    assert not [name for name, _ in probe.get_service_names_and_types()
                if name.startswith("/polsun_driver/") and not name.endswith("/get_type_description")]
    probe.destroy_node()


def test_failed_configure_leaves_the_node_unconfigured_and_alive(ros_context, executor):
    # A missing DBC file: configure fails, naming the parameter.
    driver = DriverNode(context=ros_context, **node_args(
        source="can", can_interface="virtual", can_channel=f"lc-{uuid.uuid4().hex}",
        dbc_file="/nonexistent/polsun.dbc", autostart=False))
    executor.add_node(driver)
    try:
        assert driver.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert "dbc_file" in str(driver._failure)
        assert driver._source is None
        # Back in unconfigured (rclpy's state machine), where configure may be tried again.
        assert driver._state_machine.current_state[1] == "unconfigured"
        assert driver.trigger_configure() == TransitionCallbackReturn.FAILURE
    finally:
        driver.close()
        driver.destroy_node()


def test_bus_driver_is_drained_while_inactive(ros_context, executor):
    channel = f"lc-{uuid.uuid4().hex}"
    driver = DriverNode(context=ros_context, **node_args(
        source="can", can_interface="virtual", can_channel=channel))
    executor.add_node(driver)
    try:
        assert driver.trigger_deactivate() == SUCCESS
        with can.Bus(interface="virtual", channel=channel) as bus:
            for _ in range(50):
                bus.send(can.Message(arbitration_id=0x300, data=bytes(8), is_extended_id=False))
            assert spin_until(executor,
                              lambda: driver._assembler.stats()["received"] == 50, 10.0)
    finally:
        driver.close()
        driver.destroy_node()
