"""The estimator's window and the sun compass on a moving vehicle, scored against the same drive
with the head's attitude known exactly at each stamp.

Per run: a drive of polsun_core.vehicle_sim; the head simulated along it (HeadSimulator with
the drive's attitude hook: 5 sensors, zenith and a ring at 60°, 2 mV, Rayleigh sky, the sun
at 37° at the seed's site); the IMU on it (simulate_imu: its rate, its phase against the
head's cycles, a clock offset, its yaw 40° off and drifting, gyro noise and bias 0.05°/s, a
tilt error if asked) fed into an AttitudeBuffer told the IMU's drift; every cycle through
polsun_core.moving_head.estimate_cycle (the estimator with the attitude at its stamp and the
ephemeris sign) and each OK estimate through heading_cycle (the compass with the tilt at its
stamp): once with the buffer, once with the exact attitude (no error: `exact_attitude`).
Scores over the cycles after the first second: yaw RMS (deg) and its ratio to the exact
attitude's, mean yaw NEES (1 expected), cycles with a heading, the sun vector's RMS angle (deg)
and mean NEES (2 expected). Pooled over --seeds drives of --seconds each.

The default prints the targets' rows: the bumpy circuit (yaw rate to ~44°/s on 6–8° of sway
and a 1.5–2° vibration at 5 Hz), head 50 Hz, IMU 100 Hz 4 ms off the head's cycles, single
cycle and window_cycles 10; the IMU's tilt exact, then with a 0.1° tilt error (Gauss–Markov,
2 s), which no estimator removes from the compass's yaw. --sweep adds the drives, head and
IMU rates, phases, windows and the clock offset known or not.

Usage: python bench/vehicle.py [--seconds 30] [--seeds 4] [--sweep]
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src" / "polsun_core"))

from polsun_core.attitude import AttitudeBuffer, AttitudeStatus
from polsun_core.attitude_arrays import feed
from polsun_core.ephemeris import SunTrack
from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator, SimBatch, parse_utc_iso8601
from polsun_core.heading import HeadingStatus, wrap_turn
from polsun_core.moving_head import AttitudeSource, CycleHeading, estimate_cycle, heading_cycle
from polsun_core.pipeline import EstimatorConfig, SunEstimator
from polsun_core.vehicle_sim import DRIVES, Drive, DriveAttitude, ImuSimConfig, simulate_imu

GEOMETRY = HeadGeometry.from_degrees(range(5), [0, 0, 90, 180, 270], [90, 60, 60, 60, 60])
SITE = (34.1447, 108.5467, 400.0)
START = "2015-07-06T00:53:00Z"
"""The sun 37° up at the seed's site, rising."""
VOLTAGE_NOISE = 0.002
WARM_UP_S = 1.0


@dataclass(frozen=True)
class Case:
    drive: str = "bumpy_circuit"
    head_hz: float = 50.0
    imu_hz: float = 100.0
    phase_ms: float = 4.0
    """The IMU's first sample after the head's first cycle."""
    time_offset_ms: float = 0.0
    """Head clock − IMU clock."""
    offset_known: bool = True
    """The buffer is configured with the IMU's time_offset (else it takes 0)."""
    tilt_error_deg: float = 0.0
    window: int = 1


@dataclass
class Scores:
    yaw_error: list[float] = dataclasses.field(default_factory=list)
    yaw_nees: list[float] = dataclasses.field(default_factory=list)
    sun_error: list[float] = dataclasses.field(default_factory=list)
    sun_nees: list[float] = dataclasses.field(default_factory=list)
    cycles: int = 0

    def add(self, other: Scores) -> None:
        for name in ("yaw_error", "yaw_nees", "sun_error", "sun_nees"):
            getattr(self, name).extend(getattr(other, name))
        self.cycles += other.cycles

    @property
    def yaw_rms(self) -> float:
        return math.degrees(math.sqrt(np.mean(np.square(self.yaw_error)))) if self.yaw_error else math.nan

    @property
    def sun_rms(self) -> float:
        return math.degrees(math.sqrt(np.mean(np.square(self.sun_error)))) if self.sun_error else math.nan

    @property
    def available(self) -> float:
        return 100.0 * len(self.yaw_error) / self.cycles


def simulate_head(drive: Drive, head_hz: float, seconds: float, seed: int) -> tuple[SimBatch, int]:
    config = HeadSimConfig(sim_start_time=START, rate_hz=head_hz, voltage_noise_stddev=VOLTAGE_NOISE,
                           latitude_deg=SITE[0], longitude_deg=SITE[1], altitude_m=SITE[2], seed=seed)
    head = HeadSimulator(config, GEOMETRY, drive.quaternion)
    return head.simulate_batch(int(seconds * head_hz)), round(parse_utc_iso8601(START) * 1e9)


def imu_buffer(drive: Drive, case: Case, start_ns: int, seed: int) -> AttitudeBuffer:
    """The IMU's samples in a buffer told its errors (ImuSimConfig.attitude_config)."""
    imu = ImuSimConfig(rate_hz=case.imu_hz, phase_s=case.phase_ms * 1e-3,
                       time_offset_s=case.time_offset_ms * 1e-3, tilt_stddev_deg=case.tilt_error_deg,
                       seed=seed + 1000)
    samples = simulate_imu(drive, imu, start_ns).samples
    buffer = AttitudeBuffer(imu.attitude_config(capacity=len(samples) + 1,
                                                time_offset=imu.time_offset_s if case.offset_known else 0.0))
    feed(buffer, samples)
    return buffer


def score(batch: SimBatch, start_ns: int, source: AttitudeSource, window: int,
          ephemeris: SunTrack) -> Scores:
    """Every cycle through the estimator and the compass as the nodes run them (offline: every
    IMU sample is in, so `waited=True` gives what a live node gets)."""
    config = EstimatorConfig(voltage_noise_stddev=VOLTAGE_NOISE, window_cycles=window)
    estimator = SunEstimator(GEOMETRY, config)
    rotation = batch.rotation
    true_yaw = np.arctan2(rotation[:, 1, 0], rotation[:, 0, 0])
    stamps = start_ns + np.round((batch.time - batch.time[0]) * 1e9).astype(np.int64)
    u1, u2, status = batch.u1.tolist(), batch.u2.tolist(), batch.status.tolist()
    warm = (batch.time - batch.time[0] < WARM_UP_S).tolist()
    out = Scores()
    for k, stamp in enumerate(stamps.tolist()):
        cycle = estimate_cycle(estimator, stamp, batch.sensor_ids, u1[k], u2[k], status[k], source, ephemeris,
                               waited=True)
        if warm[k]:
            continue
        out.cycles += 1
        assert not isinstance(cycle, AttitudeStatus)  # offline nothing waits
        est = cycle.estimate
        if est.status != EstimateStatus.OK:
            continue
        error = est.direction - batch.sun_head[k]
        out.sun_error.append(2.0 * math.asin(min(1.0, float(np.linalg.norm(error)) / 2.0)))
        out.sun_nees.append(float(error @ np.linalg.pinv(np.reshape(est.covariance, (3, 3)), hermitian=True)
                                  @ error))
        compass = heading_cycle(est.direction, est.covariance, stamp, source, ephemeris, waited=True)
        if not isinstance(compass, CycleHeading) or compass.heading.status != HeadingStatus.OK:
            continue
        yaw_error = float(wrap_turn(compass.heading.yaw - true_yaw[k]))
        out.yaw_error.append(yaw_error)
        out.yaw_nees.append(yaw_error ** 2 / float(compass.heading.yaw_variance))
    return out


def run(cases: list[Case], seconds: float, seeds: int) -> dict[Case, tuple[Scores, Scores]]:
    """(IMU, exact) scores per case, pooled over the seeds; simulations shared between cases."""
    ephemeris = SunTrack(*SITE)
    out = {case: (Scores(), Scores()) for case in cases}
    heads: dict[tuple[str, float, int], tuple[Drive, SimBatch, int]] = {}
    exact: dict[tuple[str, float, int, int], Scores] = {}
    for seed in range(seeds):
        for case in cases:
            key = (case.drive, case.head_hz, seed)
            if key not in heads:
                drive = DRIVES[case.drive](duration=seconds + 1.0, seed=seed)
                heads[key] = (drive, *simulate_head(drive, case.head_hz, seconds, seed))
            drive, batch, start_ns = heads[key]
            imu = score(batch, start_ns, imu_buffer(drive, case, start_ns, seed), case.window, ephemeris)
            reference = (case.drive, case.head_hz, case.window, seed)
            if reference not in exact:
                exact[reference] = score(batch, start_ns, DriveAttitude(drive, start_ns), case.window,
                                         ephemeris)
            out[case][0].add(imu)
            out[case][1].add(exact[reference])
        heads = {k: v for k, v in heads.items() if k[2] != seed}
    return out


HEADER = ("| drive | head Hz | IMU Hz | phase ms | offset ms | window | IMU tilt error ° | yaw RMS ° (exact) "
          "| ratio | yaw NEES (exact) | heading % (exact) | sun RMS ° (exact) | sun NEES (exact) |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def row(case: Case, imu: Scores, exact: Scores) -> str:
    offset = f"{case.time_offset_ms:g}" + ("" if case.time_offset_ms == 0.0 else
                                          " known" if case.offset_known else " unknown")
    return (f"| {case.drive} | {case.head_hz:g} | {case.imu_hz:g} | {case.phase_ms:g} | {offset} "
            f"| {case.window} | {case.tilt_error_deg:g} | {imu.yaw_rms:.4f} ({exact.yaw_rms:.4f}) "
            f"| {imu.yaw_rms / exact.yaw_rms:.3f} "
            f"| {np.mean(imu.yaw_nees):.2f} ({np.mean(exact.yaw_nees):.2f}) "
            f"| {imu.available:.1f} ({exact.available:.1f}) | {imu.sun_rms:.4f} ({exact.sun_rms:.4f}) "
            f"| {np.mean(imu.sun_nees):.2f} ({np.mean(exact.sun_nees):.2f}) |")


def table(title: str, cases: list[Case], seconds: float, seeds: int) -> dict[Case, tuple[Scores, Scores]]:
    started = time.perf_counter()
    results = run(cases, seconds, seeds)
    print(f"\n{title} ({seeds} drives of {seconds:g} s; in brackets the same drives with the attitude "
          "exact)\n")
    print(HEADER)
    for case in cases:
        print(row(case, *results[case]))
    print(f"\n({time.perf_counter() - started:.0f} s)")
    return results


def targets(results: dict[Case, tuple[Scores, Scores]], single: Case, window: Case) -> None:
    """The targets' checks on the rows with the IMU's tilt exact."""
    (s_imu, s_exact), (w_imu, w_exact) = results[single], results[window]
    checks = [  # (target, value, lowest, highest)
        ("single cycle: yaw RMS / exact", s_imu.yaw_rms / s_exact.yaw_rms, 0.0, 1.10),
        ("single cycle: mean yaw NEES", float(np.mean(s_imu.yaw_nees)), 0.7, 1.3),
        ("single cycle: % of cycles with a heading", s_imu.available, 99.0, 100.0),
        ("window 10: yaw RMS / exact", w_imu.yaw_rms / w_exact.yaw_rms, 0.0, 1.15),
        ("window 10: yaw RMS / single cycle", w_imu.yaw_rms / s_imu.yaw_rms, 0.0, 0.5),
        ("window 10: mean yaw NEES", float(np.mean(w_imu.yaw_nees)), 0.7, 1.3),
        ("window 10, exact attitude: mean yaw NEES", float(np.mean(w_exact.yaw_nees)), 0.7, 1.3),
    ]
    print("\n| target | value | range | met |\n|---|---|---|---|")
    for name, value, low, high in checks:
        print(f"| {name} | {value:.3f} | [{low:g}, {high:g}] | {'yes' if low <= value <= high else 'NO'} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="length of each drive")
    parser.add_argument("--seeds", type=int, default=4, help="drives per row")
    parser.add_argument("--sweep", action="store_true",
                        help="also the drives, rates, phases, windows and offsets")
    args = parser.parse_args()
    single, window = Case(), Case(window=10)
    cases = [single, dataclasses.replace(single, tilt_error_deg=0.1), window,
             dataclasses.replace(window, tilt_error_deg=0.1)]
    results = table("1. the targets' drive: head 50 Hz, IMU 100 Hz 4 ms off its cycles", cases, args.seconds,
                    args.seeds)
    targets(results, single, window)
    if not args.sweep:
        return
    table("2. the drives and windows", [Case(drive=d, window=w) for d in DRIVES for w in (1, 5, 10, 20)],
          args.seconds, args.seeds)
    table("3. head rates", [Case(head_hz=h, window=w) for h in (10.0, 20.0, 50.0, 100.0) for w in (1, 10)],
          args.seconds, args.seeds)
    table("4. IMU rates and phases, window 10",
          [Case(imu_hz=r, phase_ms=f * 1e3 / r, window=10) for r in (50.0, 100.0, 200.0, 400.0)
           for f in (0.0, 0.25, 0.5)],
          args.seconds, args.seeds)
    table("5. the IMU's clock 20 ms early, its time_offset configured or not",
          [Case(time_offset_ms=20.0, offset_known=k, window=w) for w in (1, 10) for k in (True, False)],
          args.seconds, args.seeds)


if __name__ == "__main__":
    main()
