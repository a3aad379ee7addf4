"""`time_offset`: a recorded drive (voltages and an IMU whose stamps are 20 ms off) in, the
offset out, within ±2 ms, as the value of attitude_time_offset_s."""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest
import yaml
from ament_index_python.packages import get_package_prefix
from geometry_msgs.msg import Quaternion, Vector3
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Imu
from std_msgs.msg import Header

from polsun_common.bags import BagWriter
from polsun_common.stamps import time_msg
from polsun_core.head import HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator, parse_utc_iso8601
from polsun_core.vehicle_sim import ImuSimConfig, bumpy_road, simulate_imu
from polsun_msgs.msg import SensorChannels, SensorVoltages

HEAD = {"sensor_ids": [0, 1, 2, 3, 4], "mount_azimuth_deg": [0.0, 0.0, 90.0, 180.0, 270.0],
        "mount_elevation_deg": [90.0, 60.0, 60.0, 60.0, 60.0], "unit_angle_deg": 45.0,
        "voltage_noise_stddev": 0.002, "frame_id": "polsun_head"}
START = "2015-07-06T02:00:00Z"  # the sun 51° up at the seed's site
HEAD_HZ = 50.0


def tool(*args: str) -> subprocess.CompletedProcess:
    exe = Path(get_package_prefix("polsun_estimator")) / "lib" / "polsun_estimator" / "time_offset"
    return subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=300)


def record_drive(path: Path, seconds: float, offset_s: float) -> None:
    drive = bumpy_road(duration=seconds + 1.0, seed=3)
    geometry = HeadGeometry.from_degrees(HEAD["sensor_ids"], HEAD["mount_azimuth_deg"],
                                         HEAD["mount_elevation_deg"], HEAD["unit_angle_deg"])
    batch = HeadSimulator(HeadSimConfig(sim_start_time=START, rate_hz=HEAD_HZ, seed=3,
                                        voltage_noise_stddev=HEAD["voltage_noise_stddev"]),
                          geometry, drive.quaternion).simulate_batch(round(seconds * HEAD_HZ))
    start_ns = round(parse_utc_iso8601(START) * 1e9)
    imu = simulate_imu(drive, ImuSimConfig(rate_hz=100.0, time_offset_s=offset_s, seed=5), start_ns).samples
    messages = []
    for k in range(len(batch)):
        stamp = round(batch.time[k] * 1e9)
        messages.append((stamp, "/voltages", serialize_message(SensorVoltages(
            header=Header(stamp=time_msg(stamp), frame_id="polsun_head"), cycle=k % 256,
            sensors=[SensorChannels(sensor_id=i, u1=float(a), u2=float(b), status=int(s))
                     for i, a, b, s in zip(batch.sensor_ids, batch.u1[k], batch.u2[k], batch.status[k])]))))
    for k in range(imu.stamp.size):
        q, w = imu.orientation[k], imu.angular_velocity[k]
        messages.append((int(imu.stamp[k]), "/imu", serialize_message(Imu(
            header=Header(stamp=time_msg(int(imu.stamp[k])), frame_id="imu"),
            orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
            orientation_covariance=imu.orientation_covariance[k].tolist(),
            angular_velocity=Vector3(x=w[0], y=w[1], z=w[2]),
            angular_velocity_covariance=imu.angular_velocity_covariance[k].tolist()))))
    with BagWriter(path, "mcap") as writer:
        writer.add_topic("/voltages", "polsun_msgs/msg/SensorVoltages")
        writer.add_topic("/imu", "sensor_msgs/msg/Imu")
        for stamp, topic, data in sorted(messages, key=lambda m: m[0]):
            writer.write(topic, stamp, data)


@pytest.fixture(scope="module")
def params(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("params") / "head.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": HEAD}}))
    return path


def test_two_minutes_of_driving_give_the_imu_offset_to_2_ms(tmp_path, params):
    record_drive(tmp_path / "drive", 120.0, 0.020)
    result = tool(str(tmp_path / "drive"), "--params-file", str(params))
    assert result.returncode == 0, result.stderr
    found = float(re.search(r"attitude_time_offset_s: (-?[0-9.]+)", result.stdout).group(1))
    assert abs(found - 0.020) < 0.002, result.stdout


def test_a_bag_without_the_imu_and_a_missing_head_are_refused(tmp_path, params):
    record_drive(tmp_path / "drive", 20.0, 0.0)
    missing = tool(str(tmp_path / "drive"), "--imu-topic", "/none", "--params-file", str(params))
    assert missing.returncode == 1 and "/none" in missing.stderr
    assert tool(str(tmp_path / "nothing_here"), "--params-file", str(params)).returncode == 1
    assert tool(str(tmp_path / "drive")).returncode == 2  # no head parameters
