"""The head's attitude at the instant of observation from a simulated IMU: accuracy, honesty,
the IMU time-offset estimate, and the lookup's cost.

Drives of polsun_core.vehicle_sim sampled by its IMU simulator (free-running clock, random
phase against the head's 50 Hz cycles) and looked up at the cycles by polsun_core.attitude.
Tables:

1. Interpolation against the drive's exact attitude (orientation exact, gyro noise 0.05°/s):
   RMS and max error (deg) of the sample at or before the stamp (a zero-order hold, as
   a sample-and-hold), the nearest sample, slerp (no rates reported) and
   the rate-corrected slerp (rates reported); the error model as actual / predicted RMS
   (√ mean |δ|² over √ mean trace Σ_motion) and the mean NEES (3 expected).
2. Extrapolation τ past the newest sample, bumpy road, 100 Hz: RMS error, predicted, NEES.
3. A noisy AHRS (tilt 0.1° Gauss–Markov over 2 s, yaw 40° off and drifting, gyro bias and
   noise 0.05°/s): mean NEES of the tilt (2 expected) and of relative rotations (3 expected).
4. The IMU time offset from two minutes of a bumpy road (head 50 Hz, 5 sensors, 2 mV; IMU
   100 Hz): estimate, 1σ, and the RMS of (estimate − truth) / 1σ (1 expected).
5. Cost (µs): the buffer's add and lookups, the array path per stamp.

Usage: python bench/attitude_accuracy.py [--seconds 60] [--seeds 6] [--offset-runs 6]
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src" / "polsun_core"))

from polsun_core.attitude import AttitudeBuffer, AttitudeStatus
from polsun_core.attitude_arrays import AttitudeTrack, ImuSamples, feed
from polsun_core.geometry import (
    quaternion_conjugate,
    quaternion_from_matrix,
    quaternion_multiply,
    rotation_vector_from_quaternion,
)
from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator, parse_utc_iso8601
from polsun_core.heading import Tilt
from polsun_core.pipeline import EstimatorConfig, SunEstimator
from polsun_core.time_offset import estimate_time_offset
from polsun_core.vehicle_sim import DRIVES, ImuSimConfig, bumpy_road, simulate_imu

HEAD_HZ = 50.0
RATES = (50.0, 100.0, 200.0, 400.0)
CLEAN = ImuSimConfig(tilt_stddev_deg=0.0, yaw_error_deg=0.0, yaw_random_walk_deg=0.0,
                     gyro_bias_stddev_deg_s=0.0)
NOISY = ImuSimConfig(yaw_random_walk_deg=0.1)
NOISY_CONFIG = NOISY.attitude_config()
"""The AHRS as the buffer is told it (ImuSimConfig.attitude_config)."""


def world_error(truth: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """δ with truth = exp([δ]×) estimate (world frame), (N, 3) rad."""
    return rotation_vector_from_quaternion(quaternion_multiply(truth, quaternion_conjugate(estimate)))


def nees(error: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """δᵀ Σ⁻¹ δ where the predicted error exceeds 1e-9 rad: at rest without rates nothing moves,
    and what is left of the error is rounding (1e-16 rad)."""
    moving = np.trace(covariance, axis1=1, axis2=2) > 1e-18
    return np.einsum("ki,ki->k", error[moving],
                     np.linalg.solve(covariance[moving], error[moving][..., None])[..., 0])


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def head_times(seconds: float) -> np.ndarray:
    return np.arange(1.0, seconds - 1.0, 1.0 / HEAD_HZ)


def held(samples: ImuSamples, times: np.ndarray, t: np.ndarray, nearest: bool) -> np.ndarray:
    """The sample at or before each t (or the nearest one)."""
    i = np.searchsorted(times, t, side="right") - 1
    if nearest:
        after = np.minimum(i + 1, times.size - 1)
        i = np.where(np.abs(times[after] - t) < np.abs(t - times[i]), after, i)
    return samples.orientation[i]


def interpolation_table(drive_name: str, seconds: float, seeds: int) -> None:
    print(f"\n1. interpolation, {drive_name}: {seeds} × {seconds:.0f} s at the head's {HEAD_HZ:.0f} Hz "
          "(deg; ratio = actual / predicted RMS, NEES 3 expected)")
    print(f"{'IMU Hz':>7} {'hold rms':>9} {'hold max':>9} {'near rms':>9} | {'slerp rms':>10} {'max':>8} "
          f"{'ratio':>6} {'NEES':>5} | {'rated rms':>10} {'max':>8} {'ratio':>6} {'NEES':>5}")
    for rate in RATES:
        error: dict[str, list[np.ndarray]] = {k: [] for k in ("hold", "near", "slerp", "rated")}
        motion: dict[str, list[np.ndarray]] = {"slerp": [], "rated": []}
        for seed in range(seeds):
            drive = DRIVES[drive_name](duration=seconds, seed=seed)
            t = head_times(seconds)
            truth = drive.quaternion(t)
            # 50 Hz divides the IMU's rates: the phase decides where the cycles fall, so draw it
            phase = float(np.random.default_rng(seed).uniform(0.0, 1.0 / rate))
            for key in ("slerp", "rated"):
                config = dataclasses.replace(CLEAN, rate_hz=rate, phase_s=phase, rate_error_ppm=40.0,
                                             report_rates=key == "rated", seed=seed)
                sim = simulate_imu(drive, config)
                found = AttitudeTrack(sim.samples).at(np.round(t * 1e9).astype(np.int64))
                assert np.all(found.ok)
                error[key].append(world_error(truth, found.quaternion))
                motion[key].append(found.motion_covariance)
            for key in ("hold", "near"):
                error[key].append(world_error(truth, held(sim.samples, sim.time, t, key == "near")))
        e = {k: np.concatenate(v) for k, v in error.items()}
        m = {k: np.concatenate(v) for k, v in motion.items()}
        deg = {k: np.degrees(np.linalg.norm(v, axis=1)) for k, v in e.items()}
        cells = [f"{rate:7.0f} {rms(deg['hold']):9.4f} {deg['hold'].max():9.4f} {rms(deg['near']):9.4f}"]
        for key, digits in (("slerp", 5), ("rated", 6)):
            predicted = math.sqrt(float(np.mean(np.trace(m[key], axis1=1, axis2=2))))
            ratio = rms(np.linalg.norm(e[key], axis=1)) / predicted
            cells.append(f"{rms(deg[key]):10.{digits}f} {deg[key].max():8.{digits}f} {ratio:6.2f} "
                         f"{np.mean(nees(e[key], m[key])):5.2f}")
        print(" | ".join(cells))


def extrapolation_table(seconds: float, seeds: int) -> None:
    print("\n2. extrapolation past the newest sample, bumpy_road, IMU 100 Hz (deg; NEES 3 expected)")
    print(f"{'tau ms':>7} | {'rated rms':>10} {'pred':>8} {'NEES':>5} | {'mean-rate rms':>13} {'pred':>8} "
          f"{'NEES':>5}")
    aheads = (0.002, 0.005, 0.01, 0.02)
    out = {(ahead, rated): ([], []) for ahead in aheads for rated in (True, False)}
    for seed in range(seeds):
        drive = bumpy_road(duration=seconds, seed=seed)
        for rated in (True, False):
            sim = simulate_imu(drive, dataclasses.replace(CLEAN, report_rates=rated, seed=seed))
            s = sim.samples
            buffer = AttitudeBuffer()
            for k in range(len(s)):
                rate, rate_cov = s.angular_velocity, s.angular_velocity_covariance
                buffer.add(int(s.stamp[k]), s.orientation[k], s.orientation_covariance[k],
                           None if rate is None else rate[k], None if rate_cov is None else rate_cov[k])
                if k < 3 or k % 5:
                    continue
                for ahead in aheads:
                    found = buffer.at(int(s.stamp[k]) + round(ahead * 1e9), extrapolate=True)
                    assert not isinstance(found, AttitudeStatus)
                    errors, covariances = out[(ahead, rated)]
                    errors.append(world_error(drive.quaternion([sim.time[k] + ahead]),
                                              np.array([found.quaternion]))[0])
                    covariances.append(np.reshape(found.motion_covariance, (3, 3)))
    for ahead in aheads:
        cells = [f"{ahead * 1e3:7.0f}"]
        for rated, width in ((True, 10), (False, 13)):
            e, c = (np.array(v) for v in out[(ahead, rated)])
            cells.append(f"{math.degrees(rms(np.linalg.norm(e, axis=1))):{width}.5f} "
                         f"{math.degrees(math.sqrt(np.mean(np.trace(c, axis1=1, axis2=2)))):8.5f} "
                         f"{np.mean(nees(e, c)):5.2f}")
        print(" | ".join(cells))


def noisy_table(seconds: float, seeds: int) -> None:
    print("\n3. a noisy AHRS on bumpy_road: mean NEES of the tilt (2 expected) and of relative rotations "
          "(3 expected)")
    print(f"{'IMU Hz':>7} {'tilt':>6} {'rel 0.1 s':>10} {'rel 0.5 s':>10} {'rel 0.1 s rms deg':>18}")
    spans = (0.1, 0.5)
    for rate in RATES:
        tilt_nees: list[float] = []
        relative: dict[float, list[np.ndarray]] = {span: [] for span in spans}
        covariance: dict[float, list[np.ndarray]] = {span: [] for span in spans}
        for seed in range(seeds):
            drive = bumpy_road(duration=seconds, seed=seed)
            sim = simulate_imu(drive, dataclasses.replace(NOISY, rate_hz=rate, seed=seed + 10))
            buffer = AttitudeBuffer(dataclasses.replace(NOISY_CONFIG, capacity=len(sim.samples)))
            feed(buffer, sim.samples)
            for t in head_times(seconds)[::5]:
                tilt = buffer.tilt_at(round(t * 1e9))
                assert isinstance(tilt, Tilt)
                true = Tilt.from_rotation(drive.rotation([t])[0], np.zeros((2, 2)))
                d = np.array([float(tilt.roll - true.roll), float(tilt.pitch - true.pitch)])
                tilt_nees.append(float(d @ np.linalg.solve(tilt.covariance, d)))
                for span in spans:
                    found = buffer.relative(round(t * 1e9), round((t - span) * 1e9))
                    assert not isinstance(found, AttitudeStatus)
                    r_now, r_then = drive.rotation([t, t - span])
                    truth = quaternion_from_matrix(r_now.T @ r_then)[None]
                    relative[span].append(world_error(truth, np.array([found.quaternion]))[0])
                    covariance[span].append(np.reshape(found.covariance, (3, 3)))
        e = {span: np.array(v) for span, v in relative.items()}
        c = {span: np.array(v) for span, v in covariance.items()}
        spread = math.degrees(rms(np.linalg.norm(e[0.1], axis=1)))
        print(f"{rate:7.0f} {np.mean(tilt_nees):6.2f} {np.mean(nees(e[0.1], c[0.1])):10.2f} "
              f"{np.mean(nees(e[0.5], c[0.5])):10.2f} {spread:18.4f}")


def offset_table(runs: int) -> None:
    print("\n4. IMU time offset from 2 min of bumpy_road (head 50 Hz, 5 sensors, 2 mV; IMU 100 Hz, "
          "yaw drifting)")
    print(f"{'run':>4} {'true ms':>8} {'estimate ms':>12} {'1σ ms':>7} {'z':>6} {'χ²/dof':>7} "
          f"{'yaw drift °':>12}")
    geometry = HeadGeometry.from_degrees(range(5), [0, 0, 90, 180, 270], [90, 60, 60, 60, 60])
    start = "2015-07-06T02:00:00Z"
    start_ns = round(parse_utc_iso8601(start) * 1e9)
    n = round(120.0 * HEAD_HZ)
    stamps = start_ns + np.round(np.arange(n) / HEAD_HZ * 1e9).astype(np.int64)
    z = []
    for run in range(runs):
        offset = (0.020, 0.0, -0.035)[run % 3]
        drive = bumpy_road(duration=121.0, seed=run)
        head = HeadSimulator(HeadSimConfig(sim_start_time=start, rate_hz=HEAD_HZ, voltage_noise_stddev=0.002,
                                           seed=run), geometry, drive.quaternion)
        batch = head.simulate_batch(n)
        est = SunEstimator(geometry, EstimatorConfig(voltage_noise_stddev=0.002)).estimate_batch(
            batch.u1, batch.u2, batch.status)
        sun = np.where((est.status == EstimateStatus.OK)[:, None], est.direction, np.nan)
        imu = simulate_imu(drive, ImuSimConfig(time_offset_s=offset, seed=run + 100), start_ns)
        found = estimate_time_offset(stamps, sun, est.covariance, imu.samples)
        z.append((found.offset - offset) / found.stddev)
        drift = math.degrees(imu.yaw_error[-1] - imu.yaw_error[0])
        print(f"{run:4d} {offset * 1e3:8.1f} {found.offset * 1e3:12.3f} {found.stddev * 1e3:7.3f} "
              f"{z[-1]:+6.2f} {found.chi2_per_dof:7.3f} {drift:12.1f}")
    print(f"RMS of (estimate − truth) / 1σ: {rms(np.array(z)):.2f} over {runs} runs")


def best_us(call, repeat: int = 5, number: int = 4000) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        for _ in range(number):
            call()
        times.append((time.perf_counter() - start) / number * 1e6)
    return min(times)


def cost_table() -> None:
    print("\n5. cost (µs, best of 5), bumpy_road, IMU 100 Hz")
    sim = simulate_imu(bumpy_road(duration=20.0), CLEAN)
    s = sim.samples
    assert s.angular_velocity is not None and s.angular_velocity_covariance is not None
    for rated in (True, False):
        rows = list(zip(s.stamp.tolist(), s.orientation.tolist(), s.orientation_covariance.tolist(),
                        s.angular_velocity.tolist() if rated else [None] * len(s),
                        s.angular_velocity_covariance.tolist() if rated else [None] * len(s)))
        buffer = AttitudeBuffer()
        start = time.perf_counter()
        for row in rows:
            buffer.add(*row)
        add = (time.perf_counter() - start) / len(rows) * 1e6
        inside, ahead = int(s.stamp[-40]) + 3_300_000, int(s.stamp[-1]) + 4_000_000
        at, extrapolating = best_us(lambda: buffer.at(inside)), best_us(lambda: buffer.at(ahead, True))
        print(f"{'rates' if rated else 'no rates':>9}: add {add:.1f}, at {at:.1f}, "
              f"at extrapolating {extrapolating:.1f}, tilt_at {best_us(lambda: buffer.tilt_at(inside)):.1f}")
    track = AttitudeTrack(s)
    stamps = np.linspace(s.stamp[0], s.stamp[-1], 100000).astype(np.int64)
    start = time.perf_counter()
    track.at(stamps)
    print(f"array path: {(time.perf_counter() - start) / stamps.size * 1e6:.2f} per stamp (100000 stamps)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="length of each drive (tables 1-3)")
    parser.add_argument("--seeds", type=int, default=6, help="drives per row (tables 1-3)")
    parser.add_argument("--offset-runs", type=int, default=6, help="two-minute drives in table 4")
    args = parser.parse_args()
    for name in DRIVES:
        interpolation_table(name, args.seconds, args.seeds)
    extrapolation_table(args.seconds, args.seeds)
    noisy_table(args.seconds, args.seeds)
    offset_table(args.offset_runs)
    cost_table()


if __name__ == "__main__":
    main()
