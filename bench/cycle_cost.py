"""Per-cycle cost of each Python stage between a head's frames and its sun_vector.

The end-to-end latency of `chain_load.py` is these stages plus the DDS hops and the wake-ups;
this prints what each stage costs on its own, in one process, for the 6-sensor head of
config/polsun.yaml (best of --repeat runs, µs per cycle). The pack/unpack rows are the Python
ends of a DDS hop (the nodes write and read the CDR bytes themselves), the part of a publish and
a take that runs under the GIL; the composed head skips both when nobody else subscribes to
`voltages`. Rows in parentheses are what the nodes did before (rclpy messages), for
comparison, and what the simulated head spends encoding its frames (its work, not the host's,
but done in the driver's process). Run in the sourced workspace (make build && source
scripts/env.sh):

    python bench/cycle_cost.py [--cycles 5000] [--repeat 5]
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import can
import cantools
import yaml
from geometry_msgs.msg import Vector3Stamped
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Header

from polsun_common import cdr
from polsun_common.messages import estimate_cdr, estimate_messages
from polsun_common.stamps import NS_PER_S, time_msg_from_seconds
from polsun_core.head import HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator
from polsun_core.pipeline import EstimatorConfig, SunEstimator
from polsun_driver.can_protocol import HeadProtocol, frame_checksum
from polsun_driver.cycle_assembly import CycleAssembler
from polsun_msgs.msg import SensorChannels, SensorVoltages, SunEstimate

ROOT = Path(__file__).resolve().parent.parent
FRAME_ID = "polsun_head"
SIM_NOISE = 0.005
"""V, 1σ of the simulated voltages, and the estimators' model of it."""


def head_parameters() -> dict:
    """The head of config/polsun.yaml, as its parameters."""
    return yaml.safe_load((ROOT / "config" / "polsun.yaml").read_text())["/**"]["ros__parameters"]


def head_geometry(head: dict | None = None) -> HeadGeometry:
    """The geometry of that head (or of `head`, its parameters)."""
    head = head or head_parameters()
    return HeadGeometry.from_degrees(head["sensor_ids"], head["mount_azimuth_deg"],
                                     head["mount_elevation_deg"], head["unit_angle_deg"])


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


def simulated(geometry: HeadGeometry, cycles: int):
    """The simulated head's cycles (batch), the DBC protocol, each cycle's frames, decoded,
    and assembled (`Cycle`s)."""
    ids = list(geometry.sensor_ids)
    simulator = HeadSimulator(
        HeadSimConfig(rate_hz=1000.0, voltage_noise_stddev=SIM_NOISE, sim_start_time="2015-07-07T04:00:00Z"),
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
    return batch, protocol, frames, decoded, assembled


def node_costs(geometry: HeadGeometry, cycles: int, repeat: int) -> list[tuple[str, float]]:
    """(what, µs per cycle) of the nodes' own per-cycle code after assembly, with a matched
    subscriber on every topic they publish (as in chain_load.py) and rclpy's publish included:
    the driver's cycle out, the estimator's take to its outputs (the estimate included), and
    the composed head's handing over (the two in one). In this process, rclpy initialised here;
    the nodes of config/polsun.yaml, the driver configured and its publishers enabled by hand
    (no frame thread: its cycles are the simulated ones given to it)."""
    import rclpy
    import rclpy.executors
    from rclpy.lifecycle import LifecycleNode

    from polsun_driver.driver_node import DriverNode
    from polsun_estimator.estimator_node import EstimatorNode

    _, _, _, _, assembled = simulated(geometry, cycles)
    wire = [cdr.pack_voltages(cdr.Voltages(*divmod(round(c.stamp * NS_PER_S), NS_PER_S), FRAME_ID,
                                           c.number % 2**32, c.sensor_ids, c.u1, c.u2, c.status))
            for c in assembled]
    args = ["--ros-args", "--params-file", str(ROOT / "config" / "polsun.yaml"),
            "-p", "autostart:=false", "-p", "source:=sim", "--log-level", "warn",
            # the simulated cycles' noise, as stage_costs' estimator has it (a model quieter
            # than the data would switch the model-error re-solve on: not this head's case)
            "-p", f"voltage_noise_stddev:=[{SIM_NOISE}]"]

    def started(driver: DriverNode) -> DriverNode:
        driver.trigger_configure()
        LifecycleNode.on_activate(driver, None)  # enables its publishers, starts no thread
        driver._active.set()
        return driver

    def matched(ready, what: str, *nodes) -> None:
        """Spun until `ready()`: the nodes learn of their subscribers by matched events."""
        executor = rclpy.executors.SingleThreadedExecutor()
        for node in nodes:
            executor.add_node(node)
        deadline = time.monotonic() + 10.0
        while not ready():
            assert time.monotonic() < deadline, f"{what} never matched"
            executor.spin_once(timeout_sec=0.05)
        for node in nodes:
            executor.remove_node(node)

    rclpy.init()
    try:
        consumer = rclpy.create_node("cycle_cost_consumer")
        for topic, kind in (("sun_vector", Vector3Stamped), ("sun_estimate", SunEstimate)):
            consumer.create_subscription(kind, topic, lambda _: None, 10, raw=True)
        # Separate processes' code: the driver packs for the estimator (its raw subscription,
        # never spun here) and a recorder; the estimator takes the bytes.
        estimator = EstimatorNode(cli_args=args)
        driver = started(DriverNode(cli_args=args))
        recorder = consumer.create_subscription(SensorVoltages, "voltages", lambda _: None, 10,
                                                raw=True)
        matched(lambda: driver._voltages_pub.get_subscription_count() == 2
                and estimator._sun_vector_pub.get_subscription_count() == 1, "separate", driver, estimator)
        costs = [
            ("driver: the cycle out to `voltages`' subscribers (DriverNode._publish_cycle)",
             best_per_cycle(driver._publish_cycle, assembled, repeat)),
            ("estimator: `voltages` taken to its outputs published, estimate included "
             "(EstimatorNode._on_voltages_cdr)",
             best_per_cycle(estimator._on_voltages_cdr, wire, repeat))]
        driver.close()
        for node in (driver, estimator):
            node.destroy_node()
        consumer.destroy_subscription(recorder)
        # The composed head, nobody else on `voltages`.
        estimator = EstimatorNode(subscribe_voltages=False, cli_args=args)
        driver = started(DriverNode(voltages_listener=estimator.on_voltages, cli_args=args))
        matched(lambda: driver._voltages_pub.get_subscription_count() == 0
                and estimator._sun_vector_pub.get_subscription_count() == 1, "composed", driver, estimator)
        costs.append(("composed head: the cycle handed over to the outputs published, estimate "
                      "included (DriverNode._publish_cycle → EstimatorNode.on_voltages)",
                      best_per_cycle(driver._publish_cycle, assembled, repeat)))
        assert estimator._cycles == repeat * len(assembled)  # every cycle estimated
        driver.close()
        for node in (driver, estimator, consumer):
            node.destroy_node()
    finally:
        rclpy.try_shutdown()
    return costs


def stage_costs(geometry: HeadGeometry, cycles: int, repeat: int, solver: str = "ml",
                window_cycles: int = 1, with_reference: bool = False) -> list[tuple[str, float]]:
    """(stage, µs per cycle) of each stage of the live path for a head of this geometry (ids
    within the DBC's); with_reference adds, in parentheses, the rclpy message building and
    (de)serializing that cdr.pack_voltages, cdr.unpack_voltages and estimate_cdr replaced (not
    stages any more)."""
    ids = list(geometry.sensor_ids)
    batch, protocol, frames, decoded, assembled = simulated(geometry, cycles)

    def values_of(c):
        """The driver's plain values of a cycle, stamp split (DriverNode._publish_cycle)."""
        sec, nanosec = divmod(round(c.stamp * NS_PER_S), NS_PER_S)
        return cdr.Voltages(sec, nanosec, FRAME_ID, c.number % 2**32, c.sensor_ids, c.u1, c.u2,
                            c.status)

    plain = [values_of(c) for c in assembled]
    wire = [cdr.pack_voltages(v) for v in plain]

    def message_of(c):
        """The SensorVoltages the driver built before it packed the bytes itself."""
        return SensorVoltages(
            header=Header(stamp=time_msg_from_seconds(c.stamp), frame_id=FRAME_ID),
            cycle=c.number % 2**32,
            sensors=[SensorChannels(sensor_id=i, u1=u1, u2=u2, status=int(s))
                     for i, u1, u2, s in zip(c.sensor_ids, c.u1, c.u2, c.status)])

    voltages = [message_of(c) for c in assembled]
    estimator = SunEstimator(geometry, EstimatorConfig(solver=solver, voltage_noise_stddev=SIM_NOISE,
                                                       window_cycles=window_cycles))
    # A window fuses cycles rotated by the head's attitude, as the node passes it.
    attitude = [tuple(q) for q in batch.attitude.tolist()] if window_cycles > 1 else [None] * cycles
    # The estimator keeps a window: time it on a fresh one, as the assembler.
    fresh = SunEstimator(geometry, estimator.config)
    timed = fresh if window_cycles > 1 else estimator

    # What the model-error check (polsun_core.model_error) costs: the same without it.
    blind = SunEstimator(geometry, dataclasses.replace(estimator.config, model_error="never"))

    def estimate(item, by=timed):
        """EstimatorNode._estimate's call: the unpacked (or handed-over) values as they are."""
        v, orientation = item
        return by.estimate(v.sensor_ids, v.u1, v.u2, v.status, orientation)

    def estimate_message(item):
        """The same from an rclpy message's fields, as the node took it before."""
        msg, orientation = item
        s = msg.sensors
        return timed.estimate([c.sensor_id for c in s], [c.u1 for c in s], [c.u2 for c in s],
                              [c.status for c in s], orientation)

    estimates = [estimator.estimate(v.sensor_ids, v.u1, v.u2, v.status, q)
                 for v, q in zip(plain, attitude)]
    outputs = [estimate_messages(e, Header(), False) for e in estimates]

    def serialize_outputs(out):
        _, sun_estimate, sun_vector = out
        serialize_message(sun_estimate)
        if sun_vector is not None:
            serialize_message(sun_vector)

    estimate_passes = 1 if window_cycles > 1 else repeat
    rows = [  # label, stage, items, passes
        (f"decode {len(ids)} frames (HeadProtocol.decode)",
         lambda c: [protocol.decode(f) for f in c], frames, repeat),
        # An assembler keeps state: one pass, over a fresh one.
        ("assemble the cycle (CycleAssembler)", assembling(ids), decoded, 1),
        ("the cycle's values, packed as SensorVoltages CDR (cdr.Voltages, cdr.pack_voltages; "
         "driver publish)", lambda c: cdr.pack_voltages(values_of(c)), assembled, repeat),
        ("unpack SensorVoltages CDR (cdr.unpack_voltages; estimator take, raw)",
         cdr.unpack_voltages, wire, repeat),
        (f"estimate ({solver})", estimate, list(zip(plain, attitude)), estimate_passes),
        # What the estimator node publishes: CDR packed straight from the estimate.
        ("pack SunEstimate and Vector3Stamped as CDR (estimate_cdr, publish)",
         lambda e: estimate_cdr(e, 0, 0, ""), estimates, repeat),
    ]
    # What the nodes did before they packed and unpacked the bytes themselves (rclpy messages
    # built, serialized, deserialized): for comparison, not part of the sum.
    database = cantools.database.load_file(str(ROOT / "config" / "polsun.dbc"))
    messages = {sid: database.get_message_by_frame_id(protocol.frame_id(sid)) for sid in ids}

    def encode_by_cantools(cycle):
        """The frames of a cycle as HeadProtocol.encode made them before it was compiled."""
        out = []
        for sid, (u1, u2) in cycle:
            data = bytearray(messages[sid].encode(
                {"U1": u1, "U2": u2, "Counter": 1, "Status": 0, "Checksum": 0}, strict=False))
            data[7] = frame_checksum(messages[sid].frame_id, data, 7)
            out.append(can.Message(timestamp=0.0, arbitration_id=messages[sid].frame_id,
                                   is_extended_id=False, data=data))
        return out

    sim_voltages = [list(zip(ids, zip(batch.u1[k].tolist(), batch.u2[k].tolist()))) for k in range(cycles)]
    reference = [
        (f"encode {len(ids)} frames (HeadProtocol.encode: the simulated head)",
         lambda c: [protocol.encode(sid, u1, u2, 1, 0, 0.0) for sid, (u1, u2) in c], sim_voltages, repeat),
        (f"encode {len(ids)} frames through cantools (the simulated head before)", encode_by_cantools,
         sim_voltages, repeat),
        ("build SensorVoltages (driver)", message_of, assembled, repeat),
        ("serialize SensorVoltages (publish, driver)", serialize_message, voltages, repeat),
        ("deserialize SensorVoltages (take, estimator)",
         lambda w: deserialize_message(w, SensorVoltages), wire, repeat),
        (f"estimate ({solver}) from the message's fields", estimate_message,
         list(zip(voltages, attitude)), estimate_passes),
        (f"estimate ({solver}) with model_error never", lambda item: estimate(item, blind),
         list(zip(plain, attitude)), estimate_passes),
        ("build SunEstimate and Vector3Stamped", lambda e: estimate_messages(e, Header(), False),
         estimates, repeat),
        ("serialize SunEstimate and Vector3Stamped", serialize_outputs, outputs, repeat),
    ]
    costs = [(label, best_per_cycle(stage, items, passes)) for label, stage, items, passes in rows]
    if with_reference:
        costs += [(f"({label})", best_per_cycle(stage, items, passes))
                  for label, stage, items, passes in reference]
    # The timed stages handled real data: every cycle complete, nearly every estimate OK, and
    # the packed voltages are the messages the driver built before.
    assert len(assembled) == cycles and all(isinstance(o[1], SunEstimate) for o in outputs)
    assert sum(isinstance(o[2], Vector3Stamped) for o in outputs) > 0.9 * len(outputs)
    assert all(deserialize_message(w, SensorVoltages) == m for w, m in zip(wire, voltages))
    assert all([bytes(m.data) for m in encode_by_cantools(c)]
               == [bytes(protocol.encode(sid, u1, u2, 1, 0, 0.0).data) for sid, (u1, u2) in c]
               for c in sim_voltages[:200])
    return costs


COMPOSED_SKIPS = ("cdr.pack_voltages", "cdr.unpack_voltages")
"""The rows the composed head does without when nobody else subscribes to `voltages`."""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=5000)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--no-nodes", dest="nodes", action="store_false",
                        help="skip the second table (the nodes' own code, rclpy initialised)")
    args = parser.parse_args()
    head = head_parameters()
    geometry = head_geometry(head)
    costs = stage_costs(geometry, args.cycles, args.repeat, head.get("solver", "ml"),
                        with_reference=True)
    print(f"## Python cost per cycle, {geometry.size} sensors (best of {args.repeat} × "
          f"{args.cycles} cycles)\n")
    print("| stage | µs per cycle |\n|---|---|")
    for label, cost in costs:
        print(f"| {label} | {cost:.1f} |")
    stages = [(label, c) for label, c in costs if not label.startswith("(")]
    total = sum(c for _, c in stages)
    composed = sum(c for label, c in stages if not any(k in label for k in COMPOSED_SKIPS))
    print(f"| **sum: frames to sun_vector, separate processes** | **{total:.1f}** |")
    print(f"| **sum: the composed head, nobody else on voltages** | **{composed:.1f}** |")
    if args.nodes:
        upstream = sum(c for label, c in stages[:2])  # decode and assemble: no node code
        nodes = node_costs(geometry, args.cycles, args.repeat)
        print(f"\n## In the nodes, rclpy's publish included (best of {args.repeat} × "
              f"{args.cycles} cycles)\n")
        print("| what | µs per cycle |\n|---|---|")
        for label, cost in nodes:
            print(f"| {label} | {cost:.1f} |")
        print(f"| **all in, separate processes (decode, assemble, driver, estimator)** | "
              f"**{upstream + nodes[0][1] + nodes[1][1]:.1f}** |")
        print(f"| **all in, the composed head (decode, assemble, composed head)** | "
              f"**{upstream + nodes[2][1]:.1f}** |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
