"""What bounded flushing costs and what it saves: record_bag killed, recovered, counted.

`--crash`: the simulated head (6 sensors at 1 kHz, paced in real time) and `record_bag` run as
executables while a subscriber in this process follows the cycle numbers; after `--seconds`
the recorder is SIGKILLed, `recover_bag` recovers its bag, and each recovered message is
compared byte for byte with the one sent, which the deterministic simulation (fixed start time
and seed) gives again when the driver is run here as fast as possible. Prints recovered/sent
and the loss in cycles and seconds, for each storage.

Default: the writer's throughput (messages/s through BagWriter, best of `--repeat`) at several
`--max-loss-s`, each message 1 ms of recording time after the last, as at 1 kHz; the flush
interval's cost is the drop against no flushing. Noisy on a shared machine: best of N.

    python bench/record_flush.py [--repeat 5]
    python bench/record_flush.py --crash [--seconds 30] [--storage mcap sqlite3]
"""
from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
NS_PER_S = 1_000_000_000
SIM_START = "2015-07-07T00:00:00Z"


def executable(package: str, name: str) -> str:
    from ament_index_python.packages import get_package_prefix
    return str(Path(get_package_prefix(package)) / "lib" / package / name)


def sample_messages(count: int) -> list[bytes]:
    """SensorVoltages of 6 sensors as the driver publishes them, serialized."""
    from rclpy.serialization import serialize_message

    from polsun_msgs.msg import SensorChannels, SensorVoltages
    rng = random.Random(1)
    return [serialize_message(SensorVoltages(cycle=k, sensors=[
        SensorChannels(sensor_id=s, u1=rng.uniform(-2, 2), u2=rng.uniform(-2, 2), status=0)
        for s in range(6)])) for k in range(count)]


def writer_throughput(storage: str, max_loss_s: float, messages: list[bytes],
                      directory: Path) -> tuple[float, int]:
    """Messages/s through BagWriter at 1 ms of log time each, and the flushes it made."""
    from polsun_common.bags import BagWriter
    path = directory / f"{storage}-{max_loss_s}-{time.monotonic_ns()}"
    start = time.perf_counter()
    with BagWriter(path, storage, max_loss_s=max_loss_s or None) as writer:
        writer.add_topic("voltages", "polsun_msgs/msg/SensorVoltages")
        for k, data in enumerate(messages):
            writer.write("voltages", k * 1_000_000, data)
    elapsed = time.perf_counter() - start
    return len(messages) / elapsed, writer.flushes


def throughput_table(repeat: int, count: int, losses: list[float]) -> None:
    messages = sample_messages(count)
    print(f"BagWriter, {count} SensorVoltages (6 sensors, {len(messages[0])} bytes), 1 ms of "
          f"log time apart; best of {repeat} rounds; on a shared machine the figures are noisy")
    print()
    print("| storage | --max-loss-s | flushes | messages/s | writer time per second recorded "
          "at 1 kHz | of which flushing |")
    print("|---|---|---|---|---|---|")
    configs = [(storage, loss) for storage in ("mcap", "sqlite3") for loss in losses]
    best: dict[tuple[str, float], tuple[float, int]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        # Rounds over all settings, so a busy moment of the machine hits them alike.
        for _ in range(repeat):
            for config in configs:
                run = writer_throughput(*config, messages, Path(tmp))
                best[config] = max(best.get(config, run), run)
    for storage, loss in configs:
        rate, flushes = best[storage, loss]
        base = best[storage, losses[0]][0]
        label = "0 (no flushing)" if loss == 0 else f"{loss:g}"
        # 1000 messages make a second of the head's recording.
        per_second_ms = 1000 * 1000 / rate
        flushing_ms = per_second_ms - 1000 * 1000 / base
        print(f"| {storage} | {label} | {flushes} | {rate:,.0f} | {per_second_ms:.1f} ms "
              f"| {flushing_ms:.1f} ms |")


@dataclass
class CrashResult:
    storage: str
    max_loss_s: float
    rate_hz: float
    sent: int            # cycles sent from the first recorded one to the kill
    recovered: int
    identical: bool      # every recovered message the subscriber got byte-identical to its copy
    compared: int        # recovered messages the subscriber got (compared byte for byte)
    mismatched: list[int]  # cycles of recovered messages unlike the simulation's (field by field)
    contiguous: bool     # the recovered cycles are one run, no gap
    recover_exit: int
    report: str

    @property
    def lost(self) -> int:
        return self.sent - self.recovered

    @property
    def lost_s(self) -> float:
        return self.lost / self.rate_hz


def crash_params(directory: Path, rate_hz: float, seconds: float) -> Path:
    config = yaml.safe_load((ROOT / "config" / "polsun.yaml").read_text())
    config["/**"]["ros__parameters"].update({
        "source": "sim", "rate_hz": rate_hz, "playback_rate": 1.0, "sim_start_time": SIM_START,
        "sim_duration_s": seconds + 60.0, "cycle_timeout": 0.5 / rate_hz})
    path = directory / "crash.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def simulated_messages(params: Path, cycles: int) -> dict[int, bytes]:
    """The first `cycles` voltages messages of the driver run with `params`, cycle -> bytes.

    The simulation is deterministic (a fixed start time and seed): the driver run here as fast
    as possible publishes, byte for byte, what the live one did; this is what was sent.
    """
    import rclpy
    from rclpy.context import Context

    from polsun_common import cdr
    from polsun_driver.driver_node import DriverNode

    sent: list[bytes] = []
    context = Context()
    rclpy.init(context=context)
    rate = yaml.safe_load(params.read_text())["/**"]["ros__parameters"]["rate_hz"]
    driver = DriverNode(context=context, cli_args=[
        "--ros-args", "--params-file", str(params), "-p", "playback_rate:=0.0",
        "-p", f"sim_duration_s:={(cycles + 10) / rate}"],
        # The listener gets each cycle's values; packed, they are the bytes the driver publishes.
        voltages_listener=lambda voltages: sent.append(cdr.pack_voltages(voltages)))
    try:
        deadline = time.monotonic() + 600.0
        while len(sent) < cycles + 10 and context.ok() and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        driver.close()
        driver.destroy_node()
        rclpy.try_shutdown(context=context)
    return {_cycle(data): data for data in sent[:cycles + 10]}


def stop(*processes: subprocess.Popen) -> None:
    """SIGINT to those still running, and wait for all."""
    for process in processes:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
        process.communicate(timeout=20)


def _cycle(data: bytes) -> int:
    from rclpy.serialization import deserialize_message

    from polsun_msgs.msg import SensorVoltages
    return deserialize_message(data, SensorVoltages).cycle


def crash_run(storage: str, seconds: float = 30.0, max_loss_s: float = 1.0,
              rate_hz: float = 1000.0, directory: Path | None = None) -> CrashResult:
    """Record the simulated head, SIGKILL the recorder after `seconds`, recover, compare."""
    import rclpy
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile

    from polsun_common.bags import BagReader
    from polsun_msgs.msg import SensorVoltages

    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        tmp_path = Path(tmp)
        params = crash_params(tmp_path, rate_hz, seconds)
        bag, recovered_bag = tmp_path / "field", tmp_path / "recovered"
        context = Context()
        rclpy.init(context=context)
        node = Node("record_flush_probe", context=context)
        got: list[bytes] = []
        node.create_subscription(SensorVoltages, "voltages", got.append,
                                 QoSProfile(depth=100000), raw=True)
        # Only to know the last cycle sent before the kill; what was sent is simulated again.
        executor = EventsExecutor(context=context)
        executor.add_node(node)
        quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.PIPE, "text": True}
        recorder = subprocess.Popen([executable("polsun_driver", "record_bag"), str(bag),
                                     "voltages", "--storage", storage, "--max-loss-s",
                                     str(max_loss_s)], **quiet)
        driver = subprocess.Popen([executable("polsun_driver", "driver"), "--ros-args",
                                   "--params-file", str(params)], **quiet)
        try:
            def spin(until: float) -> None:
                while time.monotonic() < until:
                    executor.spin_once(timeout_sec=0.01)

            deadline = time.monotonic() + 60.0
            while not got and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            if not got:
                raise RuntimeError("the driver published nothing within 60 s")
            spin(time.monotonic() + seconds)
            recorder.send_signal(signal.SIGKILL)
            sent_at_kill = len(got)
            recorder.wait(timeout=10)
            spin(time.monotonic() + 0.5)  # what was in flight, for the byte comparison
        finally:
            stop(recorder, driver)
            executor.shutdown()
            node.destroy_node()
            rclpy.try_shutdown(context=context)
        result = subprocess.run([executable("polsun_driver", "recover_bag"), str(bag),
                                 str(recovered_bag)], capture_output=True, text=True,
                                timeout=300)
        with BagReader(recovered_bag) as reader:
            recovered = [data for _, _, _, data in reader.messages(["/voltages"])]
    heard = {_cycle(data): data for data in got}
    cycles = [_cycle(data) for data in recovered]
    # The driver numbers its cycles one by one: the last the subscriber had at the kill tells
    # how many were sent since the first one recorded.
    last_sent = max(_cycle(data) for data in got[:sent_at_kill])
    # Nothing recovered: count from the first cycle the subscriber had, the best estimate.
    first = cycles[0] if cycles else min(heard)
    with tempfile.TemporaryDirectory() as tmp:
        sent = simulated_messages(crash_params(Path(tmp), rate_hz, seconds),
                                  max([*cycles, last_sent]) + 1)
    pairs = list(zip(cycles, recovered, strict=True))
    return CrashResult(
        storage, max_loss_s, rate_hz, last_sent - first + 1, len(recovered),
        all(heard[c] == data for c, data in pairs if c in heard),
        sum(1 for c, _ in pairs if c in heard),
        [c for c, data in pairs if not _same_message(sent.get(c), data)],
        cycles == list(range(first, first + len(cycles))),
        result.returncode, result.stdout.strip() + result.stderr.strip())


def _same_message(simulated: bytes | None, received: bytes) -> bool:
    """Field for field: rclpy leaves CDR's alignment gaps uninitialized, so two serializations
    of one message differ in those bytes (the recorder keeps the wire's bytes unchanged)."""
    from rclpy.serialization import deserialize_message

    from polsun_msgs.msg import SensorVoltages
    return simulated is not None and (deserialize_message(simulated, SensorVoltages)
                                      == deserialize_message(received, SensorVoltages))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--crash", action="store_true", help="the SIGKILL run (see above)")
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--max-loss-s", type=float, default=1.0)
    parser.add_argument("--storage", nargs="+", default=["mcap", "sqlite3"])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--messages", type=int, default=30000)
    args = parser.parse_args()
    if not args.crash:
        throughput_table(args.repeat, args.messages, [0.0, 1.0, 0.1, 0.01])
        return 0
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(120, 200)))
    print(f"record_bag SIGKILLed after {args.seconds:g} s of 6 sensors at {args.rate:g} Hz, "
          f"--max-loss-s {args.max_loss_s:g}, then recover_bag")
    print()
    print("| storage | sent | recovered | lost (cycles) | lost (s) | bound (s) | "
          "byte-identical to the subscriber's copy | equal to the simulation | no gap |")
    print("|---|---|---|---|---|---|---|---|---|")
    for storage in args.storage:
        r = crash_run(storage, args.seconds, args.max_loss_s, args.rate)
        bound = f"{r.max_loss_s:g}" if r.max_loss_s else "none (no flushing)"
        print(f"| {storage} | {r.sent} | {r.recovered} | {r.lost} | {r.lost_s:.3f} | {bound} | "
              f"{'all' if r.identical else 'NO'} {r.compared} | "
              f"{'NO' if r.mismatched else 'all'} | {'yes' if r.contiguous else 'NO'} |",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
