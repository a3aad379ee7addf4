"""How much turntable rotation and sun-elevation spread the field calibration needs.

The calibration benchmark's simulated head (errors drawn: polarizer 1°, α 0.5°, gains 2 %,
offsets 5 mV, mounts and rolls 0.5°; σ_U 2 mV; 10 % clouded samples) at the seed's site, 10 Hz, fitted with
polsun_core.calibration_fit.fit_field for recordings of different turntable spans and times of
day. Per run: the parameters held beyond the seven the model itself cannot see (the six rolls
and the zenith sensor's azimuth), the median 1σ of the mount elevations, polarizer offsets and
gains, and what the calibration's own uncertainty adds to a sun direction (1σ, degrees, median
over suns above 10° at every azimuth), from its covariance.

Usage: python bench/calibration_coverage.py [--minutes 4] [--seeds 2]
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src" / "polsun_core"))

from polsun_core import calibration as cal
from polsun_core import calibration_fit as cf
from polsun_core import information as info
from polsun_core.ephemeris import sun_direction_enu
from polsun_core.geometry import from_azimuth_elevation, phi_from_sun
from polsun_core.head import ChannelStatus, HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator, parse_utc_iso8601
from polsun_core.sky import RayleighSky

HEAD = HeadGeometry.from_degrees(range(6), [0, 0, 72, 144, 216, 288], [90, 60, 60, 60, 60, 60], 45.0)
SITE = cf.Site(34.144722, 108.546667, 400.0)
SIGMA_U = 0.002
DRAWN = {"mount_error_stddev_deg": 0.5, "roll_error_stddev_deg": 0.5, "polarizer_offset_stddev_deg": 1.0,
         "unit_angle_error_stddev_deg": 0.5, "gain_error_stddev": 0.02, "offset_error_stddev_v": 0.005}
PRIOR = cf.Prior.default(6, mount_azimuth=math.radians(0.5), mount_elevation=math.radians(0.5),
                         roll=math.radians(0.5), polarizer_offset=math.radians(1.0),
                         unit_angle=math.radians(0.5), gain_u1=0.02, gain_u2=0.02, offset_u1=0.005,
                         offset_u2=0.005)
STRUCTURAL = 7  # six rolls and the zenith sensor's azimuth: absorbed whatever the data
# UTC start times at the site (local time is UTC+8): early morning to noon
TIMES = ("2015-07-06T22:30:00Z", "2015-07-07T00:00:00Z", "2015-07-07T01:30:00Z",
         "2015-07-07T04:30:00Z")


def sun_sigma_deg(result: cf.FitResult) -> float:
    """Median over suns of the calibration's share of the sun direction's 1σ (deg)."""
    cov = result.head_covariance
    az, el = np.meshgrid(np.radians(np.arange(0, 360, 30)), np.radians([10, 30, 50, 70]))
    suns = from_azimuth_elevation(az.ravel(), el.ravel())
    views = np.broadcast_to(HEAD.rows[:, 2, :], (len(suns), HEAD.size, 3))
    degree, _ = RayleighSky(0.6).polarization(suns[:, None, :], views)
    sigmas = []
    for sun, d in zip(suns, degree):
        phi = phi_from_sun(sun, HEAD.mount_azimuth, HEAD.mount_elevation)
        u1, u2 = cal.forward(phi[None], d[None], HEAD, result.errors)
        _, jac, basis = info.residuals(phi, HEAD.rows[:, 0, :], HEAD.rows[:, 1, :], sun)
        weight = 1.0 / cal.phi_variance(u1, u2, HEAD, result.errors, SIGMA_U)[0]
        sens = cal.angle_sensitivity(u1, u2, sun, HEAD, result.errors)[0]
        c = cal.sun_covariance(jac, weight, basis, cal.angle_covariance(sens, cov))
        sigmas.append(math.degrees(math.sqrt(np.trace(c))))
    return float(np.median(sigmas))


def sun_elevations(start: str, minutes: float) -> str:
    """The sun's elevation at the start and the end of a recording, from the ephemeris."""
    t0 = parse_utc_iso8601(start)
    sun = sun_direction_enu(np.array([t0, t0 + 60.0 * minutes]), SITE.latitude_deg,
                            SITE.longitude_deg, SITE.altitude_m)
    low, high = np.degrees(np.arcsin(sun[:, 2]))
    return f"{start[11:16]} UTC, sun {low:.0f}–{high:.0f}°"


def run(span_deg: float, start: str, minutes: float, seed: int) -> tuple[cf.FitResult, float]:
    positions = int(span_deg // 30) + 1
    dwell = minutes * 60.0 / positions
    config = HeadSimConfig(sim_start_time=start, rate_hz=10.0, voltage_noise_stddev=SIGMA_U,
                           turntable_step_deg=30.0 if span_deg else 0.0, turntable_dwell_s=dwell,
                           turntable_max_deg=span_deg, cloud_probability=0.1, seed=seed,
                           latitude_deg=SITE.latitude_deg, longitude_deg=SITE.longitude_deg,
                           altitude_m=SITE.altitude_m, **DRAWN)
    batch = HeadSimulator(config, HEAD).simulate_batch(int(minutes * 600))
    data = cf.FieldData(batch.time, batch.rotation, batch.u1, batch.u2, batch.status == ChannelStatus.OK)
    t = time.perf_counter()
    result = cf.fit_field(HEAD, data, SITE, SIGMA_U, PRIOR)
    return result, time.perf_counter() - t


def row(label: str, results: list[tuple[cf.FitResult, float]]) -> str:
    held = np.mean([len(r.held) - STRUCTURAL for r, _ in results])
    sd = np.median([np.sqrt(np.diag(r.head_covariance)).reshape(6, len(cal.KINDS)) for r, _ in results],
                   axis=0)
    el = math.degrees(np.median(sd[:, cal.KINDS.index("mount_elevation")]))
    pol = math.degrees(np.median(sd[:, cal.KINDS.index("polarizer_offset")]))
    gain = 100 * np.median(sd[:, cal.KINDS.index("gain_u1")])
    sun = np.median([sun_sigma_deg(r) for r, _ in results])
    seconds = np.mean([s for _, s in results])
    return f"| {label} | {held:.1f} | {el:.3f} | {pol:.3f} | {gain:.2f} | {sun:.3f} | {seconds:.0f} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=4.0)
    parser.add_argument("--seeds", type=int, default=2)
    args = parser.parse_args()
    header = ("| {} | held beyond the 7 | σ mount elevation (°) | σ polarizer offset (°) | σ gain (%) "
              "| calibration's sun σ (°) | fit (s) |\n|---|---|---|---|---|---|---|")
    print(f"{args.minutes:g}-minute recordings at 10 Hz, median over {args.seeds} drawn heads\n")
    print(header.format(f"turntable span ({sun_elevations(TIMES[2], args.minutes)})"))
    for span in (0.0, 30.0, 90.0, 180.0, 330.0):
        results = [run(span, TIMES[2], args.minutes, seed) for seed in range(args.seeds)]
        print(row(f"{span:.0f}°", results), flush=True)
    print()
    print(header.format("time of day, turntable 0-330°"))
    for start in TIMES:
        results = [run(330.0, start, args.minutes, seed) for seed in range(args.seeds)]
        print(row(sun_elevations(start, args.minutes), results), flush=True)


if __name__ == "__main__":
    main()
