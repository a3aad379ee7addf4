"""`sun_markers` and `heading_markers`: one cycle's estimate, and the compass heading, as
visualization_msgs/MarkerArray in the head frame, for RViz and Foxglove. Lengths are in the
head's unit sphere: the sun arrow is the unit sun vector.

Namespaces (a display can switch each on and off):
- `sun`: the estimated sun, an arrow from the head's origin (only when the estimate is OK);
- `sun_1sigma`, `sun_3sigma`: the cones of directions at Mahalanobis distance 1 and 3 from it
  (`polsun_core.cones`), which hold 39 % and 98.9 % of the error of an honest covariance;
- `sensor_view`: each sensor's view direction (id = sensor id);
- `e_vector`: each sensor's measured E-vector (maximum-polarization direction, an axis
  without sign), a segment across the tip of its view arrow, green if used, red if not;
- `sensor_label`: the sensor's id, and why it was not used;
- `north`, `east` (heading_markers): ENU's north and east seen from the head, and the yaw.
Every array starts with DELETEALL, so a marker of an earlier cycle never lingers. The nodes
build them only while subscribed, at most once per `markers_period_s` of stamps: they are
for eyes, and a 1 kHz head would swamp a viewer.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Point, Vector3
from rclpy.parameter import Parameter
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from polsun_common.parameters import ParameterSpec
from polsun_core import cones
from polsun_core.geometry import view_direction
from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.pipeline import Estimate

MARKER_PARAMETERS = (
    ParameterSpec("markers_period_s", Parameter.Type.DOUBLE,
                  "s of observation time between two marker arrays; 0 = every cycle.",
                  default=0.1, read_only=True, floating_range=(0.0, 60.0)),
)
SIGMAS = (1.0, 3.0)
CONE_POINTS = 32
VIEW_LENGTH = 0.6
E_VECTOR_HALF_LENGTH = 0.15
SUN = ColorRGBA(r=1.0, g=0.8, b=0.0, a=1.0)
CONE = {1.0: ColorRGBA(r=1.0, g=0.55, b=0.0, a=0.45), 3.0: ColorRGBA(r=1.0, g=0.55, b=0.0, a=0.15)}
VIEW = ColorRGBA(r=0.6, g=0.6, b=0.65, a=0.8)
USED = ColorRGBA(r=0.1, g=0.8, b=0.2, a=1.0)
UNUSED = ColorRGBA(r=0.9, g=0.1, b=0.1, a=1.0)
LABEL = ColorRGBA(r=1.0, g=1.0, b=1.0, a=0.9)
NORTH = ColorRGBA(r=0.2, g=0.5, b=1.0, a=1.0)
EAST = ColorRGBA(r=0.6, g=0.75, b=1.0, a=0.8)
COMPASS_LENGTH = 0.8


class MarkerThrottle:
    """At most one marker array per period of stamps (ns); stamps that jump back by more
    than a period (a replay starting again) start it over."""

    def __init__(self, period_s: float) -> None:
        self._period_ns = round(period_s * 1e9)
        self._due: int | None = None

    def due(self, stamp_ns: int) -> bool:
        if self._due is not None and stamp_ns < self._due - self._period_ns:
            self._due = None
        if self._due is not None and stamp_ns < self._due:
            return False
        self._due = stamp_ns + self._period_ns
        return True


def _point(v: Iterable[float]) -> Point:
    x, y, z = (float(c) for c in v)
    return Point(x=x, y=y, z=z)


def _marker(header: Header, namespace: str, marker_id: int, kind: int, color: ColorRGBA,
            scale: tuple[float, float, float], points: Sequence[Point] = ()) -> Marker:
    return Marker(header=header, ns=namespace, id=marker_id, type=kind, action=Marker.ADD,
                  scale=Vector3(x=scale[0], y=scale[1], z=scale[2]), color=color,
                  points=list(points), lifetime=Duration(), frame_locked=False)


def _arrow(header: Header, namespace: str, marker_id: int, tip: np.ndarray,
           color: ColorRGBA, width: float) -> Marker:
    # ARROW from points: scale = shaft diameter, head diameter, head length.
    return _marker(header, namespace, marker_id, Marker.ARROW, color,
                   (width, 2.5 * width, 4.0 * width), [_point((0.0, 0.0, 0.0)), _point(tip)])


def _cone(header: Header, sigma: float, direction: np.ndarray,
          covariance: np.ndarray) -> Marker:
    ring = cones.rim(direction, covariance, sigma, CONE_POINTS)
    apex = _point((0.0, 0.0, 0.0))
    points = []
    for j in range(len(ring)):
        points += [apex, _point(ring[j]), _point(ring[(j + 1) % len(ring)])]
    return _marker(header, f"sun_{sigma:g}sigma", 0, Marker.TRIANGLE_LIST, CONE[sigma],
                   (1.0, 1.0, 1.0), points)


def sun_markers(estimate: Estimate, geometry: HeadGeometry, header: Header) -> MarkerArray:
    """The markers of one cycle's estimate (header: its stamp and the head frame)."""
    markers = [Marker(header=header, action=Marker.DELETEALL)]
    direction = np.asarray(estimate.direction, dtype=float)
    covariance = np.asarray(estimate.covariance, dtype=float)
    if estimate.status == EstimateStatus.OK and np.all(np.isfinite(direction)):
        markers.append(_arrow(header, "sun", 0, direction, SUN, 0.03))
        if np.all(np.isfinite(covariance)):
            markers += [_cone(header, sigma, direction, covariance) for sigma in SIGMAS]
    views = view_direction(geometry.mount_azimuth, geometry.mount_elevation)
    index = {sensor_id: i for i, sensor_id in enumerate(geometry.sensor_ids)}
    for m in estimate.measurements:
        tip = VIEW_LENGTH * views[index[m.sensor_id]]
        markers.append(_arrow(header, "sensor_view", m.sensor_id, tip, VIEW, 0.015))
        e = np.asarray(m.e_vector, dtype=float)
        label = f"{m.sensor_id}" if m.used else f"{m.sensor_id}: {m.reason}"
        if np.all(np.isfinite(e)):
            markers.append(_marker(
                header, "e_vector", m.sensor_id, Marker.LINE_LIST, USED if m.used else UNUSED,
                (0.02, 0.0, 0.0), [_point(tip - E_VECTOR_HALF_LENGTH * e),
                                   _point(tip + E_VECTOR_HALF_LENGTH * e)]))
        markers.append(_text(header, "sensor_label", m.sensor_id,
                             tip * (1.0 + 0.15 / VIEW_LENGTH), label))
    return MarkerArray(markers=markers)


def _text(header: Header, namespace: str, marker_id: int, position: np.ndarray,
          text: str) -> Marker:
    marker = _marker(header, namespace, marker_id, Marker.TEXT_VIEW_FACING, LABEL,
                     (0.0, 0.0, 0.06))
    marker.pose.position = _point(position)
    marker.text = text
    return marker


def heading_markers(head_to_enu: np.ndarray, yaw: float, yaw_stddev: float,
                    header: Header) -> MarkerArray:
    """North and east of ENU in the head frame (head_to_enu: the 3x3 rotation of the
    heading), labelled, and the yaw (REP-103: counter-clockwise from east) with its 1σ."""
    enu_in_head = np.asarray(head_to_enu, dtype=float).T  # columns: east, north, up
    markers = [Marker(header=header, action=Marker.DELETEALL)]
    for namespace, axis, color, label in (("north", 1, NORTH, "N"), ("east", 0, EAST, "E")):
        tip = COMPASS_LENGTH * enu_in_head[:, axis]
        markers.append(_arrow(header, namespace, 0, tip, color, 0.02))
        markers.append(_text(header, namespace, 1, 1.12 * tip, label))
    markers.append(_text(header, "north", 2, np.array([0.0, 0.0, -0.25]),
                         f"yaw {math.degrees(yaw):.2f}° ± {math.degrees(yaw_stddev):.2f}°"))
    return MarkerArray(markers=markers)

