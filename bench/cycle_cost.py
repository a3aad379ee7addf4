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

from polsun_common.messages import estimate_cdr, estimate_messages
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


def stage_costs(geometry: HeadGeometry, cycles: int, repeat: int, solver: str = "ml",
                window_cycles: int = 1, with_reference: bool = False) -> list[tuple[str, float]]:
    """(stage, µs per cycle) of each stage of the live path for a head of this geometry (ids
    within the DBC's); with_reference adds, in parentheses, the message building and
    serializing that estimate_cdr replaced (not a stage any more)."""
    ids = list(geometry.sensor_ids)
    simulator = HeadSimulator(
        HeadSimConfig(rate_hz=1000.0, voltage_noise_stddev=0.005, sim_start_time="2015-07-07T04:00:00Z"),
        geometry)
    batch = simulator.simulate_batch(cycles)
    protocol = HeadProtocol.from_dbc(ROOT / "config" / "polsun.dbc")
    frames = [[protocol.encode(s, float(batch.u1[k, i]), float(batch.u2[k, i]), k % 256, 0,
                               float(batch.time[k])) for i, s in enumerate(ids)]
              for k in range(cycles)]

    decoded = [[protocol.decode(f) for f in cycle] for cycle in frames]
    assemble = assembling(ids)
    assembled = []
    for cycle_frames in decoded:
        assembled += assemble(cycle_frames)
    voltages = [SensorVoltages(header=Header(), cycle=c.number, sensors=[
        SensorChannels(sensor_id=i, u1=u1, u2=u2, status=int(s))
        for i, u1, u2, s in zip(c.sensor_ids, c.u1, c.u2, c.status)]) for c in assembled]
    wire = [serialize_message(m) for m in voltages]
    estimator = SunEstimator(geometry, EstimatorConfig(solver=solver, voltage_noise_stddev=0.005,
                                                       window_cycles=window_cycles))
    # A window fuses cycles rotated by the head's attitude, as the node passes it.
    attitude = [tuple(q) for q in batch.attitude.tolist()] if window_cycles > 1 else [None] * cycles

    def estimate(item):
        msg, orientation = item
        s = msg.sensors
        return estimator.estimate([c.sensor_id for c in s], [c.u1 for c in s], [c.u2 for c in s],
                                  [c.status for c in s], orientation)

    inputs = list(zip(voltages, attitude))
    estimates = [estimate(item) for item in inputs]
    outputs = [estimate_messages(e, Header(), False) for e in estimates]

    def serialize_outputs(out):
        _, sun_estimate, sun_vector = out
        serialize_message(sun_estimate)
        if sun_vector is not None:
            serialize_message(sun_vector)

    # The estimator keeps a window: time it on a fresh one, as the assembler.
    fresh = SunEstimator(geometry, estimator.config)

    def estimate_fresh(item):
        msg, orientation = item
        s = msg.sensors
        return fresh.estimate([c.sensor_id for c in s], [c.u1 for c in s], [c.u2 for c in s],
                              [c.status for c in s], orientation)

    rows = [  # label, stage, items, passes
        (f"decode {len(ids)} frames (HeadProtocol.decode)",
         lambda c: [protocol.decode(f) for f in c], frames, repeat),
        # An assembler keeps state: one pass, over a fresh one.
        ("assemble the cycle (CycleAssembler)", assembling(ids), decoded, 1),
        ("serialize SensorVoltages (publish, driver)", serialize_message, voltages, repeat),
        ("deserialize SensorVoltages (take, estimator)",
         lambda w: deserialize_message(w, SensorVoltages), wire, repeat),
        (f"estimate ({solver})", estimate_fresh if window_cycles > 1 else estimate, inputs,
         1 if window_cycles > 1 else repeat),
        # What the estimator node publishes: CDR packed straight from the estimate.
        ("pack SunEstimate and Vector3Stamped as CDR (estimate_cdr, publish)",
         lambda e: estimate_cdr(e, 0, 0, ""), estimates, repeat),
    ]
    # Building rclpy messages and serializing them, as the node did before estimate_cdr (and
    # still does for polarization): for comparison, not part of the sum.
    reference = [
        ("build SunEstimate and Vector3Stamped", lambda e: estimate_messages(e, Header(), False),
         estimates, repeat),
        ("serialize SunEstimate and Vector3Stamped", serialize_outputs, outputs, repeat),
    ]
    costs = [(label, best_per_cycle(stage, items, passes)) for label, stage, items, passes in rows]
    if with_reference:
        costs += [(f"({label})", best_per_cycle(stage, items, passes))
                  for label, stage, items, passes in reference]
    # The timed stages handled real data: every cycle complete, nearly every estimate OK.
    assert len(assembled) == cycles and all(isinstance(o[1], SunEstimate) for o in outputs)
    assert sum(isinstance(o[2], Vector3Stamped) for o in outputs) > 0.9 * len(outputs)
    return costs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=5000)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    head = yaml.safe_load((ROOT / "config" / "polsun.yaml").read_text())["/**"]["ros__parameters"]
    geometry = HeadGeometry.from_degrees(head["sensor_ids"], head["mount_azimuth_deg"],
                                         head["mount_elevation_deg"], head["unit_angle_deg"])
    costs = stage_costs(geometry, args.cycles, args.repeat, head.get("solver", "ml"),
                        with_reference=True)
    print(f"## Python cost per cycle, {geometry.size} sensors (best of {args.repeat} × "
          f"{args.cycles} cycles)\n")
    print("| stage | µs per cycle |\n|---|---|")
    for label, cost in costs:
        print(f"| {label} | {cost:.1f} |")
    total = sum(c for label, c in costs if not label.startswith("("))
    print(f"| **sum: frames to sun_vector, both processes** | **{total:.1f}** |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
