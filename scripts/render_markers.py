"""Render sun_markers and heading_markers from a real run into docs/figures/sun_markers.png.

Runs the installed `head` (simulated driver and estimator in one process) and `heading`
executables with config/polsun.yaml (one sensor under cloud, so one E-vector is unused, and a
larger voltage noise, so the cones are wide enough to see), records what they publish for
--seconds, stops them with SIGINT and draws, with matplotlib:
- left, the last sun_markers and heading_markers arrays as they are (head frame, unit sphere);
- right, the tangent plane around the simulator's true sun (degrees, gnomonic): the 1σ and
  3σ cone rims of the last array (moved onto the truth) and every estimate of the run, with
  the share of them inside each cone by their own published covariance.

Usage (workspace built and sourced): python scripts/render_markers.py [--seconds 15]
    [--domain-id 213]
The run has a DDS domain of its own, so no other head on this machine gets into the picture.
"""
from __future__ import annotations

import argparse
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import matplotlib
import numpy as np
import rclpy
from ament_index_python.packages import get_package_prefix
from geometry_msgs.msg import Vector3Stamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from visualization_msgs.msg import Marker, MarkerArray

from polsun_common.stamps import nanoseconds
from polsun_core.information import tangent_basis
from polsun_msgs.msg import SunEstimate

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "docs" / "figures" / "sun_markers.png"
RUN_ARGS = ["-p", "voltage_noise_stddev:=[0.02]", "-p", "clouded_sensors:=[3]",
            "-p", "markers_period_s:=0.0"]


def executable(package: str, name: str) -> str:
    return str(Path(get_package_prefix(package)) / "lib" / package / name)


def xyz(point) -> np.ndarray:
    return np.array([point.x, point.y, point.z])


def rgba(marker: Marker) -> tuple[float, float, float, float]:
    return (marker.color.r, marker.color.g, marker.color.b, marker.color.a)


def record(seconds: float) -> tuple[MarkerArray, MarkerArray, list[SunEstimate], dict[int, np.ndarray]]:
    ros_args = ["--ros-args", "--params-file", str(ROOT / "config" / "polsun.yaml"), *RUN_ARGS]
    processes = [subprocess.Popen([executable("polsun_estimator", name), *ros_args],
                                  stdout=subprocess.DEVNULL, start_new_session=True)
                 for name in ("head", "heading")]
    rclpy.init()
    node = Node("render_markers")
    sun: list[MarkerArray] = []
    heading: list[MarkerArray] = []
    estimates: list[SunEstimate] = []
    truths: dict[int, np.ndarray] = {}
    node.create_subscription(MarkerArray, "sun_markers", sun.append, 10)
    node.create_subscription(MarkerArray, "heading_markers", heading.append, 10)
    node.create_subscription(SunEstimate, "sun_estimate", estimates.append, 100)
    node.create_subscription(
        Vector3Stamped, "sun_vector_truth",
        lambda m: truths.__setitem__(nanoseconds(m.header.stamp), xyz(m.vector)), 100)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and all(p.poll() is None for p in processes):
            executor.spin_once(timeout_sec=0.05)
    finally:
        for p in processes:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        codes = [p.wait(timeout=20) for p in processes]
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    if any(codes) or not sun or not heading:
        raise SystemExit(f"render_markers: exit codes {codes}, {len(sun)} sun_markers, "
                         f"{len(heading)} heading_markers: nothing to draw")
    return sun[-1], heading[-1], estimates, truths


def draw_markers(ax, arrays: list[MarkerArray]) -> None:
    for array in arrays:
        for m in array.markers:
            if m.action != Marker.ADD:
                continue
            points = np.array([xyz(p) for p in m.points]) if m.points else None
            if m.type == Marker.ARROW:
                ax.quiver(*points[0], *(points[1] - points[0]), color=rgba(m),
                          linewidth=1.0 + 40.0 * m.scale.x, arrow_length_ratio=0.12)
            elif m.type == Marker.TRIANGLE_LIST:
                ax.add_collection3d(Poly3DCollection(points.reshape(-1, 3, 3), facecolor=rgba(m),
                                                     edgecolor="none"))
            elif m.type == Marker.LINE_LIST:
                for a, b in points.reshape(-1, 2, 3):
                    ax.plot(*np.stack([a, b]).T, color=rgba(m), linewidth=3.0)
            elif m.type == Marker.TEXT_VIEW_FACING:
                ax.text(*xyz(m.pose.position), m.text, fontsize=8, color="black")
    ax.set_xlim(-0.8, 0.8)
    ax.set_ylim(-0.8, 0.8)
    ax.set_zlim(-0.3, 1.1)
    ax.set_box_aspect((1.6, 1.6, 1.4))
    ax.set_xlabel("x (head)")
    ax.set_ylabel("y (head)")
    ax.set_zlabel("z (head)")
    ax.view_init(elev=22, azim=-60)


def tangent(points: np.ndarray, centre: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """deg, gnomonic coordinates of unit vectors around centre."""
    g = points / (points @ centre)[:, None] - centre
    return np.degrees(g @ basis)


def draw_tangent_plane(ax, sun: MarkerArray, estimates: list[SunEstimate],
                       truths: dict[int, np.ndarray]) -> str:
    arrow = next(m for m in sun.markers if m.ns == "sun")
    last = xyz(arrow.points[1])
    paired = [(e, truths[nanoseconds(e.header.stamp)]) for e in estimates
              if e.status == SunEstimate.STATUS_OK and nanoseconds(e.header.stamp) in truths]
    truth = paired[-1][1]
    basis = tangent_basis(truth)
    inside = {}
    for k, colour in ((3, (1.0, 0.55, 0.0, 0.25)), (1, (1.0, 0.55, 0.0, 0.6))):
        cone = next(m for m in sun.markers if m.ns == f"sun_{k}sigma")
        rim = np.array([xyz(p) for i, p in enumerate(cone.points) if i % 3 == 1])
        # The last array's rim, as offsets from its own sun, drawn around the truth.
        ring = tangent(rim, last, tangent_basis(last)) @ (tangent_basis(last).T @ basis)
        ax.fill(*ring.T, color=colour, label=f"{k}σ cone (last cycle)")
        # Each estimate against its own published covariance (pseudo-inverse, not the rim).
        shares = []
        for estimate, true_sun in paired:
            s = xyz(estimate.direction)
            g = true_sun / (true_sun @ s) - s
            pinv = np.linalg.pinv(np.reshape(estimate.covariance, (3, 3)), rcond=1e-12)
            shares.append(g @ pinv @ g <= k * k)
        inside[k] = 100.0 * np.mean(shares)
    estimated = tangent(np.array([xyz(e.direction) for e, _ in paired]), truth, basis)
    ax.plot(*estimated.T, ".", color="tab:blue", markersize=3, label=f"{len(paired)} estimates")
    ax.plot(0.0, 0.0, "k+", markersize=14, label="true sun")
    ax.set_aspect("equal")
    ax.set_xlabel("deg (tangent plane at the true sun)")
    ax.set_ylabel("deg")
    ax.legend(loc="upper right", fontsize=8)
    return (f"truth inside the 1σ cone {inside[1]:.0f} % (39 % expected), inside 3σ "
            f"{inside[3]:.0f} % (98.9 %)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--domain-id", type=int, default=213,
                        help="ROS_DOMAIN_ID of the run (its nodes and this recorder)")
    args = parser.parse_args()
    os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)
    sun, heading, estimates, truths = record(args.seconds)
    figure = plt.figure(figsize=(13, 6))
    draw_markers(figure.add_subplot(1, 2, 1, projection="3d"), [sun, heading])
    coverage = draw_tangent_plane(figure.add_subplot(1, 2, 2), sun, estimates, truths)
    last = next(e for e in reversed(estimates) if e.status == SunEstimate.STATUS_OK)
    figure.suptitle(
        f"sun_markers and heading_markers of the simulated head (voltage noise 0.02 V, "
        f"sensor 3 clouded): sun az {math.degrees(last.azimuth):.1f}°, el "
        f"{math.degrees(last.elevation):.1f}°, 1σ {math.degrees(last.azimuth_stddev):.2f}° / "
        f"{math.degrees(last.elevation_stddev):.2f}°\n{coverage}", fontsize=10)
    figure.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.out, dpi=110)
    print(f"render_markers: {args.out}; {coverage}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
