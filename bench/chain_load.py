"""Load benchmark: the simulated head at N sensors × R Hz through driver and estimator.

Prints cycles lost (sun estimates expected − received by a separate subscriber process,
separating the cycles sent before DDS matched the new driver's publisher), the
end-to-end latency from the frames' timestamp to `sun_vector` received, beside a bare rclpy
hop (a publisher process → the same subscriber) measured in the same run, and each process's
CPU use. `--composed` runs the composed head (`polsun_estimator head`: driver and estimator
in one process) in place of the two executables. `--pause-s` freezes the head's processes
(SIGSTOP) that long halfway through, as a stall of the machine would: they then catch up in a
burst, which must lose nothing. Run in the sourced workspace
(make build && source scripts/env.sh):

    python bench/chain_load.py --seconds 60 --rate 1000 [--composed] [--pause-s 0.5]
"""
from __future__ import annotations

import argparse
import contextlib
import math
import os
import random
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from ament_index_python.packages import get_package_prefix

ROOT = Path(__file__).resolve().parent.parent
CLK_TCK = os.sysconf("SC_CLK_TCK")
STAMP = struct.Struct("<iI")  # builtin_interfaces/Time in little-endian CDR


def executable(package: str, name: str) -> str:
    return str(Path(get_package_prefix(package)) / "lib" / package / name)


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def hop_publisher(rate: float, seconds: float) -> int:
    """The bare rclpy hop: Vector3Stamped stamped with the wall clock, at the same rate."""
    import rclpy
    from geometry_msgs.msg import Vector3Stamped

    from polsun_common.stamps import time_msg_from_seconds
    rclpy.init()
    node = rclpy.create_node("bare_hop_publisher")
    publisher = node.create_publisher(Vector3Stamped, "bare_hop", 10)
    time.sleep(3.0)  # discovery, as for the chain
    start = time.time()
    for k in range(int(rate * seconds)):
        delay = start + k / rate - time.time()
        if delay > 0:
            time.sleep(delay)
        msg = Vector3Stamped()
        msg.header.stamp = time_msg_from_seconds(time.time())
        publisher.publish(msg)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def params_file(directory: str, rate: float, seconds: float, sensors: int) -> str:
    config = yaml.safe_load((ROOT / "config" / "polsun.yaml").read_text())
    p = config["/**"]["ros__parameters"]
    if sensors != len(p["sensor_ids"]):
        p["sensor_ids"] = list(range(sensors))
        p["mount_azimuth_deg"] = [0.0] + [360.0 * i / (sensors - 1) for i in range(sensors - 1)]
        p["mount_elevation_deg"] = [90.0] + [60.0] * (sensors - 1)
    p.update({"source": "sim", "rate_hz": rate, "playback_rate": 1.0, "sim_start_time": "",
              "sim_duration_s": seconds, "cycle_timeout": 0.5 / rate})
    path = os.path.join(directory, "load.yaml")
    Path(path).write_text(yaml.safe_dump(config))
    return path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--sensors", type=int, default=6)
    parser.add_argument("--composed", action="store_true",
                        help="driver and estimator in one process (the head executable)")
    parser.add_argument("--pause-s", type=float, default=0.0,
                        help="freeze driver and estimator this long halfway through")
    parser.add_argument("--role", default="main", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "hop":
        return hop_publisher(args.rate, args.seconds)

    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from polsun_msgs.msg import SunEstimate

    # A domain of its own: nothing else on this machine talks into the measurement.
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(120, 200)))
    expected = round(args.rate * args.seconds)
    with tempfile.TemporaryDirectory() as tmp:
        params = params_file(tmp, args.rate, args.seconds, args.sensors)
        ros_args = ["--ros-args", "--params-file", params]
        estimator = None if args.composed else subprocess.Popen(
            [executable("polsun_estimator", "estimator"), *ros_args],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        hop = subprocess.Popen([sys.executable, __file__, "--role", "hop", "--rate",
                                str(args.rate), "--seconds", str(args.seconds)])
        rclpy.init()
        node = rclpy.create_node("load_subscriber")
        executor = EventsExecutor()  # the consumer as light as the nodes' own executor
        executor.add_node(node)
        chain_latency: list[float] = []
        hop_latency: list[float] = []
        estimate_stamps: list[int] = []

        # Raw (CDR) subscriptions: the header stamp sits right after the 4-byte encapsulation,
        # so this process reads it without deserializing and stays a light consumer.
        def stamp_ns(data: bytes) -> int:
            sec, nanosec = STAMP.unpack_from(data, 4)
            return sec * 1_000_000_000 + nanosec

        def on_vector(target):
            def callback(data):
                target.append(time.time() - stamp_ns(data) * 1e-9)
            return callback

        def on_estimate(data):
            estimate_stamps.append(stamp_ns(data))

        # SensorData (best effort) as a navigation stack would, deep enough not to drop.
        consumer_qos = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, depth=1000)
        node.create_subscription(Vector3Stamped, "sun_vector", on_vector(chain_latency),
                                 consumer_qos, raw=True)
        node.create_subscription(Vector3Stamped, "bare_hop", on_vector(hop_latency),
                                 consumer_qos, raw=True)
        node.create_subscription(SunEstimate, "sun_estimate", on_estimate, 1000, raw=True)
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:  # discovery before the head starts
            executor.spin_once(timeout_sec=0.05)
        head = executable("polsun_estimator", "head") if args.composed \
            else executable("polsun_driver", "driver")
        driver = subprocess.Popen([head, *ros_args],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wall0, own0 = time.monotonic(), time.process_time()
        idle_since = None
        driver_cpu = 0.0
        frozen = [p for p in (driver, estimator) if p is not None]
        pause_at = wall0 + args.seconds / 2 if args.pause_s > 0 else math.inf
        resume_at = math.inf
        while True:
            if time.monotonic() >= pause_at:  # this process goes on taking what arrives
                pause_at, resume_at = math.inf, time.monotonic() + args.pause_s
                for p in frozen:
                    p.send_signal(signal.SIGSTOP)
            if time.monotonic() >= resume_at:
                resume_at = math.inf
                for p in frozen:
                    p.send_signal(signal.SIGCONT)
            before = len(estimate_stamps)
            executor.spin_once(timeout_sec=0.01 if resume_at < math.inf else 0.1)
            if driver.poll() is None:  # its last reading before it exits at the end
                with contextlib.suppress(FileNotFoundError, ProcessLookupError):
                    driver_cpu = cpu_seconds(driver.pid)
            if driver.poll() is not None and hop.poll() is not None:
                idle_since = idle_since or time.monotonic()
                if len(estimate_stamps) == before and time.monotonic() - idle_since > 2.0:
                    break
            if time.monotonic() - wall0 > args.seconds + 60:
                break
        wall = time.monotonic() - wall0
        cpu = {"driver": driver_cpu / wall,
               "estimator": cpu_seconds(estimator.pid) / wall if estimator else 0.0,
               "subscriber": (time.process_time() - own0) / wall}
        if estimator is not None:
            estimator.send_signal(signal.SIGINT)
            estimator.wait(timeout=20)
        for p in (driver, hop):
            if p.poll() is None:
                p.kill()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()

    chain = np.array(chain_latency) * 1e3
    # Cycle k is stamped start + k / rate: the received stamps say which cycles arrived.
    stamps = np.array(sorted(estimate_stamps), dtype=np.int64)
    index = np.round((stamps - stamps[0]) * 1e-9 * args.rate).astype(np.int64) if stamps.size \
        else np.zeros(0, dtype=np.int64)
    span = int(index[-1]) + 1 if index.size else 0
    received = int(np.unique(index).size)
    bare = np.array(hop_latency) * 1e3
    layout = ("composed head (driver + estimator in one process)" if args.composed
              else "driver sim → estimator")
    pause = f", frozen {args.pause_s:g} s halfway" if args.pause_s > 0 else ""
    print(f"## {args.sensors} sensors × {args.rate:g} Hz for {args.seconds:g} s "
          f"({layout} → subscriber process{pause})\n")
    print("| figure | value |\n|---|---|")
    print(f"| cycles expected | {expected} |")
    print(f"| sun_estimate received | {stamps.size} |")
    print(f"| cycles sent before the first arrived (DDS matching at start-up) | "
          f"{expected - span} |")
    print(f"| cycles lost after the first arrived | {span - received} |")
    print(f"| sun_vector received | {chain.size} |")
    for label, values in (("frame → sun_vector", chain), ("bare rclpy hop", bare)):
        if values.size:
            print(f"| latency {label}, median / p99 (ms) | {np.median(values):.3f} / "
                  f"{np.percentile(values, 99):.3f} |")
    if chain.size and bare.size:
        print(f"| median chain ÷ median bare hop | {np.median(chain) / np.median(bare):.2f} |")
    if args.composed:
        print(f"| CPU head / subscriber (% of one core) | {100 * cpu['driver']:.0f} / "
              f"{100 * cpu['subscriber']:.0f} |")
    else:
        print(f"| CPU driver / estimator / subscriber (% of one core) | "
              f"{100 * cpu['driver']:.0f} / {100 * cpu['estimator']:.0f} / "
              f"{100 * cpu['subscriber']:.0f} |")
    print(f"| wall time (s) | {wall:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
