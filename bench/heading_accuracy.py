"""Sun compass accuracy against sun elevation: RMS yaw error and predicted σ, two heads.

Per trial: a HeadSimulator cycle (Rayleigh sky, Gaussian voltage noise) at a random site, time,
yaw and tilt; the single-scattering estimate (SunEstimator, ml, fit_sky_model '') of its
voltages; the heading from it,
the ephemeris sun and the tilt measured with noise (polsun_core.heading, limits opened to
0°–89.9° so the figure shows what the default 5°/80° limits cut). The same scenes for both
heads. Writes docs/figures/heading_accuracy.png and docs/heading_accuracy.md, prints the table.
Usage: python bench/heading_accuracy.py [--per-bin 300] [--seed 1]
"""
from __future__ import annotations

import argparse
import math
import sys
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src" / "polsun_core"))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from polsun_core.ephemeris import sun_direction_enu  # noqa: E402
from polsun_core.head import EstimateStatus, HeadGeometry  # noqa: E402
from polsun_core.head_sim import HeadSimConfig, HeadSimulator  # noqa: E402
from polsun_core.heading import HeadingConfig, HeadingStatus, Tilt, solve_heading, wrap_turn  # noqa: E402
from polsun_core.pipeline import EstimatorConfig, SunEstimator  # noqa: E402

VOLTAGE_NOISE = 0.002  # V, config/polsun.yaml
SKY_FIT = ""
"""The single-scattering estimator: each trial is one cycle of a fresh estimator on the
simulator's single-scattering sky, and the figures are the compass's. (The default sky fit
learns its neutral-point distance over its first cycles, and with two sensors not at all.)"""
BIN_DEG = 5.0
DEFAULT_LIMITS = (HeadingConfig().min_sun_elevation, HeadingConfig().max_sun_elevation)
OPEN_LIMITS = HeadingConfig(min_sun_elevation=0.0, max_sun_elevation=math.radians(89.9))
HEADS = {
    "seed, 2 sensors": {"sensor_ids": (0, 1), "mount_azimuth": np.radians([0.0, 0.0]),
                            "mount_elevation": np.radians([90.0, 60.0]),
                            "unit_angle": np.radians([45.0, 45.0])},
    "config/polsun.yaml, 6 sensors": {
        "sensor_ids": tuple(range(6)), "mount_azimuth": np.radians([0, 0, 72, 144, 216, 288]),
        "mount_elevation": np.radians([90, 60, 60, 60, 60, 60]), "unit_angle": np.radians([45.0] * 6)},
}
YEAR_2015 = datetime(2015, 1, 1, tzinfo=UTC).timestamp()


def scenes(rng: np.random.Generator, per_bin: int) -> np.ndarray:
    """(time, lat, lon, elevation_deg) rows, `per_bin` in each BIN_DEG band of 0-90 deg.

    Half the candidates are tropical sites near local noon, where the sun nears the zenith.
    """
    bins = int(90 / BIN_DEG)
    rows: list[np.ndarray] = []
    filled = np.zeros(bins, dtype=int)
    while np.any(filled < per_bin):
        size = 4000
        lon = rng.uniform(-180.0, 180.0, size)
        day = YEAR_2015 + 86400.0 * rng.integers(0, 365, size)
        noon = rng.random(size) < 0.5
        lat = np.where(noon, rng.uniform(-23.4, 23.4, size), rng.uniform(-60.0, 60.0, size))
        times = np.where(noon, day + 3600.0 * (12.0 - lon / 15.0 + rng.uniform(-1, 1, size)),
                         day + rng.uniform(0.0, 86400.0, size))
        el = np.degrees(np.arcsin(sun_direction_enu(times, lat, lon, 0.0)[:, 2]))
        for k in np.flatnonzero((el >= 0.0) & (el < 90.0)):
            b = int(el[k] // BIN_DEG)
            if filled[b] < per_bin:
                filled[b] += 1
                rows.append(np.array([times[k], lat[k], lon[k], el[k]]))
    return np.stack(rows)


def run(head: dict, rows: np.ndarray, tilt_stddev: float, seed: int) -> dict[str, np.ndarray]:
    """Yaw error, predicted variance and status per trial for one head."""
    rng = np.random.default_rng(seed)  # same attitudes and tilt noise for every head
    out = {k: np.full(len(rows), np.nan) for k in ("error", "variance")}
    out["estimate_ok"] = np.zeros(len(rows), dtype=bool)
    out["status"] = np.full(len(rows), -1)
    for k, (t, lat, lon, _) in enumerate(rows):
        yaw, pitch, roll = rng.uniform(-180, 180), rng.uniform(-10, 10), rng.uniform(-10, 10)
        measured_tilt = np.radians([roll, pitch]) + rng.normal(0.0, tilt_stddev, 2)
        sim = HeadSimulator(HeadSimConfig(
            latitude_deg=lat, longitude_deg=lon, altitude_m=0.0,
            sim_start_time=datetime.fromtimestamp(t, UTC).isoformat(),
            head_yaw_deg=yaw, head_pitch_deg=pitch, head_roll_deg=roll,
            voltage_noise_stddev=VOLTAGE_NOISE, seed=k), HeadGeometry(**head))
        cycle = sim.step()
        estimate = SunEstimator(sim.geometry, EstimatorConfig(
            voltage_noise_stddev=VOLTAGE_NOISE, fit_sky_model=SKY_FIT)).estimate(
            cycle.sensor_ids, cycle.u1, cycle.u2, cycle.status)
        out["estimate_ok"][k] = estimate.status == EstimateStatus.OK
        if not out["estimate_ok"][k]:
            continue
        heading = solve_heading(estimate.direction, estimate.covariance, cycle.sun_enu,
                                Tilt.from_stddev(*measured_tilt, tilt_stddev, tilt_stddev),
                                OPEN_LIMITS)
        out["status"][k] = heading.status
        if heading.status == HeadingStatus.OK:
            out["error"][k] = wrap_turn(heading.yaw - math.radians(yaw))
            out["variance"][k] = heading.yaw_variance
    return out


def table(results: dict[str, dict], elevation: np.ndarray) -> str:
    lines = ["| head | sun elevation (deg) | trials | flagged by the estimator | inconsistent "
             "| RMS yaw error (deg) | RMS predicted σ (deg) | mean NEES | within 3σ |",
             "|---|---|---|---|---|---|---|---|---|"]
    lo_lim, hi_lim = (math.degrees(v) for v in DEFAULT_LIMITS)
    for name, res in results.items():
        for lo in np.arange(0.0, 90.0, BIN_DEG):
            sel = (elevation >= lo) & (elevation < lo + BIN_DEG)
            ok = sel & (res["status"] == HeadingStatus.OK)
            err, var = res["error"][ok], res["variance"][ok]
            outside = "" if lo_lim <= lo and lo + BIN_DEG <= hi_lim else " (no heading by default)"
            counts = (f"| {name} | {lo:.0f}–{lo + BIN_DEG:.0f}{outside} | {sel.sum()} "
                      f"| {np.count_nonzero(sel & ~res['estimate_ok'])} "
                      f"| {np.count_nonzero(sel & (res['status'] == HeadingStatus.INCONSISTENT))} ")
            if not np.any(ok):  # every estimate flagged: nothing to take statistics of
                lines.append(counts + "| — | — | — | — |")
                continue
            lines.append(
                counts + f"| {math.degrees(math.sqrt(np.mean(err ** 2))):.3f} "
                f"| {math.degrees(math.sqrt(np.mean(var))):.3f} | {np.mean(err ** 2 / var):.2f} "
                f"| {100 * np.mean(err ** 2 <= 9 * var):.1f} % |")
    return "\n".join(lines)


def figure(results: dict[str, dict], elevation: np.ndarray, path: Path) -> None:
    centres = np.arange(0.0, 90.0, BIN_DEG) + BIN_DEG / 2
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for (name, res), colour in zip(results.items(), ("tab:red", "tab:blue")):
        rms, sigma = [], []
        for c in centres:
            ok = (np.abs(elevation - c) < BIN_DEG / 2) & (res["status"] == HeadingStatus.OK)
            if not np.any(ok):  # every estimate flagged: a gap in the curve
                rms.append(np.nan)
                sigma.append(np.nan)
                continue
            rms.append(math.degrees(math.sqrt(np.mean(res["error"][ok] ** 2))))
            sigma.append(math.degrees(math.sqrt(np.mean(res["variance"][ok]))))
        ax.semilogy(centres, rms, "o-", color=colour, label=f"{name}: RMS error")
        ax.semilogy(centres, sigma, "s--", color=colour, mfc="none", label=f"{name}: predicted σ")
    for limit in DEFAULT_LIMITS:
        ax.axvline(math.degrees(limit), color="grey", lw=0.8, ls=":")
    ax.set_xlabel("sun elevation (deg)")
    ax.set_ylabel("yaw error (deg)")
    ax.set_title("Sun compass: yaw error vs sun elevation (dotted: default limits)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-bin", type=int, default=300, help="trials per 5° elevation band")
    parser.add_argument("--tilt-stddev-deg", type=float, default=0.2)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    rows = scenes(rng, args.per_bin)
    tilt_stddev = math.radians(args.tilt_stddev_deg)
    results = {name: run(head, rows, tilt_stddev, args.seed + 1) for name, head in HEADS.items()}
    header = (
        f"# Sun compass accuracy\n\n`python bench/heading_accuracy.py --per-bin {args.per_bin} "
        f"--tilt-stddev-deg {args.tilt_stddev_deg:g} --seed {args.seed}`: {len(rows)} trials per "
        f"head (the same scenes), random site (|lat| ≤ 60°), time, yaw and tilt (roll, pitch "
        f"uniform in ±10°, measured with σ = {args.tilt_stddev_deg:g}°), Rayleigh sky "
        f"(d_max 0.6), σ_U = {VOLTAGE_NOISE * 1e3:g} mV, the single-scattering estimator (ml; "
        f"one cycle of a fresh estimator per trial). Flagged = the estimator's "
        f"status is not OK (no heading is computed); inconsistent = the compass's elevation "
        f"test rejected it; the statistics are over the remaining trials.\n\n"
        f"![yaw error vs sun elevation](figures/heading_accuracy.png)\n\n")
    text = table(results, rows[:, 3])
    print(text)
    (ROOT / "docs" / "heading_accuracy.md").write_text(header + text + "\n")
    figure(results, rows[:, 3], ROOT / "docs" / "figures" / "heading_accuracy.png")


if __name__ == "__main__":
    main()
