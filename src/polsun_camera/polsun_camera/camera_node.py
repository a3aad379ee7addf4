"""`ros2 run polsun_camera camera`: a polarization camera's `image_raw` and `camera_info` in;
`aolp`, `dolp`, `aolp_color`, `polarization`, `sun_estimate` and `sun_vector` out.

A thin shell: parameters → `FrameProcessor` and the sun estimate of the frame's blocks
(polsun_camera.frames, shared with process_camera_bag; polsun_core.block_estimator) →
messages. `sun_estimate` goes out for every frame and `sun_vector` when the estimate is OK, as
the estimator publishes them (reliable). Both inputs are subscribed with the SensorData profile under the
names camera drivers publish (a remap or a namespace connects any driver); every callback runs
guarded (polsun_common.inputs), so a bad message costs that message, counted by reason on
/diagnostics. Every output carries the image's stamp (REP-145). The images are built only while
someone subscribes to one of them, the polarization only while someone subscribes to it.
"""
from __future__ import annotations

import math
import time
from collections import Counter

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

from polsun_camera.camera_parameters import (
    CAMERA_NODE_PARAMETERS,
    CAMERA_PARAMETERS,
    NODE_NAME,
    SUN_ESTIMATE_PARAMETERS,
    block_estimator_config,
    camera_config,
)
from polsun_camera.frames import (
    Frame,
    FrameProcessor,
    image_outputs,
    polarization_output,
    sun_estimate,
    sun_outputs,
)
from polsun_common import diagnostics
from polsun_common.inputs import InputGuard
from polsun_common.listening import listened
from polsun_common.parameters import declare, listed_options
from polsun_common.runner import destroyed_on_failure, main_of
from polsun_core.block_estimator import BlockEstimator
from polsun_core.camera import BlockStatus
from polsun_core.head import EstimateStatus, status_label
from polsun_msgs.msg import PolarizationArray, SunEstimate

IMAGE_QOS = QoSProfile(depth=2)
"""The published images: reliable, and a short history (a frame is megabytes)."""


class CameraNode(Node):
    @destroyed_on_failure
    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **listed_options(kwargs))
        values = {**declare(self, CAMERA_PARAMETERS), **declare(self, CAMERA_NODE_PARAMETERS),
                  **declare(self, SUN_ESTIMATE_PARAMETERS)}
        self._values = values
        self._frames = FrameProcessor(camera_config(values), values["camera_frame_id"])
        self._estimator = BlockEstimator(block_estimator_config(values))
        self._aolp_pub, self._aolp_listeners = listened(self.create_publisher, Image, "aolp", IMAGE_QOS)
        self._dolp_pub, self._dolp_listeners = listened(self.create_publisher, Image, "dolp", IMAGE_QOS)
        self._colour_pub, self._colour_listeners = listened(self.create_publisher, Image, "aolp_color",
                                                            IMAGE_QOS)
        self._polarization_pub, self._polarization_listeners = listened(
            self.create_publisher, PolarizationArray, "polarization", 10)
        # as the estimator node: reliable, keep last 10
        self._sun_vector_pub = self.create_publisher(Vector3Stamped, "sun_vector", 10)
        self._sun_estimate_pub = self.create_publisher(SunEstimate, "sun_estimate", 10)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # Every input checked where it enters, every callback guarded (polsun_common.inputs).
        self._inputs = InputGuard(self)
        self._inputs.subscribe(CameraInfo, "camera_info", self._on_camera_info, qos_profile_sensor_data)
        self._inputs.subscribe(Image, "image_raw", self._on_image, qos_profile_sensor_data)

        self._frame_count = 0
        self._frames_at_last_report = 0
        self._last_blocks: dict[str, int] = {}
        self._last_noise: tuple[float, float] | None = None
        self._unusable: Counter[str] = Counter()
        """Frames without a measurement, by the status most of their blocks had."""
        self._last_unusable: str | None = None
        self._status_counts: Counter[int] = Counter()
        """Sun estimates by status code."""
        self._last_status: int | None = None
        self._seconds: list[float] = []
        """Processing time of each frame since the last report."""
        self._last_report = time.monotonic()
        self._last_input = time.monotonic()
        self._inputs.timer(values["diagnostics_period_s"], self._publish_diagnostics, "diagnostics")
        config = self._frames.head.config
        self.get_logger().info(
            f"measuring blocks of {config.block_size}x{config.block_size} superpixels"
            f"{', masked' if config.mask is not None else ''}")

    # -- inputs -------------------------------------------------------------------------------
    def _on_camera_info(self, msg: CameraInfo) -> None:
        self._frames.camera_info(msg, self.get_clock().now().nanoseconds)

    def _on_image(self, msg: Image) -> None:
        start = time.perf_counter()
        self._last_input = time.monotonic()
        images = bool(self._aolp_listeners or self._dolp_listeners or self._colour_listeners)
        frame = self._frames.image(msg, self.get_clock().now().nanoseconds, images)
        self._estimate_sun(frame)
        if images:
            aolp, dolp, colour = image_outputs(frame)
            for publisher, listeners, data in ((self._aolp_pub, self._aolp_listeners, aolp),
                                               (self._dolp_pub, self._dolp_listeners, dolp),
                                               (self._colour_pub, self._colour_listeners, colour)):
                if listeners:
                    publisher.publish(data)
        if self._polarization_listeners:
            self._polarization_pub.publish(polarization_output(frame))
        self._count(frame)
        self._seconds.append(time.perf_counter() - start)

    # -- the sun estimate ---------------------------------------------------------------------
    def _estimate_sun(self, frame: Frame) -> None:
        """The frame's sun_estimate, and its sun_vector when OK (the plain vector first: it is
        what a navigation stack waits for)."""
        estimate = sun_estimate(self._estimator, frame)
        self._status_counts[estimate.status] += 1
        self._last_status = estimate.status
        estimate_bytes, vector_bytes = sun_outputs(estimate, frame)
        if vector_bytes is not None:
            self._sun_vector_pub.publish(vector_bytes)
        if estimate_bytes is None:
            self._inputs.drop("sun_estimate", "not_finite")
        else:
            self._sun_estimate_pub.publish(estimate_bytes)

    # -- diagnostics --------------------------------------------------------------------------
    def _count(self, frame: Frame) -> None:
        self._frame_count += 1
        m = frame.measurement
        self._last_blocks = m.counts()
        self._last_noise = (None if m.noise is None
                            else (m.noise.gain_e_per_dn, m.noise.read_noise_e))
        self._last_unusable = frame.unusable()
        if self._last_unusable is not None:
            self._unusable[self._last_unusable] += 1
            self.get_logger().warning(
                f"image_raw: no block of the frame is a measurement (mostly {self._last_unusable})",
                throttle_duration_sec=1.0)

    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        elapsed = now - self._last_report
        rate = (self._frame_count - self._frames_at_last_report) / elapsed if elapsed > 0 else 0.0
        self._last_report, self._frames_at_last_report = now, self._frame_count
        seconds, self._seconds = self._seconds, []
        silent_s = now - self._last_input
        if self._frame_count == 0 and self._inputs.any():
            level, message = diagnostics.ERROR, "every image was rejected"
        elif self._frame_count == 0:
            level, message = diagnostics.STALE, "no image_raw received yet"
        elif silent_s > self._values["input_timeout_s"]:
            level, message = diagnostics.ERROR, f"no image_raw for {silent_s:.1f} s"
        elif self._last_unusable is not None:
            level, message = diagnostics.WARN, f"no measurement in the last frame ({self._last_unusable})"
        elif self._last_status is not None and self._last_status != EstimateStatus.OK:
            level, message = diagnostics.WARN, f"the last sun estimate is {status_label(self._last_status)}"
        elif self._inputs.any():
            level, message = diagnostics.WARN, "input messages rejected"
        else:
            level, message = diagnostics.OK, "ok"
        values: dict[str, object] = {"frames": self._frame_count, "fps": f"{rate:.2f}"}
        values.update({f"blocks.{s.label}": self._last_blocks.get(s.label, 0) for s in BlockStatus})
        gain, read = self._last_noise if self._last_noise is not None else (math.nan, math.nan)
        values["noise.gain_e_per_dn"] = f"{gain:.4g}" if math.isfinite(gain) else "not measured"
        values["noise.read_noise_e"] = f"{read:.4g}" if math.isfinite(read) else "not measured"
        values["processing_ms.mean"] = f"{1e3 * sum(seconds) / len(seconds):.1f}" if seconds else "-"
        values["processing_ms.max"] = f"{1e3 * max(seconds):.1f}" if seconds else "-"
        values.update({f"frames_unusable.{k}": n for k, n in sorted(self._unusable.items())})
        values.update({f"status.{s.label}": self._status_counts[s] for s in EstimateStatus})
        values.update(self._inputs.values())
        self._diagnostics_pub.publish(diagnostics.array(
            Header(stamp=self.get_clock().now().to_msg()),
            [diagnostics.status(f"{self.get_name()}: polarization camera",
                                self._values["camera_frame_id"], level, message, values)]))


main = main_of(NODE_NAME, CameraNode)
