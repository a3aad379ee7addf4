"""Parameters as users write them: one value for every sensor or one per sensor, in a file, on
the command line and through `ros2 param set`, for the node, the driver, process_bag and
calibrate; and one line naming the parameter and both lengths for a list of the wrong length."""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml
from ament_index_python.packages import get_package_prefix
from conftest import load_script
from rclpy.parameter import Parameter

from polsun_common.bags import BagReader
from polsun_estimator.estimator_node import EstimatorNode

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
bench = load_script("bench/process_bag_throughput.py")
OUTPUTS = ("/polarization", "/sun_estimate", "/sun_vector")


def readme_head_file() -> dict:
    """The head file the README shows users (its first yaml block with sensor_ids)."""
    blocks = re.findall(r"```yaml\n(.*?)```", README.read_text(), flags=re.DOTALL)
    return next(yaml.safe_load(b) for b in blocks if "sensor_ids" in b)


def write(tmp_path: Path, name: str, parameters: dict) -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": parameters}}))
    return path


def executable(package: str, name: str) -> str:
    return str(Path(get_package_prefix(package)) / "lib" / package / name)


def run(package: str, name: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([executable(package, name), *args], capture_output=True, text=True,
                          timeout=120)


def one_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    return lines[0]


@pytest.fixture(scope="module")
def scalar_head() -> dict:
    head = readme_head_file()["/**"]["ros__parameters"]
    # what the README promises users: one value each, written as a plain number
    assert isinstance(head["unit_angle_deg"], float) and isinstance(head["voltage_noise_stddev"], float)
    return head


@pytest.fixture(scope="module")
def as_lists(scalar_head) -> dict:
    n = len(scalar_head["sensor_ids"])
    return {**scalar_head, "unit_angle_deg": [scalar_head["unit_angle_deg"]] * n,
            "voltage_noise_stddev": [scalar_head["voltage_noise_stddev"]] * n}


def test_the_readme_file_of_scalars_loads_into_the_estimator(ros_context, tmp_path, scalar_head):
    node = EstimatorNode(context=ros_context, cli_args=[
        "--ros-args", "--params-file", str(write(tmp_path, "head.yaml", scalar_head))])
    try:
        n = len(scalar_head["sensor_ids"])
        np.testing.assert_allclose(np.degrees(node._geometry.unit_angle), [scalar_head["unit_angle_deg"]] * n)
        np.testing.assert_allclose(node._estimator._settings.noise, [scalar_head["voltage_noise_stddev"]] * n)
    finally:
        node.destroy_node()


def test_ros2_param_set_takes_a_scalar_or_a_list_and_refuses_a_wrong_length(ros_context, tmp_path,
                                                                          scalar_head):
    node = EstimatorNode(context=ros_context, cli_args=[
        "--ros-args", "--params-file", str(write(tmp_path, "head.yaml", scalar_head))])
    try:
        n = len(scalar_head["sensor_ids"])
        assert node.set_parameters([Parameter("voltage_noise_stddev", value=0.003)])[0].successful
        np.testing.assert_allclose(node._estimator._settings.noise, [0.003] * n)
        per_sensor = [0.001 * (k + 1) for k in range(n)]
        assert node.set_parameters([Parameter("voltage_noise_stddev", value=per_sensor)])[0].successful
        np.testing.assert_allclose(node._estimator._settings.noise, per_sensor)
        short = node.set_parameters([Parameter("voltage_noise_stddev", value=[0.1, 0.2])])[0]
        assert not short.successful
        assert "voltage_noise_stddev" in short.reason and f"got 2 values for {n} sensors" in short.reason
        text = node.set_parameters([Parameter("voltage_noise_stddev", value="two millivolts")])[0]
        assert not text.successful and "voltage_noise_stddev" in text.reason
        # a refused value leaves the last good one in force
        np.testing.assert_allclose(node._estimator._settings.noise, per_sensor)
    finally:
        node.destroy_node()


@pytest.fixture(scope="module")
def field_bag(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("bag") / "field"
    bench.write_simulated_bag(path, bench.simulate(60))
    return path


def test_process_bag_reads_scalars_as_it_reads_lists(tmp_path, field_bag, scalar_head, as_lists):
    outputs = {}
    for name, head in (("scalar", scalar_head), ("lists", as_lists)):
        params = write(tmp_path, f"{name}.yaml", head)
        result = run("polsun_estimator", "process_bag", str(field_bag), str(tmp_path / name),
                     "--params-file", str(params))
        assert result.returncode == 0, result.stderr
        with BagReader(tmp_path / name) as reader:
            outputs[name] = list(reader.messages(OUTPUTS))
    assert outputs["scalar"] == outputs["lists"] and len(outputs["scalar"]) > 60


def test_the_simulated_driver_runs_on_scalars(tmp_path, scalar_head):
    params = write(tmp_path, "head.yaml", {**scalar_head, "source": "sim", "rate_hz": 20.0,
                                            "sim_duration_s": 0.5, "playback_rate": 0.0,
                                            "clouded_sensors": scalar_head["sensor_ids"][1]})
    result = run("polsun_driver", "driver", "--ros-args", "--params-file", str(params))
    assert result.returncode == 0, result.stderr
    assert "10 cycles published" in result.stderr + result.stdout


@pytest.mark.parametrize(("package", "name"), [("polsun_estimator", "estimator"),
                                               ("polsun_driver", "driver"),
                                               ("polsun_estimator", "process_bag"),
                                               ("polsun_estimator", "calibrate")])
@pytest.mark.parametrize("parameter", ["unit_angle_deg", "voltage_noise_stddev"])
def test_a_list_of_the_wrong_length_is_one_line_naming_both_lengths(tmp_path, field_bag, scalar_head,
                                                                    package, name, parameter):
    n = len(scalar_head["sensor_ids"])
    value = 1e-3 if parameter == "voltage_noise_stddev" else 45.0
    params = write(tmp_path, "head.yaml", {**scalar_head, parameter: [value, value]})
    args = {"estimator": ["--ros-args"], "driver": ["--ros-args"],
            "process_bag": [str(field_bag), str(tmp_path / "out")],
            "calibrate": [str(field_bag), "-o", str(tmp_path / "c.yaml")]}[name]
    result = run(package, name, *args, "--params-file", str(params))
    assert result.returncode == 2, result.stderr
    line = one_line(result.stderr)
    assert parameter in line and f"got 2 values for {n} sensors" in line and f"or {n}" in line, line
