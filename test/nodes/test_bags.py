"""Bags through rosbags: types, process_bag, play_bag + the live estimator, record_bag."""
from __future__ import annotations

import array
import io
import json
import math
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from ament_index_python.packages import get_package_prefix, get_package_share_directory
from conftest import load_script, spin_until
from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader
from std_msgs.msg import Header

from polsun_common import cdr
from polsun_common.bags import BagReader, BagWriter, typestore
from polsun_common.stamps import nanoseconds
from polsun_core.head import HeadGeometry
from polsun_core.pipeline import SunEstimator
from polsun_estimator.estimator_node import EstimatorNode
from polsun_estimator.estimator_parameters import estimator_config
from polsun_estimator.process_bag import load_parameters, process_bag, terminal_progress
from polsun_msgs.msg import PolarizationArray, SensorChannels, SensorVoltages, SunEstimate

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "polsun.yaml"
bench = load_script("bench/process_bag_throughput.py")

CYCLES = 120
# Sensors 1-5 drop out for two seconds: only the zenith sensor is left (INSUFFICIENT).
DROPOUT = tuple((sid, 4.0, 6.0) for sid in range(1, 6))
OUTPUT_TYPES = {"/polarization": PolarizationArray, "/sun_estimate": SunEstimate,
                "/sun_vector": Vector3Stamped}


def executable(package: str, name: str) -> str:
    return str(Path(get_package_prefix(package)) / "lib" / package / name)


@pytest.fixture(scope="module")
def sim_batch():
    return bench.simulate(CYCLES, dropout=DROPOUT)


@pytest.fixture(scope="module")
def parameters():
    return load_parameters([str(CONFIG)], [])


@pytest.fixture
def voltages_bag(tmp_path, sim_batch):
    path = tmp_path / "field"
    return path, bench.write_simulated_bag(path, sim_batch)


def read_outputs(path: Path) -> dict[str, list]:
    """Deserialized messages of each output topic, with their log times."""
    with BagReader(path) as reader:
        got: dict[str, list] = {topic: [] for topic in OUTPUT_TYPES}
        for topic, _, log_time, data in reader.messages(OUTPUT_TYPES):
            got[topic].append((log_time, deserialize_message(data, OUTPUT_TYPES[topic])))
    return got


def flatten(value, path: str = "") -> list[tuple[str, object]]:
    """A message as (field path, leaf value) pairs (compared field by field, not as bytes:
    rmw leaves CDR padding bytes uninitialised)."""
    if hasattr(value, "get_fields_and_field_types"):
        return [leaf for name in value.get_fields_and_field_types()
                for leaf in flatten(getattr(value, name), f"{path}.{name}")]
    if isinstance(value, (list, tuple, np.ndarray, array.array)):
        return [leaf for i, v in enumerate(value) for leaf in flatten(v, f"{path}[{i}]")]
    return [(path, value)]


def assert_same_message(got, expected) -> None:
    """Equal but for the last bits of floats: the per-cycle (plain-float) and the batch (numpy)
    kernels round differently, and Gauss-Newton stops 1e-5 rad short of the minimum, where the
    χ² still moves with the iterate at first order (seen: 1.2e-12 relative); every discrete
    field (status, used, stamps) is exact."""
    pairs = list(zip(flatten(got), flatten(expected), strict=True))
    for (path, a), (other, b) in pairs:
        assert path == other
        if isinstance(a, float) and not (math.isnan(a) and math.isnan(b)):
            assert math.isclose(a, b, rel_tol=1e-10, abs_tol=1e-14), (path, a, b)
        elif not isinstance(a, float):
            assert a == b, (path, a, b)


def assert_sky_batch_follows_per_cycle(got: dict[str, list], expected: dict[str, list]) -> None:
    """The sky fit's batch against its per-cycle path, which the live node runs. The batch fits
    many cycles at once, each at δ's state the cycles before it leave, in passes over them until
    each was fitted within NEUTRAL_POINT_TOLERANCE of that state and from where the per-cycle
    fit starts: every discrete field (status, used, stamps) is exact, the measurements' floats to
    the last bits, and what Gauss-Newton's stop (1e-5 rad) and that tolerance leave: the suns
    within a thousandth of their 1σ (seen: 1e-4; of two sensors, a hundredth), the covariance
    within 1e-4 of its trace (seen: 1.3e-5), the χ² within 0.005 (seen: 4e-4)."""
    for topic in OUTPUT_TYPES:
        assert [t for t, _ in got[topic]] == [t for t, _ in expected[topic]]
        for (_, a), (_, b) in zip(got[topic], expected[topic]):
            for (path, x), (other, y) in zip(flatten(a), flatten(b), strict=True):
                assert path == other
                if not isinstance(x, float):
                    assert x == y, (topic, path, x, y)
                elif topic == "/polarization" and not (math.isnan(x) and math.isnan(y)):
                    assert math.isclose(x, y, rel_tol=1e-10, abs_tol=1e-14), (path, x, y)
    pairs = [(a, b) for (_, a), (_, b) in zip(got["/sun_estimate"], expected["/sun_estimate"])
             if b.status == SunEstimate.STATUS_OK]
    assert len(pairs) >= 100
    for cycle, (a, b) in enumerate(pairs):
        sigma = math.sqrt(b.covariance[0] + b.covariance[4] + b.covariance[8])
        # Two sensors have nothing to spare: δ's error can be most of their 1σ, so the
        # tolerance's 1 % of δ's share (NEUTRAL_POINT_TOLERANCE) is a percent of their 1σ.
        two = len(b.sensors_used) <= 2
        loose = 10.0 if two else 1.0
        assert np.linalg.norm(direction(a) - direction(b)) < loose * sigma / 1000, cycle
        np.testing.assert_allclose(a.covariance, b.covariance, rtol=0, atol=loose * 1e-4 * sigma**2)
        assert abs(a.chi2 - b.chi2) < (max(0.005, 1e-3 * b.chi2) if two else 0.005), (cycle, a.chi2, b.chi2)


def direction(msg: SunEstimate) -> np.ndarray:
    return np.array([msg.direction.x, msg.direction.y, msg.direction.z])


def one_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


# -- types and metadata ---------------------------------------------------------------------
def test_typestore_types_come_from_the_installed_definitions():
    share = Path(get_package_share_directory("polsun_msgs")) / "msg"
    store = typestore()
    for path in sorted(share.glob("*.msg")):
        name = f"polsun_msgs/msg/{path.stem}"
        hashes = json.loads(path.with_suffix(".json").read_text())["type_hashes"]
        expected = next(h["hash_string"] for h in hashes if h["type_name"] == name)
        assert store.hash_rihs01(name) == expected  # rosidl's hash of the same .msg


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_written_bags_follow_rosbag2_jazzy_and_carry_definitions(tmp_path, voltages_bag,
                                                                 parameters, storage):
    out = tmp_path / "out"
    process_bag(voltages_bag[0], out, *parameters, storage=storage)
    info = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == storage
    topics = {t["topic_metadata"]["name"]: t["topic_metadata"]
              for t in info["topics_with_message_count"]}
    assert set(topics) == set(OUTPUT_TYPES)
    store = typestore()
    for topic in topics.values():
        assert topic["type_description_hash"] == store.hash_rihs01(topic["type"])
        assert topic["offered_qos_profiles"][0]["reliability"] == "reliable"
    with Reader(out) as reader:
        definitions = {c.topic: c.msgdef.data for c in reader.connections}
    # The schema records (mcap) or message_definitions table (sqlite3) hold the full text.
    assert "float64 chi2" in definitions["/sun_estimate"]
    assert "MSG: std_msgs/Header" in definitions["/sun_estimate"]
    assert "bool used" in definitions["/polarization"]


# -- process_bag ----------------------------------------------------------------------------
@pytest.mark.parametrize("sky", ["", "berry"])
def test_batch_and_per_cycle_paths_write_the_same_messages(tmp_path, voltages_bag, parameters, sky):
    batch, single = tmp_path / "batch", tmp_path / "single"
    head, values = parameters
    values = {**values, "fit_sky_model": sky}
    summary = process_bag(voltages_bag[0], batch, head, values)
    process_bag(voltages_bag[0], single, head, values, per_cycle=True)
    assert summary.cycles == CYCLES
    assert summary.statuses["ok"] > 0 and summary.statuses["insufficient"] > 0
    got, expected = read_outputs(batch), read_outputs(single)
    if sky:
        assert_sky_batch_follows_per_cycle(got, expected)
        return
    for topic in OUTPUT_TYPES:
        assert [t for t, _ in got[topic]] == [t for t, _ in expected[topic]]
        for (_, a), (_, b) in zip(got[topic], expected[topic]):
            assert_same_message(a, b)


def test_several_bags_in_parallel_equal_one_at_a_time(tmp_path, sim_batch, parameters):
    inputs = []
    for k, count in enumerate((300, 700, 500)):
        inputs.append(tmp_path / f"day{k}")
        bench.write_simulated_bag(inputs[-1], bench.repeated(sim_batch, count))
    out = tmp_path / "out"
    result = subprocess.run([executable("polsun_estimator", "process_bag"), *map(str, inputs),
                             str(out), "--params-file", str(CONFIG), "--jobs", "2"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stderr == "" and len(result.stdout.splitlines()) == 3  # quiet off a terminal
    for source, count in zip(inputs, (300, 700, 500)):
        assert f"{source} -> {out / source.name}: {count} of {count} cycles" in result.stdout
        alone = tmp_path / f"{source.name}_alone"
        process_bag(source, alone, *parameters)
        # The batch path's CDR is deterministic (zero padding): the bags hold the same bytes.
        with BagReader(out / source.name) as got, BagReader(alone) as expected:
            assert list(got.messages(OUTPUT_TYPES)) == list(expected.messages(OUTPUT_TYPES))


def test_the_benchmarks_fast_input_is_the_recorded_one(tmp_path, sim_batch):
    slow, fast = tmp_path / "slow", tmp_path / "fast"
    bench.write_simulated_bag(slow, bench.repeated(sim_batch, 250))
    bench.write_bag_fast(fast, sim_batch, 250, block=100)
    with BagReader(slow) as a, BagReader(fast) as b:
        pairs = list(zip(a.messages(["/voltages"]), b.messages(["/voltages"]), strict=True))
    assert len(pairs) == 250
    for (_, _, time_a, data_a), (_, _, time_b, data_b) in pairs:
        assert time_a == time_b
        a, b = (deserialize_message(d, SensorVoltages) for d in (data_a, data_b))
        # NaN (missing sensors) equal NaN; every other value exactly equal.
        assert [(p, "nan" if v != v else v) for p, v in flatten(a)] == \
               [(p, "nan" if v != v else v) for p, v in flatten(b)]


@pytest.mark.parametrize("sky", ["", "berry"])
def test_sensor_sets_that_change_within_a_bag(tmp_path, sim_batch, parameters, sky):
    """Cycles with sensors missing, reordered or unknown to the head go through the batch path
    as through the per-cycle one (the live node's mapping)."""
    source = tmp_path / "mixed"
    rng = np.random.default_rng(5)
    with BagWriter(source) as writer:
        writer.add_topic("/voltages", "polsun_msgs/msg/SensorVoltages")
        for k in range(600):
            ids = [int(i) for i in rng.permutation(len(sim_batch.sensor_ids))[:rng.integers(0, 7)]]
            c = k % len(sim_batch.time)
            sensors = [SensorChannels(sensor_id=sim_batch.sensor_ids[i], u1=float(sim_batch.u1[c, i]),
                                      u2=float(sim_batch.u2[c, i]),
                                      status=int(sim_batch.status[c, i])) for i in ids]
            if k % 5 == 0:
                sensors.append(SensorChannels(sensor_id=999, u1=0.1, u2=0.2))
            header = Header(frame_id="" if k % 7 == 0 else "other_frame")
            header.stamp.sec = k
            writer.write("/voltages", k, serialize_message(SensorVoltages(
                header=header, cycle=k, sensors=sensors)))
    batch, single = tmp_path / "batch", tmp_path / "single"
    head, values = parameters
    values = {**values, "fit_sky_model": sky}
    process_bag(source, batch, head, values)
    process_bag(source, single, head, values, per_cycle=True)
    got, expected = read_outputs(batch), read_outputs(single)
    assert len(got["/sun_estimate"]) == 600 and len(got["/sun_vector"]) > 100
    assert {m.header.frame_id for _, m in got["/sun_estimate"]} == {"polsun_head", "other_frame"}
    if sky:
        assert_sky_batch_follows_per_cycle(got, expected)
        return
    for topic in OUTPUT_TYPES:
        assert [t for t, _ in got[topic]] == [t for t, _ in expected[topic]]
        for (_, a), (_, b) in zip(got[topic], expected[topic]):
            assert_same_message(a, b)


def test_window_with_orientation_runs_cycle_by_cycle_as_the_node(tmp_path, sim_batch, parameters):
    source = tmp_path / "with_orientation"
    bench.write_simulated_bag(source, sim_batch, orientation=True)
    head, values = parameters
    values = {**values, "window_cycles": 3}
    process_bag(source, tmp_path / "out", head, values)
    estimates = [m for _, m in read_outputs(tmp_path / "out")["/sun_estimate"]]

    geometry = HeadGeometry.from_degrees(head["sensor_ids"], head["mount_azimuth_deg"],
                                         head["mount_elevation_deg"], head["unit_angle_deg"])
    estimator = SunEstimator(geometry, estimator_config(values))
    for k, msg in enumerate(estimates):
        expected = estimator.estimate(sim_batch.sensor_ids, sim_batch.u1[k], sim_batch.u2[k],
                                      sim_batch.status[k], sim_batch.attitude[k])
        assert msg.status == expected.status
        np.testing.assert_allclose(direction(msg), expected.direction, rtol=0, atol=1e-12)
    assert len(estimates) == CYCLES


def test_corrupt_input_names_the_file_and_keeps_what_was_processed(tmp_path, sim_batch):
    # Two 1 MiB mcap chunks; the second is damaged.
    source = tmp_path / "damaged"
    bench.write_simulated_bag(source, bench.repeated(sim_batch, 8000))
    data = source / "damaged.mcap"
    raw = bytearray(data.read_bytes())
    raw[int(0.8 * len(raw)):int(0.8 * len(raw)) + 20000] = b"\xa5" * 20000
    data.write_bytes(bytes(raw))
    out = tmp_path / "out"
    result = subprocess.run([executable("polsun_estimator", "process_bag"), str(source),
                             str(out), "--params-file", str(CONFIG)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 1
    line = one_line(result.stderr)
    assert str(source) in line and str(out) in line
    processed = int(re.search(r"processed (\d+) of 8000 cycles", line).group(1))
    assert 0 < processed < 8000
    assert len(read_outputs(out)["/sun_estimate"]) == processed


def test_truncated_input_is_one_clear_line(tmp_path, voltages_bag):
    data = voltages_bag[0] / "field.mcap"
    data.write_bytes(data.read_bytes()[:-100])
    result = subprocess.run([executable("polsun_estimator", "process_bag"),
                             str(voltages_bag[0]), str(tmp_path / "out"), "--params-file",
                             str(CONFIG)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 1
    assert str(voltages_bag[0]) in one_line(result.stderr)


def test_missing_head_parameters_stop_with_exit_2(tmp_path, voltages_bag):
    result = subprocess.run([executable("polsun_estimator", "process_bag"),
                             str(voltages_bag[0]), str(tmp_path / "out")],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "sensor_ids" in one_line(result.stderr)
    assert not (tmp_path / "out").exists()


def test_progress_only_on_a_terminal():
    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    assert terminal_progress(io.StringIO()) is None
    stream = Terminal()
    times = iter([100.0, 102.0, 102.05, 104.0])
    show = terminal_progress(stream, lambda: next(times))
    show(1000, 4000)
    assert stream.getvalue() == "\rprocess_bag: 1000/4000 cycles ( 25.0 %), 500 cycles/s, ETA 0:00:06"
    show(1010, 4000)  # within 0.1 s of the last line: not redrawn
    show(4000, 4000)
    assert stream.getvalue().endswith("\rprocess_bag: 4000/4000 cycles (100.0 %), 1,000 cycles/s, "
                                      "ETA 0:00:00")


# -- live versus offline --------------------------------------------------------------------
def test_replayed_live_estimator_and_process_bag_agree(tmp_path, voltages_bag, parameters,
                                                       ros_context, executor):
    bag, stamps = voltages_bag
    # The per-cycle path is the live node's to the last bit; the batch follows it (above).
    process_bag(bag, tmp_path / "offline", *parameters, per_cycle=True)
    offline = read_outputs(tmp_path / "offline")

    estimator = EstimatorNode(context=ros_context, cli_args=[
        "--ros-args", "--params-file", str(CONFIG), "-p", "use_sim_time:=true"])
    probe = Node("bags_probe", context=ros_context)
    live: dict[str, list] = {topic: [] for topic in OUTPUT_TYPES}
    for topic, msg_type in OUTPUT_TYPES.items():
        probe.create_subscription(msg_type, topic, live[topic].append, QoSProfile(depth=1000))
    executor.add_node(estimator)
    executor.add_node(probe)
    player = subprocess.Popen(
        [executable("polsun_driver", "play_bag"), str(bag), "--rate", "5",
         "--wait-for-subscribers", "1", "--delay", "1.0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        expected = {topic: len(messages) for topic, messages in offline.items()}

        def missing() -> list[int]:
            return sorted(set(stamps) - {nanoseconds(m.header.stamp) for m in live["/sun_estimate"]})

        assert spin_until(executor, lambda: {t: len(m) for t, m in live.items()} == expected,
                          40.0), (f"{ {t: len(m) for t, m in live.items()} } != {expected}; missing "
                                  f"{missing()}")
        # /clock came from the bag's log times: the node's sim time is the last one.
        assert spin_until(executor, lambda: estimator.get_clock().now().nanoseconds == stamps[-1])
        assert player.wait(timeout=15) == 0
    finally:
        player.kill()
        player.communicate()
        estimator.destroy_node()
        probe.destroy_node()

    assert [nanoseconds(m.header.stamp) for m in live["/sun_estimate"]] == stamps
    assert [t for t, _ in offline["/sun_estimate"]] == stamps  # log time = the input's
    for got, (_, expected) in zip(live["/sun_estimate"], offline["/sun_estimate"]):
        assert got.header == expected.header and got.status == expected.status
        np.testing.assert_allclose(direction(got), direction(expected), rtol=0, atol=1e-12)
    assert {m.status for m in live["/sun_estimate"]} >= {SunEstimate.STATUS_OK,
                                                         SunEstimate.STATUS_INSUFFICIENT}
    assert [m.header for m in live["/sun_vector"]] == [m.header for _, m in offline["/sun_vector"]]
    assert [m.header for m in live["/polarization"]] == \
        [m.header for _, m in offline["/polarization"]]
    # What a cycle did not estimate goes out as not reported (REP-145), never as NaN.
    insufficient = [m for m in live["/sun_estimate"] if m.status == SunEstimate.STATUS_INSUFFICIENT]
    assert insufficient and all(
        (m.direction.x, m.direction.y, m.direction.z) == (0.0, 0.0, 0.0) and m.covariance[0] == -1.0
        and m.azimuth_stddev == -1.0 for m in insufficient)
    assert all(math.isfinite(v) for _, v in flatten(list(live.values())) if isinstance(v, float))


# -- record_bag -----------------------------------------------------------------------------
def test_recording_stopped_by_sigint_holds_every_message(tmp_path, ros_context, executor):
    count = 25
    out = tmp_path / "recording"
    recorder = subprocess.Popen([executable("polsun_driver", "record_bag"), str(out), "voltages"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    node = Node("bags_publisher", context=ros_context)
    executor.add_node(node)
    try:
        publisher = node.create_publisher(SensorVoltages, "voltages", QoSProfile(depth=count))
        assert spin_until(executor, lambda: publisher.get_subscription_count() > 0, 20.0)
        # 6 sensors and the head's frame_id: 181 bytes, which Fast DDS pads to 184 on the way.
        for cycle in range(count):
            publisher.publish(SensorVoltages(
                header=Header(frame_id="polsun_head"), cycle=cycle,
                sensors=[SensorChannels(sensor_id=i, u1=0.1 * i, u2=-0.1 * i) for i in range(6)]))
        # Reliable on localhost: delivered within milliseconds; leave the recorder a margin.
        assert publisher.wait_for_all_acked()
        time.sleep(0.5)
        recorder.send_signal(signal.SIGINT)
        stdout, stderr = recorder.communicate(timeout=20)
    finally:
        recorder.kill()
        node.destroy_node()
    assert recorder.returncode == 0 and "Traceback" not in stderr, stderr
    assert f"{count} messages" in stdout
    with BagReader(out) as reader:
        recorded = [data for _, _, _, data in reader.messages(["/voltages"])]
    cycles = [deserialize_message(data, SensorVoltages).cycle for data in recorded]
    assert cycles == list(range(count))
    # What process_bag reads: the recorded bytes, padding and all.
    batch = cdr.decode_voltages(recorded)
    assert batch.cycle.tolist() == cycles and batch.frame_ids == ("polsun_head",)
    assert batch.u1[:, 1:].tolist() == [[0.1 * i for i in range(1, 6)]] * count
