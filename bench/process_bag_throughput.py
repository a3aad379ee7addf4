"""Throughput of process_bag: a bag of N simulated cycles, timed end to end and core-only.

Usage (workspace sourced): python bench/process_bag_throughput.py [--cycles 100000]
    [--storage mcap|sqlite3] [--fit-sky-model berry|rayleigh|'']

The simulator is slow (an ephemeris and a sky per cycle), so a block of simulated cycles is
repeated with advancing stamps to make N. End to end = `process_bag` on the bag (read,
deserialize, estimate, build and serialize the three outputs, write). Core =
`SunEstimator.estimate_batch` on the same voltages as arrays. `write_simulated_bag` is also what
test/nodes/test_bags.py records its bags with.
"""
from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from geometry_msgs.msg import Quaternion, QuaternionStamped
from rclpy.serialization import serialize_message
from std_msgs.msg import Header

from polsun_common.bags import BagWriter
from polsun_common.cdr import Stamped, encode_voltages
from polsun_common.stamps import time_msg
from polsun_core.head import HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator, SimBatch
from polsun_core.pipeline import SunEstimator
from polsun_estimator.estimator_parameters import estimator_config
from polsun_estimator.process_bag import load_parameters, process_bag
from polsun_msgs.msg import SensorChannels, SensorVoltages

CONFIG = Path(__file__).resolve().parents[1] / "config" / "polsun.yaml"
HEAD = yaml.safe_load(CONFIG.read_text())["/**"]["ros__parameters"]
SIM = {"sim_start_time": "2015-07-07T00:00:00Z", "voltage_noise_stddev": 0.002,
       "turntable_step_deg": 10.0, "turntable_dwell_s": 2.0, "cloud_probability": 0.05}


SIM_BLOCK = 1000
CORE_CYCLES = 1_000_000


def simulate(cycles: int, **overrides) -> SimBatch:
    """Cycles of the configured head (config/polsun.yaml) under a simulated sky."""
    config = HeadSimConfig(**{**SIM, **overrides})
    simulator = HeadSimulator(config, HeadGeometry.from_degrees(
        HEAD["sensor_ids"], HEAD["mount_azimuth_deg"], HEAD["mount_elevation_deg"],
        HEAD["unit_angle_deg"]))
    return simulator.simulate_batch(cycles)


def repeated(batch: SimBatch, cycles: int, first: int = 0) -> SimBatch:
    """The batch's cycles over and over, stamps and cycle numbers going on: cycles first to
    first + cycles of that endless sequence."""
    count = len(batch)
    numbers = np.arange(first, first + cycles)
    take = numbers % count
    period = count * (batch.time[1] - batch.time[0]) if count > 1 else 1.0
    laps = numbers // count
    return dataclasses.replace(
        batch, index=numbers, time=batch.time[take] + laps * period,
        **{name: getattr(batch, name)[take] for name in (
            "u1", "u2", "present", "status", "sun_head", "sun_enu", "attitude",
            "turntable_angle", "phi", "degree", "clouded", "rotation")})


def write_simulated_bag(path: Path, batch: SimBatch, storage: str = "mcap",
                        orientation: bool = False) -> list[int]:
    """Record the batch as the driver publishes it (log time = stamp); return the stamps (ns)."""
    stamps = [round(t * 1e9) for t in batch.time]
    with BagWriter(path, storage) as writer:
        writer.add_topic("/voltages", "polsun_msgs/msg/SensorVoltages")
        if orientation:
            writer.add_topic("/head_orientation", "geometry_msgs/msg/QuaternionStamped")
        for k, stamp in enumerate(stamps):
            header = Header(stamp=time_msg(stamp), frame_id=HEAD["frame_id"])
            if orientation:
                q = batch.attitude[k].tolist()
                writer.write("/head_orientation", stamp, serialize_message(QuaternionStamped(
                    header=header, quaternion=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))))
            writer.write("/voltages", stamp, serialize_message(SensorVoltages(
                header=header, cycle=int(batch.index[k]),
                sensors=[SensorChannels(sensor_id=sid, u1=u1, u2=u2, status=status)
                         for sid, u1, u2, status in zip(batch.sensor_ids, batch.u1[k].tolist(),
                                                        batch.u2[k].tolist(),
                                                        batch.status[k].tolist())])))
    return stamps


def timed_process_bag(source: Path, target: Path, head: dict, values: dict, storage: str
                      ) -> tuple[object, float, float]:
    """process_bag's summary, wall time and peak RSS (MiB) of the process running it."""
    start = time.perf_counter()
    summary = process_bag(source, target, head, values, storage)
    seconds = time.perf_counter() - start
    return summary, seconds, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def write_bag_fast(path: Path, batch: SimBatch, cycles: int, storage: str = "mcap",
                   block: int = 100_000) -> None:
    """What write_simulated_bag writes (no orientation) for `repeated(batch, cycles)`, made block
    by block through the CDR codec and block writes: millions of cycles in seconds, in bounded
    memory."""
    with BagWriter(path, storage) as writer:
        writer.add_topic("/voltages", "polsun_msgs/msg/SensorVoltages")
        for first in range(0, cycles, block):
            part = repeated(batch, min(block, cycles - first), first)
            stamps = np.round(part.time * 1e9).astype(np.int64)
            headers = Stamped(stamps // 10**9, stamps % 10**9, np.zeros(len(stamps), np.int64),
                              (HEAD["frame_id"],))
            writer.write_block(("/voltages",), np.zeros(len(stamps), np.int64), stamps,
                               encode_voltages(headers, cycle=part.index,
                                               sensor_ids=part.sensor_ids, u1=part.u1,
                                               u2=part.u2, status=part.status))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=100_000)
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    parser.add_argument("--fit-sky-model", choices=("berry", "rayleigh", ""), default=None,
                        help="the estimator's fit_sky_model (default: config/polsun.yaml's)")
    args = parser.parse_args()
    head, values = load_parameters([str(CONFIG)], None)
    if args.fit_sky_model is not None:
        values = {**values, "fit_sky_model": args.fit_sky_model}
    sim = simulate(min(args.cycles, SIM_BLOCK))
    with tempfile.TemporaryDirectory() as tmp:
        source = Path(tmp) / "in"
        start = time.perf_counter()
        write_bag_fast(source, sim, args.cycles, args.storage)
        written = time.perf_counter() - start

        # In a process of its own, so that its peak RSS is its own (not the input's making).
        with multiprocessing.get_context("spawn").Pool(1) as pool:
            summary, end_to_end, rss_mib = pool.apply(
                timed_process_bag, (source, Path(tmp) / "out", head, values, args.storage))

    geometry = HeadGeometry.from_degrees(head["sensor_ids"], head["mount_azimuth_deg"],
                                         head["mount_elevation_deg"], head["unit_angle_deg"])
    estimator = SunEstimator(geometry, estimator_config(values))
    # The core on at most a million of the same cycles (more would only fill memory).
    core_cycles = min(args.cycles, CORE_CYCLES)
    batch = repeated(sim, core_cycles)
    start = time.perf_counter()
    estimator.estimate_batch(batch.u1, batch.u2, batch.status)
    core = (time.perf_counter() - start) * args.cycles / core_cycles

    print(f"{args.cycles} simulated cycles of {geometry.size} sensors, solver "
          f"{values['solver']}, fit_sky_model '{values['fit_sky_model']}', {args.storage} storage; "
          f"{summary}\n")
    print("| stage | seconds | cycles/s |")
    print("|---|---|---|")
    for stage, seconds in (("write the input bag", written),
                           ("process_bag end to end", end_to_end),
                           ("core (estimate_batch)", core)):
        print(f"| {stage} | {seconds:.2f} | {args.cycles / seconds:,.0f} |")
    print(f"\npeak RSS of the process_bag process: {rss_mib:.0f} MiB")


if __name__ == "__main__":
    main()
