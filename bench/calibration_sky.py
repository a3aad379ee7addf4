"""Calibration under the sky the estimator assumes: a level head's heading after a turntable
calibration fitted under Rayleigh's sky and under Berry's, on a Rayleigh and on a Berry sky.

Per sky (rayleigh; berry with d_max 0.6 and δ = --delta, 12.5° by default: neutral points 25°
apart) and drawn head (the errors of bench/calibration.py: first polarizer pair 1°, α 0.5°,
gains 2 %, offsets 5 mV, mounts and rolls 0.5°; σ_U = 2 mV): a turntable recording of
--minutes at 10 Hz from 2015-07-07 01:00 UTC (0-330° in 30° steps, 10 % clouded samples),
recorded as a bag and calibrated by the installed `calibrate` with --sky-model rayleigh and
berry (δ fitted from the estimator's 20° ± 5°). Then on another day, 2015-07-20, the same head
level and still for --fresh-minutes, morning (01:00 UTC) and afternoon (08:30 UTC), at each of
--yaws, no clouds, under the same sky: the estimator of the head's parameters and the
calibration file, its sun levelled with the exact tilt (polsun_core.heading.solve_heading) and
the ephemeris sun giving the yaw; per 10-s block the mean yaw error, and its RMS over the blocks
of all yaws (and heads). The ideal head (no errors, no calibration) is the floor.

Usage (workspace sourced): python bench/calibration_sky.py            (a few minutes)
       python bench/calibration_sky.py --fresh-minutes 20 --seeds 3 --yaws 0 60 120 180 240 300
"""
from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from calibration import CONFIG, estimator, record_turntable, run_calibrate, simulate

from polsun_core.head import EstimateStatus
from polsun_core.heading import HeadingStatus, Tilt, solve_heading, wrap_turn

BLOCK_S = 10.0
RATE_HZ = 10.0  # the simulator's default, config/polsun.yaml's
FRESH_DAY = "2015-07-20"
TIMES = {"morning": "01:00:00", "afternoon": "08:30:00"}
ESTIMATORS = {"berry": {"fit_sky_model": "berry"}, "''": {"fit_sky_model": ""}}
"""The estimators scored: the Berry sky fit, and the single-scattering path (model_error auto)."""


def sky_settings(sky: str, delta_deg: float) -> dict[str, object]:
    return {"sky_model": sky, "neutral_point_distance_deg": delta_deg} if sky == "berry" else {}


def block_errors(params_files: list[str], seed: int, errors: bool, sky: dict[str, object],
                 clock: str, yaw: float, minutes: float, settings: dict[str, object]) -> np.ndarray:
    """Mean yaw error (deg) per 10-s block of a level, still head (blocks without a heading left out)."""
    cycles = round(minutes * 60.0 * RATE_HZ)
    # the seed draws the head of its calibration (and that recording's noise sequence again:
    # one cycle's share in the fit of thousands is negligible)
    _, batch = simulate(seed, cycles, errors=errors, sim_start_time=f"{FRESH_DAY}T{clock}Z",
                        head_yaw_deg=yaw, **sky)
    out = estimator(params_files, **settings).estimate_batch(batch.u1, batch.u2, batch.status)
    level = Tilt.from_stddev(0.0, 0.0, 0.0, 0.0)
    heading = solve_heading(out.direction, out.covariance, batch.sun_enu, level)
    ok = (out.status == EstimateStatus.OK) & (heading.status == HeadingStatus.OK)
    error = np.where(ok, np.degrees(wrap_turn(heading.yaw - math.radians(yaw))), np.nan)
    per_block = int(BLOCK_S * RATE_HZ)
    blocks = error[: cycles // per_block * per_block].reshape(-1, per_block)
    counted = np.isfinite(blocks).any(axis=1)
    return np.nanmean(blocks[counted], axis=1)


def rms(values: list[np.ndarray]) -> float:
    return float(np.sqrt(np.mean(np.concatenate(values) ** 2)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=20.0, help="turntable recording (min)")
    parser.add_argument("--fresh-minutes", type=float, default=5.0,
                        help="the level head's recording at each time of day and yaw (min)")
    parser.add_argument("--yaws", type=float, nargs="+", default=[0.0, 120.0, 240.0],
                        help="the level head's yaws (deg)")
    parser.add_argument("--seeds", type=int, default=1, help="drawn heads")
    parser.add_argument("--delta", type=float, default=12.5, help="the Berry sky's δ (deg)")
    args = parser.parse_args()
    fits = []  # (sky, fitted under, seed, provenance, wall s)
    scores: dict[tuple[str, str, str, str], list[np.ndarray]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for sky in ("rayleigh", "berry"):
            settings = sky_settings(sky, args.delta)
            for seed in range(args.seeds):
                workdir = Path(tmp) / f"{sky}_{seed}"
                workdir.mkdir()
                _, bag = record_turntable(seed, args.minutes, workdir, **settings)
                files = {"ideal head": [str(CONFIG)]}
                for model in ("rayleigh", "berry"):
                    out = workdir / f"calibration_{model}.yaml"
                    start = time.perf_counter()
                    run_calibrate(bag, out, "--sky-model", model)
                    wall = time.perf_counter() - start
                    provenance = yaml.safe_load(out.read_text())["/**"]["ros__parameters"][
                        "calibration_provenance"]
                    fits.append((sky, model, seed, provenance, wall))
                    files[f"calibrated under {model}"] = [str(CONFIG), str(out)]
                for label, params in files.items():
                    for when, clock in TIMES.items():
                        for name, est in ESTIMATORS.items():
                            key = (sky, label, when, name)
                            scores.setdefault(key, [])
                            for yaw in args.yaws:
                                scores[key].append(block_errors(
                                    params, seed, label != "ideal head", settings, clock, yaw,
                                    args.fresh_minutes, est))
    sky_text = f"berry: d_max 0.6, δ {args.delta:g}° (neutral points {2 * args.delta:g}° apart)"
    print(f"{args.seeds} drawn head(s); calibration: {args.minutes:g} min at 10 Hz from 2015-07-07 "
          f"01:00 UTC, turntable 0-330° in 30° steps, 10 % clouded samples; rayleigh: d_max 0.6; "
          f"{sky_text}\n")
    print("| sky | head | fitted under | χ²/dof | residual RMS (mV) | fitted δ (°) | d scale | "
          "calibrate, wall (s) |\n|---|---|---|---|---|---|---|---|")
    for sky, model, seed, p, wall in fits:
        delta = (f"{p['neutral_point_distance_deg']:.3f} ± {p['neutral_point_distance_stddev_deg']:.3f}"
                 if "neutral_point_distance_deg" in p else "")
        print(f"| {sky} | {seed} | {model} | {p['chi2_per_dof']:.3f} | "
              f"{1e3 * p['residual_rms_after_v']:.3f} | {delta} | {p['degree_scale']:.4f} | {wall:.0f} |")
    blocks = int(args.fresh_minutes * 60 / BLOCK_S)
    print(f"\nlevel head, still, {FRESH_DAY} {TIMES['morning'][:5]} and {TIMES['afternoon'][:5]} UTC for "
          f"{args.fresh_minutes:g} min each, yaws {', '.join(f'{y:g}' for y in args.yaws)}°: RMS over "
          f"the 10-s blocks ({blocks} per yaw) of each block's mean heading error (°); estimator "
          "fit_sky_model berry, and '' (single scattering)\n")
    header = [f"{when}, {name}" for name in ESTIMATORS for when in TIMES]
    print("| sky | head | " + " | ".join(header) + " |\n|---|---|" + "---|" * len(header))
    labels = ("ideal head", "calibrated under rayleigh", "calibrated under berry")
    for sky in ("rayleigh", "berry"):
        for label in labels:
            cells = [f"{rms(scores[(sky, label, when, name)]):.4f}" for name in ESTIMATORS for when in TIMES]
            print(f"| {sky} | {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
