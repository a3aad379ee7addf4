"""Camera frames in bags: process_camera_bag writes what the live camera node publishes, byte for
byte, its sun_vector and sun_estimate too; the simulated camera recorded with record_bag and
replayed with play_bag through the live node gives what process_camera_bag gives from the
recording; the tool's command line."""
from __future__ import annotations

import subprocess

from conftest import spin_until
from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Image
from test_bags import executable
from test_camera_node import (
    FRAME_ID,
    PARAMETERS,
    SIM_PARAMETERS,
    SUN_OUTPUTS,
    camera_node,
    listening,
    messages,
    render,
)
from test_camera_node import OUTPUTS as IMAGE_AND_BLOCK_OUTPUTS

from polsun_camera.camera_sim_node import CameraSimNode
from polsun_camera.process_camera_bag import load_parameters, process_camera_bag
from polsun_common.bags import BagReader, BagWriter
from polsun_common.stamps import NS_PER_S
from polsun_driver.record_bag import Recorder
from polsun_msgs.msg import PolarizationArray, SunEstimate

START = 1_529_546_400 * NS_PER_S
OUTPUTS = IMAGE_AND_BLOCK_OUTPUTS + SUN_OUTPUTS
TYPES = {"polarization": PolarizationArray, "sun_vector": Vector3Stamped, "sun_estimate": SunEstimate}


def bag_outputs(path, namespace: str = "") -> dict[str, list[tuple[int, bytes]]]:
    with BagReader(path) as reader:
        return {t: [(log_time, data) for _, _, log_time, data in reader.messages([f"{namespace}/{t}"])]
                for t in OUTPUTS}


def recording(path, feeds: list[tuple[str, object]], namespace: str = "") -> list[int]:
    """A bag of the messages, at log times one ms apart; the log times of the images."""
    times = []
    with BagWriter(path) as writer:
        writer.add_topic(f"{namespace}/image_raw", "sensor_msgs/msg/Image")
        writer.add_topic(f"{namespace}/camera_info", "sensor_msgs/msg/CameraInfo")
        for k, (topic, msg) in enumerate(feeds):
            writer.write(f"{namespace}/{topic}", START + k * 1_000_000, serialize_message(msg))
            if topic == "image_raw":
                times.append(START + k * 1_000_000)
    return times


def test_offline_equals_live_byte_for_byte(ros_context, tmp_path):
    frames = [render(seed=k, elapsed_s=0.25 * k) for k in range(4)]
    feeds: list[tuple[str, object]] = [("image_raw", messages(frames[0])[1])]  # before any camera info
    for frame in frames:
        info, image = messages(frame)
        feeds += [("camera_info", info), ("image_raw", image)]
    bad = messages(frames[1])[1]
    bad.encoding = "rgb8"
    feeds.append(("image_raw", bad))
    # live: the bytes the node publishes, each message through its guarded callback
    node = camera_node(ros_context)
    harness = listening(node)
    live: dict[str, list[bytes]] = {t: [] for t in OUTPUTS}
    for publisher in node.publishers:
        topic = publisher.topic_name.lstrip("/")
        if topic in live:
            publisher.publish = live[topic].append
    try:
        for topic, msg in feeds:
            harness.feed(topic, msg)
    finally:
        node.destroy_node()
    times = recording(tmp_path / "in", feeds)
    parameters = load_parameters([], ["--ros-args", *(a for p in PARAMETERS for a in ("-p", p))])
    summary = process_camera_bag(tmp_path / "in", tmp_path / "out", parameters)
    assert summary.frames == len(frames)
    assert dict(summary.rejected) == {"image_raw.no_camera_info": 1, "image_raw.encoding": 1}
    offline = bag_outputs(tmp_path / "out")
    for topic in OUTPUTS:
        assert len(live[topic]) == len(frames), topic
        assert [data for _, data in offline[topic]] == live[topic], topic
        # each output at its image's log time
        assert [t for t, _ in offline[topic]] == times[1:1 + len(frames)], topic


def test_the_outputs_go_into_the_image_topics_namespace(tmp_path):
    info, image = messages(render())
    recording(tmp_path / "in", [("camera_info", info), ("image_raw", image)], "/front")
    parameters = load_parameters([], ["--ros-args", *(a for p in PARAMETERS for a in ("-p", p))])
    summary = process_camera_bag(tmp_path / "in", tmp_path / "out", parameters,
                                 image_topic="/front/image_raw", camera_info_topic="front/camera_info")
    assert summary.frames == 1
    assert all(len(m) == 1 for m in bag_outputs(tmp_path / "out", "/front").values())


def test_recorded_and_replayed_frames_through_the_live_node_equal_process_camera_bag(
        ros_context, executor, tmp_path):
    # record the simulated camera as a driver publishes it
    writer = BagWriter(tmp_path / "recording", max_loss_s=1.0)
    sim = CameraSimNode(context=ros_context, cli_args=["--ros-args", *(a for p in SIM_PARAMETERS
                                                                       for a in ("-p", p))])
    recorder = Recorder(writer, ["image_raw", "camera_info"], context=ros_context)
    executor.add_node(sim)
    executor.add_node(recorder)
    try:
        assert spin_until(executor, lambda: writer.count >= 12, timeout_s=30.0)
    finally:
        sim.close()
        writer.close()
        executor.remove_node(sim)
        executor.remove_node(recorder)
        sim.destroy_node()
        recorder.destroy_node()
    parameters = load_parameters([], ["--ros-args", *(a for p in PARAMETERS for a in ("-p", p))])
    summary = process_camera_bag(tmp_path / "recording", tmp_path / "offline", parameters)
    offline = bag_outputs(tmp_path / "offline")
    assert summary.frames >= 4 and not summary.rejected.get("image_raw.size_mismatch")

    # replay it through the live node
    camera = camera_node(ros_context)
    probe = Node("camera_bags_probe", context=ros_context)
    live: dict[str, list] = {t: [] for t in OUTPUTS}
    for topic in OUTPUTS:
        probe.create_subscription(TYPES.get(topic, Image), topic, live[topic].append, QoSProfile(depth=100))
    executor.add_node(camera)
    executor.add_node(probe)
    player = subprocess.Popen(
        [executable("polsun_driver", "play_bag"), str(tmp_path / "recording"), "--wait-for-subscribers",
         "1", "--delay", "1.0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert spin_until(executor, lambda: all(len(live[t]) >= summary.frames for t in OUTPUTS), 40.0), \
            {t: len(m) for t, m in live.items()}
        assert player.wait(timeout=15) == 0
    finally:
        player.kill()
        player.communicate()
        camera.destroy_node()
        probe.destroy_node()
    for topic in OUTPUTS:
        msg_type = TYPES.get(topic, Image)
        assert live[topic] == [deserialize_message(d, msg_type) for _, d in offline[topic]], topic
        assert {m.header.frame_id for m in live[topic]} == {FRAME_ID}


def test_the_command_line(tmp_path):
    info, image = messages(render())
    recording(tmp_path / "in", [("camera_info", info), ("image_raw", image)])
    tool = executable("polsun_camera", "process_camera_bag")
    done = subprocess.run([tool, str(tmp_path / "in"), str(tmp_path / "out"), "--ros-args",
                           *(a for p in PARAMETERS for a in ("-p", p))], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "1 of 1 frames" in done.stdout
    again = subprocess.run([tool, str(tmp_path / "in"), str(tmp_path / "out")], capture_output=True,
                           text=True)
    assert again.returncode == 1 and again.stderr.count("\n") == 1 and "out" in again.stderr
    bad = subprocess.run([tool, str(tmp_path / "in"), str(tmp_path / "out2"), "--ros-args", "-p",
                          "block_size:=0"], capture_output=True, text=True)
    assert bad.returncode == 2 and "block_size" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "out2").exists()  # settings are checked before any file is touched
    missing = subprocess.run([tool, str(tmp_path / "nothing"), str(tmp_path / "out3")], capture_output=True,
                             text=True)
    assert missing.returncode == 1 and "nothing" in missing.stderr
