"""The calibration chain: a simulated head with drawn errors, recorded,
calibrated by the `calibrate` tool, and evaluated on fresh data from another day, time and
heading by the estimator with and without the calibration file.

The head of config/polsun.yaml; drawn errors: first polarizer pair 1°, second pair's angle
0.5°, gains 2 %, offsets 5 mV, mounts (azimuth, elevation) and rolls 0.5°; σ_U = 2 mV. The
calibration recording: 10 Hz, turntable 0-330° in 30° steps, 10 % clouded samples. The fresh
data: another day, time and heading, the head tilted, no turntable, no clouds. The figures go to
docs/figures/calibration_*.png.

Usage (workspace sourced): python bench/calibration.py [--minutes 6] [--seeds 5] [--fresh 3000]
       python bench/calibration.py --cost   (what the calibration costs the estimator per cycle)
"""
from __future__ import annotations

import argparse
import dataclasses
import subprocess
import tempfile
import time
from pathlib import Path

import matplotlib
import numpy as np
import yaml
from ament_index_python.packages import get_package_prefix
from process_bag_throughput import write_simulated_bag

from polsun_common.calibration_parameters import CALIBRATION_PARAMETERS, calibration
from polsun_common.parameters import HEAD_PARAMETERS, read_files
from polsun_core import calibration as cal
from polsun_core import calibration_fit as cf
from polsun_core import calibration_parameters as cp
from polsun_core.calibrated_head import CalibratedEstimator, estimator_for
from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator, SimBatch
from polsun_core.pipeline import SunEstimator
from polsun_estimator.estimator_parameters import ESTIMATOR_PARAMETERS, NODE_NAME, estimator_config

matplotlib.use("Agg")
import matplotlib.pyplot as plt

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "polsun.yaml"
FIGURES = ROOT / "docs" / "figures"
HEAD = yaml.safe_load(CONFIG.read_text())["/**"]["ros__parameters"]
SITE = {"latitude_deg": HEAD["latitude_deg"], "longitude_deg": HEAD["longitude_deg"],
        "altitude_m": HEAD["altitude_m"]}
DRAWN = {"mount_error_stddev_deg": 0.5, "roll_error_stddev_deg": 0.5, "polarizer_offset_stddev_deg": 1.0,
         "unit_angle_error_stddev_deg": 0.5, "gain_error_stddev": 0.02, "offset_error_stddev_v": 0.005}
PRIOR = ["--prior", "mount_azimuth=0.5", "--prior", "mount_elevation=0.5", "--prior", "roll=0.5",
         "--prior", "polarizer_offset=1", "--prior", "unit_angle=0.5", "--prior", "gain_u1=0.02",
         "--prior", "gain_u2=0.02", "--prior", "offset_u1=0.005", "--prior", "offset_u2=0.005"]
SIGMA_U = 0.002
CALIBRATION_START = "2015-07-07T01:00:00Z"
FRESH = {"sim_start_time": "2015-07-20T05:30:00Z", "head_yaw_deg": 40.0, "head_pitch_deg": 1.5,
         "head_roll_deg": -1.0}


def geometry() -> HeadGeometry:
    return HeadGeometry.from_degrees(HEAD["sensor_ids"], HEAD["mount_azimuth_deg"],
                                     HEAD["mount_elevation_deg"], HEAD["unit_angle_deg"])


def simulate(seed: int, cycles: int, errors: bool = True,
             **settings: object) -> tuple[HeadSimulator, SimBatch]:
    config = HeadSimConfig(voltage_noise_stddev=SIGMA_U, seed=seed, **SITE,
                           **(DRAWN if errors else {}), **settings)  # type: ignore[arg-type]
    simulator = HeadSimulator(config, geometry())
    return simulator, simulator.simulate_batch(cycles)


def record_turntable(seed: int, minutes: float, workdir: Path, **sky: object) -> tuple[HeadSimulator, Path]:
    """The turntable run (0-330° in 30° steps, 10 % clouded samples) as a bag, under `sky`."""
    dwell = minutes * 60.0 / 12
    sim, batch = simulate(seed, int(minutes * 600), sim_start_time=CALIBRATION_START,
                          turntable_step_deg=30.0, turntable_dwell_s=dwell, turntable_max_deg=330.0,
                          cloud_probability=0.1, **sky)
    bag = workdir / f"turntable_{seed}"
    write_simulated_bag(bag, batch, orientation=True)
    return sim, bag


def run_calibrate(bag: Path, out: Path, *options: str) -> str:
    """The installed `calibrate` on the bag with the drawings' prior; its summary."""
    exe = Path(get_package_prefix("polsun_estimator")) / "lib" / "polsun_estimator" / "calibrate"
    run = subprocess.run([str(exe), str(bag), "-o", str(out), "--params-file", str(CONFIG), *PRIOR,
                          *options], capture_output=True, text=True, timeout=1800)
    if run.returncode != 0:
        raise SystemExit(f"calibrate failed: {run.stderr.strip()}")
    return run.stdout


def calibrate(seed: int, minutes: float, workdir: Path) -> tuple[HeadSimulator, Path, str]:
    """Record the turntable run as a bag and calibrate it with the installed tool."""
    sim, bag = record_turntable(seed, minutes, workdir)
    out = workdir / f"calibration_{seed}.yaml"
    return sim, out, run_calibrate(bag, out)


def effective_truth(errors: cal.SensorErrors, g: HeadGeometry) -> np.ndarray:
    """The drawn errors as the file can know them: rolls (and the zenith sensor's azimuth, a
    roll) absorbed into both polarizer angles; as the file's parameters (SI, KINDS order)."""
    zenith = np.isclose(g.mount_elevation, np.pi / 2)
    turn = errors.roll + np.where(zenith, errors.mount_azimuth, 0.0)
    eff = dataclasses.replace(errors, roll=np.zeros(g.size), polarizer_offset=errors.polarizer_offset - turn,
                              unit_angle=errors.unit_angle - turn,
                              mount_azimuth=np.where(zenith, 0.0, errors.mount_azimuth))
    return eff.as_matrix().ravel()


def file_errors(values: dict, g: HeadGeometry) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The file's parameters as errors from the nominal head (SI), their covariance, the held."""
    known = cp.from_parameters(values, g.sensor_ids)
    # the zenith sensor's elevation past 90° is written as (λ + 180°, 180° − θ): undo it
    el = known.geometry.mount_elevation
    az = known.geometry.mount_azimuth
    flip = np.abs(np.angle(np.exp(1j * (az - g.mount_azimuth)))) > np.pi / 2
    el = np.where(flip, np.pi - el, el)
    az = np.where(flip, az - np.pi, az)
    sign = np.where(flip, -1.0, 1.0)
    e = cal.SensorErrors(np.angle(np.exp(1j * (az - g.mount_azimuth))), el - g.mount_elevation,
                         known.errors.roll, known.errors.polarizer_offset,
                         known.geometry.unit_angle - g.unit_angle, known.errors.gain, known.errors.offset)
    k = len(cal.KINDS)
    flips = np.ones(g.size * k)
    flips[np.arange(g.size) * k + 1] = sign
    held = [h.split(":")[0] for h in values["calibration_provenance"]["held"] if h]
    return e.as_matrix().ravel(), known.covariance * np.outer(flips, flips), held


def estimator(params_files: list[str], **overrides: object) -> SunEstimator | CalibratedEstimator:
    """The estimator exactly as the node builds it from these parameter files (and overrides)."""
    head, values, calibrated = read_files(
        NODE_NAME, params_files, (HEAD_PARAMETERS, ESTIMATOR_PARAMETERS, CALIBRATION_PARAMETERS), [])
    values.update(overrides)
    g = HeadGeometry.from_degrees(head["sensor_ids"], head["mount_azimuth_deg"],
                                  head["mount_elevation_deg"], head["unit_angle_deg"])
    return estimator_for(g, estimator_config({**head, **values}), calibration(head, calibrated))


def score(est: SunEstimator | CalibratedEstimator, batch: SimBatch) -> dict[str, np.ndarray]:
    """Angular error (deg) and NEES (2 DOF, the published covariance) of the OK estimates."""
    out = est.estimate_batch(batch.u1, batch.u2, batch.status)
    ok = out.status == EstimateStatus.OK
    s, truth = out.direction[ok], batch.sun_head[ok]
    err = np.degrees(np.arccos(np.clip(np.sum(s * truth, axis=1), -1.0, 1.0)))
    cov = out.covariance[ok].reshape(-1, 3, 3)
    e = truth - s
    nees = np.einsum("ki,kij,kj->k", e, np.linalg.pinv(cov, rcond=1e-10, hermitian=True), e)
    return {"time": batch.time[ok] - batch.time[0], "error": err, "nees": nees,
            "ok": np.array(ok.mean())}


def residuals_per_sensor(sim: HeadSimulator, values: dict, g: HeadGeometry, minutes: float,
                         seed: int) -> tuple[np.ndarray, np.ndarray]:
    """RMS residual (mV) per sensor of the calibration recording, ideal model vs the file's."""
    _, batch = simulate(seed, int(minutes * 600), sim_start_time=CALIBRATION_START,
                        turntable_step_deg=30.0, turntable_dwell_s=minutes * 5.0,
                        turntable_max_deg=330.0, cloud_probability=0.0)
    errors, _, _ = file_errors(values, g)
    light = cf.SkyLight(g, cf.sun_at(batch.time, cf.Site(**SITE)), batch.rotation)
    scale = values["calibration_provenance"]["degree_scale"]
    rms = []
    for e in (cal.SensorErrors.zeros(g.size), cal.SensorErrors.from_matrix(errors.reshape(g.size, -1))):
        phi, shape = light(e)
        u1, u2 = cal.forward(phi, scale * shape, g, e)
        r = np.concatenate([batch.u1 - u1, batch.u2 - u2])
        rms.append(1e3 * np.sqrt(np.mean(r**2, axis=0)))
    return rms[0], rms[1]


def cost() -> None:
    """µs per cycle of estimate() and estimate_batch(), ideal vs calibrated (best of 5)."""
    g = geometry()
    _, batch = simulate(0, 2000, sim_start_time=CALIBRATION_START, turntable_step_deg=30.0,
                        turntable_dwell_s=10.0, turntable_max_deg=330.0)
    k = len(cal.KINDS) * g.size
    root = np.random.default_rng(0).normal(size=(k, k)) * 1e-4
    known = cp.from_parameters(cp.to_parameters(g, cal.SensorErrors.zeros(g.size), root @ root.T),
                               g.sensor_ids)
    head, values = read_files(NODE_NAME, [str(CONFIG)], (HEAD_PARAMETERS, ESTIMATOR_PARAMETERS), [])
    config = estimator_config({**head, **values})
    ids = list(g.sensor_ids)
    cycles = [(batch.u1[i].tolist(), batch.u2[i].tolist(), batch.status[i].tolist()) for i in range(2000)]
    print("| estimator | estimate() µs/cycle | estimate_batch() µs/cycle |\n|---|---|---|")
    for label, est in (("SunEstimator (no calibration)", SunEstimator(g, config)),
                       ("CalibratedEstimator", estimator_for(g, config, known))):
        single, many = [], []
        for _ in range(5):
            t = time.perf_counter()
            for u1, u2, st in cycles:
                est.estimate(ids, u1, u2, st)
            single.append((time.perf_counter() - t) / len(cycles))
            t = time.perf_counter()
            est.estimate_batch(batch.u1, batch.u2, batch.status)
            many.append((time.perf_counter() - t) / len(cycles))
        print(f"| {label} | {1e6 * min(single):.1f} | {1e6 * min(many):.2f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cost", action="store_true", help="only time the estimator, per cycle")
    parser.add_argument("--minutes", type=float, default=6.0, help="calibration recording (min)")
    parser.add_argument("--seeds", type=int, default=5, help="drawn heads")
    parser.add_argument("--fresh", type=int, default=3000, help="fresh cycles per head")
    args = parser.parse_args()
    if args.cost:
        cost()
        return
    g = geometry()
    rows, parameter_nees, within, count, first = [], [], 0, 0, None
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.seeds):
            sim, path, summary = calibrate(seed, args.minutes, Path(tmp))
            values = yaml.safe_load(path.read_text())["/**"]["ros__parameters"]
            got, cov, held = file_errors(values, g)
            truth = effective_truth(sim.errors, g)
            names = [f"{k}[{i}]" for i in g.sensor_ids for k in cal.KINDS]
            keep = np.array([n not in held for n in names])
            e = (got - truth)[keep]
            c = cov[np.ix_(keep, keep)]
            parameter_nees.append(float(e @ np.linalg.solve(c, e)) / keep.sum())
            within += int(np.sum(np.abs(e) <= 3 * np.sqrt(np.diag(c))))
            count += int(keep.sum())
            ideal = estimator([str(CONFIG)])
            calibrated = estimator([str(CONFIG), str(path)])
            _, fresh_ideal = simulate(1000 + seed, args.fresh, errors=False, **FRESH)
            _, fresh = simulate(seed, args.fresh, **FRESH)  # the same drawn head (same seed)
            single = {"fit_sky_model": ""}
            result = {"ideal": score(ideal, fresh_ideal),
                      "blind": score(estimator([str(CONFIG)], model_error="never", **single), fresh),
                      "before": score(estimator([str(CONFIG)], model_error="auto", **single), fresh),
                      "sky": score(estimator([str(CONFIG)]), fresh), "after": score(calibrated, fresh)}
            rows.append(result)
            if first is None:
                first = (result, residuals_per_sensor(sim, values, g, args.minutes, seed), summary)
    rms = {k: np.sqrt(np.mean(np.concatenate([r[k]["error"] for r in rows]) ** 2)) for k in rows[0]}
    nees = {k: np.mean(np.concatenate([r[k]["nees"] for r in rows])) for k in rows[0]}
    print(f"{args.seeds} drawn heads; calibration: {args.minutes:g} min at 10 Hz from {CALIBRATION_START}, "
          f"turntable 0-330° in 30° steps, 10 % clouded samples; fresh: {args.fresh} cycles from "
          f"{FRESH['sim_start_time']}, yaw {FRESH['head_yaw_deg']:g}°, pitch {FRESH['head_pitch_deg']:g}°, "
          f"roll {FRESH['head_roll_deg']:g}°\n")
    print("| estimator on fresh data | RMS angular error (°) | mean NEES (2 expected) |\n|---|---|---|")
    for key, label in (("ideal", "ideal head (no errors), same noise"),
                       ("blind", "real head, ideal model, single scattering, model_error never"),
                       ("before", "real head, ideal model, single scattering, model_error auto"),
                       ("sky", "real head, ideal model, the default sky fit"),
                       ("after", "real head, calibration file")):
        print(f"| {label} | {rms[key]:.3f} | {nees[key]:.2f} |")
    print(f"\nRMS after ÷ ideal RMS: {rms['after'] / rms['ideal']:.3f} (target ≤ 1.15); mean NEES after "
          f"{nees['after']:.2f} (target [1.7, 2.3])")
    print(f"parameters within 3σ of the drawn truth: {within} of {count} ({100 * within / count:.1f} %); "
          f"parameter NEES per parameter, per head: {', '.join(f'{v:.2f}' for v in parameter_nees)} "
          f"(1 expected; mean {np.mean(parameter_nees):.2f})")
    result, (before_mv, after_mv), summary = first
    print("\nthe first head's calibration summary:\n" + summary)
    FIGURES.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for key, label in (("before", "no calibration"), ("after", "with the calibration"),
                       ("ideal", "ideal head")):
        ax.plot(result[key]["time"], result[key]["error"], ".", ms=2, label=label)
    ax.set(xlabel="time on the fresh day (s)", ylabel="angular error (°)", yscale="log",
           title="Sun direction error on fresh data, head 0")
    ax.legend(markerscale=5)
    fig.tight_layout()
    fig.savefig(FIGURES / "calibration_error_vs_time.png", dpi=110)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    x = np.arange(g.size)
    ax.bar(x - 0.2, before_mv, 0.4, label="ideal model")
    ax.bar(x + 0.2, after_mv, 0.4, label="calibrated model")
    ax.axhline(1e3 * SIGMA_U, color="k", lw=0.8, ls="--", label="σ_U")
    ax.set(xticks=x, xticklabels=[str(i) for i in g.sensor_ids], xlabel="sensor",
           ylabel="RMS residual (mV, both channels)", title="Calibration recording, head 0, no clouds")
    ax.legend()
    fig.tight_layout()
    fig.savefig(FIGURES / "calibration_residuals_per_sensor.png", dpi=110)
    print(f"figures: {FIGURES / 'calibration_error_vs_time.png'}, "
          f"{FIGURES / 'calibration_residuals_per_sensor.png'}")


if __name__ == "__main__":
    main()
