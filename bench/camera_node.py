"""What the camera node costs per frame, and whether record_bag keeps up with a camera.

1. The node's per-frame code (polsun_camera.frames, what the live node and process_camera_bag
   run): a raw mono16 frame from the simulated camera (a 185° fisheye at the zenith, 12-bit) as
   the node receives it (rclpy's deserialization of the Image), measured by the camera head,
   and its outputs encoded: polarization alone; with the sun estimate of its blocks
   (polsun_core.block_estimator, its sun_estimate and sun_vector encoded) by the
   single-scattering estimator and by the Berry sky fit; and the whole frame as the node runs
   it with every output subscribed: the AoLP/DoLP/false-colour images, polarization and the
   sun estimate of the estimator's default settings. ms per frame on one core (the median of
   --repeat runs, the fastest in brackets), against resolution and block size; and the
   simulated camera's render.
2. record_bag (a process of its own, as `ros2 run`) recording `image_raw` and `camera_info`
   from a publisher of 2448×2048 mono16 frames (10 MB) at --fps: frames published and recorded,
   messages and megabytes per second written, with its default crash bound (--max-loss-s 1);
   with Fast DDS's default transports and with config/fastdds_large_data.xml.

    python bench/camera_node.py [--repeat 7] [--frames 50] [--fps 10]

Needs the sourced workspace.
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

# one core, as a node's frame callback runs: BLAS may not spread a product over the others
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import rclpy
from ament_index_python.packages import get_package_prefix
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image

from polsun_camera.camera_sim_node import camera_info
from polsun_camera.frames import (
    MAX_BLOCKS,
    FrameProcessor,
    image_outputs,
    polarization_output,
    sun_estimate,
    sun_outputs,
)
from polsun_common import cdr
from polsun_common.bags import BagReader
from polsun_common.stamps import NS_PER_S
from polsun_core.block_estimator import BlockEstimator
from polsun_core.camera import CameraConfig
from polsun_core.camera_sim import CameraSimConfig, CameraSimulator
from polsun_core.lens import Intrinsics
from polsun_core.pipeline import EstimatorConfig

SIZES = ((640, 512), (1224, 1024), (2448, 2048))
BLOCK_SIZES = (5, 8, 12, 16, 32)
FIELD_OF_VIEW_DEG = 185.0
STAMP = 1_529_546_400 * NS_PER_S


def timed(run: Callable[[], object], repeat: int) -> tuple[float, float]:
    """(median, fastest) wall time of `run` in ms."""
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times), 1e3 * min(times)


def cell(figures: tuple[float, float]) -> str:
    return f"{figures[0]:.1f} ({figures[1]:.1f})"


def per_frame(repeat: int) -> None:
    default = EstimatorConfig().fit_sky_model or "single scattering"
    print("| frame | block | blocks | ok | take the Image | blocks + polarization "
          "| + sun_estimate, single scattering | + sun_estimate, Berry sky fit "
          f"| the whole frame: images, polarization, sun_estimate ({default}) |")
    print("|---|---|---|---|---|---|---|---|---|")
    renders = []
    for width, height in SIZES:
        intrinsics = Intrinsics.ideal_fisheye(width, height, FIELD_OF_VIEW_DEG)
        simulator = CameraSimulator(CameraSimConfig(), intrinsics)
        renders.append((width, height, timed(simulator.render, max(3, repeat // 2))))
        frame = simulator.render()
        data = cdr.pack_image(*divmod(STAMP, NS_PER_S), "polsun_camera", height, width, "mono16", False,
                              2 * width, frame.image.tobytes())
        message = deserialize_message(data, Image)
        take = timed(lambda: deserialize_message(data, Image), repeat)
        info = camera_info(intrinsics, *divmod(STAMP, NS_PER_S), "polsun_camera")
        for block_size in BLOCK_SIZES:
            rows, columns = height // (2 * block_size), width // (2 * block_size)
            if rows * columns > MAX_BLOCKS:
                continue
            processor = FrameProcessor(CameraConfig(block_size=block_size, saturation_dn=4095.0))
            processor.camera_info(info, 0)
            polarization_output(processor.image(message, 0, images=False))  # its layout, once

            def blocks() -> None:
                polarization_output(processor.image(message, 0, images=False))

            def with_sun(estimator: BlockEstimator) -> Callable[[], None]:
                def run() -> None:
                    frame_out = processor.image(message, 0, images=False)
                    polarization_output(frame_out)
                    sun_outputs(sun_estimate(estimator, frame_out), frame_out)
                return run

            def everything(estimator: BlockEstimator) -> None:
                frame_out = processor.image(message, 0, images=True)
                sun_outputs(sun_estimate(estimator, frame_out), frame_out)
                image_outputs(frame_out)
                polarization_output(frame_out)

            single = BlockEstimator(EstimatorConfig(fit_sky_model=""))
            berry = BlockEstimator(EstimatorConfig(fit_sky_model="berry"))
            node = BlockEstimator(EstimatorConfig())
            for estimator in (single, berry, node):  # the sky fit's χ² limits, once
                sun_estimate(estimator, processor.image(message, 0, images=False))
            result = processor.image(message, 0, images=False).measurement
            print(f"| {width}×{height} ({width * height / 1e6:.1f} MP) | {block_size} | {result.status.size} "
                  f"| {int(result.ok.sum())} | {cell(take)} | {cell(timed(blocks, repeat))} "
                  f"| {cell(timed(with_sun(single), repeat))} | {cell(timed(with_sun(berry), repeat))} "
                  f"| {cell(timed(lambda: everything(node), repeat))} |", flush=True)
    print()
    print("| frame | the simulated camera's render, ms |")
    print("|---|---|")
    for width, height, figures in renders:
        print(f"| {width}×{height} | {cell(figures)} |")


def describe(lost: dict[str, list[int]]) -> str:
    """Which frames' messages a recording lacks, by topic."""
    text = "; ".join(f"{topic.lstrip('/')} " + ", ".join(f"#{k}" for k in frames)
                     for topic, frames in lost.items() if frames)
    return text or "none"


def cpu_seconds(pid: int) -> float:
    """User and system CPU time of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def recorder(frames: int, fps: float) -> None:
    """record_bag against a publisher of 5-megapixel frames at `fps`."""
    width, height = 2448, 2048
    directory = Path(tempfile.mkdtemp(prefix="polsun-camera-bench-"))
    bag = directory / "bag"
    exe = Path(get_package_prefix("polsun_driver")) / "lib" / "polsun_driver" / "record_bag"
    process = subprocess.Popen([str(exe), str(bag), "image_raw", "camera_info"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rclpy.init()
    node = Node("camera_bench_publisher")
    try:
        images = node.create_publisher(Image, "image_raw", QoSProfile(depth=10))
        infos = node.create_publisher(CameraInfo, "camera_info", QoSProfile(depth=10))
        deadline = time.monotonic() + 30.0
        while min(images.get_subscription_count(), infos.get_subscription_count()) == 0:
            if time.monotonic() > deadline:
                raise RuntimeError("record_bag did not subscribe within 30 s")
            time.sleep(0.05)
        time.sleep(0.5)  # both subscriptions matched both ways
        pixels = np.random.default_rng(0).integers(0, 4096, (height, width), dtype=np.uint16)
        busy_before = cpu_seconds(process.pid)
        intrinsics = Intrinsics.ideal_fisheye(width, height, FIELD_OF_VIEW_DEG)
        start = time.monotonic()
        for k in range(frames):
            due = start + k / fps
            while (wait := due - time.monotonic()) > 0:
                time.sleep(min(wait, 0.005))
            sec, nanosec = divmod(STAMP + round(k * NS_PER_S / fps), NS_PER_S)
            infos.publish(camera_info(intrinsics, sec, nanosec, "polsun_camera"))
            images.publish(cdr.pack_image(sec, nanosec, "polsun_camera", height, width, "mono16", False,
                                          2 * width, pixels.data.cast("B")))
        published_s = time.monotonic() - start
        busy_s = cpu_seconds(process.pid) - busy_before
        acknowledged = images.wait_for_all_acked(Duration(seconds=60)) and infos.wait_for_all_acked(
            Duration(seconds=60))
        # what the recorder holds in its queue still takes its time to write
        time.sleep(2.0)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        process.send_signal(signal.SIGINT)
        _, errors = process.communicate(timeout=60)
        for line in errors.splitlines():
            if "WARN" in line or "ERROR" in line:
                print(f"record_bag: {line}", file=sys.stderr)
    with BagReader(bag) as reader:
        counts = {topic: count for topic, (_, count) in reader.topics().items()}
        log_times = [t for _, _, t, _ in reader.messages(["/image_raw"])]
        stamps = {topic: {int.from_bytes(d[4:8], "little", signed=True) * NS_PER_S
                          + int.from_bytes(d[8:12], "little") for _, _, _, d in reader.messages([topic])}
                  for topic in ("/image_raw", "/camera_info")}
    lost = {topic: [k for k in range(frames) if STAMP + round(k * NS_PER_S / fps) not in recorded]
            for topic, recorded in stamps.items()}
    size_mb = sum(f.stat().st_size for f in bag.iterdir()) / 1e6
    span = (log_times[-1] - log_times[0]) / NS_PER_S if len(log_times) > 1 else float("nan")
    shutil.rmtree(directory, ignore_errors=True)
    recorded = counts.get("/image_raw", 0)
    print(f"| {frames} ({frames / published_s:.1f} fps) | {width}×{height} mono16, "
          f"{2 * width * height / 1e6:.1f} MB | {'yes' if acknowledged else 'no'} | {recorded} "
          f"| {counts.get('/camera_info', 0)} | {describe(lost)} "
          f"| {(recorded + counts.get('/camera_info', 0)) / span:.1f} "
          f"| {size_mb * (recorded - 1) / max(recorded, 1) / span:.0f} | {1e3 * busy_s / frames:.0f} ms "
          f"| {size_mb:.0f} MB |", flush=True)


TRANSPORTS = {"Fast DDS's defaults": None, "config/fastdds_large_data.xml":
              Path(__file__).resolve().parents[1] / "config" / "fastdds_large_data.xml"}
"""Fast DDS reads its profiles once per process: each is measured in a process of its own."""


def recorders(frames: int, fps: float) -> None:
    print("| transport | frames published | at | acknowledged | image_raw recorded | camera_info recorded "
          "| lost | messages/s written | MB/s written | recorder's CPU per frame | bag |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, profile in TRANSPORTS.items():
        env = {k: v for k, v in os.environ.items() if k != "FASTRTPS_DEFAULT_PROFILES_FILE"}
        if profile is not None:
            env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile)
        row = subprocess.run([sys.executable, __file__, "--recorder-row", "--frames", str(frames), "--fps",
                              str(fps)], env=env, capture_output=True, text=True, check=True).stdout
        print(f"| {name} {row.strip().splitlines()[-1]}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--frames", type=int, default=50, help="frames for record_bag (default 50)")
    parser.add_argument("--fps", type=float, default=10.0, help="their rate (default 10)")
    parser.add_argument("--no-recorder", dest="recorder", action="store_false",
                        help="the per-frame figures only")
    parser.add_argument("--recorder-only", dest="per_frame", action="store_false",
                        help="the recorder's figures only")
    parser.add_argument("--recorder-row", action="store_true",
                        help="one recorder run with this process's transport, as a table row")
    args = parser.parse_args()
    if args.recorder_row:
        recorder(args.frames, args.fps)
        return 0
    if args.per_frame:
        per_frame(args.repeat)
    if args.recorder:
        if args.per_frame:
            print()
        recorders(args.frames, args.fps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
