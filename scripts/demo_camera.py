"""The polarization camera: the simulated camera through the camera node, printing per frame the
blocks it measured and the pixel noise it measured from the frames (run through
`make demo-camera`, which builds and sources the workspace).

Starts the installed executables the way `ros2 run` would, in one process group each, with
config/camera.yaml and Fast DDS's shared memory sized for frames (config/fastdds_large_data.xml,
unless FASTRTPS_DEFAULT_PROFILES_FILE says otherwise); listens to `polarization` (its bytes: a
frame of 20000 blocks is slow to turn into Python messages) and the camera's /diagnostics; stops
them with SIGINT after --seconds.
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
from ament_index_python.packages import get_package_prefix
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.qos import QoSProfile

from polsun_common import cdr
from polsun_common.stamps import NS_PER_S
from polsun_msgs.msg import PolarizationArray

ROOT = Path(__file__).resolve().parent.parent
# Frames of 10 MB between processes: shared memory that carries them whole (the camera node's
# SensorData subscription would lose most of them in fragments otherwise; docs/camera.md).
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(ROOT / "config" / "fastdds_large_data.xml"))
NODES = (("polsun_camera", "camera_sim"), ("polsun_camera", "camera"))
HEADER = f"{'stamp':>17} {'blocks used':>12} {'of':>6} {'gain e-/DN':>12} {'read e-':>12} {'node ms':>8}"


def executable(package: str, name: str) -> str:
    return str(Path(get_package_prefix(package)) / "lib" / package / name)


def used_blocks(data: bytes) -> tuple[int, int, int]:
    """(stamp ns, blocks used, blocks) of a PolarizationArray's CDR bytes."""
    sec = int.from_bytes(data[4:8], "little", signed=True)
    nanosec, frame_length = (int.from_bytes(data[k:k + 4], "little") for k in (8, 12))
    count_at = 16 + frame_length + (-(12 + frame_length) % 4)
    count = int.from_bytes(data[count_at:count_at + 4], "little")
    layout = cdr.polarization_layout(frame_length, count)
    rows = np.frombuffer(data[:layout.size], np.uint8).reshape(1, -1)
    used = int(layout.read(rows, "used").sum()) if count else 0
    return sec * NS_PER_S + nanosec, used, count


class Printer(Node):
    """A line per frame: its blocks used, and the noise and time of the camera's last report."""

    def __init__(self) -> None:
        super().__init__("polsun_camera_demo")
        self.create_subscription(PolarizationArray, "polarization", self._on_polarization,
                                 QoSProfile(depth=10), raw=True)
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)
        self._report: dict[str, str] = {}
        self.simulated: dict[str, str] = {}
        """The simulated camera's report: its true noise."""
        self.frames: list[int] = []
        print(HEADER, flush=True)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if "polarization camera" in status.name:
                self._report = {kv.key: kv.value for kv in status.values}
            elif "simulated camera" in status.name:
                self.simulated = {kv.key: kv.value for kv in status.values}

    def _on_polarization(self, data: bytes) -> None:
        stamp, used, count = used_blocks(data)
        self.frames.append(used)
        report = self._report
        print(f"{stamp / NS_PER_S:17.3f} {used:12d} {count:6d} "
              f"{report.get('noise.gain_e_per_dn', '-'):>12} {report.get('noise.read_noise_e', '-'):>12} "
              f"{report.get('processing_ms.mean', '-'):>8}", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="run time; 0 = until Ctrl-C")
    parser.add_argument("--params-file", default=str(ROOT / "config" / "camera.yaml"))
    parser.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                        help="extra ROS arguments for both nodes, e.g. -p block_size:=16")
    args = parser.parse_args()
    ros_args = ["--ros-args", "--params-file", args.params_file, *args.ros_args]
    processes = [subprocess.Popen([executable(package, name), *ros_args], stdout=subprocess.DEVNULL,
                                  start_new_session=True) for package, name in NODES]
    rclpy.init()
    printer = Printer()
    try:
        deadline = time.monotonic() + args.seconds if args.seconds > 0 else float("inf")
        while time.monotonic() < deadline and all(p.poll() is None for p in processes):
            rclpy.spin_once(printer, timeout_sec=0.1)
    except KeyboardInterrupt:
        pass
    finally:
        frames, simulated = printer.frames, printer.simulated
        printer.destroy_node()
        rclpy.try_shutdown()
    failed = [(NODES[i], p.returncode) for i, p in enumerate(processes) if p.poll() is not None]
    for p in processes:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    codes = [p.wait(timeout=20) for p in processes]
    for (package, name), code in failed:
        print(f"demo-camera: {package} {name} stopped early with exit code {code}", file=sys.stderr)
    mean = f"{np.mean(frames):.0f}" if frames else "no"
    truth = (f"; the simulated camera's gain is {simulated['noise.gain_e_per_dn']} e-/DN, its read noise "
             f"{simulated['noise.read_noise_e']} e-" if simulated else "")
    print(f"summary: {len(frames)} frames measured, {mean} blocks used per frame{truth}")
    return 1 if failed or any(codes) or not frames else 0


if __name__ == "__main__":
    sys.exit(main())
