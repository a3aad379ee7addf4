"""`ros2 run polsun_estimator monitor`: once a second, the estimated sun beside the simulator's
truth, the angular error, the error the estimator predicted (1σ), and the running NEES.

Estimates and truths are paired by stamp: both carry the time of observation of one cycle.
"""
from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np
from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data

from polsun_common import inputs
from polsun_common.inputs import InputGuard
from polsun_common.parameters import ParameterSpec, declare, listed_options
from polsun_common.runner import destroyed_on_failure, main_of
from polsun_common.stamps import nanoseconds
from polsun_core import information
from polsun_core.geometry import azimuth_elevation
from polsun_core.head import status_label
from polsun_msgs.msg import SunEstimate

NODE_NAME = "polsun_monitor"
PENDING_LIMIT = 1000

MONITOR_PARAMETERS = (
    ParameterSpec("print_period_s", Parameter.Type.DOUBLE, "s, period of the printed lines.",
                  default=1.0, read_only=True, floating_range=(0.05, 3600.0)),
)


class MonitorNode(Node):
    @destroyed_on_failure
    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **listed_options(kwargs))
        values = declare(self, MONITOR_PARAMETERS)
        self._estimates: OrderedDict[int, SunEstimate] = OrderedDict()
        self._truths: OrderedDict[int, np.ndarray] = OrderedDict()
        # Every input checked where it enters, every callback guarded (polsun_common.inputs).
        self._inputs = InputGuard(self)
        self._inputs.subscribe(SunEstimate, "sun_estimate", self._on_estimate, qos_profile_sensor_data)
        self._inputs.subscribe(Vector3Stamped, "sun_vector_truth", self._on_truth,
                               qos_profile_sensor_data)
        self._last: tuple[SunEstimate, np.ndarray] | None = None
        self._paired = 0
        self._flagged = 0
        self._sum_error2 = 0.0
        self._sum_nees = 0.0
        self._inputs.timer(values["print_period_s"], self._print, "print")
        print(f"{'stamp':>17} {'status':>12} {'az_est':>8} {'el_est':>8} {'az_true':>8} "
              f"{'el_true':>8} {'err_deg':>8} {'1σ_deg':>7} {'rms_deg':>8} {'NEES':>6} {'n':>6}",
              flush=True)

    def _on_estimate(self, msg: SunEstimate) -> None:
        if msg.status == SunEstimate.STATUS_OK:
            inputs.sun_estimate(msg)  # only estimates that pass are scored
        self._pair(nanoseconds(msg.header.stamp), estimate=msg)

    def _on_truth(self, msg: Vector3Stamped) -> None:
        self._pair(nanoseconds(msg.header.stamp), truth=inputs.unit_vector(msg.vector, "truth"))

    def _pair(self, stamp: int, estimate: SunEstimate | None = None,
              truth: np.ndarray | None = None) -> None:
        if estimate is not None:
            truth = self._truths.pop(stamp, None)
            if truth is None:
                self._remember(self._estimates, stamp, estimate)
                return
        else:
            estimate = self._estimates.pop(stamp, None)
            if estimate is None:
                self._remember(self._truths, stamp, truth)
                return
        if truth is not None:
            self._score(estimate, truth)

    @staticmethod
    def _remember(pending: OrderedDict, stamp: int, value) -> None:
        pending[stamp] = value
        while len(pending) > PENDING_LIMIT:
            pending.popitem(last=False)

    def _score(self, estimate: SunEstimate, truth: np.ndarray) -> None:
        self._last = (estimate, truth)
        if estimate.status != SunEstimate.STATUS_OK:
            self._flagged += 1
            return
        d = estimate.direction
        direction = np.array([d.x, d.y, d.z])
        error = math.acos(min(1.0, max(-1.0, float(direction @ truth))))
        self._paired += 1
        self._sum_error2 += error**2
        self._sum_nees += float(information.nees_from_covariance(direction, truth,
                                                                  np.asarray(estimate.covariance)))

    def _print(self) -> None:
        if self._last is None:
            print("waiting for sun_estimate and sun_vector_truth ...", flush=True)
            return
        estimate, truth = self._last
        d = estimate.direction
        direction = np.array([d.x, d.y, d.z])
        az_true, el_true = (math.degrees(float(a)) for a in azimuth_elevation(truth))
        stamp = nanoseconds(estimate.header.stamp) * 1e-9
        status = status_label(estimate.status)
        if estimate.status == SunEstimate.STATUS_OK:
            error = math.degrees(math.acos(min(1.0, max(-1.0, float(direction @ truth)))))
            sigma = math.degrees(math.sqrt(max(0.0, float(np.trace(
                np.asarray(estimate.covariance).reshape(3, 3))))))
            estimated = (f"{math.degrees(estimate.azimuth):8.3f} "
                         f"{math.degrees(estimate.elevation):8.3f}")
            scored = f"{error:8.4f} {sigma:7.4f}"
        else:
            estimated, scored = f"{'-':>8} {'-':>8}", f"{'-':>8} {'-':>7}"
        if self._paired:
            rms = math.degrees(math.sqrt(self._sum_error2 / self._paired))
            running = f"{rms:8.4f} {self._sum_nees / self._paired:6.2f}"
        else:
            running = f"{'-':>8} {'-':>6}"
        print(f"{stamp:17.3f} {status:>12} {estimated} {az_true:8.3f} {el_true:8.3f} "
              f"{scored} {running} {self._paired:6d}", flush=True)

    def close(self) -> None:
        if self._paired:
            rms = math.degrees(math.sqrt(self._sum_error2 / self._paired))
            print(f"summary: {self._paired} estimates scored, {self._flagged} flagged; "
                  f"RMS angular error {rms:.4f} deg, mean NEES {self._sum_nees / self._paired:.2f} "
                  f"(2 expected)", flush=True)


main = main_of(NODE_NAME, MonitorNode)
