"""Every installed executable, as `ros2 run` starts it: SIGINT and SIGTERM end it with exit 0
and no traceback; a bad parameter ends it with one line naming the parameter and exit 2."""
from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_prefix

CONFIG = Path(__file__).resolve().parents[2] / "config" / "polsun.yaml"
NODES = [("polsun_driver", "driver"), ("polsun_estimator", "estimator"),
         ("polsun_estimator", "head"), ("polsun_estimator", "monitor"),
         ("polsun_estimator", "heading")]
STARTED = "[INFO]"  # every node logs one line once it is up


def executable(package: str, name: str) -> str:
    return str(Path(get_package_prefix(package)) / "lib" / package / name)


def start(package: str, name: str, *ros_args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [executable(package, name), "--ros-args", "--params-file", str(CONFIG), *ros_args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize(("package", "name"), NODES, ids=[n for _, n in NODES])
def test_signal_ends_the_node_cleanly(package, name, sig):
    process = start(package, name)
    time.sleep(3.0)  # up and spinning (start-up takes about a second here)
    assert process.poll() is None, process.communicate()
    process.send_signal(sig)
    stdout, stderr = process.communicate(timeout=20)
    assert process.returncode == 0, stderr
    assert "Traceback" not in stderr + stdout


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


def small_bag(path: Path) -> Path:
    """A bag of simulated voltages, written with the same helper the bag tests use."""
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "process_bag_throughput", CONFIG.parents[1] / "bench" / "process_bag_throughput.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    bench.write_simulated_bag(path, bench.simulate(20))
    return path


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_ends_the_bag_tools_cleanly_and_leaves_a_readable_bag(tmp_path, sig):
    from polsun_common.bags import BagReader
    bag = small_bag(tmp_path / "in")
    player = subprocess.Popen([executable("polsun_driver", "play_bag"), str(bag), "--loop"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    recorder = subprocess.Popen([executable("polsun_driver", "record_bag"),
                                 str(tmp_path / "out"), "voltages"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(4.0)
    for process in (recorder, player):
        assert process.poll() is None, process.communicate()
        process.send_signal(sig)
        stdout, stderr = process.communicate(timeout=20)
        assert process.returncode == 0, stderr
        assert "Traceback" not in stderr + stdout
    reader = BagReader(tmp_path / "out")
    try:
        recorded = sum(1 for _ in reader.messages(["/voltages"]))
    finally:
        reader.close()
    assert recorded > 0
