"""`ros2 run polsun_estimator estimator`: voltages in; polarization, sun_vector, sun_estimate out.

A thin shell over polsun_core.pipeline: parameters → SunEstimator → messages. Every output is
stamped with the voltages' stamp (the time of observation), so live, replayed and simulated
runs behave the same whatever the node clock is. `voltages` is taken as its CDR bytes and
unpacked straight into the values the estimator takes (`cdr.unpack_voltages`: no rclpy
message is built); malformed bytes are counted by reason and reported on /diagnostics. In the
composed head (`head_node`) the driver hands the same values to `on_voltages` directly instead
of through the `voltages` topic.
With `ephemeris_sign` the sign's evidence is the ephemeris sun's elevation at the stamp and
site, given the head orientation of the stamp (else the hemisphere prior decides).
The head orientation at each cycle's stamp (for the window and the ephemeris sign) is
interpolated between the `head_orientation` samples around it (polsun_core.attitude; a cycle
waits up to `attitude_wait_s` for the sample after its stamp), and each cycle goes through
polsun_core.moving_head.estimate_cycle, as process_bag runs it.
"""
from __future__ import annotations

import threading
import time
from collections import Counter

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import QuaternionStamped, Vector3Stamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription
from std_msgs.msg import Header
from visualization_msgs.msg import MarkerArray

from polsun_common import cdr, diagnostics, inputs
from polsun_common.attitude_parameters import ATTITUDE_PARAMETERS, attitude_config
from polsun_common.calibration_parameters import CALIBRATION_PARAMETERS, calibration
from polsun_common.inputs import InputGuard
from polsun_common.listening import listened
from polsun_common.markers import MARKER_PARAMETERS, MarkerThrottle, sun_markers
from polsun_common.messages import estimate_cdr, polarization_message
from polsun_common.parameters import HEAD_PARAMETERS, SITE_PARAMETERS, ConfigError, declare, listed_options
from polsun_common.runner import destroyed_on_failure, main_of
from polsun_common.stamps import NS_PER_S
from polsun_core.attitude import Attitude, AttitudeBuffer, AttitudeStatus
from polsun_core.calibrated_head import CalibratedEstimator, estimator_for
from polsun_core.ephemeris import SunTrack
from polsun_core.head import EstimateStatus, HeadGeometry, status_label
from polsun_core.moving_head import CycleEstimate, Waiting, estimate_cycle
from polsun_core.pipeline import Estimate, SunEstimator
from polsun_estimator.estimator_parameters import ESTIMATOR_PARAMETERS, NODE_NAME, TUNABLE, estimator_config
from polsun_msgs.msg import PolarizationArray, SensorVoltages, SunEstimate

ORIENTATION_QUEUE = 256
UNKNOWN_COVARIANCE = [0.0] * 9
"""head_orientation's covariance: QuaternionStamped has none (sensor_msgs/Imu's all-zeros)."""
# The SensorData profile (best effort, REP-2003) with a deep queue: after a stall of the
# machine (a few hundred ms seen here) the driver catches up in a burst faster than this node
# estimates, and at 1 kHz a second of cycles must wait here rather than be dropped.
VOLTAGES_QOS = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT,
                          durability=DurabilityPolicy.VOLATILE,
                          history=HistoryPolicy.KEEP_LAST, depth=1000)

class EstimatorNode(Node):
    @destroyed_on_failure
    def __init__(self, subscribe_voltages: bool = True, **kwargs) -> None:
        super().__init__(NODE_NAME, **listed_options(kwargs))
        # Voltages may come from another thread (the composed head's frame reader) while the
        # timers and parameter callbacks run on the executor: one lock over the estimate path.
        self._lock = threading.Lock()
        head = declare(self, HEAD_PARAMETERS)
        self._values = {**head, **declare(self, ESTIMATOR_PARAMETERS),
                        **declare(self, MARKER_PARAMETERS)}
        self._values.update(declare(self, ATTITUDE_PARAMETERS))
        # The site is needed (and declared) only for the ephemeris sign.
        self._ephemeris: SunTrack | None = None
        if self._values["ephemeris_sign"]:
            site = declare(self, SITE_PARAMETERS)
            self._ephemeris = SunTrack(site["latitude_deg"], site["longitude_deg"], site["altitude_m"])
        # head_orientation (QuaternionStamped) reports no covariance: its samples are known only
        # up to the motion between them, which is what the window needs.
        self._attitudes = AttitudeBuffer(attitude_config(self._values))
        self._attitude_lookups: Counter[str] = Counter()
        """Cycles by what the head orientation at their stamp was (ok, or why there was none)."""
        self._frame_id = head["frame_id"]
        self._geometry = HeadGeometry.from_degrees(
            head["sensor_ids"], head["mount_azimuth_deg"], head["mount_elevation_deg"],
            head["unit_angle_deg"])
        # a calibration file passed after the head's: applied before the inversion, and its
        # uncertainty in every estimate's covariance
        self._calibration = calibration(head, declare(self, CALIBRATION_PARAMETERS))
        self._estimator = estimator_for(self._geometry, estimator_config(self._values), self._calibration)
        self._pending: SunEstimator | CalibratedEstimator | None = None
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        self._polarization_pub, self._polarization_listeners = listened(
            self.create_publisher, PolarizationArray, "polarization", 10)
        self._sun_vector_pub = self.create_publisher(Vector3Stamped, "sun_vector", 10)
        self._sun_estimate_pub = self.create_publisher(SunEstimate, "sun_estimate", 10)
        self._markers_pub, self._markers_listeners = listened(self.create_publisher, MarkerArray,
                                                              "sun_markers", 10)
        self._markers_throttle = MarkerThrottle(self._values["markers_period_s"])
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # Every input checked where it enters, every callback guarded (polsun_common.inputs).
        self._inputs = InputGuard(self)
        if subscribe_voltages:
            self._inputs.subscribe(SensorVoltages, "voltages", self._on_voltages_cdr, VOLTAGES_QOS,
                                   raw=True)
        self._orientation_sub: Subscription | None = None
        self._sync_orientation_subscription()
        # Voltages waiting for the head orientation after their stamp, oldest first.
        self._waiting: Waiting[cdr.Voltages] = Waiting(self._values["attitude_wait_s"])
        # Releases voltages whose orientation never came (attitude_wait_s).
        self._inputs.timer(0.05, self._release_waiting, "orientation_wait")

        self._cycles = 0
        self._cycles_at_last_report = 0
        self._status_counts: Counter[int] = Counter()
        """Estimates by status code (labelled only for diagnostics: a label costs per cycle)."""
        self._dropped: Counter[str] = Counter()
        self._ignored_sensors = 0
        self._last_report = self.get_clock().now()
        # On the monotonic clock, as the queue's arrival times: a stall of the input, whatever
        # the (simulated) node clock does, and no rclpy Time made per cycle.
        self._last_input = time.monotonic()
        self._inputs.timer(self._values["diagnostics_period_s"], self._publish_diagnostics,
                           "diagnostics")
        self.get_logger().info(
            f"estimating the sun from {self._geometry.size} sensors with solver "
            f"'{self._values['solver']}'{', calibrated' if self._calibration else ''}")

    # -- parameters: validate in the on-set callback, apply in the post-set one --------------
    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        try:
            changed = {p.name: TUNABLE[p.name].value(p.value) for p in parameters if p.name in TUNABLE}
        except ConfigError as error:
            return SetParametersResult(successful=False, reason=str(error))
        if not changed:
            return SetParametersResult(successful=True)
        try:
            self._pending = estimator_for(self._geometry, estimator_config({**self._values, **changed}),
                                          self._calibration)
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
    def _uses_orientation(self) -> bool:
        return self._values["window_cycles"] > 1 or self._ephemeris is not None

    def _sync_orientation_subscription(self) -> None:
        """Listen to head_orientation only while epochs are fused or the ephemeris gives the
        sign: at 1 kHz it is not free."""
        fusing = self._uses_orientation()
        if fusing and self._orientation_sub is None:
            # Reliable and deep: a dropped attitude would rotate an epoch into the wrong frame.
            self._orientation_sub = self._inputs.subscribe(
                QuaternionStamped, "head_orientation", self._on_orientation,
                QoSProfile(depth=ORIENTATION_QUEUE))
        elif not fusing and self._orientation_sub is not None:
            self.destroy_subscription(self._orientation_sub)
            self._orientation_sub = None

    def _on_orientation(self, msg: QuaternionStamped) -> None:
        if msg.header.frame_id != self._values["world_frame_id"]:
            raise inputs.Rejected("frame_id", f"frame_id '{msg.header.frame_id}', not the world's "
                                  f"'{self._values['world_frame_id']}' (world_frame_id)")
        stamp = inputs.stamp(msg.header.stamp, self.get_clock().now().nanoseconds)
        orientation = inputs.quaternion(msg.quaternion)
        with self._lock:
            self._attitudes.add(stamp, orientation, UNKNOWN_COVARIANCE)
            self._release_ready()

    def _on_voltages_cdr(self, data: bytes) -> None:
        """`voltages` as received: unpacked, or rejected (counted by reason) when malformed."""
        try:
            voltages = cdr.unpack_voltages(data)
        except cdr.CdrError as error:
            raise inputs.Rejected(error.reason, str(error)) from None
        self.on_voltages(voltages)

    def on_voltages(self, voltages: cdr.Voltages) -> None:
        """One cycle's voltages: estimated now, or once the head orientation of its stamp
        is in (when fusing epochs)."""
        with self._lock:
            self._last_input = time.monotonic()
            self._waiting.add(voltages, self._last_input)
            self._release_ready()

    def _release_waiting(self) -> None:
        with self._lock:
            self._release_ready()

    def _release_ready(self) -> None:
        """Estimate the waiting voltages, in order, as their orientation arrives or times out."""
        # Before the first orientation, ask the graph whether one is coming (once one has
        # arrived, the cheap test decides).
        fusing = self._uses_orientation() and (
            bool(len(self._attitudes)) or self.count_publishers("head_orientation") > 0)
        attitudes = self._attitudes if fusing else None
        for voltages, cycle in self._waiting.release(
                time.monotonic(), lambda v, waited: self._cycle(v, attitudes, waited)):
            # One cycle that cannot be published costs that cycle, never the node.
            with self._inputs.handling("voltages", voltages):
                self._publish(voltages, cycle)

    def _cycle(self, voltages: cdr.Voltages, attitudes: AttitudeBuffer | None,
               waited: bool) -> CycleEstimate | AttitudeStatus | None:
        stamp_ns = voltages.sec * NS_PER_S + voltages.nanosec
        with self._inputs.handling("voltages", voltages):
            return estimate_cycle(self._estimator, stamp_ns, voltages.sensor_ids, voltages.u1,
                                  voltages.u2, voltages.status, attitudes, self._ephemeris, waited)
        return None  # the guard counted it: the cycle is dropped

    def _publish(self, voltages: cdr.Voltages, cycle: CycleEstimate | AttitudeStatus | None) -> None:
        if not isinstance(cycle, CycleEstimate):
            return
        estimate = cycle.estimate
        if cycle.attitude is not None:
            found = cycle.attitude
            self._attitude_lookups["ok" if isinstance(found, Attitude) else found.label] += 1
        sec, nanosec = voltages.sec, voltages.nanosec
        stamp_ns = sec * NS_PER_S + nanosec
        frame_id = voltages.frame_id or self._frame_id
        self._count(estimate)
        sun_estimate, sun_vector = estimate_cdr(estimate, sec, nanosec, frame_id)
        # The plain vector first: it is what a navigation stack waits for.
        if sun_vector is not None:
            self._sun_vector_pub.publish(sun_vector)
        if sun_estimate is None:
            self._inputs.drop("sun_estimate", "not_finite")
        else:
            self._sun_estimate_pub.publish(sun_estimate)
        if self._polarization_listeners:
            self._polarization_pub.publish(
                polarization_message(estimate, self._header(sec, nanosec, frame_id)))
        self._publish_markers(estimate, stamp_ns, frame_id)

    @staticmethod
    def _header(sec: int, nanosec: int, frame_id: str) -> Header:
        return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id)

    def _publish_markers(self, estimate: Estimate, stamp_ns: int, frame_id: str) -> None:
        """Built only while someone looks, and at most once per markers_period_s of stamps."""
        if self._markers_listeners and self._markers_throttle.due(stamp_ns):
            sec, nanosec = divmod(stamp_ns, NS_PER_S)
            self._markers_pub.publish(sun_markers(estimate, self._geometry,
                                                  self._header(sec, nanosec, frame_id)))

    def _count(self, estimate: Estimate) -> None:
        self._cycles += 1
        self._status_counts[estimate.status] += 1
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
        statuses: Counter[str] = Counter()
        for code, count in self._status_counts.items():
            statuses[status_label(code)] += count
        bad = self._cycles - statuses["ok"]
        silent_s = time.monotonic() - self._last_input
        if self._cycles == 0 and self._inputs.any():
            level, message = diagnostics.ERROR, "every input message was rejected"
        elif self._cycles == 0:
            level, message = diagnostics.STALE, "no voltages received yet"
        elif silent_s > self._values["input_timeout_s"]:
            level, message = diagnostics.ERROR, f"no voltages for {silent_s:.1f} s"
        elif bad and statuses["ok"] == 0:
            level, message = diagnostics.ERROR, "no usable sun estimate"
        elif self._dropped or bad:
            level, message = diagnostics.WARN, "sensors dropped or estimates flagged"
        elif self._inputs.any():
            level, message = diagnostics.WARN, "input messages rejected"
        else:
            level, message = diagnostics.OK, "ok"
        values = {"rate_hz": f"{rate:.2f}", "cycles": self._cycles,
                  "solver": self._values["solver"],
                  "sensors_not_in_geometry": self._ignored_sensors}
        values.update(self._inputs.values())
        values.update({f"status.{name}": statuses[name]
                       for name in (status.label for status in EstimateStatus)})
        values.update({f"dropped.{key}": count for key, count in sorted(self._dropped.items())})
        values.update({f"attitude.{key}": n for key, n in sorted(self._attitude_lookups.items())})
        if self._uses_orientation():
            values.update({f"head_orientation.{k}": n for k, n in sorted(self._attitudes.counts.items())})
            values["head_orientation.restarts"] = self._attitudes.restarts
        check = self._estimator.model_error_state()
        if check is not None:
            values.update({"model_error.active": str(check.active).lower(),
                           "model_error.chi2_per_dof": f"{check.chi2_per_dof:.3f}",
                           "model_error.degree_chi2_per_dof": f"{check.degree_chi2_per_dof:.3f}",
                           "model_error.covariance_inflation": f"{check.covariance_inflation:.3f}"})
        sky = self._estimator.sky_state()
        if sky is not None:
            values.update({"sky.covariance_inflation": f"{sky.covariance_inflation:.3f}",
                           "sky.chi2_per_dof": f"{sky.chi2_per_dof:.3f}",
                           "sky.model_error_deg": f"{sky.model_error_deg:.3f}",
                           "sky.neutral_point_distance_deg": f"{sky.neutral_point_distance_deg:.3f}",
                           "sky.neutral_point_distance_stddev_deg":
                               f"{sky.neutral_point_distance_stddev_deg:.3f}"})
        self._diagnostics_pub.publish(diagnostics.array(
            Header(stamp=now.to_msg()),
            [diagnostics.status(f"{self.get_name()}: sun estimate", self._frame_id, level,
                                message, values)]))


main = main_of(NODE_NAME, EstimatorNode)
