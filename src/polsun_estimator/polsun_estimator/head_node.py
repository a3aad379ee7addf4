"""`ros2 run polsun_estimator head`: the driver and the estimator composed in one process.

The same two nodes, names, parameters and topics as `polsun_driver driver` plus
`polsun_estimator estimator`, but each cycle's voltages reach the estimator by a function call
on the driver's frame thread instead of a DDS round trip (pack, transport, wake-up, unpack):
the Python counterpart of a C++ component container with intra-process communication. What is
handed over are the cycle's plain values (`cdr.Voltages`), so no message is built or parsed on
the way. `voltages` is still published, packed, whenever a recorder or monitor subscribes. Use
it where the sun vector's latency or the CPU budget matters; run the two executables apart to
restart or place them separately.
"""
from __future__ import annotations

from polsun_common.runner import main_of
from polsun_driver.driver_node import DriverNode
from polsun_estimator.estimator_node import EstimatorNode

NAME = "polsun_head"


def make_nodes(**node_kwargs) -> tuple[DriverNode, EstimatorNode]:
    """The two nodes (`node_kwargs` go to both), the driver first: it is closed first, so its
    frame thread stops feeding the estimator before that is destroyed."""
    estimator = EstimatorNode(subscribe_voltages=False, **node_kwargs)
    try:
        return DriverNode(voltages_listener=estimator.on_voltages, **node_kwargs), estimator
    except BaseException:
        estimator.destroy_node()
        raise


main = main_of(NAME, make_nodes)
