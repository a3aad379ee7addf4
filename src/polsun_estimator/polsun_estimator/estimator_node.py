"""`ros2 run polsun_estimator estimator`: voltages in; polarization, sun_vector, sun_estimate out.

A thin shell over polsun_core.pipeline: parameters → SunEstimator → messages. Every output is
stamped with the voltages' stamp (the time of observation), so live, replayed and simulated
runs behave the same whatever the node clock is. In the composed head (`head_node`) the
driver hands its voltages to `on_voltages` directly instead of through the `voltages` topic.
"""
from __future__ import annotations

import bisect
import math
import threading
import time
from collections import Counter, deque

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import QuaternionStamped, Vector3, Vector3Stamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Header

from polsun_common import diagnostics
from polsun_common.parameters import HEAD_PARAMETERS, ParameterSpec, declare
from polsun_common.runner import main_of
from polsun_common.stamps import nanoseconds
from polsun_core.pipeline import (
    STATUS_NAMES,
    STATUS_OK,
    Estimate,
    EstimatorConfig,
    HeadGeometry,
    SunEstimator,
)
from polsun_msgs.msg import PolarizationArray, PolarizationMeasurement, SensorVoltages, SunEstimate

NODE_NAME = "polsun_estimator"
ORIENTATION_BUFFER = 256
# The SensorData profile (best effort, REP-2003) with a deep queue: after a stall of the
# machine (a few hundred ms seen here) the driver catches up in a burst faster than this node
# estimates, and at 1 kHz a second of cycles must wait here rather than be dropped.
VOLTAGES_QOS = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT,
                          durability=DurabilityPolicy.VOLATILE,
                          history=HistoryPolicy.KEEP_LAST, depth=1000)

ESTIMATOR_PARAMETERS = (
    ParameterSpec("solver", Parameter.Type.STRING,
                  "seed_lsq (seed eqs. 13-15), eigen (weighted TLS) or ml (maximum likelihood).",
                  default="ml"),
    ParameterSpec("min_degree_of_polarization", Parameter.Type.DOUBLE,
                  "Sensors seeing a degree of polarization below this are not used (cloud).",
                  default=0.05, floating_range=(0.0, 0.99)),
    ParameterSpec("voltage_noise_stddev", Parameter.Type.DOUBLE_ARRAY,
                  "V, 1σ of each channel: one value for all sensors or one per sensor.",
                  default=[0.005]),
    ParameterSpec("window_cycles", Parameter.Type.INTEGER,
                  "Cycles fused (needs head_orientation; 1 = current cycle only).",
                  default=1, integer_range=(1, 1000)),
    ParameterSpec("hemisphere_prior_axis", Parameter.Type.DOUBLE_ARRAY,
                  "The sun is taken on this axis' side when continuity cannot decide (head frame).",
                  default=[0.0, 0.0, 1.0]),
    ParameterSpec("horizon_margin_deg", Parameter.Type.DOUBLE,
                  "deg: nearer than this to the prior's horizon the sign is AMBIGUOUS.",
                  default=2.0, floating_range=(0.0, 45.0)),
    ParameterSpec("degeneracy_threshold", Parameter.Type.DOUBLE,
                  "Smallest accepted reciprocal condition of the Fisher information.",
                  default=1e-3, floating_range=(1e-12, 0.5)),
    ParameterSpec("chi2_significance", Parameter.Type.DOUBLE,
                  "False-alarm probability of the residual test that drops outlier sensors.",
                  default=1e-3, floating_range=(1e-12, 0.5)),
    ParameterSpec("orientation_wait_s", Parameter.Type.DOUBLE,
                  "s that voltages wait for the head orientation of their stamp when fusing "
                  "epochs (the two topics arrive in no fixed order).", default=0.2,
                  read_only=True, floating_range=(0.0, 10.0)),
    ParameterSpec("input_timeout_s", Parameter.Type.DOUBLE,
                  "s without voltages before diagnostics report the input lost.",
                  default=1.0, read_only=True, floating_range=(0.01, 3600.0)),
    ParameterSpec("diagnostics_period_s", Parameter.Type.DOUBLE,
                  "s, period of the /diagnostics status.", default=1.0, read_only=True,
                  floating_range=(0.05, 60.0)),
)
TUNABLE = {spec.name for spec in ESTIMATOR_PARAMETERS if not spec.read_only}


def estimator_config(values: dict) -> EstimatorConfig:
    """The core's config from parameter values; raises ValueError naming the bad field."""
    noise = tuple(values["voltage_noise_stddev"])
    return EstimatorConfig(
        solver=values["solver"],
        min_degree_of_polarization=values["min_degree_of_polarization"],
        voltage_noise_stddev=noise[0] if len(noise) == 1 else noise,
        window_cycles=values["window_cycles"],
        hemisphere_prior_axis=tuple(values["hemisphere_prior_axis"]),
        horizon_margin=math.radians(values["horizon_margin_deg"]),
        degeneracy_threshold=values["degeneracy_threshold"],
        chi2_significance=values["chi2_significance"],
    )


def estimate_messages(estimate: Estimate, header: Header, with_polarization: bool = True
                      ) -> tuple[PolarizationArray | None, SunEstimate, Vector3Stamped | None]:
    """The outputs of one cycle; process_bag uses it too, so live and offline give equal messages.

    The sun_vector is None unless the status is OK: only a vector the estimator stands
    behind goes to consumers of the plain vector. The polarization array, the costliest to
    build, is None unless asked for.
    """
    polarization = PolarizationArray(header=header, measurements=[
        PolarizationMeasurement(
            sensor_id=m.sensor_id, angle=m.phi, angle_stddev=m.phi_stddev, degree=m.degree,
            e_vector=Vector3(x=m.e_vector[0], y=m.e_vector[1], z=m.e_vector[2]), used=m.used)
        for m in estimate.measurements]) if with_polarization else None
    direction = Vector3(x=float(estimate.direction[0]), y=float(estimate.direction[1]),
                        z=float(estimate.direction[2]))
    sun_estimate = SunEstimate(
        header=header, direction=direction,
        covariance=[float(c) for c in estimate.covariance],
        azimuth=estimate.azimuth, elevation=estimate.elevation,
        azimuth_stddev=estimate.azimuth_stddev, elevation_stddev=estimate.elevation_stddev,
        sensors_used=[m.sensor_id for m in estimate.measurements if m.used],
        solver=estimate.solver, status=estimate.status, chi2=estimate.chi2)
    sun_vector = (Vector3Stamped(header=header, vector=direction)
                  if estimate.status == STATUS_OK else None)
    return polarization, sun_estimate, sun_vector


class OrientationBuffer:
    """Recent head orientations by stamp (ns), matched to the voltages of the same instant."""

    def __init__(self, size: int = ORIENTATION_BUFFER) -> None:
        self._stamps: deque[int] = deque(maxlen=size)
        self._quaternions: deque[tuple[float, float, float, float]] = deque(maxlen=size)

    def add(self, stamp: int, quaternion: tuple[float, float, float, float]) -> None:
        if self._stamps and stamp < self._stamps[-1]:
            # Time went backwards (a replay restarted): the old attitudes no longer apply.
            self._stamps.clear()
            self._quaternions.clear()
        self._stamps.append(stamp)
        self._quaternions.append(quaternion)

    def at(self, stamp: int) -> tuple[float, float, float, float] | None:
        """The latest orientation at or before the stamp; None without any."""
        index = bisect.bisect_right(self._stamps, stamp) - 1
        return self._quaternions[index] if index >= 0 else None

    def reached(self, stamp: int) -> bool:
        """True once an orientation stamped at or after `stamp` has arrived."""
        return bool(self._stamps) and self._stamps[-1] >= stamp

    def __bool__(self) -> bool:
        return bool(self._stamps)


class EstimatorNode(Node):
    def __init__(self, subscribe_voltages: bool = True, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        # Voltages may come from another thread (the composed head's frame reader) while the
        # timers and parameter callbacks run on the executor: one lock over the estimate path.
        self._lock = threading.Lock()
        head = declare(self, HEAD_PARAMETERS)
        self._values = declare(self, ESTIMATOR_PARAMETERS)
        self._frame_id = head["frame_id"]
        self._geometry = HeadGeometry.from_degrees(
            head["sensor_ids"], head["mount_azimuth_deg"], head["mount_elevation_deg"],
            head["unit_angle_deg"])
        self._estimator = SunEstimator(self._geometry, estimator_config(self._values))
        self._pending: SunEstimator | None = None
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        self._polarization_pub = self.create_publisher(PolarizationArray, "polarization", 10)
        self._sun_vector_pub = self.create_publisher(Vector3Stamped, "sun_vector", 10)
        self._sun_estimate_pub = self.create_publisher(SunEstimate, "sun_estimate", 10)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        if subscribe_voltages:
            self.create_subscription(SensorVoltages, "voltages", self.on_voltages, VOLTAGES_QOS)
        self._orientation_sub = None
        self._orientations = OrientationBuffer()
        self._sync_orientation_subscription()
        # Voltages waiting for their head orientation, oldest first, with their arrival time.
        self._waiting: deque[tuple[SensorVoltages, float]] = deque()
        # Releases voltages whose orientation never came (orientation_wait_s).
        self.create_timer(0.05, self._release_waiting)

        self._cycles = 0
        self._cycles_at_last_report = 0
        self._status_counts: Counter[str] = Counter()
        self._dropped: Counter[str] = Counter()
        self._ignored_sensors = 0
        self._last_report = self.get_clock().now()
        self._last_input = self._last_report
        self.create_timer(self._values["diagnostics_period_s"], self._publish_diagnostics)
        self.get_logger().info(
            f"estimating the sun from {self._geometry.size} sensors with solver "
            f"'{self._values['solver']}'")

    # -- parameters: validate in the on-set callback, apply in the post-set one --------------
    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        changed = {p.name: p.value for p in parameters if p.name in TUNABLE}
        if not changed:
            return SetParametersResult(successful=True)
        try:
            self._pending = SunEstimator(self._geometry,
                                         estimator_config({**self._values, **changed}))
        except ValueError as error:
            self._pending = None
            return SetParametersResult(successful=False, reason=str(error))
        with self._lock:
            self._values.update(changed)
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        if self._pending is not None:
            with self._lock:
                self._estimator, self._pending = self._pending, None
            self._sync_orientation_subscription()
            self.get_logger().info(
                "estimator settings now: " + ", ".join(
                    f"{p.name}={p.value}" for p in parameters if p.name in TUNABLE))

    # -- inputs -------------------------------------------------------------------------------
    def _sync_orientation_subscription(self) -> None:
        """Listen to head_orientation only while epochs are fused: at 1 kHz it is not free."""
        fusing = self._values["window_cycles"] > 1
        if fusing and self._orientation_sub is None:
            # Reliable and deep: a dropped attitude would rotate an epoch into the wrong frame.
            self._orientation_sub = self.create_subscription(
                QuaternionStamped, "head_orientation", self._on_orientation,
                QoSProfile(depth=ORIENTATION_BUFFER))
        elif not fusing and self._orientation_sub is not None:
            self.destroy_subscription(self._orientation_sub)
            self._orientation_sub = None

    def _on_orientation(self, msg: QuaternionStamped) -> None:
        q = msg.quaternion
        with self._lock:
            self._orientations.add(nanoseconds(msg.header.stamp), (q.x, q.y, q.z, q.w))
            self._release_ready()

    def _orientation_at(self, stamp: int) -> tuple[float, float, float, float] | None:
        """The head orientation for the window (None when the window is off)."""
        if self._values["window_cycles"] <= 1:
            return None
        return self._orientations.at(stamp)

    def on_voltages(self, msg: SensorVoltages) -> None:
        """One cycle's voltages: estimated now, or once the head orientation of its stamp
        is in (when fusing epochs)."""
        with self._lock:
            self._last_input = self.get_clock().now()
            self._waiting.append((msg, time.monotonic()))
            self._release_ready()

    def _release_waiting(self) -> None:
        with self._lock:
            self._release_ready()

    def _release_ready(self) -> None:
        """Estimate the waiting voltages, in order, as their orientation arrives or times out."""
        # Before the first orientation, ask the graph whether one is coming (once one has
        # arrived, the cheap test decides).
        fusing = self._values["window_cycles"] > 1 and (
            bool(self._orientations) or self.count_publishers("head_orientation") > 0)
        while self._waiting:
            msg, arrived = self._waiting[0]
            if fusing and not self._orientations.reached(nanoseconds(msg.header.stamp)) \
                    and time.monotonic() - arrived < self._values["orientation_wait_s"]:
                return
            self._waiting.popleft()
            self._estimate(msg)

    def _estimate(self, msg: SensorVoltages) -> None:
        sensors = msg.sensors
        estimate = self._estimator.estimate(
            [c.sensor_id for c in sensors], [c.u1 for c in sensors], [c.u2 for c in sensors],
            [c.status for c in sensors], self._orientation_at(nanoseconds(msg.header.stamp)))
        header = Header(stamp=msg.header.stamp, frame_id=msg.header.frame_id or self._frame_id)
        self._count(estimate)
        polarization, sun_estimate, sun_vector = estimate_messages(
            estimate, header, self._polarization_pub.get_subscription_count() > 0)
        # The plain vector first: it is what a navigation stack waits for.
        if sun_vector is not None:
            self._sun_vector_pub.publish(sun_vector)
        self._sun_estimate_pub.publish(sun_estimate)
        if polarization is not None:
            self._polarization_pub.publish(polarization)

    def _count(self, estimate) -> None:
        self._cycles += 1
        self._status_counts[STATUS_NAMES.get(estimate.status, str(estimate.status))] += 1
        self._ignored_sensors += estimate.sensors_ignored
        for m in estimate.measurements:
            if not m.used:
                self._dropped[f"{m.sensor_id}:{m.reason}"] += 1

    # -- diagnostics --------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        with self._lock:
            self._publish_diagnostics_locked()

    def _publish_diagnostics_locked(self) -> None:
        now = self.get_clock().now()
        elapsed = (now - self._last_report).nanoseconds * 1e-9
        rate = (self._cycles - self._cycles_at_last_report) / elapsed if elapsed > 0 else 0.0
        self._last_report, self._cycles_at_last_report = now, self._cycles
        bad = self._cycles - self._status_counts["ok"]
        silent_s = (now - self._last_input).nanoseconds * 1e-9
        if self._cycles == 0:
            level, message = diagnostics.STALE, "no voltages received yet"
        elif silent_s > self._values["input_timeout_s"]:
            level, message = diagnostics.ERROR, f"no voltages for {silent_s:.1f} s"
        elif bad and self._status_counts["ok"] == 0:
            level, message = diagnostics.ERROR, "no usable sun estimate"
        elif self._dropped or bad:
            level, message = diagnostics.WARN, "sensors dropped or estimates flagged"
        else:
            level, message = diagnostics.OK, "ok"
        values = {"rate_hz": f"{rate:.2f}", "cycles": self._cycles,
                  "solver": self._values["solver"],
                  "sensors_not_in_geometry": self._ignored_sensors}
        values.update({f"status.{name}": self._status_counts[name]
                       for name in STATUS_NAMES.values()})
        values.update({f"dropped.{key}": count for key, count in sorted(self._dropped.items())})
        self._diagnostics_pub.publish(diagnostics.array(
            Header(stamp=now.to_msg()),
            [diagnostics.status(f"{self.get_name()}: sun estimate", self._frame_id, level,
                                message, values)]))


main = main_of(NODE_NAME, EstimatorNode)
