"""The RViz config and the Foxglove layout: valid files whose every topic is one the nodes
publish, with the type the display expects, whose message paths name real fields, and whose
marker namespaces are the ones the markers carry."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import spin_until
from std_msgs.msg import Header
from test_markers import GEOMETRY, estimate_of

from polsun_common.markers import heading_markers, sun_markers

# rosidl_runtime_py comes with the ros2 command line (apt ROS, or ../shared/ros2-tools).
get_message = pytest.importorskip(
    "rosidl_runtime_py.utilities",
    reason="rosidl_runtime_py comes with the ros2 tools (../shared/ros2-tools/install.sh)").get_message

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
RVIZ = yaml.safe_load((CONFIG_DIR / "polsun.rviz").read_text())
FOXGLOVE = json.loads((CONFIG_DIR / "polsun.foxglove.json").read_text())
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
RVIZ_TYPES = {"rviz_default_plugins/MarkerArray": MARKER_ARRAY}


def rviz_topics() -> dict[str, str]:
    """topic → the message type its display shows."""
    return {d["Topic"]["Value"]: RVIZ_TYPES[d["Class"]]
            for d in RVIZ["Visualization Manager"]["Displays"] if "Topic" in d}


def foxglove_paths() -> list[str]:
    """Every topic or message path the layout's panels read."""
    paths: list[str] = []
    for panel_id, config in FOXGLOVE["configById"].items():
        kind = panel_id.split("!")[0]
        if kind == "3D":
            paths += list(config["topics"])
        elif kind in ("Plot", "StateTransitions"):
            paths += [p["value"] for p in config["paths"]]
        elif kind == "RawMessages":
            paths.append(config["topicPath"])
        elif kind == "DiagnosticSummary":
            paths.append(config["topicToRender"])
        else:
            pytest.fail(f"panel {panel_id} not checked by this test")
    return paths


def layout_panels(node) -> set[str]:
    if isinstance(node, str):
        return {node}
    return layout_panels(node["first"]) | layout_panels(node["second"])


@pytest.fixture
def running_graph(ros_context, executor):
    """The compass chain in-process: its topics and their types."""
    from test_faults import SIM, node_args

    from polsun_driver.driver_node import DriverNode
    from polsun_estimator.estimator_node import EstimatorNode
    from polsun_estimator.heading_node import HeadingNode
    nodes = [EstimatorNode(context=ros_context, **node_args()),
             HeadingNode(context=ros_context, **node_args()),
             DriverNode(context=ros_context, **node_args(**SIM))]
    for node in nodes:
        executor.add_node(node)
    try:
        topics: dict[str, list[str]] = {}

        def seen() -> bool:
            topics.update(dict(nodes[0].get_topic_names_and_types()))
            return {"/sun_markers", "/heading_markers", "/heading"} <= set(topics)
        assert spin_until(executor, seen, 10.0)
        yield topics
    finally:
        for node in nodes:
            close = getattr(node, "close", None)
            if close is not None:
                close()
            node.destroy_node()


def test_rviz_config_shows_topics_the_nodes_publish(running_graph):
    assert RVIZ["Visualization Manager"]["Global Options"]["Fixed Frame"] == "polsun_head"
    for topic, msg_type in rviz_topics().items():
        assert running_graph.get(topic) == [msg_type], topic


def test_rviz_namespaces_are_the_markers_namespaces():
    estimate = estimate_of([0] * 6)
    carried = {m.ns for m in sun_markers(estimate, GEOMETRY, Header()).markers[1:]} | \
        {m.ns for m in heading_markers(np.eye(3), 0.0, 0.01, Header()).markers[1:]}
    listed = set()
    for display in RVIZ["Visualization Manager"]["Displays"]:
        listed |= set(display.get("Namespaces", {}))
    assert listed == carried


def test_foxglove_layout_reads_fields_of_topics_the_nodes_publish(running_graph):
    assert layout_panels(FOXGLOVE["layout"]) == set(FOXGLOVE["configById"])
    for path in foxglove_paths():
        topic, *fields = path.split(".")
        assert topic in running_graph, topic
        (msg_type,) = running_graph[topic]
        msg_class = get_message(msg_type)
        for field in fields:  # one level deep in this layout: a field, or one element of it
            name = re.sub(r"\[\d+\]$", "", field)
            assert name in msg_class.get_fields_and_field_types(), path
