"""Messages checked where they enter a node, once per message type, and every callback guarded.

A navigation stack runs for hours: one corrupt message from a flaky IMU driver or GNSS receiver
must cost that message, not the node, and never reach the stack that fuses the node's output.

- The checks (`quaternion`, `covariance`, `stamp`, `fix`, `sun_estimate`) return the values a
  node uses, or raise `Rejected` with a short reason. A rejected message changes no state.
- `InputGuard` makes a node's subscriptions and timers: each callback runs guarded, so a
  `Rejected` is counted by topic and reason with a throttled warning, and any other exception
  is logged with the topic and a short summary of the message, counted, and the node carries
  on. Outputs that fail their check (`finite`) are dropped and counted the same way.
  `values()` gives the counts for /diagnostics.
"""
from __future__ import annotations

import contextlib
import math
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.subscription import Subscription
from rclpy.timer import Timer

from polsun_common.stamps import NS_PER_S

QUATERNION_TOLERANCE = 1e-2
"""|q| within 1 ± this is renormalised (float32 IMU drivers and rounding); beyond, rejected."""
UNIT_TOLERANCE = 1e-6
"""A sun estimate's direction must be this close to unit length (the estimator's are to 1e-15)."""
SYMMETRY_TOLERANCE = 1e-9
"""Largest |C − Cᵀ| relative to the largest |C| of a covariance taken as symmetric."""
COVARIANCE_MAX = 1e6
"""Largest magnitude of a covariance's element: the covariances polsun takes are of angles and
unit vectors (rad², a few at most); one of 1e308 is corrupt, and would overflow on the way."""
EIGENVALUE_TOLERANCE = 1e-9
"""Smallest eigenvalue of a covariance, relative to its largest, taken as zero (rounding of a
rank-deficient covariance such as a unit vector's) rather than negative."""
ALTITUDE_RANGE_M = (-1000.0, 100000.0)
"""A fix's altitude outside this is rejected (the site parameters' own range)."""
STAMP_FUTURE_S = 60.0
"""A stamp further than this ahead of the node's clock is rejected: a corrupt stamp would
otherwise look like the newest sample and push every real one out."""
WARNING_PERIOD_S = 1.0
SUMMARY_CHARS = 200
STATUS_FIX = 0
"""sensor_msgs/NavSatStatus STATUS_FIX: the lowest status that carries a position."""


class Rejected(ValueError):
    """A message a node does not use; `reason` is its diagnostics key, the text says why."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


def quaternion(q: Any, name: str = "quaternion") -> tuple[float, float, float, float]:
    """A geometry_msgs/Quaternion as (x, y, z, w) of unit norm."""
    values = (float(q.x), float(q.y), float(q.z), float(q.w))
    if not all(math.isfinite(v) for v in values):
        raise Rejected(f"{name}_not_finite", f"{name} {values} is not finite")
    norm = math.sqrt(sum(v * v for v in values))
    if not abs(norm - 1.0) <= QUATERNION_TOLERANCE:
        raise Rejected(f"{name}_not_unit", f"{name} {values} has norm {norm:.6g}, not 1")
    return (values[0] / norm, values[1] / norm, values[2] / norm, values[3] / norm)


def covariance(values: Sequence[float], name: str = "covariance") -> np.ndarray | None:
    """A row-major 3×3 covariance (REP-103), or None where its first element is −1 (REP-145:
    not reported). All zeros is returned as it is: sensor_msgs/Imu's "unknown", which the
    node replaces by its parameter."""
    c = np.asarray(values, dtype=float)
    if c.shape != (9,):
        raise Rejected(f"{name}_size", f"{name} has {c.size} elements, not 9")
    if c[0] == -1.0:
        return None
    if not np.all(np.isfinite(c)):
        raise Rejected(f"{name}_not_finite", f"{name} is not finite")
    c = c.reshape(3, 3)
    scale = float(np.max(np.abs(c)))
    if scale > COVARIANCE_MAX:
        raise Rejected(f"{name}_too_large", f"{name} has an element of {scale:.3g}, above {COVARIANCE_MAX:g}")
    if float(np.max(np.abs(c - c.T))) > SYMMETRY_TOLERANCE * scale:
        raise Rejected(f"{name}_not_symmetric", f"{name} is not symmetric")
    smallest = float(np.linalg.eigvalsh(c)[0]) if scale > 0.0 else 0.0
    if smallest < -EIGENVALUE_TOLERANCE * scale:
        raise Rejected(f"{name}_not_positive_semidefinite",
                       f"{name} has a negative eigenvalue ({smallest:.3g})")
    return c


def stamp(stamp_msg: Any, now_ns: int) -> int:
    """A header stamp in ns: not zero (no time of observation) and not far ahead of the node's
    clock (which is 0 until a simulated clock has started: then nothing is ahead of it)."""
    ns = int(stamp_msg.sec) * NS_PER_S + int(stamp_msg.nanosec)
    if ns == 0:
        raise Rejected("stamp_zero", "the stamp is zero: no time of observation")
    if now_ns > 0 and ns > now_ns + round(STAMP_FUTURE_S * NS_PER_S):
        raise Rejected("stamp_in_future",
                       f"the stamp is {(ns - now_ns) / NS_PER_S:.3g} s ahead of the node's clock")
    return ns


def fix(msg: Any) -> tuple[float, float, float]:
    """A sensor_msgs/NavSatFix's (latitude, longitude, altitude); the altitude is NaN where the
    fix has none (the message's own convention for a 2-D fix)."""
    if msg.status.status < STATUS_FIX:
        raise Rejected("no_fix", f"status {msg.status.status}: no position")
    latitude, longitude, altitude = float(msg.latitude), float(msg.longitude), float(msg.altitude)
    if not -90.0 <= latitude <= 90.0:  # NaN compares False
        raise Rejected("latitude", f"latitude {latitude} is not in [-90, 90]")
    if not -180.0 <= longitude <= 180.0:
        raise Rejected("longitude", f"longitude {longitude} is not in [-180, 180]")
    low, high = ALTITUDE_RANGE_M
    if not (math.isnan(altitude) or low <= altitude <= high):
        raise Rejected("altitude", f"altitude {altitude} m is not in [{low:g}, {high:g}]")
    return latitude, longitude, altitude


def unit_vector(v: Any, name: str) -> np.ndarray:
    """A geometry_msgs/Vector3 that must be a unit vector (a direction the estimator made)."""
    vector = np.array([v.x, v.y, v.z], dtype=float)
    if not np.all(np.isfinite(vector)):
        raise Rejected(f"{name}_not_finite", f"the {name} is not finite")
    norm = float(np.linalg.norm(vector))
    if not abs(norm - 1.0) <= UNIT_TOLERANCE:
        raise Rejected(f"{name}_not_unit", f"the {name} has norm {norm:.6g}, not 1")
    return vector / norm


def sun_estimate(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """A polsun_msgs/SunEstimate's unit direction and 3×3 covariance."""
    direction = unit_vector(msg.direction, "direction")
    c = covariance(msg.covariance)
    if c is None:
        raise Rejected("covariance_not_reported", "the covariance is not reported")
    return direction, c


def finite(values: Sequence[float]) -> bool:
    """Whether every value is finite: the check of every number a node publishes."""
    return all(math.isfinite(v) for v in values)


def summary(msg: Any) -> str:
    """A message as a short line for a log."""
    text = repr(msg)
    return text if len(text) <= SUMMARY_CHARS else text[:SUMMARY_CHARS] + "..."


class InputGuard:
    """A node's subscriptions and timers, each callback guarded, and the counts of what was
    rejected, what failed and which outputs were dropped, by topic and reason."""

    def __init__(self, node: Node) -> None:
        self._node = node
        self.rejected: Counter[str] = Counter()
        """`topic.reason` → messages rejected by a check."""
        self.failed: Counter[str] = Counter()
        """topic → messages whose handling raised."""
        self.dropped: Counter[str] = Counter()
        """`topic.reason` → outputs not published."""
        self.handlers: dict[str, Callable[[Any], None]] = {}
        """The handler of each subscribed topic, as the guarded callback calls it (by name, so
        a test can put a failing one in its place)."""
        self._warned: dict[str, float] = {}

    def subscribe(self, msg_type: Any, topic: str, handler: Callable[[Any], None],
                  qos: QoSProfile | int, **options: Any) -> Subscription:
        self.handlers[topic] = handler

        def guarded(msg: Any) -> None:
            with self.handling(topic, msg):
                self.handlers[topic](msg)

        return self._node.create_subscription(msg_type, topic, guarded, qos, **options)

    def timer(self, period_s: float, callback: Callable[[], None], name: str) -> Timer:
        def guarded() -> None:
            with self.handling(name, None):
                callback()

        return self._node.create_timer(period_s, guarded)

    @contextlib.contextmanager
    def handling(self, topic: str, msg: Any) -> Iterator[None]:
        """Run the body for one message of `topic`: a Rejected is counted and warned of, any
        other exception logged with the message and counted; neither leaves the body."""
        try:
            yield
        except Rejected as rejection:
            self.reject(topic, rejection)
        except Exception as error:  # noqa: BLE001 - one bad message must never stop the node
            self.failed[topic] += 1
            self._warn(f"failed:{topic}", f"{topic}: handling a message failed "
                       f"({type(error).__name__}: {error}); dropped it and carrying on: "
                       f"{summary(msg)}", error=True)

    def reject(self, topic: str, rejection: Rejected) -> None:
        self.rejected[f"{topic}.{rejection.reason}"] += 1
        self._warn(f"{topic}.{rejection.reason}", f"{topic} rejected ({rejection.reason}): {rejection}")

    def drop(self, topic: str, reason: str) -> None:
        """An output that failed its check: counted and not published."""
        self.dropped[f"{topic}.{reason}"] += 1
        self._warn(f"drop:{topic}.{reason}", f"{topic} not published: {reason}", error=True)

    def _warn(self, key: str, text: str, error: bool = False) -> None:
        now = time.monotonic()
        if now - self._warned.get(key, -math.inf) < WARNING_PERIOD_S:
            return
        self._warned[key] = now
        # One call site per severity: rclpy's logger holds each site to one.
        if error:
            self._node.get_logger().error(text)
        else:
            self._node.get_logger().warning(text)

    def any(self) -> bool:
        return bool(self.rejected or self.failed or self.dropped)

    def values(self) -> dict[str, int]:
        """The counts for /diagnostics: input_rejected.<topic>.<reason>, input_failed.<topic>,
        output_dropped.<topic>.<reason>."""
        return {**{f"input_rejected.{k}": n for k, n in sorted(self.rejected.items())},
                **{f"input_failed.{k}": n for k, n in sorted(self.failed.items())},
                **{f"output_dropped.{k}": n for k, n in sorted(self.dropped.items())}}
