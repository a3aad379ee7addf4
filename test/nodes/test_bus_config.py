"""A bus that cannot work as configured stops the driver (exit code 2), also when it is a
reopened bus that failed; one that may come back is retried (test_faults)."""
from __future__ import annotations

import uuid
from pathlib import Path

import can
from conftest import spin_until
from rclpy.parameter import Parameter

from polsun_driver import driver_node
from polsun_driver.driver_node import DriverNode
from polsun_driver.errors import SourceMisconfigured

CONFIG = Path(__file__).resolve().parents[2] / "config" / "polsun.yaml"


def test_reopened_bus_that_can_never_work_stops_the_driver_with_exit_2(ros_context, executor,
                                                                        monkeypatch):
    channel = f"polsun-config-{uuid.uuid4().hex}"
    driver = DriverNode(context=ros_context, cli_args=["--ros-args", "--params-file", str(CONFIG)],
                        parameter_overrides=[
                            Parameter("source", value="can"),
                            Parameter("can_interface", value="virtual"),
                            Parameter("can_channel", value=channel),
                            Parameter("reconnect_max_backoff_s", value=0.2)])
    executor.add_node(driver)
    errors: list[str] = []
    monkeypatch.setattr(driver.get_logger(), "error", errors.append, raising=False)

    def misconfigured(*args, **kwargs):  # the adapter came back as a device we may not open
        raise SourceMisconfigured("can_channel", f"cannot open CAN virtual:{channel}: "
                                                 "[Errno 13] Permission denied")

    def broken_recv(timeout):
        raise can.CanOperationError("Network is down")

    monkeypatch.setattr(driver_node, "open_source", misconfigured)
    monkeypatch.setattr(driver._source._bus, "recv", broken_recv)
    spin_until(executor, lambda: False, timeout_s=5)  # until the driver stops itself
    assert not ros_context.ok()
    assert driver.exit_code == 2
    assert len(errors) == 2 and "Network is down" in errors[0]  # the outage, then the stop
    assert "parameter 'can_channel'" in errors[1] and "Permission denied" in errors[1]
    driver.close()
