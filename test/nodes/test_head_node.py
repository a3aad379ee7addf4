"""The composed head: driver and estimator in one process, voltages handed over directly.

Each cycle is estimated exactly once (the estimator does not also take `voltages` from DDS),
the estimates match the simulator's truth, and `voltages` still goes out for recorders."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import spin_until
from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node
from test_faults import SIM, node_args

from polsun_estimator.head_node import make_nodes
from polsun_msgs.msg import SensorVoltages, SunEstimate

CYCLES = 80


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def test_composed_head_estimates_every_cycle_once_and_matches_the_truth(ros_context, executor):
    probe = Node("head_probe", context=ros_context)
    got: dict[str, list] = {"voltages": [], "estimates": [], "vectors": [], "truth": []}
    probe.create_subscription(SensorVoltages, "voltages", got["voltages"].append, 1000)
    probe.create_subscription(SunEstimate, "sun_estimate", got["estimates"].append, 1000)
    probe.create_subscription(Vector3Stamped, "sun_vector", got["vectors"].append, 1000)
    probe.create_subscription(Vector3Stamped, "sun_vector_truth", got["truth"].append, 1000)
    executor.add_node(probe)
    # Nodes of earlier tests of this run (same DDS domain) can linger in discovery a while.
    assert spin_until(executor, lambda: probe.count_publishers("sun_estimate") == 0, 10.0)
    driver, estimator = make_nodes(context=ros_context, **node_args(
        **SIM, sim_duration_s=CYCLES / SIM["rate_hz"]))
    executor.add_node(driver)
    executor.add_node(estimator)
    try:
        # The driver ends the simulation by shutting the context down.
        spin_until(executor, lambda: not ros_context.ok(), timeout_s=30.0)
    finally:
        driver.close()
    assert driver.exit_code == 0
    voltage_stamps = [stamp_ns(m) for m in got["voltages"]]
    estimate_stamps = [stamp_ns(m) for m in got["estimates"]]
    # The probe matched before the head started; the last cycles may miss the shutdown.
    assert len(estimate_stamps) >= CYCLES - 5
    assert len(set(estimate_stamps)) == len(estimate_stamps)  # never estimated twice
    # Estimated before it is published: every cycle seen on `voltages` has its estimate.
    assert set(voltage_stamps) <= set(estimate_stamps)
    assert estimator._cycles == driver._cycles_published
    truth = {stamp_ns(m): m.vector for m in got["truth"]}
    errors = []
    for vector in got["vectors"]:
        t = truth.get(stamp_ns(vector))
        if t is not None:
            a = np.array([vector.vector.x, vector.vector.y, vector.vector.z])
            b = np.array([t.x, t.y, t.z])
            errors.append(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))
    assert len(errors) >= CYCLES - 10
    assert np.median(errors) < 1.0 and max(errors) < 5.0, errors
    probe.destroy_node()


@pytest.mark.parametrize(("bad", "reason"), [({"solver": "newton"}, "solver"),
                                             ({"source": "nonsense"}, "source")],
                         ids=["estimator", "driver"])
def test_a_bad_parameter_stops_the_composed_head_before_it_starts_and_leaves_no_node(
        ros_context, bad, reason):
    probe = Node("ghost_probe", context=ros_context)
    with pytest.raises(ValueError, match=reason):
        make_nodes(context=ros_context, **node_args(**{**SIM, **bad}))
    # The node that failed destroyed itself, and the estimator made before a failing driver
    # went too: no ghost keeps a name (and a lifecycle service) another process may call.
    # The graph is the context's own participant's, so it holds no stale remote entries.
    # (rclpy's destroy_node leaves ~/get_type_description behind, for any node.)
    assert probe.get_node_names() == ["ghost_probe"]
    assert not [name for name, _ in probe.get_service_names_and_types()
                if name.startswith(("/polsun_driver/", "/polsun_estimator/"))
                and not name.endswith("/get_type_description")]
    probe.destroy_node()
