"""A node started with a malformed head description exits non-zero with one clear line."""
from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
import yaml
from ament_index_python.packages import get_package_prefix

CONFIG = Path(__file__).resolve().parents[2] / "config" / "polsun.yaml"
EXECUTABLES = [("polsun_estimator", "estimator"), ("polsun_driver", "driver")]

BREAKAGES = {
    "unequal_arrays": ("mount_azimuth_deg", [0.0, 10.0]),
    "elevation_out_of_range": ("mount_elevation_deg", [90.0, 60.0, 60.0, 60.0, 60.0, 95.0]),
    "alpha_zero": ("unit_angle_deg", [0.0]),
    "alpha_ninety": ("unit_angle_deg", [90.0]),
    "alpha_beyond_range": ("unit_angle_deg", [120.0]),
    "alpha_per_sensor_short": ("unit_angle_deg", [45.0, 45.0]),
    "alpha_not_a_number": ("unit_angle_deg", "forty-five"),
    "wrong_type": ("sensor_ids", "zero one"),
}


def run_with(tmp_path: Path, package: str, name: str, key: str, value) -> subprocess.CompletedProcess:
    config = yaml.safe_load(CONFIG.read_text())
    config["/**"]["ros__parameters"][key] = value
    path = tmp_path / "broken.yaml"
    path.write_text(yaml.safe_dump(config))
    exe = Path(get_package_prefix(package)) / "lib" / package / name
    return subprocess.run([str(exe), "--ros-args", "--params-file", str(path)],
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize(("package", "name"), EXECUTABLES)
@pytest.mark.parametrize("breakage", sorted(BREAKAGES))
def test_malformed_head_config_exits_with_one_clear_line(tmp_path, package, name, breakage):
    key, value = BREAKAGES[breakage]
    result = run_with(tmp_path, package, name, key, value)
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert key in lines[0]
