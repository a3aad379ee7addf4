"""Every subscription of every node fuzzed: thousands of hostile messages (seeded), interleaved
with valid ones. The node stays up, answers the valid ones exactly as a run without the hostile
ones does, and publishes no number that is not finite. The same messages inside a bag for
process_bag."""
from __future__ import annotations

import math

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Quaternion, QuaternionStamped, Vector3, Vector3Stamped
from harness import Harness, non_finite
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Imu, NavSatFix, NavSatStatus
from std_msgs.msg import Header
from test_estimator_node import CONFIG, HEAD, voltages_for
from test_heading_node import SEED_SITE, estimate_msg, truth_sun

from polsun_common.bags import BagReader, BagWriter
from polsun_core import geometry
from polsun_core.geometry import quaternion_from_matrix, rotation_from_ypr
from polsun_estimator.estimator_node import EstimatorNode
from polsun_estimator.heading_node import HeadingNode
from polsun_estimator.monitor_node import MonitorNode
from polsun_estimator.process_bag import load_parameters, process_bag
from polsun_msgs.msg import SensorChannels, SensorVoltages, SunEstimate

HOSTILE = 2000
VALID = 60
START = 1436225718  # 2015-07-06T23:35:18Z, the seed's morning
BAD_FLOATS = (math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0)
SUN = geometry.from_azimuth_elevation(0.4, 0.7)  # in ENU: seen from the moving head


def stamp(k: int) -> Time:
    return Time(sec=START + k // 10, nanosec=(k % 10) * 100_000_000)


def interleave(rng: np.random.Generator, valid: list, hostile: list) -> list[tuple[bool, object]]:
    """The valid messages in their order, each hostile one at a random place among them."""
    slots = np.sort(rng.integers(0, len(valid) + 1, len(hostile)))
    out: list[tuple[bool, object]] = []
    h = 0
    for k, msg in enumerate(valid):
        while h < len(hostile) and slots[h] <= k:
            out.append((False, hostile[h]))
            h += 1
        out.append((True, msg))
    out += [(False, m) for m in hostile[h:]]
    return out


def run(make, feeds: list[tuple[str, object]], listen: bool = False) -> Harness:
    node = make()
    harness = Harness(node)
    if listen:  # build the outputs only made for a subscriber (polarization, markers)
        for name in ("_polarization_listeners", "_markers_listeners"):
            if hasattr(node, name):
                getattr(node, name).count = 1
    try:
        for topic, msg in feeds:
            harness.feed(topic, msg)
    finally:
        node.destroy_node()
    return harness


def answered(harness: Harness, topic: str) -> list[bytes]:
    """What the node published on the topic for cycles it could estimate: a message that holds
    no measurement is a cycle of the head too, answered INSUFFICIENT (and, like every cycle,
    with its polarization, published right after its sun_estimate)."""
    published = harness.published[topic]
    if topic in ("sun_estimate", "polarization"):
        statuses = [m.status for m in harness.published["sun_estimate"]]
        published = [m for m, status in zip(published, statuses) if status != SunEstimate.STATUS_INSUFFICIENT]
    return [serialize_message(m) for m in published]


def assert_answers_as_the_control(make, valid_feeds, hostile_feeds, rng, outputs: list[str]):
    control = run(make, valid_feeds, listen=True)
    fuzzed = run(make, [m for _, m in interleave(rng, valid_feeds, hostile_feeds)], listen=True)
    for topic in outputs:
        assert control.published[topic], topic  # the control run answers
        assert answered(fuzzed, topic) == answered(control, topic), topic
    for topic, messages in fuzzed.published.items():
        assert not non_finite(messages), topic
    return fuzzed


def random_sun(rng: np.random.Generator) -> np.ndarray:
    return geometry.from_azimuth_elevation(rng.uniform(-math.pi, math.pi), rng.uniform(0.3, 1.3))


def voltages(k: int, sun: np.ndarray) -> SensorVoltages:
    msg = voltages_for(sun)
    msg.header.stamp = stamp(k)
    return msg


def hostile_voltages(rng: np.random.Generator, good: bytes, kinds: tuple[int, ...] = tuple(range(6))
                     ) -> list[bytes]:
    """Bytes that are no SensorVoltages (random, cut short, grown, of another encapsulation) and
    SensorVoltages that hold no measurement (NaN, infinite and huge voltages, only ids the head
    does not have, no sensors)."""
    ids = HEAD["sensor_ids"]
    out: list[bytes] = []
    for k in range(HOSTILE):
        kind = kinds[k % len(kinds)]
        if kind == 0:
            out.append(rng.bytes(int(rng.integers(0, 400))))
        elif kind == 1:
            out.append(good[: int(rng.integers(0, len(good) - 4))])
        elif kind == 2:
            data = bytearray(good)
            if k % 2:
                data[int(rng.integers(0, 4))] ^= int(rng.integers(1, 256))
            else:
                data += rng.bytes(int(rng.integers(4, 64)))
            out.append(bytes(data))
        else:
            bad = BAD_FLOATS[:-1] if kind == 3 else (math.nan,)
            sensors = [SensorChannels(sensor_id=int(i), u1=float(rng.choice(bad)), u2=float(rng.choice(bad)),
                                      status=int(rng.integers(0, 4))) for i in ids]
            if kind == 4:  # ids the head does not have
                sensors = [SensorChannels(sensor_id=int(100 + i), u1=0.1, u2=-0.1) for i in ids]
            if kind == 5:
                sensors = []
            out.append(serialize_message(SensorVoltages(
                header=Header(stamp=stamp(int(rng.integers(0, VALID))), frame_id="polsun_head"),
                sensors=sensors)))
    return out


def estimator(*params: str):
    return lambda: EstimatorNode(context=pytest.context, cli_args=[
        "--ros-args", "--params-file", str(CONFIG), *(a for p in params for a in ("-p", p))])


@pytest.fixture(autouse=True)
def context(ros_context):
    pytest.context = ros_context  # the node factories' context
    yield
    del pytest.context


def test_voltages(ros_context):
    rng = np.random.default_rng(1)
    valid = [("voltages", serialize_message(voltages(k, random_sun(rng)))) for k in range(VALID)]
    hostile = [("voltages", m) for m in hostile_voltages(rng, valid[0][1])]
    fuzzed = assert_answers_as_the_control(estimator(), valid, hostile, rng,
                                           ["sun_estimate", "sun_vector", "polarization"])
    assert fuzzed.node._inputs.rejected.total() >= HOSTILE // 3


def orientation(k: int, q: tuple[float, float, float, float], at: Time | None = None) -> QuaternionStamped:
    return QuaternionStamped(header=Header(stamp=at or stamp(k), frame_id="enu"),
                             quaternion=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def hostile_quaternions(rng: np.random.Generator) -> list[tuple[float, float, float, float]]:
    out = []
    for _ in range(HOSTILE):
        q = rng.normal(size=4)
        q = q / np.linalg.norm(q) * rng.choice([0.0, 0.5, 1.5, 1e154])
        q[rng.integers(0, 4)] = rng.choice(BAD_FLOATS) if rng.random() < 0.5 else q[0]
        if abs(math.hypot(*q) - 1.0) < 0.1:
            q[0] = math.nan
        out.append(tuple(float(c) for c in q))
    return out


def test_head_orientation(ros_context):
    rng = np.random.default_rng(2)
    valid = []
    for k in range(VALID):
        r = rotation_from_ypr(0.05 * k, 0.02 * math.sin(k), 0.01)
        q = tuple(float(c) for c in quaternion_from_matrix(r))
        valid += [("head_orientation", orientation(k, q)),
                  ("voltages", serialize_message(voltages(k, r.T @ SUN)))]
    hostile = [("head_orientation", orientation(int(rng.integers(0, VALID)), q))
               for q in hostile_quaternions(rng)]
    # stamps the node must not take: none, and far ahead of its clock
    hostile += [("head_orientation", orientation(0, (0.0, 0.0, 0.0, 1.0), at))
                for at in (Time(), Time(sec=4_000_000_000))]
    fuzzed = assert_answers_as_the_control(estimator("window_cycles:=5"), valid, hostile, rng,
                                           ["sun_estimate", "sun_vector", "polarization"])
    reasons = {k.split(".")[1] for k in fuzzed.node._inputs.rejected}
    assert {"quaternion_not_finite", "quaternion_not_unit", "stamp_zero", "stamp_in_future"} <= reasons


SITE = SEED_SITE
HEADING_AT = 1436238000  # 2015-07-07T03:00:00Z, the sun 63° up at the seed's site


def heading_node(**params):
    values = {"latitude_deg": SITE[0], "longitude_deg": SITE[1], "altitude_m": SITE[2], **params}
    return lambda: HeadingNode(context=pytest.context, parameter_overrides=[
        Parameter(k, value=v) for k, v in values.items()])


def estimate_at(k: int, yaw: float, pitch: float = 0.0, roll: float = 0.0) -> SunEstimate:
    at = Time(sec=HEADING_AT + k)
    return estimate_msg(truth_sun(SITE, at, yaw, pitch, roll), at)


def hostile_estimates(rng: np.random.Generator) -> list[SunEstimate]:
    out = []
    for k in range(HOSTILE):
        msg = estimate_at(int(rng.integers(0, VALID)), float(rng.uniform(-3, 3)))
        kind = k % 5
        if kind == 0:
            setattr(msg.direction, "xyz"[k % 3], float(rng.choice(BAD_FLOATS)))
        elif kind == 1:
            msg.direction = Vector3(x=float(rng.normal()), y=float(rng.normal()), z=2.0)
        elif kind == 2:
            cov = rng.normal(size=(3, 3))
            msg.covariance = [float(rng.choice(BAD_FLOATS)) if rng.random() < 0.3 else float(c)
                              for c in (cov if rng.random() < 0.5 else -cov @ cov.T).ravel()]
        elif kind == 3:
            msg.header.stamp = Time() if rng.random() < 0.5 else Time(sec=4_000_000_000)
        else:  # the estimator's own statuses that are no sun to take a heading from
            msg.status = int(rng.choice([SunEstimate.STATUS_DEGENERATE, SunEstimate.STATUS_INSUFFICIENT,
                                         SunEstimate.STATUS_AMBIGUOUS, 250]))
        out.append(msg)
    return out


def test_sun_estimate(ros_context):
    rng = np.random.default_rng(3)
    valid = [("sun_estimate", estimate_at(k, 0.1 * k)) for k in range(VALID)]
    hostile = [("sun_estimate", m) for m in hostile_estimates(rng)]
    assert_answers_as_the_control(heading_node(), valid, hostile, rng, ["heading"])


def imu_at(k: int, yaw: float, pitch: float, roll: float, covariance=None, ns: int = 0) -> Imu:
    x, y, z, w = (float(c) for c in quaternion_from_matrix(rotation_from_ypr(yaw + 2.0, pitch, roll)))
    cov = np.diag([1e-6, 1e-6, 1.0]) if covariance is None else covariance
    at = Time(sec=HEADING_AT + k - (ns < 0), nanosec=ns % 1_000_000_000)
    return Imu(header=Header(stamp=at, frame_id="polsun_head"),
               orientation=Quaternion(x=x, y=y, z=z, w=w),
               orientation_covariance=[float(c) for c in np.asarray(cov).ravel()])


def test_imu(ros_context):
    rng = np.random.default_rng(4)
    valid = []
    for k in range(VALID):
        yaw, pitch, roll = 0.1 * k, 0.05 * math.sin(k), 0.03 * math.cos(k)
        # the estimate's stamp bracketed by two of the imu's samples 20 ms apart
        valid += [("imu", imu_at(k, yaw, pitch, roll, ns=-10_000_000)),
                  ("sun_estimate", estimate_at(k, yaw, pitch, roll)),
                  ("imu", imu_at(k, yaw, pitch, roll, ns=10_000_000))]
    hostile = []
    for k, q in enumerate(hostile_quaternions(rng)):
        if k % 2:
            msg = imu_at(int(rng.integers(0, VALID)), 0.0, 0.0, 0.0)
            msg.orientation = Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])
        else:
            cov = rng.normal(size=(3, 3))
            cov = -cov @ cov.T if k % 4 else cov  # not PSD, or not symmetric
            if k % 8 == 0:
                cov[1, 1] = rng.choice(BAD_FLOATS[:3])
            msg = imu_at(int(rng.integers(0, VALID)), 0.0, 0.0, 0.0, cov)
        hostile.append(("imu", msg))
    assert_answers_as_the_control(heading_node(use_imu_tilt=True), valid, hostile, rng, ["heading"])


def fix_at(k: int, latitude: float, longitude: float, altitude: float,
           status: int = NavSatStatus.STATUS_FIX) -> NavSatFix:
    return NavSatFix(header=Header(stamp=Time(sec=HEADING_AT + k)), status=NavSatStatus(status=status),
                     latitude=latitude, longitude=longitude, altitude=altitude)


def test_fix(ros_context):
    rng = np.random.default_rng(5)
    valid = []
    for k in range(VALID):
        valid += [("fix", fix_at(k, SITE[0] + 1e-5 * k, SITE[1], SITE[2])),
                  ("sun_estimate", estimate_at(k, 0.1 * k))]
    hostile = []
    for k in range(HOSTILE):
        latitude, longitude, altitude = SITE
        kind = k % 4
        if kind == 0:
            latitude = float(rng.choice([*BAD_FLOATS[:5], 90.5, -91.0]))
        elif kind == 1:
            longitude = float(rng.choice([*BAD_FLOATS[:5], 180.1, -200.0]))
        elif kind == 2:
            altitude = float(rng.choice([math.inf, -math.inf, 1e308, -5000.0]))
        hostile.append(("fix", fix_at(k, latitude, longitude, altitude,
                                      NavSatStatus.STATUS_NO_FIX if kind == 3 else NavSatStatus.STATUS_FIX)))
    assert_answers_as_the_control(heading_node(), valid, hostile, rng, ["heading"])


def test_monitor(ros_context, capsys):
    rng = np.random.default_rng(6)
    valid = []
    for k in range(VALID):
        sun = random_sun(rng)
        at = stamp(k)
        valid += [("sun_estimate", estimate_msg(sun, at)),
                  ("sun_vector_truth", Vector3Stamped(header=Header(stamp=at), vector=Vector3(
                      x=float(sun[0]), y=float(sun[1]), z=float(sun[2]))))]
    hostile = []
    for k, msg in enumerate(hostile_estimates(rng)):
        if k % 5 < 3:  # an OK estimate whose direction or covariance is broken
            msg.header.stamp = stamp(int(rng.integers(0, VALID)))
            hostile.append(("sun_estimate", msg))
        else:
            v = rng.normal(size=3) * rng.choice([0.0, 2.0, math.nan])
            hostile.append(("sun_vector_truth", Vector3Stamped(header=Header(stamp=stamp(k % VALID)),
                                                               vector=Vector3(x=v[0], y=v[1], z=v[2]))))

    def scored(feeds) -> tuple[int, float, float]:
        node = MonitorNode(context=ros_context)
        harness = Harness(node)
        try:
            for topic, msg in feeds:
                harness.feed(topic, msg)
            return node._paired, node._sum_error2, node._sum_nees
        finally:
            node.destroy_node()

    control = scored(valid)
    assert control[0] == VALID and all(math.isfinite(v) for v in control)
    assert scored([m for _, m in interleave(rng, valid, hostile)]) == control


@pytest.mark.parametrize("fit_sky_model", ["", "berry"])
def test_process_bag(tmp_path, fit_sky_model):
    """The estimator's inputs inside a bag: malformed bytes, hostile voltages and orientations.
    Cycles without a measurement are cycles of the head all the same (INSUFFICIENT, and an
    epoch of the window): with a window only the malformed bytes come in among the valid ones.
    The single-scattering estimator through the batch path; the sky fit per cycle, since its
    batch takes δ's state at blocks of cycles that the extra INSUFFICIENT cycles move (the
    batch against the per-cycle path: test_bags)."""
    rng = np.random.default_rng(7)
    head, values = load_parameters([str(CONFIG)], [])
    valid = []
    for k in range(VALID):
        r = rotation_from_ypr(0.05 * k, 0.0, 0.01)
        q = tuple(float(c) for c in quaternion_from_matrix(r))
        valid += [("/head_orientation", serialize_message(orientation(k, q))),
                  ("/voltages", serialize_message(voltages(k, r.T @ SUN)))]
    orientations = [("/head_orientation", serialize_message(orientation(int(rng.integers(0, VALID)), q)))
                    for q in hostile_quaternions(rng)]

    def processed(name: str, messages: list[tuple[str, bytes]], window: int):
        source = tmp_path / f"{name}_in"
        with BagWriter(source, "mcap") as writer:
            writer.add_topic("/voltages", "polsun_msgs/msg/SensorVoltages")
            writer.add_topic("/head_orientation", "geometry_msgs/msg/QuaternionStamped")
            for k, (topic, data) in enumerate(messages):
                writer.write(topic, START * 10**9 + k, data)
        summary = process_bag(source, tmp_path / f"{name}_out", head,
                              {**values, "window_cycles": window, "fit_sky_model": fit_sky_model},
                              per_cycle=bool(fit_sky_model))
        with BagReader(tmp_path / f"{name}_out") as reader:
            out: dict[str, list] = {}
            for topic, _, _, data in reader.messages(OUTPUTS):
                out.setdefault(topic, []).append(deserialize_message(data, OUTPUTS[topic]))
        return out, summary

    for window, kinds in ((1, tuple(range(6))), (5, (0, 1))):
        hostile = [("/voltages", m) for m in hostile_voltages(rng, valid[1][1], kinds)] + orientations
        control, _ = processed(f"control{window}", valid, window)
        mixed = [m for _, m in interleave(rng, valid, hostile)]
        fuzzed, summary = processed(f"fuzzed{window}", mixed, window)
        assert summary.rejected.total() >= HOSTILE // 3, summary
        for topic, messages in fuzzed.items():
            assert not non_finite(messages), topic
        # The batch path's results depend on how a block's cycles fall into numpy's operations
        # in the last bits only (estimate_batch), so to 1e-12 rather than to the bit.
        answered = [m for m in fuzzed["/sun_estimate"] if m.status != SunEstimate.STATUS_INSUFFICIENT]
        expected = control["/sun_estimate"]
        assert len(expected) == VALID and [m.header for m in answered] == [m.header for m in expected]
        assert [m.status for m in answered] == [m.status for m in expected], window
        np.testing.assert_allclose([[*list(m.covariance), m.direction.x, m.direction.y, m.direction.z]
                                    for m in answered],
                                   [[*list(m.covariance), m.direction.x, m.direction.y, m.direction.z]
                                    for m in expected], rtol=0, atol=1e-12)
        assert [m.header for m in fuzzed["/sun_vector"]] == [m.header for m in control["/sun_vector"]]


OUTPUTS = {"/sun_estimate": SunEstimate, "/sun_vector": Vector3Stamped}
