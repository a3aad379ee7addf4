"""Per-cycle cost of each Python stage between a head's frames and its sun_vector.

The end-to-end latency of `chain_load.py` is these stages plus the DDS hops and the wake-ups;
this prints what each stage costs on its own, in one process, for the 6-sensor head of
config/polsun.yaml (best of --repeat runs, µs per cycle). The serialize/deserialize rows are
the Python ends of a DDS hop (rclpy's message conversion), the part of a publish and a take
that runs under the GIL. Run in the sourced workspace (make build && source scripts/env.sh):

    python bench/cycle_cost.py [--cycles 5000] [--repeat 5]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import yaml
from geometry_msgs.msg import Vector3Stamped
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Header

from polsun_common.messages import estimate_messages
from polsun_core.head import HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator
from polsun_core.pipeline import EstimatorConfig, SunEstimator
from polsun_driver.can_protocol import HeadProtocol
from polsun_driver.cycle_assembly import CycleAssembler
from polsun_msgs.msg import SensorChannels, SensorVoltages, SunEstimate

ROOT = Path(__file__).resolve().parent.parent


def best_per_cycle(stage, items, repeat: int) -> float:
    """Smallest mean µs per item over `repeat` passes of stage(item) over items."""
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        for item in items:
            stage(item)
        best = min(best, (time.perf_counter() - start) / len(items))
    return best * 1e6


def assembling(ids):
    """A stage that assembles one cycle's decoded frames, with an assembler of its own."""
    assembler = CycleAssembler(ids, 0.0005)

    def assemble(cycle_frames):
        out = []
        for item in cycle_frames:
            out += assembler.push(item)
            out += assembler.poll(item.timestamp)
        return out

    return assemble


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=5000)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    head = yaml.safe_load((ROOT / "config" / "polsun.yaml").read_text())["/**"]["ros__parameters"]
    geometry = HeadGeometry.from_degrees(head["sensor_ids"], head["mount_azimuth_deg"],
                                         head["mount_elevation_deg"], head["unit_angle_deg"])
    ids = list(geometry.sensor_ids)
    simulator = HeadSimulator(
        HeadSimConfig(rate_hz=1000.0, voltage_noise_stddev=0.005, sim_start_time="2015-07-07T04:00:00Z"),
        geometry)
    batch = simulator.simulate_batch(args.cycles)
    protocol = HeadProtocol.from_dbc(ROOT / "config" / "polsun.dbc")
    frames = [[protocol.encode(s, float(batch.u1[k, i]), float(batch.u2[k, i]), k % 256, 0,
                               float(batch.time[k])) for i, s in enumerate(ids)]
              for k in range(args.cycles)]

    decoded = [[protocol.decode(f) for f in cycle] for cycle in frames]
    assemble = assembling(ids)
    cycles = []
    for cycle_frames in decoded:
        cycles += assemble(cycle_frames)
    voltages = [SensorVoltages(header=Header(), cycle=c.number, sensors=[
        SensorChannels(sensor_id=ch.sensor_id, u1=ch.u1, u2=ch.u2, status=int(ch.status))
        for ch in c.channels]) for c in cycles]
    wire = [serialize_message(m) for m in voltages]
    estimator = SunEstimator(geometry, EstimatorConfig(solver=head.get("solver", "ml"),
                                                       voltage_noise_stddev=0.005))

    def estimate(msg):
        s = msg.sensors
        return estimator.estimate([c.sensor_id for c in s], [c.u1 for c in s], [c.u2 for c in s],
                                  [c.status for c in s])

    estimates = [estimate(m) for m in voltages]
    outputs = [estimate_messages(e, Header(), False) for e in estimates]

    def serialize_outputs(out):
        _, sun_estimate, sun_vector = out
        serialize_message(sun_estimate)
        if sun_vector is not None:
            serialize_message(sun_vector)

    repeat = args.repeat
    rows = [  # label, stage, items, passes
        ("decode 6 frames (HeadProtocol.decode)", lambda c: [protocol.decode(f) for f in c],
         frames, repeat),
        # An assembler keeps state: one pass, over a fresh one.
        ("assemble the cycle (CycleAssembler)", assembling(ids), decoded, 1),
        ("serialize SensorVoltages (publish, driver)", serialize_message, voltages, repeat),
        ("deserialize SensorVoltages (take, estimator)",
         lambda w: deserialize_message(w, SensorVoltages), wire, repeat),
        (f"estimate ({estimator.config.solver})", estimate, voltages, repeat),
        ("build SunEstimate and Vector3Stamped", lambda e: estimate_messages(e, Header(), False),
         estimates, repeat),
        ("serialize SunEstimate and Vector3Stamped (publish)", serialize_outputs, outputs, repeat),
    ]
    print(f"## Python cost per cycle, {len(ids)} sensors (best of {args.repeat} × "
          f"{args.cycles} cycles)\n")
    print("| stage | µs per cycle |\n|---|---|")
    total = 0.0
    for label, stage, items, passes in rows:
        cost = best_per_cycle(stage, items, passes)
        total += cost
        print(f"| {label} | {cost:.1f} |")
    print(f"| **sum: frames to sun_vector, both processes** | **{total:.1f}** |")
    # The timed stages handled real data: every cycle complete, nearly every estimate OK.
    assert len(cycles) == args.cycles and all(isinstance(o[1], SunEstimate) for o in outputs)
    assert sum(o[2] is not None and isinstance(o[2], Vector3Stamped) for o in outputs) > 0.9 * len(outputs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
