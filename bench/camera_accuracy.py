"""The camera's sun estimate against the Cramér–Rao bound of its own blocks, and the compass on it.

The simulated camera (polsun_core.camera_sim, its default noise: 2.5 e⁻/DN, 2.5 e⁻ read noise,
12 bits, the zenith at a quarter of the range) is a 2448×2048 mosaic behind a 185° equidistant
fisheye looking at the zenith, at the default site on 2018-06-21, the sun at each of
--elevations. Every frame is measured by the camera head (blocks of --block-size superpixels)
and estimated by polsun_core.block_estimator with each estimator of --estimators (`single`:
the single-scattering estimator, fit_sky_model ''; `berry`: the Berry sky fit, δ fitted), a
fresh estimator per sun. The bound is that of the camera's own measurement model: the Fisher
information of the blocks' φ with their σ at the true sun (camera_sim.sun_crlb: the noiseless
frame measured with the true noise) under the sky's model, the Berry model's with δ known; for
a direction on the sphere it is 2-D, and RMS / √tr(CRLB) is 1 for an efficient estimator. NEES
is the error against the estimate's covariance (2 expected). The compass
(polsun_core.moving_head.Compass, the level camera's tilt given) turns each OK estimate into a
yaw: its NEES against the true yaw, 0 (1 expected; no heading where its elevation test rejects
the estimate). "estimate ms": the median time of BlockEstimator.estimate per frame.

    python bench/camera_accuracy.py [--frames 8] [--elevations 10,25,40,55,70,75] [--block-size 8]

Targets: the Rayleigh sky within 1.15 × the bound with a mean NEES in [1.7, 2.3]; the Berry sky
through the sky fit within 1.3 × the Berry model's bound.
"""
from __future__ import annotations

import argparse
import math
import os
import time
from datetime import UTC, datetime

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from polsun_core import information as info
from polsun_core.block_estimator import BlockEstimator
from polsun_core.camera import CameraConfig, CameraHead
from polsun_core.camera_sim import CameraSimConfig, CameraSimulator, sun_crlb
from polsun_core.ephemeris import sun_direction_enu
from polsun_core.head import EstimateStatus
from polsun_core.head_sim import parse_utc_iso8601
from polsun_core.heading import HeadingConfig, HeadingStatus, Tilt
from polsun_core.lens import Intrinsics
from polsun_core.moving_head import Compass
from polsun_core.pipeline import EstimatorConfig

WIDTH, HEIGHT, FIELD_OF_VIEW_DEG = 2448, 2048, 185.0
DAY = "2018-06-21T00:00:00"
ESTIMATORS = {"single": EstimatorConfig(fit_sky_model=""), "berry": EstimatorConfig(fit_sky_model="berry")}
SKIES = ("rayleigh", "berry")
LEVEL = Tilt.from_stddev(0.0, 0.0, 1e-6, 1e-6)
"""The simulated camera looks at the zenith, image +x east, image down north: its optical frame is
ENU, yaw 0, level (known to a µrad)."""
COMPASS = HeadingConfig(ephemeris_stddev=1e-9)
"""The simulator's sun is the compass's ephemeris itself: no error of its own (the default 0.004°
is SPA's against the real sun, twice the camera's 1σ here)."""


def time_at(elevation_deg: float, config: CameraSimConfig) -> str:
    """The morning's UTC (ISO-8601, whole seconds) at which the sun has this elevation."""
    start = parse_utc_iso8601(DAY) - 6 * 3600.0  # before sunrise at the site (UTC+7.2)

    def elevation(t: float) -> float:
        s = sun_direction_enu(t, config.latitude_deg, config.longitude_deg, config.altitude_m)
        return math.degrees(math.asin(s[2]))

    low, high = start, start + 12 * 3600.0
    while elevation(high) < elevation_deg:  # to the day's highest sun, or beyond
        high += 600.0
    for _ in range(60):
        mid = 0.5 * (low + high)
        low, high = (mid, high) if elevation(mid) < elevation_deg else (low, mid)
    return datetime.fromtimestamp(round(low), UTC).strftime("%Y-%m-%dT%H:%M:%S")


def mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else math.nan


def row(sky: str, name: str, elevation: float, errors: list[float], bounds: list[float],
        nees: list[float], yaw_nees: list[float], ok: int, frames: int, ms: list[float]) -> str:
    rms = math.sqrt(np.mean(np.square(errors))) if errors else math.nan
    bound = math.sqrt(np.mean(bounds))
    return (f"| {sky} | {name} | {elevation:g} | {ok}/{frames} | {math.degrees(rms):.5f} "
            f"| {math.degrees(bound):.5f} | {rms / bound:.3f} | {mean(nees):.2f} "
            f"| {mean(yaw_nees):.2f} | {np.median(ms):.0f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=8, help="frames per sun and sky (default 8)")
    parser.add_argument("--elevations", default="10,25,40,55,70,75", help="sun elevations, deg")
    parser.add_argument("--block-size", type=int, default=CameraConfig.block_size,
                        help="superpixels per block side (default the camera's)")
    parser.add_argument("--estimators", default="single,berry", help="single, berry (default both)")
    parser.add_argument("--skies", default="rayleigh,berry", help="rayleigh, berry (default both)")
    args = parser.parse_args()
    elevations = [float(e) for e in args.elevations.split(",")]
    names = args.estimators.split(",")
    intrinsics = Intrinsics.ideal_fisheye(WIDTH, HEIGHT, FIELD_OF_VIEW_DEG)
    head = CameraHead(CameraConfig(block_size=args.block_size, saturation_dn=4095.0))
    print(f"{WIDTH}×{HEIGHT}, {FIELD_OF_VIEW_DEG:g}° equidistant fisheye at the zenith, blocks of "
          f"{args.block_size} superpixels, {args.frames} frames per sun; angles in deg")
    print()
    print("| sky | estimator | sun elevation | OK | RMS error | √tr CRLB | RMS / √CRLB | mean NEES "
          "| compass NEES | estimate ms |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    pooled: dict[tuple[str, str], list[tuple[float, float, float, float]]] = {}
    for sky in args.skies.split(","):
        for elevation in elevations:
            config = CameraSimConfig(sky_model=sky, sim_start_time=time_at(elevation, CameraSimConfig()))
            simulator = CameraSimulator(config, intrinsics)
            frames = [simulator.render() for _ in range(args.frames)]
            bound = sun_crlb(frames[0], head, simulator.sky)
            compass = Compass((config.latitude_deg, config.longitude_deg, config.altitude_m), COMPASS,
                              tilt=LEVEL)
            measured = [head.measure(f.image, f.encoding, intrinsics) for f in frames]
            for name in names:
                estimator = BlockEstimator(ESTIMATORS[name])
                errors, nees, yaw_nees, ms = [], [], [], []
                ok = 0
                for frame, m in zip(frames, measured):
                    start = time.perf_counter()
                    e = estimator.estimate(m.phi, m.phi_stddev, m.degree, m.degree_stddev, m.ok, m.a, m.b)
                    ms.append((time.perf_counter() - start) * 1e3)
                    if e.status != EstimateStatus.OK:
                        continue
                    ok += 1
                    errors.append(math.acos(min(1.0, float(e.direction @ frame.sun_camera))))
                    nees.append(float(info.nees_from_covariance(e.direction, frame.sun_camera, e.covariance)))
                    heading = compass.heading(e.direction, e.covariance, round(frame.time * 1e9)).heading
                    yaw = math.nan
                    if int(heading.status) == HeadingStatus.OK:
                        yaw = float(heading.yaw) ** 2 / float(heading.yaw_variance)
                        yaw_nees.append(yaw)
                    pooled.setdefault((sky, name), []).append((errors[-1] ** 2, bound, nees[-1], yaw))
                print(row(sky, name, elevation, errors, [bound], nees, yaw_nees, ok, len(frames), ms),
                      flush=True)
    print()
    print("| sky | estimator | frames | RMS / √CRLB | mean NEES | compass NEES (headings) |")
    print("|---|---|---|---|---|---|")
    for (sky, name), values in pooled.items():
        arr = np.array(values)
        ratio = math.sqrt(np.mean(arr[:, 0] / arr[:, 1]))
        yaw = arr[np.isfinite(arr[:, 3]), 3]
        print(f"| {sky} | {name} | {len(values)} | {ratio:.3f} | {np.mean(arr[:, 2]):.2f} "
              f"| {mean(yaw.tolist()):.2f} ({yaw.size}) |")


if __name__ == "__main__":
    main()
