"""The system as a ROS 2 user runs it, through the real `ros2` command line: `ros2 launch` of
each launch file, `ros2 topic hz`, `ros2 param set`, `ros2 lifecycle set` on the managed
driver, `ros2 interface show`, and Ctrl-C to the launch's process group (exit 0, every node
finished cleanly, no traceback). Skipped where `ros2` is not installed (apt ROS 2 Jazzy has
it; on the pip path, `../shared/ros2-tools/install.sh .venv`, which CI runs)."""
from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(
    shutil.which("ros2") is None,
    reason="no ros2 command line here (apt ROS 2 Jazzy has it; on the pip path run "
           "../shared/ros2-tools/install.sh .venv and source scripts/env.sh)")

ROOT = Path(__file__).resolve().parents[2]
MSG_DIR = ROOT / "src" / "polsun_msgs" / "msg"
RATE_HZ = 10.0  # config/polsun.yaml's simulated head


# The verbs that ask the graph through the ros2 daemon.
GRAPH_VERBS = {"node", "param", "lifecycle", "topic"}


def ros2(*args: str, timeout_s: float = 20.0) -> subprocess.CompletedProcess:
    try:
        result = subprocess.run(["ros2", *args], capture_output=True, text=True,
                                timeout=timeout_s)
        # The daemon can list a node before it has discovered the node's services.
        if args[0] not in GRAPH_VERBS or "Node not found" not in result.stderr:
            return result
    except subprocess.TimeoutExpired:
        if args[0] not in GRAPH_VERBS:
            raise
    # On a loaded machine the ros2 daemon was seen to stall for over 30 s (twice in a full
    # run of the suite here), and to lag behind the graph: once more without it, which is
    # slower (about 7 s) but direct.
    return subprocess.run(["ros2", *args, "--no-daemon", "--spin-time", "3"],
                          capture_output=True, text=True, timeout=2 * timeout_s)


def concurrently(*questions: Callable[[], Any]) -> list[Any]:
    """The answers of `ros2` commands that change nothing, asked at once: each spends most of
    its time waiting on discovery."""
    with ThreadPoolExecutor(len(questions)) as pool:
        return [future.result() for future in [pool.submit(q) for q in questions]]


def lifecycle_state(node: str) -> str:
    """`ros2 lifecycle get`'s output; its service call hung once in a full run of the suite
    (through the daemon and without it, 60 s), so a call that times out is made again."""
    for _ in range(2):
        try:
            return ros2("lifecycle", "get", node).stdout
        except subprocess.TimeoutExpired:
            pass
    return ros2("lifecycle", "get", node).stdout


@pytest.fixture(scope="module", autouse=True)
def ros2_daemon():
    """The graph verbs start a ros2 daemon (of this run's DDS domain); it goes with the tests."""
    yield
    ros2("daemon", "stop")


def node_list(expected: set[str], timeout_s: float = 20.0) -> set[str]:
    """`ros2 node list` until it shows the expected nodes (discovery takes a moment)."""
    deadline = time.monotonic() + timeout_s
    nodes = set(ros2("node", "list").stdout.split())
    while not expected <= nodes and time.monotonic() < deadline:
        nodes = set(ros2("node", "list").stdout.split())
    return nodes


class Launched:
    """`ros2 launch polsun_estimator FILE ARGS` in a process group of its own, as a terminal
    runs it; `interrupt()` is the terminal's Ctrl-C: SIGINT to every process of the group."""

    def __init__(self, launch_file: str, *arguments: str) -> None:
        # A path is launched as it is, a bare name from polsun_estimator's share/.
        where = [] if "/" in launch_file else ["polsun_estimator"]
        self.process = subprocess.Popen(
            ["ros2", "launch", *where, launch_file, *arguments],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
        self._lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self._lines.append(line)

    @property
    def output(self) -> str:
        return "".join(self._lines)

    def wait_for(self, pattern: str, count: int = 1, timeout_s: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.process.poll() is None:
            if len(re.findall(pattern, self.output)) >= count:
                return True
            time.sleep(0.1)
        return len(re.findall(pattern, self.output)) >= count

    def interrupt(self, timeout_s: float = 30.0) -> int:
        os.killpg(self.process.pid, signal.SIGINT)
        self.process.wait(timeout=timeout_s)
        self._reader.join(timeout=5.0)
        return self.process.returncode

    def kill(self) -> None:
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait()


def assert_clean_end(launched: Launched, processes: int) -> None:
    """Ctrl-C ends the launch with exit 0 and every process finished cleanly."""
    code = launched.interrupt()
    output = launched.output
    assert code == 0, output
    assert "Traceback" not in output and "has died" not in output, output
    assert output.count("process has finished cleanly") == processes, output


def topic_rate(topic: str, reports: int = 3, timeout_s: float = 30.0, window: int | None = None) -> float:
    """The `average rate` that `ros2 topic hz` prints for the topic in its `reports`-th report
    (one a second), over the last `window` messages (None: all since it started)."""
    windowed = () if window is None else ("--window", str(window))
    hz = subprocess.Popen(["ros2", "topic", "hz", topic, *windowed], stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, start_new_session=True)
    rate = float("nan")
    timer = threading.Timer(timeout_s, lambda: os.killpg(hz.pid, signal.SIGKILL))
    timer.start()
    try:
        assert hz.stdout is not None
        seen = 0
        for line in hz.stdout:
            if match := re.match(r"average rate: ([0-9.]+)", line):
                rate, seen = float(match.group(1)), seen + 1
                if seen == reports:
                    break
    finally:
        timer.cancel()
        if hz.poll() is None:
            os.killpg(hz.pid, signal.SIGINT)
        hz.wait(timeout=10)
    return rate


def assert_rate(topic: str, expected_hz: float, tolerance_hz: float) -> None:
    # The rate of seconds 2-5 after `ros2 topic hz` started: on a loaded machine its own start
    # delays its first callbacks, whose messages then arrive bunched, and an average from the
    # start read up to 14 % high (11.4 Hz of 10, 55.3 of 50).
    rate = topic_rate(topic, reports=5, window=round(3 * expected_hz))
    assert abs(rate - expected_hz) < tolerance_hz, f"{topic}: {rate} Hz, {expected_hz} expected"


@pytest.fixture
def launch():
    started: list[Launched] = []

    def start(launch_file: str, *arguments: str) -> Launched:
        started.append(Launched(launch_file, *arguments))
        return started[-1]
    yield start
    for launched in started:
        launched.kill()


UP = r"reading 6 sensors"  # the driver's line once its source is open


def test_head_launch_runs_two_nodes_takes_a_calibration_file_and_parameter_changes(
        launch, tmp_path):
    # A second file's values win over params_file's, as a calibration's must.
    calibration = tmp_path / "calibration.yaml"
    calibration.write_text("/**:\n  ros__parameters:\n    chi2_significance: 0.01\n")
    launched = launch("head.launch.py", f"calibration_file:={calibration}")
    assert launched.wait_for(UP), launched.output
    assert_rate("/sun_vector", RATE_HZ, 1.0)
    nodes, chi2, state = concurrently(
        lambda: node_list({"/polsun_driver", "/polsun_estimator"}),
        lambda: ros2("param", "get", "/polsun_estimator", "chi2_significance").stdout,
        lambda: lifecycle_state("/polsun_driver"))
    assert {"/polsun_driver", "/polsun_estimator"} <= nodes, nodes
    assert "0.01" in chi2
    # autostart (the default): the managed driver is active, as `ros2 run` users expect.
    assert state.startswith("active"), state
    changed = ros2("param", "set", "/polsun_estimator", "solver", "eigen")
    assert "Set parameter successful" in changed.stdout, changed.stdout + changed.stderr
    assert "eigen" in ros2("param", "get", "/polsun_estimator", "solver").stdout
    rejected = ros2("param", "set", "/polsun_estimator", "solver", "newton")
    assert "Setting parameter failed: solver: unknown solver" in rejected.stderr, rejected
    assert "eigen" in ros2("param", "get", "/polsun_estimator", "solver").stdout
    assert_clean_end(launched, processes=2)


def test_composed_head_launch_in_a_namespace(launch):
    launched = launch("head.launch.py", "composed:=true", "namespace:=roof", "log_level:=warn")
    # At warn, the start-up lines are not logged: wait for the graph instead.
    nodes = node_list({"/roof/polsun_driver", "/roof/polsun_estimator"}, timeout_s=30.0)
    assert {"/roof/polsun_driver", "/roof/polsun_estimator"} <= nodes, nodes
    assert_rate("/roof/sun_vector", RATE_HZ, 1.0)
    assert not re.search(UP, launched.output)  # the driver's info line, below warn
    # The composed head's driver is managed too.
    assert "Transitioning successful" in ros2("lifecycle", "set", "/roof/polsun_driver",
                                              "deactivate").stdout
    assert lifecycle_state("/roof/polsun_driver").startswith("inactive")
    assert_clean_end(launched, processes=1)


LIFECYCLE_TARGET = {"configure": "inactive", "activate": "active", "deactivate": "inactive",
                    "cleanup": "unconfigured", "shutdown": "finalized"}


def lifecycle_set(node: str, transition: str) -> None:
    """`ros2 lifecycle set`; a call that hangs (seen twice in full runs of the suite, through
    the daemon and without it) is checked by the node's state, and made again if it did not
    get there."""
    for _ in range(2):
        try:
            result = ros2("lifecycle", "set", node, transition)
            break
        except subprocess.TimeoutExpired:
            if lifecycle_state(node).startswith(LIFECYCLE_TARGET[transition]):
                return
    else:
        result = ros2("lifecycle", "set", node, transition)
    assert "Transitioning successful" in result.stdout, result.stdout + result.stderr


def lifecycle_nodes(expected: set[str], timeout_s: float = 20.0) -> set[str]:
    """`ros2 lifecycle nodes` until it shows the expected nodes: the daemon can list a node
    before it has discovered the node's lifecycle services ("Node not found" meanwhile)."""
    deadline = time.monotonic() + timeout_s
    nodes = set(ros2("lifecycle", "nodes").stdout.split())
    while not expected <= nodes and time.monotonic() < deadline:
        time.sleep(0.2)
        nodes = set(ros2("lifecycle", "nodes").stdout.split())
    return nodes


def test_managed_driver_through_ros2_lifecycle(launch):
    launched = launch("head.launch.py", "autostart:=false")
    assert launched.wait_for(r"estimating the sun"), launched.output
    assert "/polsun_driver" in lifecycle_nodes({"/polsun_driver"})
    assert lifecycle_state("/polsun_driver").startswith("unconfigured")
    lifecycle_set("/polsun_driver", "configure")
    assert launched.wait_for(UP), launched.output  # configure opened the simulated head
    assert lifecycle_state("/polsun_driver").startswith("inactive")
    lifecycle_set("/polsun_driver", "activate")
    assert_rate("/sun_vector", RATE_HZ, 1.0)
    lifecycle_set("/polsun_driver", "deactivate")
    assert np.isnan(topic_rate("/voltages", reports=1, timeout_s=4.0))  # nothing published
    lifecycle_set("/polsun_driver", "activate")
    assert_rate("/voltages", RATE_HZ, 1.0)
    refused = ros2("lifecycle", "set", "/polsun_driver", "configure")  # not from active
    assert refused.returncode != 0 and "Unknown transition" in refused.stderr + refused.stdout
    lifecycle_set("/polsun_driver", "shutdown")
    assert lifecycle_state("/polsun_driver").startswith("finalized")
    assert_clean_end(launched, processes=2)


def test_compass_launch_publishes_heading(launch):
    launched = launch("compass.launch.py")
    assert launched.wait_for(UP) and launched.wait_for("sun compass at"), launched.output
    assert_rate("/heading", RATE_HZ, 1.0)
    assert_clean_end(launched, processes=3)


def test_replay_launch_estimates_a_bag_on_its_clock(launch, tmp_path):
    from test_executables import small_bag
    bag = small_bag(tmp_path / "in", cycles=2000)  # 200 s of the 10 Hz head
    launched = launch("replay.launch.py", f"bag:={bag}", "rate:=5.0")
    assert launched.wait_for(r"estimating the sun"), launched.output
    assert_rate("/sun_estimate", 5 * RATE_HZ, 5.0)
    # with its type, echo need not wait for discovery to name it
    echoed = ros2("topic", "echo", "--once", "/clock", "rosgraph_msgs/msg/Clock")
    assert re.search(r"sec: 14362", echoed.stdout), echoed.stdout  # the recording's 2015 time
    assert_clean_end(launched, processes=2)


USER_LAUNCH = """
from launch import LaunchDescription
from launch_ros.actions import Node


def generate_launch_description():
    params = [{config!r}]
    return LaunchDescription([
        Node(package="polsun_driver", executable="driver", parameters=params, output="screen"),
        Node(package="polsun_estimator", executable="estimator", parameters=params,
             output="screen"),
        Node(package="polsun_estimator", executable="monitor", parameters=params,
             output="screen"),
        Node(package="polsun_driver", executable="record_bag",
             arguments=[{bag!r}, "voltages", "sun_estimate"], output="screen"),
    ])
"""


def test_ctrl_c_to_a_users_launch_with_monitor_and_recorder_leaves_a_readable_bag(tmp_path):
    from polsun_common.bags import BagReader
    launch_file = tmp_path / "user.launch.py"
    bag = tmp_path / "recording"
    launch_file.write_text(USER_LAUNCH.format(config=str(ROOT / "config" / "polsun.yaml"),
                                              bag=str(bag)))
    launched = Launched(str(launch_file))
    try:
        assert launched.wait_for(r"recording /sun_estimate"), launched.output
        assert launched.wait_for(r"waiting for sun_estimate|\bok\b"), launched.output
        time.sleep(2.0)
        assert_clean_end(launched, processes=4)
    finally:
        launched.kill()
    with BagReader(bag) as reader:
        counts = {topic: count for topic, (_, count) in reader.topics().items()}
    assert counts["/voltages"] > 0 and counts["/sun_estimate"] > 0, counts


def test_launch_names_a_missing_calibration_file(tmp_path):
    missing = tmp_path / "absent.yaml"
    result = ros2("launch", "polsun_estimator", "head.launch.py", f"calibration_file:={missing}")
    assert result.returncode != 0
    assert f"calibration_file: no such file {missing}" in result.stdout + result.stderr
    assert "Traceback" not in result.stdout + result.stderr


@pytest.mark.parametrize("msg", sorted(p.stem for p in MSG_DIR.glob("*.msg")))
def test_interface_show_gives_the_msg_file(msg):
    shown = ros2("interface", "show", f"polsun_msgs/msg/{msg}")
    assert shown.returncode == 0, shown.stderr
    # The definition as written, comments included; nested types come expanded, indented.
    top_level = [line for line in shown.stdout.splitlines() if line and not line[0].isspace()]
    written = [line for line in (MSG_DIR / f"{msg}.msg").read_text().splitlines() if line]
    assert top_level == written


def test_interface_package_lists_every_msg_file():
    listed = set(ros2("interface", "package", "polsun_msgs").stdout.split())
    assert listed == {f"polsun_msgs/msg/{p.stem}" for p in MSG_DIR.glob("*.msg")}
