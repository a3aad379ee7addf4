"""`ros2 run polsun_camera camera_sim`: the simulated polarization camera (polsun_core.camera_sim)
as a driver publishes one: `image_raw` (mono8 or mono16, the raw mosaic) and `camera_info` with
every frame, both reliable (REP-2003), `sun_vector_truth` in the camera's optical frame, and
`/clock` with `publish_clock`.

Frames are rendered on a thread of their own, each ahead of its stamp, and go out at it: live
(no `sim_start_time`, `playback_rate` 1) when the wall clock reaches the stamp, otherwise at
`playback_rate` times the simulated pace, or as fast as they render with `playback_rate` 0.
After `sim_duration_s` of simulated time the node stops (exit 0).
"""
from __future__ import annotations

import dataclasses
import math
import threading
import time
import traceback
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Vector3, Vector3Stamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

from polsun_common import cdr, diagnostics
from polsun_common.parameters import (
    SITE_PARAMETERS,
    ConfigError,
    ParameterSpec,
    declare,
    field_parameter,
    listed_options,
)
from polsun_common.runner import destroyed_on_failure, main_of
from polsun_common.stamps import NS_PER_S, time_msg
from polsun_core.camera_sim import CameraFrame, CameraSimConfig, CameraSimulator
from polsun_core.geometry import quaternion_from_matrix, rotation_from_ypr
from polsun_core.lens import Intrinsics

NODE_NAME = "polsun_camera_sim"
EXIT_FAILED = 1
END_LINGER_S = 1.0
"""After the last frame, reliable subscribers get this long to take it before the node goes."""
# Field -> parameter names that differ: the simulated camera's own noise and offset, which the
# camera node's parameters of those names would otherwise take from a shared parameters file.
_RENAMED = {"seed": "sim_seed", "black_level_dn": "sim_black_level_dn",
            "gain_e_per_dn": "sim_gain_e_per_dn", "read_noise_e": "sim_read_noise_e"}
_FIELDS = tuple(f for f in dataclasses.fields(CameraSimConfig) if "description" in f.metadata)
LENSES = {"fisheye": Intrinsics.ideal_fisheye, "pinhole": Intrinsics.ideal_pinhole}

CAMERA_SIM_PARAMETERS = (
    *(field_parameter(f, _RENAMED.get(f.name), "" if f.name == "sim_start_time" else None)
      for f in _FIELDS),
    ParameterSpec("frame_rate_hz", Parameter.Type.DOUBLE, "Hz, frames per second of simulated time.",
                  default=2.0, read_only=True, floating_range=(0.001, 1000.0)),
    ParameterSpec("playback_rate", Parameter.Type.DOUBLE,
                  "Pacing: 1.0 = real time (without sim_start_time: each frame at its wall-clock "
                  "stamp), 0 = as fast as the frames render.", default=1.0, read_only=True,
                  floating_range=(0.0, 1000.0)),
    ParameterSpec("sim_duration_s", Parameter.Type.DOUBLE,
                  "s of simulated time, then the node stops; 0 = no end.", default=0.0,
                  read_only=True, floating_range=(0.0, 1e9)),
    ParameterSpec("publish_clock", Parameter.Type.BOOL,
                  "Publish /clock from the frames' stamps (run the other nodes with use_sim_time).",
                  default=False, read_only=True),
    ParameterSpec("lens", Parameter.Type.STRING,
                  "fisheye (equidistant, its field filling the image's shorter side) or pinhole "
                  "(plumb_bob, the field across the image's width); ideal, centred, no distortion.",
                  default="fisheye", read_only=True),
    ParameterSpec("image_width", Parameter.Type.INTEGER, "Pixels across (even).", default=2448,
                  read_only=True, integer_range=(2, 16384)),
    ParameterSpec("image_height", Parameter.Type.INTEGER, "Pixels down (even).", default=2048,
                  read_only=True, integer_range=(2, 16384)),
    ParameterSpec("lens_field_of_view_deg", Parameter.Type.DOUBLE,
                  "deg, the lens's field: a fisheye's across the image's shorter side, a "
                  "pinhole's across its width.", default=185.0, read_only=True,
                  floating_range=(1.0, 360.0)),
    ParameterSpec("camera_yaw_deg", Parameter.Type.DOUBLE,
                  "deg, the camera's attitude (optical frame → ENU) Rz(yaw) Ry(pitch) Rx(roll); "
                  "0, 0, 0 looks at the zenith, image +x east, image down north.", default=0.0,
                  read_only=True, floating_range=(-360.0, 360.0)),
    ParameterSpec("camera_pitch_deg", Parameter.Type.DOUBLE, "deg, the camera's pitch.", default=0.0,
                  read_only=True, floating_range=(-180.0, 180.0)),
    ParameterSpec("camera_roll_deg", Parameter.Type.DOUBLE, "deg, the camera's roll.", default=0.0,
                  read_only=True, floating_range=(-180.0, 180.0)),
    ParameterSpec("camera_frame_id", Parameter.Type.STRING,
                  "frame_id of image_raw, camera_info and the truth: the camera's optical frame.",
                  default="polsun_camera", read_only=True),
    ParameterSpec("diagnostics_period_s", Parameter.Type.DOUBLE,
                  "s, period of the /diagnostics status.", default=1.0, read_only=True,
                  floating_range=(0.05, 60.0)),
)


def sim_config(values: dict[str, Any]) -> CameraSimConfig:
    """The simulator's config from parameter values (the simulator's own and the site); raises
    ConfigError or ValueError naming the bad parameter."""
    settings = {f.name: values[_RENAMED.get(f.name, f.name)] for f in _FIELDS}
    if len(settings["cloud_degree_range"]) != 2:
        raise ConfigError("parameter 'cloud_degree_range': expected low, high, got "
                          f"{settings['cloud_degree_range']}")
    settings["cloud_degree_range"] = tuple(settings["cloud_degree_range"])
    attitude = rotation_from_ypr(*(math.radians(values[f"camera_{a}_deg"]) for a in ("yaw", "pitch", "roll")))
    x, y, z, w = (float(q) for q in quaternion_from_matrix(attitude))
    return CameraSimConfig(**settings, latitude_deg=values["latitude_deg"],
                           longitude_deg=values["longitude_deg"], altitude_m=values["altitude_m"],
                           attitude_xyzw=(x, y, z, w))


def lens(values: dict[str, Any]) -> Intrinsics:
    """The simulated camera's ideal lens; raises ConfigError naming the bad parameter."""
    if values["lens"] not in LENSES:
        raise ConfigError(f"parameter 'lens': unknown lens {values['lens']!r}; choose one of "
                          f"{sorted(LENSES)}")
    width, height = values["image_width"], values["image_height"]
    for name, size in (("image_width", width), ("image_height", height)):
        if size % 2:
            raise ConfigError(f"parameter '{name}': a 2x2 polarizer mosaic needs an even size, got {size}")
    return LENSES[values["lens"]](width, height, values["lens_field_of_view_deg"])


def camera_info(intrinsics: Intrinsics, sec: int, nanosec: int, frame_id: str) -> CameraInfo:
    """The CameraInfo a calibrated driver publishes for the raw image (REP-104): K and D; R the
    identity and P = [K | 0], the raw image being its own rectified one as far as P says."""
    k = list(intrinsics.k)
    return CameraInfo(
        header=Header(stamp=time_msg(sec * NS_PER_S + nanosec), frame_id=frame_id),
        width=intrinsics.width, height=intrinsics.height,
        distortion_model=intrinsics.distortion_model, d=list(intrinsics.d), k=k,
        r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p=[k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0])


class CameraSimNode(Node):
    @destroyed_on_failure
    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **listed_options(kwargs))
        values = {**declare(self, SITE_PARAMETERS), **declare(self, CAMERA_SIM_PARAMETERS)}
        self._values = values
        self._frame_id = values["camera_frame_id"]
        self._simulator = CameraSimulator(sim_config(values), lens(values))
        self._live = not values["sim_start_time"] and values["playback_rate"] == 1.0
        self._period = 1.0 / values["frame_rate_hz"]
        if self._simulator.start_time is None:
            # the first frame one period from now, so that it has the time to render
            self._simulator.start_time = time.time() + self._period
        self._image_pub = self.create_publisher(Image, "image_raw", 10)
        self._info_pub = self.create_publisher(CameraInfo, "camera_info", 10)
        self._truth_pub = self.create_publisher(Vector3Stamped, "sun_vector_truth", 10)
        self._clock_pub = (self.create_publisher(Clock, "/clock", 10) if values["publish_clock"]
                           else None)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(values["diagnostics_period_s"], self._publish_diagnostics)
        self.exit_code = 0
        self._published = 0
        self._late = 0
        self._render_s = 0.0
        self._state = "running"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="polsun_camera_sim", daemon=True)
        self._thread.start()
        intrinsics = self._simulator.intrinsics
        self.get_logger().info(
            f"simulating a {intrinsics.width}x{intrinsics.height} {values['lens']} camera at "
            f"{values['frame_rate_hz']:g} Hz ({values['sky_model']} sky)")

    def close(self) -> None:
        """Stop the frame thread (the runner calls this before destroying the node)."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)

    # -- the frame thread ---------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._frames()
        except Exception:  # noqa: BLE001 - a bug in the simulator must stop the node loudly
            if self._stop.is_set() or not self.context.ok():
                return  # shutting down: a publish into the closed context fails, as it may
            self.get_logger().fatal(f"camera simulator crashed:\n{traceback.format_exc()}")
            self.exit_code = EXIT_FAILED
            self.context.try_shutdown()

    def _frames(self) -> None:
        duration = self._values["sim_duration_s"] or math.inf
        rate = self._values["playback_rate"]
        assert self._simulator.start_time is not None  # set in __init__
        # stamps in integer nanoseconds from the start: a float time of 1.5e9 s is 0.24 µs coarse
        start_ns = round(self._simulator.start_time * NS_PER_S)
        origin: float | None = None  # paced: the monotonic time of the simulation's start
        k = 0
        while not self._stop.is_set() and k * self._period < duration:
            elapsed = k * self._period
            started = time.perf_counter()
            frame = self._simulator.render(elapsed)
            self._render_s = time.perf_counter() - started
            if self._live:
                wait = frame.time - time.time()
            elif rate > 0:
                origin = time.monotonic() - elapsed / rate if origin is None else origin
                wait = origin + elapsed / rate - time.monotonic()
            else:
                wait = 0.0
            if wait < 0.0 and (self._live or rate > 0):
                self._late += 1  # it rendered slower than its pace
            if wait > 0.0 and self._stop.wait(wait):
                return
            self._publish(frame, start_ns + round(elapsed * NS_PER_S))
            k += 1
        if not self._stop.is_set():
            self._state = "finished"
            self.get_logger().info(f"end of the simulation; {self._published} frames published, stopping")
            self._publish_diagnostics()
            if not self._stop.wait(END_LINGER_S):
                self.context.try_shutdown()

    def _publish(self, frame: CameraFrame, stamp_ns: int) -> None:
        sec, nanosec = divmod(stamp_ns, NS_PER_S)
        if self._clock_pub is not None:
            self._clock_pub.publish(Clock(clock=time_msg(sec * NS_PER_S + nanosec)))
        # the camera info first, so that a camera node has it in hand when the image comes
        self._info_pub.publish(camera_info(frame.intrinsics, sec, nanosec, self._frame_id))
        image = frame.image.astype(frame.image.dtype.newbyteorder("<"), copy=False)
        self._image_pub.publish(cdr.pack_image(
            sec, nanosec, self._frame_id, image.shape[0], image.shape[1], frame.encoding, False,
            image.strides[0], image.data.cast("B")))
        s = frame.sun_camera
        self._truth_pub.publish(Vector3Stamped(
            header=Header(stamp=time_msg(sec * NS_PER_S + nanosec), frame_id=self._frame_id),
            vector=Vector3(x=float(s[0]), y=float(s[1]), z=float(s[2]))))
        self._published += 1

    # -- diagnostics --------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        config = self._simulator.config
        level = diagnostics.WARN if self._late else diagnostics.OK
        message = f"{self._late} frames late" if self._late else self._state
        self._diagnostics_pub.publish(diagnostics.array(
            Header(stamp=self.get_clock().now().to_msg()),
            [diagnostics.status(f"{self.get_name()}: simulated camera", self._frame_id, level, message,
                                {"frames_published": self._published, "frames_late": self._late,
                                 "render_ms": f"{1e3 * self._render_s:.1f}", "state": self._state,
                                 # the truth a camera node's measured noise compares with
                                 "noise.gain_e_per_dn": f"{config.gain_e_per_dn:.4g}",
                                 "noise.read_noise_e": f"{config.read_noise_e:.4g}"})]))


main = main_of(NODE_NAME, CameraSimNode)
