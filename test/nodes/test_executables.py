"""Every installed executable, as `ros2 run` starts it: SIGINT and SIGTERM end it with exit 0
and no traceback, however many of them arrive (a terminal's Ctrl-C reaches the whole process
group, and `ros2 launch` adds its own SIGINT); a bad parameter ends it with one line naming the
parameter and exit 2."""
from __future__ import annotations

import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_prefix
from conftest import load_script, made_once

CONFIG = Path(__file__).resolve().parents[2] / "config" / "polsun.yaml"
CAMERA_CONFIG = CONFIG.with_name("camera.yaml")
NODES = [("polsun_driver", "driver"), ("polsun_estimator", "estimator"),
         ("polsun_estimator", "head"), ("polsun_estimator", "monitor"),
         ("polsun_estimator", "heading"), ("polsun_camera", "camera"), ("polsun_camera", "camera_sim")]
STARTED = "[INFO]"  # every node logs one line once it is up
# ... except the monitor, which prints (flushed) once its timer runs.
UP = {"monitor": "waiting for"}
# What stops a process: one signal, and the bursts of a Ctrl-C under `ros2 launch` (the
# terminal's SIGINT, launch's SIGINT a few ms later) or of an impatient user.
SIGNAL_BURSTS = {
    "SIGINT": (signal.SIGINT,),
    "SIGTERM": (signal.SIGTERM,),
    "SIGINTx3": (signal.SIGINT, signal.SIGINT, signal.SIGINT),
    "SIGINT+SIGTERM": (signal.SIGINT, signal.SIGTERM),
}
BURST_GAP_S = 0.05
# The longest a node is given after its start-up line to settle into its executor's wait.
SETTLE_S = 0.5


def executable(package: str, name: str) -> str:
    return str(Path(get_package_prefix(package)) / "lib" / package / name)


def start(package: str, name: str, *ros_args: str) -> subprocess.Popen:
    config = CAMERA_CONFIG if package == "polsun_camera" else CONFIG
    return subprocess.Popen(
        [executable(package, name), "--ros-args", "--params-file", str(config), *ros_args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


class Output:
    """A process's stdout and stderr read on threads, so a test can wait for a line."""

    def __init__(self, process: subprocess.Popen) -> None:
        self._process = process
        self._lines: list[str] = []
        self._readers = [threading.Thread(target=self._read, args=(stream,), daemon=True)
                         for stream in (process.stdout, process.stderr)]
        for reader in self._readers:
            reader.start()

    def _read(self, stream) -> None:
        for line in stream:
            self._lines.append(line)

    def wait_for(self, text: str, timeout_s: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self._process.poll() is None:
            if any(text in line for line in self._lines):
                return True
            time.sleep(0.05)
        return any(text in line for line in self._lines)

    def finish(self, timeout_s: float = 20.0) -> str:
        """Wait for the process to end; everything it wrote."""
        self._process.wait(timeout=timeout_s)
        for reader in self._readers:
            reader.join(timeout=5.0)
        return "".join(self._lines)


def main_thread(pid: int) -> tuple[str, int]:
    """The state of the process's main thread (/proc/PID/task/PID/stat) and its CPU ticks."""
    fields = Path(f"/proc/{pid}/task/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return fields[0], int(fields[11]) + int(fields[12])


def wait_until_spinning(process: subprocess.Popen, ceiling_s: float = SETTLE_S) -> None:
    """Until the node's main thread sleeps in the executor's wait: asleep (S) in two looks
    20 ms apart without a CPU tick in between, where start-up runs flat out; `ceiling_s` at
    most."""
    deadline = time.monotonic() + ceiling_s
    before = None
    while time.monotonic() < deadline and process.poll() is None:
        try:
            now = main_thread(process.pid)
        except FileNotFoundError:  # ended in between
            return
        if before is not None and before[0] == now[0] == "S" and before[1] == now[1]:
            return
        before = now
        time.sleep(0.02)


def send_burst(process: subprocess.Popen, burst: tuple[int, ...]) -> None:
    for sig in burst:
        process.send_signal(sig)
        time.sleep(BURST_GAP_S)


@pytest.mark.parametrize("burst", SIGNAL_BURSTS.values(), ids=SIGNAL_BURSTS.keys())
@pytest.mark.parametrize(("package", "name"), NODES, ids=[n for _, n in NODES])
def test_signals_end_the_node_cleanly(package, name, burst):
    process = start(package, name)
    output = Output(process)
    try:
        assert output.wait_for(UP.get(name, STARTED)), output.finish()
        wait_until_spinning(process)
        assert process.poll() is None, output.finish()
        send_burst(process, burst)
        text = output.finish()
    finally:
        process.kill()
    assert process.returncode == 0, text
    assert "Traceback" not in text


BAD_PARAMETERS = [
    ("polsun_driver", "driver", "source", "bogus"),
    ("polsun_driver", "driver", "dbc_file", "/nonexistent/polsun.dbc"),
    ("polsun_driver", "driver", "rate_hz", "-1.0"),
    ("polsun_driver", "driver", "sim_start_time", "yesterday"),
    ("polsun_driver", "driver", "sky_model", "mie"),
    ("polsun_driver", "driver", "voltage_noise_stddev", "[0.1,0.2]"),
    ("polsun_driver", "driver", "sensor_dropout", "[1.0,2.0]"),
    ("polsun_driver", "driver", "latitude_deg", "91.0"),
    ("polsun_estimator", "estimator", "solver", "newton"),
    ("polsun_estimator", "estimator", "min_degree_of_polarization", "1.5"),
    ("polsun_estimator", "estimator", "voltage_noise_stddev", "[-0.1]"),
    ("polsun_estimator", "estimator", "window_cycles", "0"),
    ("polsun_estimator", "estimator", "hemisphere_prior_axis", "[0.0,0.0]"),
    ("polsun_estimator", "head", "source", "bogus"),
    ("polsun_estimator", "head", "solver", "newton"),
    ("polsun_estimator", "monitor", "print_period_s", "0.0"),
    ("polsun_estimator", "heading", "latitude_deg", "95.0"),
    ("polsun_estimator", "heading", "max_sun_elevation_deg", "-10.0"),
    ("polsun_camera", "camera", "block_size", "0"),
    ("polsun_camera", "camera", "angle_direction", "widdershins"),
    ("polsun_camera", "camera", "mask_file", "/nonexistent/mask.png"),
    ("polsun_camera", "camera_sim", "lens", "telephoto"),
    ("polsun_camera", "camera_sim", "image_width", "321"),
    ("polsun_camera", "camera_sim", "sky_model", "mie"),
    ("polsun_camera", "camera_sim", "latitude_deg", "91.0"),
]


@pytest.mark.parametrize(("package", "name", "parameter", "value"), BAD_PARAMETERS,
                         ids=[f"{n}-{p}" for _, n, p, _ in BAD_PARAMETERS])
def test_bad_parameter_exits_with_one_line_naming_it(package, name, parameter, value):
    process = start(package, name, "-p", f"{parameter}:={value}")
    stdout, stderr = process.communicate(timeout=30)
    assert process.returncode == 2, stderr
    assert "Traceback" not in stderr + stdout
    # The composed head's first node may have logged its start before the second one failed.
    lines = [line for line in stderr.splitlines() if line.strip() and STARTED not in line]
    assert len(lines) == 1 and parameter in lines[0], stderr


# None of these can ever open on this machine (no SocketCAN in the kernel, no pyusb, no
# PCAN-Basic library): configuration errors, not a bus to wait for.
NEVER_OPENS = ["bogus", "socketcan", "gs_usb", "pcan"]


@pytest.mark.parametrize("interface", NEVER_OPENS)
def test_can_interface_that_can_never_open_exits_2_naming_it(interface):
    process = start("polsun_driver", "driver", "-p", "source:=can", "-p",
                    f"can_interface:={interface}")
    stdout, stderr = process.communicate(timeout=30)
    assert process.returncode == 2, stderr
    assert "Traceback" not in stderr + stdout
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "can_interface" in lines[0] and interface in lines[0], stderr


def test_missing_log_file_is_named(tmp_path):
    missing = tmp_path / "absent.log"
    process = start("polsun_driver", "driver", "-p", "source:=log", "-p", f"log_file:={missing}")
    _, stderr = process.communicate(timeout=30)
    assert process.returncode == 2 and str(missing) in stderr and "Traceback" not in stderr


def small_bag(path: Path, cycles: int = 20) -> Path:
    """A bag of simulated voltages, written with the same helper the bag tests use."""
    bench = load_script("bench/process_bag_throughput.py")
    bench.write_simulated_bag(path, bench.repeated(bench.simulate(min(cycles, 1000)), cycles))
    return path


# The tools only read their input: one bag for all the tests of a kind.
@pytest.fixture(scope="module")
def input_bag(tmp_path_factory) -> Path:
    return small_bag(tmp_path_factory.mktemp("in") / "in")


@pytest.fixture(scope="module")
def long_bag(tmp_path_factory) -> Path:
    """Some 10 s of cycle-by-cycle processing here (the batch path would be done in one)."""
    return made_once(tmp_path_factory, "long_bag", lambda path: small_bag(path, cycles=40000))


@pytest.mark.parametrize("burst", SIGNAL_BURSTS.values(), ids=SIGNAL_BURSTS.keys())
def test_signals_end_the_bag_tools_cleanly_and_leave_a_readable_bag(tmp_path, input_bag, burst):
    from polsun_common.bags import BagReader
    bag = input_bag
    # The player starts once the recorder subscribes, so the recording cannot be empty.
    player = subprocess.Popen([executable("polsun_driver", "play_bag"), str(bag), "--loop",
                               "--wait-for-subscribers", "1"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    recorder = subprocess.Popen([executable("polsun_driver", "record_bag"),
                                 str(tmp_path / "out"), "voltages"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    outputs = {recorder: Output(recorder), player: Output(player)}
    try:
        assert outputs[recorder].wait_for("recording /voltages"), outputs[recorder].finish()
        time.sleep(1.0)
        for process in (recorder, player):
            assert process.poll() is None, outputs[process].finish()
            send_burst(process, burst)
            text = outputs[process].finish()
            assert process.returncode == 0, text
            assert "Traceback" not in text
    finally:
        recorder.kill()
        player.kill()
    reader = BagReader(tmp_path / "out")
    try:
        recorded = sum(1 for _ in reader.messages(["/voltages"]))
    finally:
        reader.close()
    assert recorded > 0


@pytest.mark.parametrize("burst", [SIGNAL_BURSTS["SIGINTx3"], SIGNAL_BURSTS["SIGTERM"]],
                         ids=["SIGINTx3", "SIGTERM"])
def test_signals_stop_process_bag_with_a_readable_shorter_output(tmp_path, long_bag, burst):
    from polsun_common.bags import BagReader
    bag = long_bag
    out = tmp_path / "out"
    process = subprocess.Popen([executable("polsun_estimator", "process_bag"), str(bag), str(out),
                                "--params-file", str(CONFIG), "--per-cycle"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    output = Output(process)
    try:
        deadline = time.monotonic() + 30.0
        while not out.exists() and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.05)
        time.sleep(1.0)
        assert process.poll() is None, output.finish()
        send_burst(process, burst)
        text = output.finish(timeout_s=60.0)
    finally:
        process.kill()
    assert process.returncode == 0, text
    assert "Traceback" not in text and "stopped by a signal" in text, text
    reader = BagReader(out)
    try:
        written = sum(1 for _ in reader.messages(["/sun_estimate"]))
    finally:
        reader.close()
    assert 0 < written < 40000


def caught_signals(pid: int) -> int:
    """The process's mask of caught signals (/proc/PID/status SigCgt)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return int(line.split()[1], 16)
    return 0


EARLY = [(package, name, ["--ros-args", "--params-file", str(CONFIG)]) for package, name in NODES]


@pytest.mark.parametrize(("package", "name", "arguments"), [
    *EARLY,
    ("polsun_driver", "play_bag", ["BAG", "--loop"]),
    ("polsun_driver", "record_bag", ["OUT", "voltages"]),
    ("polsun_estimator", "process_bag", ["BAG", "OUT", "--params-file", str(CONFIG)]),
], ids=[n for _, n in NODES] + ["play_bag", "record_bag", "process_bag"])
def test_ctrl_c_while_the_modules_import_is_a_clean_stop(tmp_path, input_bag, package, name,
                                                        arguments):
    # Python catches SIGINT from its start, SIGTERM only once polsun's handlers are in: the
    # burst goes out the moment they are, while rclpy and the node's modules still import.
    arguments = [str(input_bag) if a == "BAG" else str(tmp_path / "out") if a == "OUT" else a
                 for a in arguments]
    process = subprocess.Popen([executable(package, name), *arguments],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 10.0
        while not caught_signals(process.pid) & (1 << (signal.SIGTERM - 1)) \
                and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.002)
        # Still importing: rclpy's extension is not loaded yet.
        assert "_rclpy_pybind11" not in Path(f"/proc/{process.pid}/maps").read_text()
        send_burst(process, SIGNAL_BURSTS["SIGINTx3"])
        stdout, stderr = process.communicate(timeout=30)
    finally:
        process.kill()
    assert process.returncode == 0, stderr
    assert "Traceback" not in stdout + stderr
