"""What `ros2 run` resolves: packages in the ament index, executables in lib/<package>/."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_prefix, get_package_share_directory

EXECUTABLES = {
    "polsun_driver": ["driver", "record_bag", "play_bag", "recover_bag"],
    "polsun_estimator": ["estimator", "monitor"],
    "polsun_camera": ["camera", "camera_sim", "process_camera_bag"],
}


@pytest.mark.parametrize("package", ["polsun_msgs", "polsun_core", "polsun_common",
                                     "polsun_driver", "polsun_estimator", "polsun_camera"])
def test_package_is_registered_in_the_ament_index(package):
    prefix = Path(get_package_prefix(package))
    marker = prefix / "share" / "ament_index" / "resource_index" / "packages" / package
    assert marker.is_file()


@pytest.mark.parametrize(("package", "executable"),
                         [(p, e) for p, names in EXECUTABLES.items() for e in names])
def test_executable_is_installed_where_ros2_run_looks(package, executable):
    # ros2 run looks in <prefix>/lib/<package>/ for an executable file of that name.
    path = Path(get_package_prefix(package)) / "lib" / package / executable
    assert path.is_file() and os.access(path, os.X_OK), path


@pytest.mark.parametrize("package", ["polsun_driver", "polsun_estimator"])
def test_head_config_is_installed_with_the_package(package):
    config = Path(get_package_share_directory(package)) / "config" / "polsun.yaml"
    assert config.is_file()
    assert "mount_azimuth_deg" in config.read_text()


def test_camera_config_is_installed_with_the_camera_package():
    config = Path(get_package_share_directory("polsun_camera")) / "config" / "camera.yaml"
    assert config.is_file()
    assert "block_size" in config.read_text()
