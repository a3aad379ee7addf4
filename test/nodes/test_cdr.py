"""The vectorised CDR codec against rclpy's serialization (and rosbags', which zero-pads)."""
from __future__ import annotations

import array
import dataclasses
import math

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Quaternion, QuaternionStamped, Vector3, Vector3Stamped
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from polsun_common import cdr
from polsun_common.bags import typestore
from polsun_msgs.msg import (
    PolarizationArray,
    PolarizationMeasurement,
    SensorChannels,
    SensorVoltages,
    SunEstimate,
)

SETTINGS = settings(max_examples=60, derandomize=True, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
# Text without NUL (a C string ends there), with non-ASCII, up to well past any alignment.
frame_ids = st.text(st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)),
                    max_size=40) | st.sampled_from(("", "head", "x" * 300))
doubles = st.floats(allow_nan=True, allow_infinity=True)
stamps = st.tuples(st.integers(-2**31, 2**31 - 1), st.integers(0, 2**32 - 1))


def plain(value: object) -> object:
    """A message as nested tuples, NaN made comparable, for exact equality."""
    if hasattr(value, "get_fields_and_field_types"):
        return tuple(plain(getattr(value, f)) for f in value.get_fields_and_field_types())
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    if isinstance(value, (list, tuple, np.ndarray)):
        return tuple(plain(v) for v in value)
    return value.item() if isinstance(value, np.generic) else value


def header(stamp: tuple[int, int], frame_id: str) -> Header:
    h = Header(frame_id=frame_id)
    h.stamp.sec, h.stamp.nanosec = stamp
    return h


def assert_rclpy_bytes(ours: bytes, msg: object) -> None:
    """ours is rclpy's serialization of msg on every byte rclpy's deserializer reads.

    rclpy leaves alignment padding uninitialised: where the two differ, flipping rclpy's byte
    must not change what rclpy deserializes, i.e. it is padding.
    """
    kind = type(msg)
    assert plain(deserialize_message(ours, kind)) == plain(msg)
    theirs = serialize_message(msg)
    assert len(ours) == len(theirs)
    for i in np.flatnonzero(np.frombuffer(ours, np.uint8) != np.frombuffer(theirs, np.uint8)):
        flipped = bytearray(theirs)
        flipped[i] ^= 0xFF
        assert plain(deserialize_message(bytes(flipped), kind)) == plain(msg), f"byte {i}"


def rosbags_bytes(msg: object, type_name: str) -> bytes:
    """The same message serialized by rosbags, an independent implementation with zero padding."""
    store = typestore()
    return bytes(store.serialize_cdr(store.deserialize_cdr(serialize_message(msg), type_name),
                                     type_name))


# -- decoding ---------------------------------------------------------------------------------

voltages = st.builds(
    lambda stamp, frame_id, cycle, sensors: SensorVoltages(
        header=header(stamp, frame_id), cycle=cycle,
        sensors=[SensorChannels(sensor_id=i, u1=a, u2=b, status=s) for i, a, b, s in sensors]),
    stamps, frame_ids, st.integers(0, 2**32 - 1),
    st.lists(st.tuples(st.integers(0, 2**16 - 1), doubles, doubles, st.integers(0, 255)),
             max_size=70))


@SETTINGS
@given(st.lists(voltages, min_size=1, max_size=25))
def test_voltages_decode_to_the_messages_rclpy_serialized(messages):
    batch = cdr.decode_voltages([serialize_message(m) for m in messages])
    for k, msg in enumerate(messages):
        n = int(batch.count[k])
        decoded = SensorVoltages(
            header=header((int(batch.sec[k]), int(batch.nanosec[k])),
                          batch.frame_ids[batch.frame[k]]),
            cycle=int(batch.cycle[k]),
            sensors=[SensorChannels(sensor_id=int(i), u1=float(a), u2=float(b), status=int(s))
                     for i, a, b, s in zip(batch.sensor_id[k, :n], batch.u1[k, :n],
                                           batch.u2[k, :n], batch.status[k, :n])])
        assert plain(decoded) == plain(msg)
        assert batch.stamp_ns[k] == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
    # Padding beyond a message's count stays NaN.
    assert np.isnan(batch.u1[np.arange(batch.u1.shape[1]) >= batch.count[:, None]]).all()


@SETTINGS
@given(st.lists(st.tuples(stamps, frame_ids, st.tuples(doubles, doubles, doubles, doubles)),
                min_size=1, max_size=25))
def test_quaternions_decode_to_the_messages_rclpy_serialized(items):
    messages = [QuaternionStamped(header=header(s, f), quaternion=Quaternion(x=x, y=y, z=z, w=w))
                for s, f, (x, y, z, w) in items]
    batch = cdr.decode_quaternions([serialize_message(m) for m in messages])
    for k, msg in enumerate(messages):
        q = msg.quaternion
        assert plain(batch.quaternion[k]) == plain([q.x, q.y, q.z, q.w])
        assert batch.frame_ids[batch.frame[k]] == msg.header.frame_id
        assert (batch.sec[k], batch.nanosec[k]) == (msg.header.stamp.sec, msg.header.stamp.nanosec)


def test_no_messages_decode_to_empty_arrays():
    batch = cdr.decode_voltages([])
    assert batch.u1.shape == (0, 0) and batch.frame_ids == ()


@pytest.mark.parametrize(("damage", "why"), [
    (lambda b: b[:-1], "bytes, expected"),
    (lambda b: b + b"\x00", "bytes, expected"),
    (lambda b: b"\x00\x00" + b[2:], "not little-endian CDR"),
    (lambda b: b[:12] + (10**6).to_bytes(4, "little") + b[16:], "runs past the end"),
    (lambda b: b[:10], "too short"),
])
def test_bad_bytes_name_the_message_and_the_fault(damage, why):
    good = serialize_message(SensorVoltages(header=Header(frame_id="head"), sensors=[
        SensorChannels(sensor_id=1)] * 3))
    with pytest.raises(cdr.CdrError, match=f"SensorVoltages message 3: .*{why}"):
        cdr.decode_voltages([good, good, damage(good), good])


# -- encoding ---------------------------------------------------------------------------------

@st.composite
def estimates(draw):
    """N cycles of estimator output for n sensors, statuses and frame_ids mixed."""
    count, n = draw(st.integers(1, 12)), draw(st.integers(0, 9))
    ids = draw(st.lists(st.integers(0, 2**16 - 1), min_size=n, max_size=n))
    floats = st.lists(doubles, min_size=count * n * 6 + count * 17,
                      max_size=count * n * 6 + count * 17)
    values = iter(draw(floats))

    def arr(*shape: int) -> np.ndarray:
        size = int(np.prod(shape))
        return np.array([next(values) for _ in range(size)]).reshape(shape)

    names = draw(st.lists(frame_ids, min_size=1, max_size=3, unique=True))
    chosen = draw(st.lists(st.sampled_from(range(len(names))), min_size=count, max_size=count))
    stamp = draw(st.lists(stamps, min_size=count, max_size=count))
    return {
        "headers": cdr.Stamped(np.array([s for s, _ in stamp], np.int32),
                            np.array([ns for _, ns in stamp], np.uint32),
                            np.array(chosen), tuple(names)),
        "ids": ids, "direction": arr(count, 3), "covariance": arr(count, 3, 3), "azimuth": arr(count),
        "elevation": arr(count), "azimuth_stddev": arr(count), "elevation_stddev": arr(count),
        "chi2": arr(count), "angle": arr(count, n), "angle_stddev": arr(count, n), "degree": arr(count, n),
        "e_vector": arr(count, n, 3),
        "used": np.array(draw(st.lists(st.booleans(), min_size=count * n, max_size=count * n)),
                      dtype=bool).reshape(count, n),
        "status": np.array(draw(st.lists(st.integers(0, 255), min_size=count, max_size=count))),
        "solver": draw(st.sampled_from(("ml", "eigen", "seed_lsq", "")))}


def headers_of(e: dict, k: int) -> Header:
    h = e["headers"]
    return header((int(h.sec[k]), int(h.nanosec[k])), h.frame_ids[h.frame[k]])


@SETTINGS
@given(estimates())
def test_sun_estimates_encode_as_rclpy_and_rosbags(e):
    ours = cdr.encode_sun_estimates(
        e["headers"], direction=e["direction"], covariance=e["covariance"],
        azimuth=e["azimuth"], elevation=e["elevation"], azimuth_stddev=e["azimuth_stddev"],
        elevation_stddev=e["elevation_stddev"], used=e["used"], sensor_ids=e["ids"],
        solver=e["solver"], status=e["status"], chi2=e["chi2"])
    for k, data in enumerate(ours):
        d = e["direction"][k].tolist()
        msg = SunEstimate(
            header=headers_of(e, k), direction=Vector3(x=d[0], y=d[1], z=d[2]),
            covariance=e["covariance"][k].reshape(9).tolist(), azimuth=float(e["azimuth"][k]),
            elevation=float(e["elevation"][k]), azimuth_stddev=float(e["azimuth_stddev"][k]),
            elevation_stddev=float(e["elevation_stddev"][k]),
            sensors_used=[i for i, u in zip(e["ids"], e["used"][k]) if u],
            solver=e["solver"], status=int(e["status"][k]), chi2=float(e["chi2"][k]))
        assert_rclpy_bytes(data, msg)
        assert data == rosbags_bytes(msg, "polsun_msgs/msg/SunEstimate")


@SETTINGS
@given(estimates())
def test_polarization_and_vectors_encode_as_rclpy_and_rosbags(e):
    polarization = cdr.encode_polarization(
        e["headers"], sensor_ids=e["ids"], angle=e["angle"], angle_stddev=e["angle_stddev"],
        degree=e["degree"], e_vector=e["e_vector"], used=e["used"])
    vectors = cdr.encode_vectors(e["headers"], e["direction"])
    for k, (data, vector) in enumerate(zip(polarization, vectors)):
        msg = PolarizationArray(header=headers_of(e, k), measurements=[
            PolarizationMeasurement(sensor_id=i, angle=float(e["angle"][k, j]),
                                    angle_stddev=float(e["angle_stddev"][k, j]),
                                    degree=float(e["degree"][k, j]),
                                    e_vector=Vector3(x=float(e["e_vector"][k, j, 0]),
                                                     y=float(e["e_vector"][k, j, 1]),
                                                     z=float(e["e_vector"][k, j, 2])),
                                    used=bool(e["used"][k, j]))
            for j, i in enumerate(e["ids"])])
        assert_rclpy_bytes(data, msg)
        assert data == rosbags_bytes(msg, "polsun_msgs/msg/PolarizationArray")
        d = e["direction"][k].tolist()
        stamped = Vector3Stamped(header=headers_of(e, k), vector=Vector3(x=d[0], y=d[1], z=d[2]))
        assert_rclpy_bytes(vector, stamped)
        assert vector == rosbags_bytes(stamped, "geometry_msgs/msg/Vector3Stamped")


@SETTINGS
@given(st.lists(voltages, min_size=1, max_size=10).filter(
    lambda ms: len({tuple(c.sensor_id for c in m.sensors) for m in ms}) == 1))
def test_voltages_encode_as_rclpy_and_rosbags(messages):
    """Messages of one sensor list (the encoder's case: a head's simulated or decoded cycles)."""
    batch = cdr.decode_voltages([serialize_message(m) for m in messages])
    out = cdr.encode_voltages(batch.headers(), cycle=batch.cycle,
                              sensor_ids=[c.sensor_id for c in messages[0].sensors],
                              u1=batch.u1, u2=batch.u2, status=batch.status)
    for data, msg in zip(out, messages):
        assert_rclpy_bytes(data, msg)
        assert data == rosbags_bytes(msg, "polsun_msgs/msg/SensorVoltages")


def test_a_selection_of_headers_encodes_only_those():
    headers = cdr.Stamped(np.array([1, 2, 3], np.int32), np.array([4, 5, 6], np.uint32),
                          np.array([0, 1, 0]), ("a", "bb"))
    chosen = headers.headers(np.array([False, True, True]))
    out = cdr.encode_vectors(chosen, np.ones((2, 3)))
    got = [deserialize_message(b, Vector3Stamped) for b in out]
    assert [(m.header.stamp.sec, m.header.frame_id) for m in got] == [(2, "bb"), (3, "a")]
    assert cdr.encode_vectors(headers.headers(np.zeros(3, bool)), np.ones((0, 3))) == []


@SETTINGS
@given(estimates())
def test_one_message_packers_give_the_encoders_bytes(e):
    """The live node's one-at-a-time packers against the vectorised encoders (tested above
    against rclpy and rosbags)."""
    h = e["headers"]
    estimates_out = cdr.encode_sun_estimates(
        h, direction=e["direction"], covariance=e["covariance"], azimuth=e["azimuth"],
        elevation=e["elevation"], azimuth_stddev=e["azimuth_stddev"],
        elevation_stddev=e["elevation_stddev"], used=e["used"], sensor_ids=e["ids"],
        solver=e["solver"], status=e["status"], chi2=e["chi2"])
    vectors_out = cdr.encode_vectors(h, e["direction"])
    for k, (estimate, vector) in enumerate(zip(estimates_out, vectors_out)):
        stamp = (int(h.sec[k]), int(h.nanosec[k]), h.frame_ids[h.frame[k]])
        assert cdr.pack_sun_estimate(
            *stamp, e["direction"][k].tolist(), e["covariance"][k].reshape(9).tolist(),
            float(e["azimuth"][k]), float(e["elevation"][k]), float(e["azimuth_stddev"][k]),
            float(e["elevation_stddev"][k]),
            [i for i, u in zip(e["ids"], e["used"][k]) if u], e["solver"], int(e["status"][k]),
            float(e["chi2"][k])) == estimate
        assert cdr.pack_vector3_stamped(*stamp, e["direction"][k].tolist()) == vector


def test_the_live_nodes_packed_outputs_are_its_messages():
    """estimate_cdr against estimate_messages serialized, for estimates of every kind the
    estimator makes (OK, too few sensors, NaN and saturated channels, a window of cycles)."""
    from polsun_common.messages import estimate_cdr, estimate_messages
    from polsun_core.head import EstimateStatus, HeadGeometry
    from polsun_core.pipeline import EstimatorConfig, SunEstimator

    geometry = HeadGeometry.from_degrees(range(6), [0, 0, 72, 144, 216, 288],
                                         [90, 45, 45, 45, 45, 45], 45.0)
    rng = np.random.default_rng(2)
    seen = set()
    for window in (1, 3):
        estimator = SunEstimator(geometry, EstimatorConfig(window_cycles=window))
        for k in range(300):
            u1, u2 = rng.normal(0, 0.2, 6), rng.normal(0, 0.2, 6)
            status = rng.choice([0, 0, 0, 0, 1, 2, 3], 6) if k % 3 else np.zeros(6, int)
            u1[rng.random(6) < 0.05] = np.nan
            estimate = estimator.estimate(list(range(6)), u1.tolist(), u2.tolist(),
                                          status.tolist(), (0.0, 0.0, 0.0, 1.0))
            seen.add(EstimateStatus(estimate.status))
            header = Header(frame_id="polsun_head")
            header.stamp.sec, header.stamp.nanosec = k, 1000 * k
            _, sun_estimate, sun_vector = estimate_messages(estimate, header, False)
            packed_estimate, packed_vector = estimate_cdr(estimate, k, 1000 * k, "polsun_head")
            assert plain(deserialize_message(packed_estimate, SunEstimate)) == plain(sun_estimate)
            assert (packed_vector is None) == (sun_vector is None)
            if sun_vector is not None:
                assert_rclpy_bytes(packed_vector, sun_vector)
            assert_rclpy_bytes(packed_estimate, sun_estimate)
    assert {EstimateStatus.OK, EstimateStatus.INSUFFICIENT} <= seen


# -- one SensorVoltages at a time: the driver's packer, the estimator's unpacker ----------------

def plain_voltages(msg: SensorVoltages) -> cdr.Voltages:
    """The message's values as `cdr.Voltages`, read from the rclpy message (the oracle)."""
    s = msg.sensors
    return cdr.Voltages(msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id,
                        msg.cycle, [c.sensor_id for c in s], [c.u1 for c in s],
                        [c.u2 for c in s], [c.status for c in s])


EDGE_VOLTAGES = [
    SensorVoltages(),  # 0 sensors, empty frame_id, zero stamp
    SensorVoltages(header=header((-2**31, 2**32 - 1), "x" * 300), cycle=2**32 - 1, sensors=[
        SensorChannels(sensor_id=2**16 - 1 - k, u1=math.nan, u2=-math.inf, status=k % 256)
        for k in range(300)]),  # many sensors, long frame_id, NaN and infinite voltages
    SensorVoltages(header=header((1436225718, 250_000_000), "polsun_head"), cycle=7, sensors=[
        SensorChannels(sensor_id=i, u1=0.1 * i, u2=-0.2 * i, status=status)
        for i, status in enumerate((SensorChannels.STATUS_OK, SensorChannels.STATUS_MISSING,
                                    SensorChannels.STATUS_SATURATED,
                                    SensorChannels.STATUS_INVALID, 255))]),  # every status
    SensorVoltages(header=header((0, 1), "kopf_ü_北"), sensors=[SensorChannels(sensor_id=3)]),
]


def check_packs_as_rclpy(msg: SensorVoltages) -> None:
    packed = cdr.pack_voltages(plain_voltages(msg))
    assert_rclpy_bytes(packed, msg)
    assert packed == rosbags_bytes(msg, "polsun_msgs/msg/SensorVoltages")  # padding zeroed


@pytest.mark.parametrize("msg", EDGE_VOLTAGES, ids=["empty", "many", "statuses", "utf8"])
def test_one_voltages_packs_as_rclpy_and_rosbags_edge_cases(msg):
    check_packs_as_rclpy(msg)


@SETTINGS
@given(voltages)
def test_one_voltages_packs_as_rclpy_and_rosbags(msg):
    check_packs_as_rclpy(msg)


def test_the_drivers_cycles_pack_to_the_messages_it_built_before():
    """The driver's plain values of an assembled cycle (statuses as ChannelStatus, a stamp in
    float seconds) against the SensorVoltages the driver built from it before it packed."""
    from polsun_common.stamps import NS_PER_S, time_msg_from_seconds
    from polsun_core.head import ChannelStatus
    from polsun_driver.cycle_assembly import Cycle

    statuses = tuple(ChannelStatus)
    for k, stamp in enumerate((0.0, 1436225718.2501, 1e9 + 0.999999999, 12.000000000499)):
        cycle = Cycle(2**32 + k, stamp, True, (1, 2, 3, 4), (0.5, math.nan, -1.25, 3.0),
                      (math.nan, 0.25, 2.5, -3.0), statuses[k:] + statuses[:k])
        sec, nanosec = divmod(round(cycle.stamp * NS_PER_S), NS_PER_S)
        packed = cdr.pack_voltages(cdr.Voltages(sec, nanosec, "polsun_head", cycle.number % 2**32,
                                                cycle.sensor_ids, cycle.u1, cycle.u2, cycle.status))
        before = SensorVoltages(
            header=Header(stamp=time_msg_from_seconds(cycle.stamp), frame_id="polsun_head"),
            cycle=cycle.number % 2**32,
            sensors=[SensorChannels(sensor_id=i, u1=u1, u2=u2, status=int(s)) for i, u1, u2, s
                     in zip(cycle.sensor_ids, cycle.u1, cycle.u2, cycle.status)])
        assert_rclpy_bytes(packed, before)


def test_one_voltages_unpacks_what_rclpy_serialized_and_what_dds_delivers():
    for msg in EDGE_VOLTAGES:
        data = serialize_message(msg)
        assert plain(cdr.unpack_voltages(data)) == plain(plain_voltages(msg))
        # From another process Fast DDS delivers the bytes padded to a multiple of 4.
        padded = data + b"\xaa" * (-len(data) % 4)
        assert plain(cdr.unpack_voltages(padded)) == plain(plain_voltages(msg))


@SETTINGS
@given(voltages)
def test_one_voltages_round_trips(msg):
    values = plain_voltages(msg)
    assert plain(cdr.unpack_voltages(cdr.pack_voltages(values))) == plain(values)
    assert plain(cdr.unpack_voltages(serialize_message(msg))) == plain(values)


REASONS = {"size", "encapsulation", "frame_id"}


@pytest.mark.parametrize(("damage", "reason", "why"), [
    (lambda b: b[:10], "size", "10 bytes is too short"),
    (lambda b: b[:-1], "size", "do not hold a frame_id of 12 bytes and 3 sensors"),
    (lambda b: b + bytes(4), "size", "do not hold"),
    (lambda b: b[:24], "size", "cycle and sensor count do not fit"),
    (lambda b: b"\x00\x00" + b[2:], "encapsulation", "not little-endian CDR"),
    (lambda b: b[:12] + (10**6).to_bytes(4, "little") + b[16:], "size", "do not fit"),
    (lambda b: b[:32] + (10**9).to_bytes(4, "little") + b[36:], "size", "1000000000 sensors"),
    (lambda b: b[:27] + b"x" + b[28:], "frame_id", "no NUL"),
    (lambda b: b[:16] + b"\xff" + b[17:], "frame_id", "not UTF-8"),
])
def test_malformed_voltages_are_rejected_with_a_reason(damage, reason, why):
    good = serialize_message(SensorVoltages(header=Header(frame_id="polsun_head"), sensors=[
        SensorChannels(sensor_id=1)] * 3))
    cdr.unpack_voltages(good)
    with pytest.raises(cdr.CdrError, match=f"SensorVoltages: .*{why}") as error:
        cdr.unpack_voltages(damage(good))
    assert error.value.reason == reason


@SETTINGS
@given(voltages, st.data())
def test_damaged_voltages_are_rejected_or_read_as_rclpy_reads_them(msg, data):
    """Truncated, extended and overwritten bytes: a CdrError with a known reason, or, when
    accepted, exactly what rclpy's deserializer reads from the same bytes."""
    good = bytearray(serialize_message(msg))
    cut = data.draw(st.integers(0, len(good)))
    damaged = data.draw(st.sampled_from([
        bytes(good[:cut]),
        bytes(good) + data.draw(st.binary(min_size=1, max_size=9)),
        bytes(good[:cut]) + data.draw(st.binary(max_size=8)) + bytes(good[cut + 8:]),
    ]))
    try:
        got = cdr.unpack_voltages(damaged)
    except cdr.CdrError as error:
        assert error.reason in REASONS
        return
    assert plain(got) == plain(plain_voltages(deserialize_message(damaged, SensorVoltages)))


@SETTINGS
@given(st.binary(max_size=200))
def test_garbage_is_rejected_with_a_reason_never_another_error(garbage):
    for data in (garbage, cdr.ENCAPSULATION + garbage):
        try:
            got = cdr.unpack_voltages(data)
        except cdr.CdrError as error:
            assert error.reason in REASONS
        else:
            assert plain(got) == plain(plain_voltages(deserialize_message(data, SensorVoltages)))


@SETTINGS
@given(voltages)
def test_the_estimator_takes_unpacked_voltages_as_it_took_the_message(msg):
    """The estimate from the unpacked values equals the one from the rclpy message's fields,
    the node's input before it subscribed raw (sensor ids drawn from the head's and others)."""
    from polsun_core.head import HeadGeometry
    from polsun_core.pipeline import SunEstimator

    geometry = HeadGeometry.from_degrees(range(6), [0, 0, 72, 144, 216, 288],
                                         [90, 45, 45, 45, 45, 45], 45.0)
    for c in msg.sensors:
        c.sensor_id %= 8
        c.status %= 4
        if math.isfinite(c.u1) and math.isfinite(c.u2):
            c.u1, c.u2 = math.tanh(c.u1), math.tanh(c.u2)  # voltages within the rails
    s = msg.sensors
    before = SunEstimator(geometry).estimate([c.sensor_id for c in s], [c.u1 for c in s],
                                             [c.u2 for c in s], [c.status for c in s])
    v = cdr.unpack_voltages(serialize_message(msg))
    after = SunEstimator(geometry).estimate(v.sensor_ids, v.u1, v.u2, v.status)
    assert plain(dataclasses.astuple(after)) == plain(dataclasses.astuple(before))


@SETTINGS
@given(st.lists(voltages, min_size=1, max_size=12), st.data())
def test_voltages_padded_as_fast_dds_delivers_them_decode_as_unpadded(messages, data):
    """Recorded from another process, messages come padded to a multiple of 4 bytes (the
    padding's bytes unspecified): all, some or none of them."""
    exact = [serialize_message(m) for m in messages]
    choice = data.draw(st.sampled_from(("all", "some", "none")))
    padded = [b + b"\xab" * (-len(b) % 4) if choice == "all" or (choice == "some" and k % 2)
              else b for k, b in enumerate(exact)]
    got, expected = cdr.decode_voltages(padded), cdr.decode_voltages(exact)
    for field in dataclasses.fields(expected):
        assert plain(getattr(got, field.name)) == plain(getattr(expected, field.name)), field.name


@pytest.mark.parametrize(("frame_id", "encoding", "height", "width", "bigendian"),
                         [("", "mono8", 2, 4, False), ("camera_optical_frame", "mono16", 4, 6, True),
                          ("c", "32FC1", 3, 2, False), ("ab", "bayer_rggb16", 2, 2, False)])
def test_an_image_packs_as_rclpy_and_rosbags(frame_id, encoding, height, width, bigendian):
    step = width * (1 if encoding.endswith("8") else 4 if encoding == "32FC1" else 2) + 3  # padded rows
    data = np.random.default_rng(height).integers(0, 256, step * height, dtype=np.uint8).tobytes()
    msg = Image(header=Header(stamp=Time(sec=1_700_000_000, nanosec=123), frame_id=frame_id),
                height=height, width=width, encoding=encoding, is_bigendian=bigendian, step=step,
                data=array.array("B", data))
    packed = cdr.pack_image(1_700_000_000, 123, frame_id, height, width, encoding, bigendian, step, data)
    assert packed == rosbags_bytes(msg, "sensor_msgs/msg/Image")  # padding zeroed
    assert deserialize_message(packed, Image) == msg
    assert len(packed) == len(serialize_message(msg))
