"""The camera node in-process: a simulated frame's images and blocks are the core's, its sun
estimate the core's at the image's stamp and frame (INSUFFICIENT without a usable block), every
bad input is rejected with its reason and costs nothing else, a failure in a callback costs one
message, and the simulated camera's frames and sun come back through the node within noise of
its truth."""
from __future__ import annotations

import colorsys
import math
import subprocess

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from conftest import spin_until
from geometry_msgs.msg import Vector3Stamped
from harness import Harness, non_finite
from PIL import Image as PngImage
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image
from test_inputs import Probe, _failing

from polsun_camera.camera_node import CameraNode
from polsun_camera.camera_parameters import block_estimator_config, read_mask
from polsun_camera.camera_sim_node import CameraSimNode, camera_info
from polsun_common import cdr
from polsun_common.parameters import ConfigError
from polsun_common.stamps import NS_PER_S, nanoseconds
from polsun_core import information, mosaic, solvers
from polsun_core.block_estimator import BlockEstimator
from polsun_core.camera import BlockStatus, CameraConfig, CameraHead
from polsun_core.camera_sim import CameraFrame, CameraSimConfig, CameraSimulator, sun_crlb
from polsun_core.head import EstimateStatus
from polsun_core.lens import Intrinsics
from polsun_core.pipeline import EstimatorConfig
from polsun_msgs.msg import PolarizationArray, SunEstimate

SMALL = Intrinsics.ideal_fisheye(320, 256, 185.0)
TOP = 4095
PARAMETERS = ("block_size:=4", f"saturation_dn:={float(TOP)}")
FRAME_ID = "polsun_camera"
OUTPUTS = ("aolp", "dolp", "aolp_color", "polarization")
SUN_OUTPUTS = ("sun_vector", "sun_estimate")


def render(seed: int = 1, intrinsics: Intrinsics = SMALL, elapsed_s: float = 0.0, **settings) -> CameraFrame:
    config = CameraSimConfig(field_of_view_deg=170.0, seed=seed, **settings)
    return CameraSimulator(config, intrinsics).render(elapsed_s)


def stamp_of(frame: CameraFrame) -> int:
    return round(frame.time * NS_PER_S)


def image_msg(raw: np.ndarray, stamp_ns: int, encoding: str = "mono16", frame_id: str = FRAME_ID) -> Image:
    """An Image as a driver publishes it (through its CDR, as a subscriber receives it)."""
    sec, nanosec = divmod(stamp_ns, NS_PER_S)
    raw = np.ascontiguousarray(raw)
    return deserialize_message(cdr.pack_image(sec, nanosec, frame_id, raw.shape[0], raw.shape[1], encoding,
                                              False, raw.strides[0], raw.tobytes()), Image)


def messages(frame: CameraFrame, stamp_ns: int | None = None, frame_id: str = FRAME_ID
             ) -> tuple[CameraInfo, Image]:
    stamp = stamp_of(frame) if stamp_ns is None else stamp_ns
    info = camera_info(frame.intrinsics, *divmod(stamp, NS_PER_S), frame_id)
    return info, image_msg(frame.image, stamp, frame.encoding, frame_id)


def camera_node(context, *parameters: str) -> CameraNode:
    return CameraNode(context=context, cli_args=["--ros-args", *(a for p in (*PARAMETERS, *parameters)
                                                                 for a in ("-p", p))])


def listening(node: CameraNode) -> Harness:
    """The node driven through its callbacks, with every output wanted."""
    harness = Harness(node)
    for name in ("_aolp_listeners", "_dolp_listeners", "_colour_listeners", "_polarization_listeners"):
        getattr(node, name).count = 1
    return harness


def feed_frame(harness: Harness, frame: CameraFrame, stamp_ns: int | None = None) -> None:
    info, image = messages(frame, stamp_ns)
    harness.feed("camera_info", info)
    harness.feed("image_raw", image)


def pixels(msg: Image) -> np.ndarray:
    """An output image's pixels: float32 (rows, columns) or uint8 (rows, columns, 3)."""
    dtype, channels = {"32FC1": ("<f4", 1), "rgb8": ("u1", 3)}[msg.encoding]
    assert msg.step == msg.width * channels * np.dtype(dtype).itemsize and not msg.is_bigendian
    values = np.frombuffer(bytes(msg.data), dtype=dtype)
    return values.reshape(msg.height, msg.width, channels)[..., 0] if channels == 1 else \
        values.reshape(msg.height, msg.width, 3)


@pytest.fixture
def node(ros_context):
    made = camera_node(ros_context)
    yield made
    made.destroy_node()


# -- outputs ----------------------------------------------------------------------------------

def test_the_sun_estimate_is_the_cores_at_the_images_stamp_and_frame(node):
    harness = listening(node)
    frame = render()
    feed_frame(harness, frame)
    estimate, = harness.published["sun_estimate"]
    vector, = harness.published["sun_vector"]
    m = CameraHead(CameraConfig(block_size=4, saturation_dn=float(TOP))).measure(frame.image, "mono16", SMALL)
    core = BlockEstimator(EstimatorConfig()).estimate(m.phi, m.phi_stddev, m.degree, m.degree_stddev, m.ok,
                                                      m.a, m.b)
    direction = [estimate.direction.x, estimate.direction.y, estimate.direction.z]
    assert direction == core.direction.tolist() and list(estimate.covariance) == core.covariance.tolist()
    assert estimate.status == EstimateStatus.OK and estimate.solver == "ml"
    assert list(estimate.sensors_used) == [s.sensor_id for s in core.measurements if s.used]
    assert [vector.vector.x, vector.vector.y, vector.vector.z] == direction
    for msg in (estimate, vector):
        assert nanoseconds(msg.header.stamp) == stamp_of(frame) and msg.header.frame_id == FRAME_ID
    # the truth within the estimate's covariance
    covariance = np.array(estimate.covariance)
    # χ²(2) at 0.999
    assert information.nees_from_covariance(np.array(direction), frame.sun_camera, covariance) < 13.8
    # as the estimator node publishes them: reliable, keep last 10
    for publisher in (node._sun_estimate_pub, node._sun_vector_pub):
        assert publisher.qos_profile.reliability == ReliabilityPolicy.RELIABLE
        assert publisher.qos_profile.depth == 10


def test_the_sun_estimate_takes_the_estimators_parameters(ros_context):
    made = camera_node(ros_context, "fit_sky_model:=berry", "chi2_significance:=0.01")
    try:
        config = made._estimator.config
        assert config.fit_sky_model == "berry" and config.chi2_significance == 0.01
        assert config == block_estimator_config(made._values)
        harness = listening(made)
        feed_frame(harness, render())
        assert harness.published["sun_estimate"][0].status == EstimateStatus.OK
        # read at start-up: a change would not reach the estimator
        assert not made.set_parameters([Parameter("fit_sky_model", value="")])[0].successful
    finally:
        made.destroy_node()


def test_a_frame_gives_the_cores_images_and_blocks(node):
    harness = listening(node)
    frame = render()
    feed_frame(harness, frame)
    assert {t: len(harness.published[t]) for t in OUTPUTS} == dict.fromkeys(OUTPUTS, 1)
    # the oracle: the core's whole-frame images (the node takes the frame in bands)
    images = mosaic.polarization_images(mosaic.superpixel_planes(frame.image), mosaic.MosaicLayout(),
                                        0.0, TOP)
    assert 0.3 < images.valid.mean() < 0.9
    aolp, dolp = pixels(harness.published["aolp"][0]), pixels(harness.published["dolp"][0])
    np.testing.assert_array_equal(aolp, np.where(images.valid, images.aolp, 0.0))
    np.testing.assert_array_equal(dolp, np.where(images.valid, images.dolp, -1.0))
    # the blocks: CameraHead.measure's, and u = −sin φ a + cos φ b (seed eq. 12)
    m = CameraHead(CameraConfig(block_size=4, saturation_dn=float(TOP))).measure(frame.image, frame.encoding,
                                                                               SMALL)
    polarization = harness.published["polarization"][0]
    got = polarization.measurements
    assert [p.sensor_id for p in got] == list(range(m.status.size))
    used = np.array([p.used for p in got])
    np.testing.assert_array_equal(used, m.ok)
    assert 500 < used.sum() < used.size
    angle = np.array([p.angle for p in got])
    np.testing.assert_array_equal(angle[m.ok], m.phi[m.ok])
    np.testing.assert_array_equal(np.array([p.angle_stddev for p in got])[m.ok], m.phi_stddev[m.ok])
    np.testing.assert_array_equal(np.array([p.degree for p in got])[m.ok], m.degree[m.ok])
    e = np.array([[p.e_vector.x, p.e_vector.y, p.e_vector.z] for p in got])
    phi = m.phi[m.ok, None]
    np.testing.assert_allclose(e[m.ok], -np.sin(phi) * m.a[m.ok] + np.cos(phi) * m.b[m.ok],
                               rtol=0, atol=1e-15)
    # not measured: not reported
    assert {(p.angle, p.angle_stddev, p.degree, p.e_vector.x, p.e_vector.y, p.e_vector.z)
            for p, ok in zip(got, m.ok) if not ok} == {(0.0, -1.0, -1.0, 0.0, 0.0, 0.0)}
    stamp = stamp_of(frame)
    for topic in OUTPUTS:
        msg = harness.published[topic][0]
        assert nanoseconds(msg.header.stamp) == stamp and msg.header.frame_id == FRAME_ID, topic
        assert not non_finite([msg]), topic


def test_the_false_colour_is_the_hsv_colour_of_aolp_and_dolp(node):
    harness = listening(node)
    feed_frame(harness, render())
    aolp, dolp = pixels(harness.published["aolp"][0]), pixels(harness.published["dolp"][0])
    colour = pixels(harness.published["aolp_color"][0])
    valid = dolp >= 0.0
    rng = np.random.default_rng(0)
    for i, j in zip(rng.integers(0, aolp.shape[0], 400), rng.integers(0, aolp.shape[1], 400)):
        hue = (float(aolp[i, j]) + 0.5 * math.pi) / math.pi % 1.0
        value = min(max(float(dolp[i, j]), 0.0), 1.0)
        expected = colorsys.hsv_to_rgb(hue, 1.0, value) if valid[i, j] else (0, 0, 0)
        assert np.abs(colour[i, j].astype(int) - np.rint(255.0 * np.array(expected))).max() <= 1, (i, j)
    assert np.all(colour[~valid] == 0) and (~valid).any()


def test_the_outputs_carry_the_frame_of_the_parameter_else_the_images(ros_context):
    frame = render()
    for parameters, expected in (((), "cam_from_driver"), (("camera_frame_id:=optical",), "optical")):
        made = camera_node(ros_context, *parameters)
        try:
            harness = listening(made)
            info, image = messages(frame, frame_id="cam_from_driver")
            harness.feed("camera_info", info)
            harness.feed("image_raw", image)
            assert {harness.published[t][0].header.frame_id for t in OUTPUTS} == {expected}
        finally:
            made.destroy_node()


def test_a_bayer_encoding_is_read_as_the_raw_mosaic(node):
    harness = listening(node)
    frame = render()
    info, mono = messages(frame)
    harness.feed("camera_info", info)
    harness.feed("image_raw", mono)
    harness.feed("image_raw", image_msg(frame.image, stamp_of(frame), "bayer_rggb16"))
    first, second = harness.published["polarization"]
    assert first == second


def test_an_image_takes_the_camera_info_of_its_stamp(node):
    # a camera that changes its size: each image meets its own camera info, whatever came since
    harness = listening(node)
    small, large = render(), render(intrinsics=Intrinsics.ideal_fisheye(384, 320, 185.0))
    info_small, image_small = messages(small, 1_000 * NS_PER_S)
    info_large, image_large = messages(large, 1_001 * NS_PER_S)
    for msg in (("camera_info", info_small), ("camera_info", info_large), ("image_raw", image_small),
                ("image_raw", image_large)):
        harness.feed(*msg)
    assert [len(p.measurements) for p in harness.published["polarization"]] == [40 * 32, 48 * 40]
    assert not node._inputs.rejected


# -- bad input ------------------------------------------------------------------------------

def _with(msg, **changes):
    for name, value in changes.items():
        setattr(msg, name, value)
    return msg


BAD_IMAGES = {
    "rgb": (lambda f: _with(messages(f)[1], encoding="rgb8"), "encoding"),
    "odd": (lambda f: _with(messages(f)[1], width=319, step=638), "size"),
    "empty": (lambda f: _with(messages(f)[1], height=0, data=[]), "size"),
    "short step": (lambda f: _with(messages(f)[1], step=100), "data_size"),
    "truncated": (lambda f: _with(messages(f)[1], data=bytes(messages(f)[1].data)[:1000]), "data_size"),
    "no stamp": (lambda f: messages(f, 0)[1], "stamp_zero"),
    "another size": (lambda f: image_msg(f.image[:128, :160], stamp_of(f)), "size_mismatch"),
}


@pytest.mark.parametrize("which", sorted(BAD_IMAGES))
def test_bad_images_are_rejected_with_their_reason(node, which):
    make, reason = BAD_IMAGES[which]
    harness = listening(node)
    frame = render()
    info, good = messages(frame)
    harness.feed("camera_info", info)
    harness.feed("image_raw", make(frame))
    assert dict(node._inputs.rejected) == {f"image_raw.{reason}": 1} and not node._inputs.failed
    assert not any(harness.published[t] for t in OUTPUTS)
    harness.feed("image_raw", good)  # and the next good one is answered
    assert all(len(harness.published[t]) == 1 for t in OUTPUTS)


def test_an_image_before_any_camera_info_waits_for_none(node):
    harness = listening(node)
    frame = render()
    info, image = messages(frame)
    harness.feed("image_raw", image)
    assert dict(node._inputs.rejected) == {"image_raw.no_camera_info": 1}
    harness.feed("camera_info", info)
    harness.feed("image_raw", image)
    assert len(harness.published["polarization"]) == 1


def _k(**entries):
    k = list(SMALL.k)
    for index, value in entries.items():
        k[int(index[1:])] = value
    return k


BAD_CAMERA_INFOS = {
    "rational polynomial": ({"distortion_model": "rational_polynomial", "d": [0.0] * 8}, "distortion_model"),
    "unknown model": ({"distortion_model": "kannala"}, "distortion_model"),
    "zero focal length": ({"k": _k(k0=0.0)}, "k"),
    "all-zero K": ({"k": [0.0] * 9}, "k"),
    "negative focal length": ({"k": _k(k4=-200.0)}, "k"),
    "NaN in K": ({"k": _k(k2=math.nan)}, "k"),
    "infinite K": ({"k": _k(k5=math.inf)}, "k"),
    "NaN in D": ({"d": [0.1, math.nan, 0.0, 0.0]}, "d"),
    "too many coefficients": ({"d": [0.0] * 5}, "d"),
    "odd size": ({"width": 321}, "size"),
    "no size": ({"width": 0}, "width"),
    "binning": ({"binning_x": 2}, "binning_x"),
    "odd region of interest": ({"roi": _with(CameraInfo().roi, x_offset=3, width=100, height=100)}, "roi"),
    "more blocks than sensor ids": ({"width": 2400, "height": 2400}, "too_many_blocks"),
}


@pytest.mark.parametrize("which", sorted(BAD_CAMERA_INFOS))
def test_bad_camera_infos_are_rejected_with_their_reason_and_the_last_good_one_stays(node, which):
    changes, reason = BAD_CAMERA_INFOS[which]
    harness = listening(node)
    frame = render()
    info, image = messages(frame)
    harness.feed("camera_info", info)
    harness.feed("camera_info", _with(messages(frame)[0], **changes))
    assert dict(node._inputs.rejected) == {f"camera_info.{reason}": 1} and not node._inputs.failed
    harness.feed("image_raw", image)
    assert len(harness.published["polarization"]) == 1


def test_a_mask_of_another_size_than_the_camera_is_the_camera_infos_fault(ros_context, tmp_path):
    mask = tmp_path / "mask.png"
    PngImage.fromarray(np.zeros((100, 100), np.uint8)).save(mask)
    made = camera_node(ros_context, f"mask_file:={mask}")
    try:
        harness = listening(made)
        harness.feed("camera_info", messages(render())[0])
        assert dict(made._inputs.rejected) == {"camera_info.mask": 1}
    finally:
        made.destroy_node()


def test_the_mask_excludes_its_blocks(ros_context, tmp_path):
    pixels_masked = np.zeros((SMALL.height, SMALL.width, 3), np.uint8)
    pixels_masked[100:140, 150:200, 1] = 255  # any channel counts
    mask = tmp_path / "mask.png"
    PngImage.fromarray(pixels_masked).save(mask)
    made = camera_node(ros_context, f"mask_file:={mask}")
    try:
        harness = listening(made)
        feed_frame(harness, render())
        expected = CameraHead(CameraConfig(block_size=4, saturation_dn=float(TOP),
                                           mask=pixels_masked.max(axis=-1))).measure(
            render().image, "mono16", SMALL)
        used = np.array([p.used for p in harness.published["polarization"][0].measurements])
        np.testing.assert_array_equal(used, expected.ok)
        assert made._last_blocks["masked"] == int(np.sum(expected.status == BlockStatus.MASKED)) == 6 * 7
    finally:
        made.destroy_node()


@pytest.mark.parametrize(("value", "reason"), [(TOP, "saturated"), (0, "dark")])
def test_a_saturated_or_dark_frame_is_answered_without_a_measurement(node, value, reason):
    harness = listening(node)
    frame = render()
    info, _ = messages(frame)
    harness.feed("camera_info", info)
    harness.feed("image_raw", image_msg(np.full(frame.image.shape, value, np.uint16), stamp_of(frame)))
    polarization = harness.published["polarization"][0]
    assert not any(p.used for p in polarization.measurements)
    assert np.all(pixels(harness.published["dolp"][0]) == -1.0)
    assert not non_finite([polarization])
    assert dict(node._unusable) == {reason: 1} and not node._inputs.rejected
    # as the estimator answers a cycle without a usable sensor: an INSUFFICIENT sun_estimate,
    # nothing estimated not reported, and no sun_vector
    estimate, = harness.published["sun_estimate"]
    assert estimate.status == EstimateStatus.INSUFFICIENT and not harness.published["sun_vector"]
    assert (estimate.direction.x, estimate.direction.y, estimate.direction.z) == (0.0, 0.0, 0.0)
    assert estimate.covariance[0] == -1.0 and estimate.azimuth_stddev == -1.0 and estimate.chi2 == -1.0
    assert list(estimate.sensors_used) == [] and not non_finite([estimate])
    assert nanoseconds(estimate.header.stamp) == stamp_of(frame) and estimate.header.frame_id == FRAME_ID
    node._publish_diagnostics()
    status = harness.published["diagnostics"][-1].status[0]
    values = {kv.key: kv.value for kv in status.values}
    assert values[f"frames_unusable.{reason}"] == "1" and reason in status.message
    assert values["status.insufficient"] == "1" and values["status.ok"] == "0"


# -- diagnostics ----------------------------------------------------------------------------

def test_diagnostics_report_frames_blocks_noise_time_and_rejections(node):
    harness = listening(node)
    node._publish_diagnostics()
    assert harness.published["diagnostics"][-1].status[0].message == "no image_raw received yet"
    frame = render()
    feed_frame(harness, frame)
    harness.feed("image_raw", _with(messages(frame)[1], encoding="rgb8"))
    harness.feed("camera_info", _with(messages(frame)[0], k=[0.0] * 9))
    node._publish_diagnostics()
    status = harness.published["diagnostics"][-1].status[0]
    values = {kv.key: kv.value for kv in status.values}
    m = CameraHead(CameraConfig(block_size=4, saturation_dn=float(TOP))).measure(frame.image, "mono16", SMALL)
    assert values["frames"] == "1"
    assert {k: int(values[f"blocks.{k}"]) for k in m.counts()} == m.counts()
    assert float(values["noise.gain_e_per_dn"]) == pytest.approx(m.noise.gain_e_per_dn, rel=1e-3)
    assert float(values["noise.gain_e_per_dn"]) == pytest.approx(2.5, rel=0.05)  # the simulator's
    assert float(values["processing_ms.max"]) >= float(values["processing_ms.mean"]) > 0.0
    assert values["input_rejected.image_raw.encoding"] == "1"
    assert values["input_rejected.camera_info.k"] == "1"
    assert values["status.ok"] == "1" and values["status.ambiguous"] == "0"
    assert status.level == b"\x01" and status.message == "input messages rejected"


# -- a failure in a callback, through the executor ------------------------------------------

def _valid_pair(k: int) -> tuple[CameraInfo, Image]:
    return messages(FRAME, stamp_of(FRAME) + k * NS_PER_S)


FRAME = render()


@pytest.mark.parametrize("topic", ["image_raw", "camera_info"])
def test_a_failure_while_handling_one_message_costs_that_message(ros_context, executor, topic):
    probe = Probe(Node("camera_probe", context=ros_context))
    executor.add_node(probe.node)
    node = camera_node(ros_context)
    executor.add_node(node)
    received = probe.listen(PolarizationArray, "polarization")
    handler = node._inputs.handlers[topic]
    node._inputs.handlers[topic] = _failing
    sent = iter(range(1000))

    def publish() -> None:
        info, image = _valid_pair(next(sent))
        probe.publish(CameraInfo, "camera_info", info)
        probe.publish(Image, "image_raw", image)

    def failed() -> bool:
        publish()
        return node._inputs.failed[topic] >= 3

    # spin_once would raise the injected error here if it went through the executor
    assert spin_until(executor, failed, timeout_s=20.0)
    node._inputs.handlers[topic] = handler

    def answered() -> bool:
        publish()
        return bool(received)

    assert spin_until(executor, answered, timeout_s=20.0)
    assert node._inputs.values()[f"input_failed.{topic}"] >= 3
    assert node.context.ok()


def test_every_subscription_is_the_guards(node):
    subscribed = {s.topic_name.lstrip("/") for s in node.subscriptions} - {"parameter_events"}
    assert subscribed == set(node._inputs.handlers) == {"image_raw", "camera_info"}
    qos = {s.topic_name.lstrip("/"): s.qos_profile for s in node.subscriptions}
    # the SensorData profile: any driver's publisher matches it, reliable or best effort
    assert {qos[t].reliability for t in ("image_raw", "camera_info")} == {ReliabilityPolicy.BEST_EFFORT}


# -- parameters -----------------------------------------------------------------------------

@pytest.mark.parametrize(("parameters", "name"), [
    (("block_size:=0",), "block_size"), (("angle_direction:=left",), "angle_direction"),
    (("layout_deg:=[0.0, 0.0, 90.0, 90.0]",), "layout_deg"), (("read_noise_e:=2.0",), "read_noise_e"),
    (("mask_file:=/nonexistent.png",), "mask_file"), (("black_level_dn:=5000.0",), "saturation_dn")])
def test_bad_parameters_stop_the_node_naming_them(ros_context, parameters, name):
    with pytest.raises((ConfigError, ValueError), match=name):
        camera_node(ros_context, *parameters)


# -- the simulated camera through the camera node -------------------------------------------

SIM_PARAMETERS = ("image_width:=320", "image_height:=256", "field_of_view_deg:=170.0",
                  "sim_start_time:=2018-06-21T02:00:00", "frame_rate_hz:=4.0", "sim_seed:=3",
                  "latitude_deg:=34.1447", "longitude_deg:=108.5467", "altitude_m:=400.0")


def test_the_simulated_camera_through_the_camera_recovers_its_truth(ros_context, executor):
    sim = CameraSimNode(context=ros_context, cli_args=["--ros-args", *(a for p in SIM_PARAMETERS
                                                                       for a in ("-p", p))])
    camera = camera_node(ros_context)
    probe = Probe(Node("camera_sim_probe", context=ros_context))
    for made in (sim, camera, probe.node):
        executor.add_node(made)
    polarization = probe.listen(PolarizationArray, "polarization")
    estimates = probe.listen(SunEstimate, "sun_estimate")
    truths = probe.listen(Vector3Stamped, "sun_vector_truth")
    images = probe.listen(Image, "image_raw")
    infos = probe.listen(CameraInfo, "camera_info")

    def matched() -> list[tuple[PolarizationArray, Vector3Stamped]]:
        truth = {nanoseconds(t.header.stamp): t for t in truths}
        return [(p, truth[nanoseconds(p.header.stamp)]) for p in polarization
                if nanoseconds(p.header.stamp) in truth]

    assert spin_until(executor, lambda: len(matched()) >= 3, timeout_s=30.0)
    # the bound of the blocks the camera uses, from the same simulated camera
    simulator = CameraSimulator(CameraSimConfig(field_of_view_deg=170.0, seed=3), SMALL)
    head = CameraHead(CameraConfig(block_size=4, saturation_dn=float(TOP)))
    bound = math.sqrt(sun_crlb(simulator.render(), head, simulator.sky))
    for p, truth in matched():
        used = [m for m in p.measurements if m.used]
        assert len(used) > 500
        u = np.array([[m.e_vector.x, m.e_vector.y, m.e_vector.z] for m in used])
        sun = solvers.eigen(u, 1.0 / np.array([m.angle_stddev for m in used]) ** 2)
        s = np.array([truth.vector.x, truth.vector.y, truth.vector.z])
        error = math.acos(min(1.0, abs(float(sun @ s))))
        assert error < 5.0 * bound, (math.degrees(error), math.degrees(bound))
        assert p.header.frame_id == truth.header.frame_id == FRAME_ID
    # the camera's own sun, within its covariance of the truth
    by_stamp = {nanoseconds(t.header.stamp): t for t in truths}
    scored = [(e, by_stamp[nanoseconds(e.header.stamp)]) for e in estimates
              if nanoseconds(e.header.stamp) in by_stamp]
    assert scored
    for e, truth in scored:
        assert e.status == EstimateStatus.OK and e.header.frame_id == FRAME_ID
        direction = np.array([e.direction.x, e.direction.y, e.direction.z])
        s = np.array([truth.vector.x, truth.vector.y, truth.vector.z])
        assert information.nees_from_covariance(direction, s, np.array(e.covariance)) < 13.8  # χ²(2) at 0.999
    # as a driver publishes: the raw mosaic and its camera info with every frame, at one stamp
    assert images[0].encoding == "mono16" and (images[0].width, images[0].height) == (320, 256)
    assert {nanoseconds(i.header.stamp) for i in infos} >= {nanoseconds(i.header.stamp) for i in images[:3]}
    info = infos[0]
    assert info.distortion_model == "equidistant" and list(info.k) == list(SMALL.k)
    sim.close()
    assert sim.exit_code == 0


def test_the_simulated_camera_stamps_frames_at_its_rate_and_sim_start_time(ros_context, executor):
    sim = CameraSimNode(context=ros_context, cli_args=[
        "--ros-args", *(a for p in (*SIM_PARAMETERS, "publish_clock:=true", "playback_rate:=0.0",
                                    "bit_depth:=8") for a in ("-p", p))])
    probe = Probe(Node("camera_sim_clock", context=ros_context))
    executor.add_node(sim)
    executor.add_node(probe.node)
    clocks = probe.listen(Clock, "/clock")
    images = probe.listen(Image, "image_raw")
    assert spin_until(executor, lambda: len(images) >= 3 and len(clocks) >= 3, timeout_s=30.0)
    stamps = [nanoseconds(i.header.stamp) for i in images]
    assert np.all(np.diff(stamps) % (NS_PER_S // 4) == 0) and np.all(np.diff(stamps) > 0)
    start = nanoseconds(Time(sec=1529546400))  # 2018-06-21T02:00:00Z
    assert (stamps[0] - start) % (NS_PER_S // 4) == 0
    assert set(stamps) & {nanoseconds(c.clock) for c in clocks}
    assert images[0].encoding == "mono8" and max(images[0].data) <= 255
    sim.close()


def test_the_simulated_camera_stops_after_its_duration(tmp_path):
    # as ros2 run starts it: the frames of sim_duration_s as fast as they render, then exit 0
    from test_executables import executable
    process = subprocess.run(
        [executable("polsun_camera", "camera_sim"), "--ros-args", *(a for p in (
            *SIM_PARAMETERS, "playback_rate:=0.0", "sim_duration_s:=1.0") for a in ("-p", p))],
        capture_output=True, text=True, timeout=60)
    assert process.returncode == 0, process.stderr
    assert "4 frames published" in process.stderr and "Traceback" not in process.stderr


def test_a_mask_is_read_by_its_colours(tmp_path):
    rgba = np.zeros((4, 6, 4), np.uint8)
    rgba[1, 2, 3] = 255  # alpha alone excludes nothing
    rgba[2, 3, 0] = 9
    PngImage.fromarray(rgba, "RGBA").save(tmp_path / "rgba.png")
    np.testing.assert_array_equal(np.argwhere(read_mask(str(tmp_path / "rgba.png"))), [[2, 3]])
    palette = PngImage.fromarray(np.array([[0, 1], [1, 0]], np.uint8), "P")
    palette.putpalette([255, 0, 0, 0, 0, 0])  # index 0 is red, index 1 black
    palette.save(tmp_path / "palette.png")
    np.testing.assert_array_equal(read_mask(str(tmp_path / "palette.png")) != 0,
                                  [[True, False], [False, True]])
    grey = np.zeros((3, 3), np.uint16)
    grey[0, 1] = 1
    PngImage.fromarray(grey).save(tmp_path / "grey16.png")
    np.testing.assert_array_equal(np.argwhere(read_mask(str(tmp_path / "grey16.png"))), [[0, 1]])
