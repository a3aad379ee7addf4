"""The camera node's two subscriptions fuzzed: thousands of hostile images and camera infos
(seeded) interleaved with valid ones. The node stays up, answers the valid frames exactly as a
run without the hostile messages does, and publishes no number that is not finite. The same
messages inside a bag, with bytes that are no message at all, for process_camera_bag."""
from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Time
from harness import Harness, non_finite
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header
from test_camera_node import PARAMETERS, camera_node, image_msg, listening, messages, render
from test_fuzz_inputs import interleave

from polsun_camera.process_camera_bag import load_parameters, process_camera_bag
from polsun_common.bags import BagReader, BagWriter, message_class
from polsun_common.stamps import NS_PER_S, nanoseconds
from polsun_core.lens import Intrinsics

HOSTILE = 2000
VALID = 12
TINY = Intrinsics.ideal_fisheye(192, 160, 185.0)
START = 1_436_225_718 * NS_PER_S
STEP = NS_PER_S // 2
OUTPUTS = ("aolp", "dolp", "aolp_color", "polarization")
BAD_FLOATS = (math.nan, math.inf, -math.inf, 0.0, -1.0, 1e308, -1e308)
ENCODINGS = ("mono8", "mono16", "bayer_rggb8", "bayer_grbg16", "rgb8", "bgr8", "32FC1", "yuv422", "",
             "mono12", "MONO16", "bayer_rggb16 ", "mono16 ")


def valid_feeds() -> list[tuple[str, object]]:
    feeds: list[tuple[str, object]] = []
    for k in range(VALID):
        info, image = messages(render(seed=k, intrinsics=TINY, elapsed_s=0.5 * k), START + k * STEP)
        feeds += [("camera_info", info), ("image_raw", image)]
    return feeds


def hostile_image(rng: np.random.Generator, good: Image) -> Image:
    """An image the node must reject: no mosaic encoding, no or an odd size, a step or data that
    cannot hold its rows, no stamp or one far ahead, or another size than the camera's."""
    kind = int(rng.integers(0, 6))
    encoding = str(rng.choice(ENCODINGS))
    height, width = (int(v) for v in rng.integers(0, 300, 2))
    item = 2 if "16" in encoding else 1
    step = width * item
    data = rng.bytes(step * height)
    stamp = Time(sec=int(START // NS_PER_S) + int(rng.integers(0, VALID)))
    if kind == 0:  # an encoding that carries no mosaic, or a size that cannot be one
        if encoding in ("mono8", "mono16", "bayer_rggb8", "bayer_grbg16"):
            width |= 1
    elif kind == 1:  # rows longer than the step
        encoding, height, width = "mono16", TINY.height, TINY.width
        step = int(rng.integers(0, 2 * width))
        data = rng.bytes(step * height)
    elif kind == 2:  # data cut short (or grown, but still short of step × height)
        encoding, height, width = "mono16", TINY.height, TINY.width
        step = 2 * width + int(rng.integers(0, 9))
        data = bytes(good.data)[:int(rng.integers(0, step * height))]
    elif kind == 3:  # no time of observation, or one far ahead of the clock
        encoding, height, width, step = good.encoding, good.height, good.width, good.step
        data = bytes(good.data)
        stamp = Time() if rng.random() < 0.5 else Time(sec=2_100_000_000)
    elif kind == 4:  # a well-formed mosaic of another size than the camera's
        encoding, height, width = "mono16", 2 * int(rng.integers(1, 120)), 2 * int(rng.integers(1, 120))
        if (width, height) == (TINY.width, TINY.height):
            width += 2
        step = 2 * width
        data = rng.bytes(step * height)
    else:  # an odd size with enough data
        encoding, height, width = "mono8", 2 * int(rng.integers(1, 100)) + 1, 2 * int(rng.integers(1, 100))
        step = width
        data = rng.bytes(step * height)
    return Image(header=Header(stamp=stamp, frame_id="x"), height=height, width=width, encoding=encoding,
                 is_bigendian=int(rng.integers(0, 2)), step=step, data=data)


def hostile_camera_info(rng: np.random.Generator, good: CameraInfo) -> CameraInfo:
    """A camera info the node must reject: a K it cannot use (NaN, infinite, zero, negative),
    a D that is not finite or too long, a distortion model it does not know, an odd or no size,
    binning, an odd region of interest, no stamp."""
    msg = CameraInfo(header=Header(stamp=good.header.stamp, frame_id="x"), width=good.width,
                     height=good.height, distortion_model=good.distortion_model, d=list(good.d),
                     k=list(good.k), r=list(good.r), p=list(good.p))
    kind = int(rng.integers(0, 8))
    if kind == 0:
        k = list(msg.k)
        for index in rng.choice([0, 2, 4, 5], int(rng.integers(1, 3)), replace=False):
            # a principal point may be anywhere finite; a focal length must be positive
            k[int(index)] = float(rng.choice(BAD_FLOATS[:5] if index in (0, 4) else BAD_FLOATS[:3]))
        msg.k = k
    elif kind == 1:
        msg.d = [float(rng.choice(BAD_FLOATS[:3]))] + [0.0] * int(rng.integers(0, 4))
    elif kind == 2:
        msg.distortion_model = str(rng.choice(["rational_polynomial", "fisheye", "", "plumb bob",
                                                "Equidistant", "kannala_brandt"]))
        msg.d = [0.0] * int(rng.integers(0, 9))
    elif kind == 3:
        msg.d = [0.0] * int(rng.integers(5, 15))  # equidistant takes 4
    elif kind == 4:
        msg.width, msg.height = 2 * int(rng.integers(0, 500)) + 1, int(rng.integers(0, 500))
    elif kind == 5:
        msg.binning_x, msg.binning_y = int(rng.integers(2, 9)), int(rng.integers(0, 9))
    elif kind == 6:
        msg.roi.x_offset, msg.roi.y_offset = 2 * int(rng.integers(0, 50)) + 1, int(rng.integers(0, 50))
        msg.roi.width, msg.roi.height = 64, 64
    else:
        msg.header.stamp = Time()
    return msg


def hostile_feeds(rng: np.random.Generator, valid: list[tuple[str, object]]) -> list[tuple[str, object]]:
    good_info, good_image = valid[0][1], valid[1][1]
    return [("image_raw", hostile_image(rng, good_image)) if rng.random() < 0.6
            else ("camera_info", hostile_camera_info(rng, good_info)) for _ in range(HOSTILE)]


def run(make, feeds: list[tuple[str, object]]) -> Harness:
    node = make()
    harness = listening(node)
    try:
        for topic, msg in feeds:
            harness.feed(topic, msg)
    finally:
        node.destroy_node()
    return harness


def test_image_raw_and_camera_info(ros_context):
    rng = np.random.default_rng(11)
    valid = valid_feeds()
    hostile = hostile_feeds(rng, valid)
    control = run(lambda: camera_node(ros_context), valid)
    fuzzed = run(lambda: camera_node(ros_context), [m for _, m in interleave(rng, valid, hostile)])
    for topic in OUTPUTS:
        assert len(control.published[topic]) == VALID, topic
        assert fuzzed.published[topic] == control.published[topic], topic
    for topic, published in fuzzed.published.items():
        assert not non_finite(published), topic
    node = fuzzed.node
    assert node._inputs.rejected.total() == HOSTILE and not node._inputs.failed
    reasons = {key.split(".", 1)[1] for key in node._inputs.rejected}
    assert reasons >= {"encoding", "size", "data_size", "stamp_zero", "stamp_in_future", "size_mismatch",
                       "k", "d", "distortion_model", "binning_x", "roi"}, reasons


def test_garbage_pixels_are_answered_with_finite_numbers(ros_context):
    # well-formed mosaics of noise, all-zero, all-saturated, a single bright pixel, big-endian
    rng = np.random.default_rng(5)
    info, _ = messages(render(intrinsics=TINY), START)
    shape = (TINY.height, TINY.width)
    frames = [rng.integers(0, 65536, shape, dtype=np.uint16), np.zeros(shape, np.uint16),
              np.full(shape, 65535, np.uint16),
              np.where(rng.random(shape) < 1e-3, 65535, 1).astype(np.uint16)]
    feeds: list[tuple[str, object]] = [("camera_info", info)]
    for k, raw in enumerate(frames):
        feeds.append(("image_raw", image_msg(raw, START + k)))
        swapped = image_msg(raw.astype(">u2"), START + k)
        swapped.is_bigendian = 1
        feeds.append(("image_raw", swapped))
    eight = rng.integers(0, 256, shape, dtype=np.uint8)
    feeds += [("image_raw", image_msg(eight, START, "mono8")),
              ("image_raw", image_msg(eight, START, "bayer_gbrg8"))]
    harness = run(lambda: camera_node(ros_context), feeds)
    for topic in (*OUTPUTS, "sun_estimate"):  # every frame has its sun_estimate, if INSUFFICIENT
        assert len(harness.published[topic]) == 2 * len(frames) + 2, topic
        assert not non_finite(harness.published[topic]), topic
    # byte order is the message's: the big-endian copy measures as the little-endian frame
    polarization = harness.published["polarization"]
    assert all(polarization[2 * k] == polarization[2 * k + 1] for k in range(len(frames) + 1))


def test_process_camera_bag(tmp_path):
    """The hostile messages in a bag, with bytes that no node would ever receive (random, cut
    short): the valid frames' outputs are the clean bag's."""
    rng = np.random.default_rng(12)
    valid = valid_feeds()
    hostile = hostile_feeds(rng, valid)[:400]
    parameters = load_parameters([], ["--ros-args", *(a for p in PARAMETERS for a in ("-p", p))])
    raw_garbage = [("image_raw", rng.bytes(int(rng.integers(0, 300)))) for _ in range(50)]
    cut = [("camera_info", serialize_message(valid[0][1])[:int(rng.integers(0, 300))]) for _ in range(50)]
    mixed = [m for _, m in interleave(rng, valid, hostile + raw_garbage + cut)]
    for name, feeds in (("clean", valid), ("hostile", mixed)):
        bag = tmp_path / name
        with BagWriter(bag) as writer:
            writer.add_topic("/image_raw", "sensor_msgs/msg/Image")
            writer.add_topic("/camera_info", "sensor_msgs/msg/CameraInfo")
            for k, (topic, msg) in enumerate(feeds):
                writer.write(topic, START + k, msg if isinstance(msg, bytes) else serialize_message(msg))
        summary = process_camera_bag(bag, tmp_path / f"{name}_out", parameters)
    # offline there is no clock to be ahead of: the images stamped far ahead are answered too
    ahead = 2_100_000_000 * NS_PER_S
    valid_stamps = {nanoseconds(m.header.stamp) for _, m in valid}
    outputs, stamps = {}, {}
    for name in ("clean", "hostile"):
        with BagReader(tmp_path / f"{name}_out") as reader:
            messages_out = {t: [(nanoseconds(deserialize_message(d, message_class(ty)).header.stamp), d)
                                for _, ty, _, d in reader.messages([f"/{t}"])] for t in OUTPUTS}
        outputs[name] = {t: [d for stamp, d in m if stamp in valid_stamps] for t, m in messages_out.items()}
        stamps[name] = {stamp for stamp, _ in messages_out["polarization"]}
    assert all(len(outputs["clean"][t]) == VALID for t in OUTPUTS)
    assert outputs["hostile"] == outputs["clean"]
    assert stamps["hostile"] - valid_stamps == {ahead}
    # every other message was rejected, and counted: the valid camera infos are the rest
    assert summary.frames + summary.rejected.total() == len(mixed) - VALID
    assert summary.rejected["image_raw.malformed"] > 0 and summary.rejected["camera_info.malformed"] > 0
