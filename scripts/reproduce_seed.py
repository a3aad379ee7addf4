"""Reproduce the seed's turntable experiment (Yang, Zhou, Huang 2018, section 3) in simulation.

    python scripts/reproduce_seed.py [--trials 500] [--sweep-trials 200] [--jobs 2]

Two sensors, A1 at (λ, θ) = (0°, 90°) and A2 at (0°, 60°), on a level turntable on the
Northwestern Polytechnical University roof (108°32′48″E, 34°8′41″N), turned clockwise from 0° to
180° in 10° steps (19 data sets), on 2015-07-06 19:40:28–19:44:19 and 2015-07-07 from 07:35:18
Beijing time. The simulated head (Rayleigh sky, `polsun_core.head_sim`) gives the noise-free
voltages and the reference sun in the head frame (ephemeris → ENU → head); Monte Carlo adds
channel noise of σ_U and four estimators are compared per turntable position:

  seed_two    the seed's two-sensor least squares (eq. 15, `solvers.seed_lsq`), Fig. 6
  seed_multi  the seed's multi-sensor method: eq. 15 on the 4 E-vectors of the current and the
              previous position, the previous rotated into the current head frame, Fig. 7
  ml_two      polsun `ml` on the two sensors (`SunEstimator`, flags instead of jumps)
  ml_window   polsun `ml` with multi-epoch fusion (`window_cycles=2` and the head orientation):
              the same readings as seed_multi
  ml_window3  the same with the two previous positions (`window_cycles=3`)
  ml_two_ephemeris  ml_two with the ephemeris sun's elevation and the head orientation as the
              sign's evidence (the node's `ephemeris_sign`)
  sky_*       the same three with SunEstimator(fit_sky_model=rayleigh) (soft weights), and the
              two-sensor one with the ephemeris sun's elevation as the sign's evidence

Writes docs/figures/seed_*.png and docs/seed_reproduction.md (regenerated from nothing) and
prints the elapsed time. Deterministic for a given --seed.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from polsun_core import information as info
from polsun_core import sensor_model as sm
from polsun_core.ephemeris import sun_direction_enu
from polsun_core.geometry import azimuth_elevation, e_vector_head, view_direction, wrap_half_turn
from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator, SimBatch, parse_utc_iso8601
from polsun_core.pipeline import EstimatorConfig, SunEstimator
from polsun_core.sky import RayleighSky
from polsun_core.sky_fit import SkyFit, SkyFitConfig
from polsun_core.sky_kernel import measure_for_fit
from polsun_core.solvers import e_vectors, eigen, seed_lsq

ROOT = Path(__file__).resolve().parent.parent

# --- the seed's experiment (section 3.1) ---------------------------------------------------
LATITUDE_DEG = 34.0 + 8.0 / 60.0 + 41.0 / 3600.0
LONGITUDE_DEG = 108.0 + 32.0 / 60.0 + 48.0 / 3600.0
ALTITUDE_M = 400.0
"""Not in the seed: Xi'an's plain is at ~400 m; 100 m moves the sun by < 0.001°."""
SENSOR_IDS = (1, 2)
MOUNT_AZIMUTH_DEG = (0.0, 0.0)
MOUNT_ELEVATION_DEG = (90.0, 60.0)
UNIT_ANGLE_DEG = 45.0
"""The seed's optimum α (eq. 8)."""
STEP_DEG = 10.0
POSITIONS = 19
RUN_SECONDS = 231.0
"""19:40:28 to 19:44:19: the 19 positions of the first run spread evenly over it."""
SPACING_S = RUN_SECONDS / (POSITIONS - 1)
SINGULAR_DEG = 90.0
"""Fig. 6 jumps at Δφ_P = 90°: the sun there lies in the plane of the two views (head x-z)."""
MAX_DEGREE = 0.6
"""Not in the seed: a clear-sky maximum degree of polarization (the simulator's default)."""


@dataclass(frozen=True)
class SeedRun:
    key: str
    start: str
    """ISO-8601 with the Beijing offset, as the seed gives it."""
    figure: str
    """The seed's panel: (a) the dusk run, (b) the morning run."""


RUNS = (SeedRun("2015-07-06 19:40", "2015-07-06T19:40:28+08:00", "a"),
        SeedRun("2015-07-07 07:35", "2015-07-07T07:35:18+08:00", "b"))

# --- the comparison ----------------------------------------------------------------------------
CHOSEN_SIGMA_MV = 0.5
"""σ_U of the main table; see `σ_U` in docs/seed_reproduction.md for why."""
SWEEP_SIGMA_MV = (0.5, 1.0, 2.0, 5.0)
GROSS_ERROR_DEG = 5.0
EPHEMERIS_STDDEV_RAD = math.radians(0.01)
"""1σ of the ephemeris sun's elevation for the sign (the heading node's default is 0.004°)."""
SEED_FIG6_BOUND_DEG = (0.5, 2.0)
SEED_FIG7_BOUND_DEG = (0.2, 1.0)
"""The seed's reported error bounds (azimuth, elevation), two sensors and multi-sensor."""


@dataclass(frozen=True)
class Method:
    key: str
    label: str
    window: int
    """Turntable positions whose readings are combined (current + window − 1 previous)."""
    seed: bool
    """The seed's eq. 15, bare: no gating, outlier test or status (so nothing is flagged)."""
    sky_fit: bool = False
    """polsun_core.sky_fit instead of SunEstimator."""
    ephemeris: bool = False
    """The sign from the ephemeris sun's elevation (site and tilt known)."""


METHODS = (Method("seed_two", "seed eq. 15, two sensors", 1, True),
           Method("seed_multi", "seed eq. 15, 4 E-vectors (+ previous position)", 2, True),
           Method("ml_two", "polsun ml, two sensors", 1, False),
           Method("ml_window", "polsun ml, window of 2 positions", 2, False),
           Method("ml_window3", "polsun ml, window of 3 positions", 3, False),
           Method("ml_two_ephemeris", "polsun ml, two sensors, sign from the ephemeris", 1, False,
                  ephemeris=True),
           Method("sky_two", "polsun sky fit, two sensors", 1, False, True),
           Method("sky_window", "polsun sky fit, window of 2 positions", 2, False, True),
           Method("sky_window3", "polsun sky fit, window of 3 positions", 3, False, True),
           Method("sky_two_ephemeris", "polsun sky fit, two sensors, sign from the ephemeris", 1,
                  False, True, True))
METHOD = {m.key: m for m in METHODS}

GEOMETRY = HeadGeometry.from_degrees(SENSOR_IDS, MOUNT_AZIMUTH_DEG, MOUNT_ELEVATION_DEG,
                                     UNIT_ANGLE_DEG)


def head_yaw_deg(run: SeedRun) -> float:
    """Head yaw at Δφ_P = 0 that puts the sun at head azimuth 0 at Δφ_P = 90° (A2's azimuth).

    The seed does not give the turntable's heading; its jump at 90° fixes it up to the
    choice of A2 facing towards (taken here) or away from the sun there.
    """
    t = parse_utc_iso8601(run.start) + SINGULAR_DEG / STEP_DEG * SPACING_S
    sun = sun_direction_enu(t, LATITUDE_DEG, LONGITUDE_DEG, ALTITUDE_M)
    # Head azimuth of the sun = ENU azimuth − yaw + Δφ_P (the turntable decreases yaw).
    return math.degrees(math.atan2(sun[1], sun[0])) + SINGULAR_DEG


def sim_config(run: SeedRun, voltage_noise_stddev: float = 0.0, seed: int = 0) -> HeadSimConfig:
    """The simulated head of a run: one cycle per turntable position."""
    return HeadSimConfig(
        latitude_deg=LATITUDE_DEG, longitude_deg=LONGITUDE_DEG, altitude_m=ALTITUDE_M,
        sim_start_time=run.start, rate_hz=1.0 / SPACING_S, head_yaw_deg=head_yaw_deg(run),
        turntable_step_deg=STEP_DEG, turntable_dwell_s=SPACING_S,
        turntable_max_deg=STEP_DEG * (POSITIONS - 1), sky_model="rayleigh",
        max_degree_of_polarization=MAX_DEGREE, voltage_noise_stddev=voltage_noise_stddev,
        seed=seed)


def simulate(run: SeedRun) -> SimBatch:
    """The 19 noise-free cycles of a run, with the reference sun and attitude."""
    simulator = HeadSimulator(sim_config(run), GEOMETRY)
    return simulator.simulate_batch(POSITIONS)


def turntable_deg() -> np.ndarray:
    return STEP_DEG * np.arange(POSITIONS)


@dataclass
class Estimates:
    """One method's estimates, arrays (trials, positions[, 3]), angles in radians."""

    direction: np.ndarray
    azimuth: np.ndarray
    elevation: np.ndarray
    azimuth_stddev: np.ndarray
    elevation_stddev: np.ndarray
    status: np.ndarray


def noisy_voltages(batch: SimBatch, sigma: float, trials: int, rng: np.random.Generator
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Monte Carlo voltages (trials, positions, sensors): the simulator's noise, drawn here.

    The simulator adds σ_U·N(0, 1) to each channel after its (here zero) calibration errors;
    drawing that on one noise-free run saves an ephemeris per trial. |U| < 0.3 V here, far
    from the ±2 V rails, so its clipping never applies.
    """
    shape = (trials, *batch.u1.shape)
    return (batch.u1 + sigma * rng.standard_normal(shape),
            batch.u2 + sigma * rng.standard_normal(shape))


def seed_estimates(batch: SimBatch, u1: np.ndarray, u2: np.ndarray, sigma: float,
                   previous: bool) -> Estimates:
    """The seed's eq. 15, bare: no gating, no outlier test, no status; z_s = 1 picks the sign.

    With `previous`, the previous position's E-vectors join, rotated into the current head
    frame (rows a R_prev^T R_now, as the pipeline's window does). The 1σ is polsun's
    first-order covariance (information module) at the seed's estimate; the seed gives none.
    """
    inv = sm.inverse(u1, u2, GEOMETRY.unit_angle)
    valid = inv.reason == sm.REASON_NONE
    phi = np.where(valid, inv.phi, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        weight = np.where(valid, 1.0 / sm.phi_variance(u1, u2, GEOMETRY.unit_angle, sigma), 0.0)
    rows = GEOMETRY.rows
    a = np.broadcast_to(rows[:, 0], (*phi.shape, 3))
    b = np.broadcast_to(rows[:, 1], (*phi.shape, 3))
    if previous:
        relative = np.einsum("pji,pjk->pik", batch.rotation[:-1], batch.rotation[1:])
        a_prev = np.zeros_like(a)
        b_prev = np.zeros_like(b)
        a_prev[:, 1:] = np.einsum("nj,pjk->pnk", rows[:, 0], relative)
        b_prev[:, 1:] = np.einsum("nj,pjk->pnk", rows[:, 1], relative)
        phi_prev = np.zeros_like(phi)
        weight_prev = np.zeros_like(weight)
        phi_prev[:, 1:] = phi[:, :-1]
        weight_prev[:, 1:] = weight[:, :-1]  # position 0 has no previous reading
        a, b = np.concatenate([a, a_prev], -2), np.concatenate([b, b_prev], -2)
        phi = np.concatenate([phi, phi_prev], -1)
        weight = np.concatenate([weight, weight_prev], -1)
    s = seed_lsq(e_vectors(a, b, phi), weight)
    _, jac, basis = info.residuals(phi, a, b, s)
    cov = info.covariance(basis, info.fisher_information(jac, weight))
    az_sd, el_sd = info.azimuth_elevation_stddev(s, cov)
    az, el = azimuth_elevation(s)
    return Estimates(s, az, el, az_sd, el_sd, np.full(az.shape, EstimateStatus.OK))


def ephemeris_estimates(batch: SimBatch, u1: np.ndarray, u2: np.ndarray, sigma: float) -> Estimates:
    """The two sensors through polsun_core.sky_fit as `SunEstimator(fit_sky_model=rayleigh)` runs
    it, but with the ephemeris sun's elevation (the head is level: its +z is the zenith) as the
    sign's evidence instead of the hemisphere prior; one fit state per trial, positions in
    order, the estimator's statuses."""
    inputs = measure_for_fit(u1, u2, np.zeros(u1.shape, dtype=np.int64), GEOMETRY.unit_angle,
                             np.full(GEOMETRY.size, sigma))
    valid = inputs.reason == sm.REASON_NONE
    phi, var = np.where(valid, inputs.phi, 0.0), inputs.noise_var
    trials, positions = u1.shape[:2]
    out = Estimates(np.empty((trials, positions, 3)), *(np.empty((trials, positions))
                                                         for _ in range(4)),
                    np.empty((trials, positions), dtype=np.int64))
    reference = np.arcsin(batch.sun_enu[:, 2])
    a, b = GEOMETRY.rows[:, 0], GEOMETRY.rows[:, 1]
    fit = SkyFit(sky_config(), a, b)
    for k in range(trials):
        fit.reset()
        used = valid[k]
        start = eigen(e_vectors(a, b, phi[k]), np.where(used, 1.0 / var[k], 0.0))
        r = fit.fit(phi[k], var[k], used, start, sun_elevation=reference,
                    sun_elevation_stddev=EPHEMERIS_STDDEV_RAD, degrees=inputs.degrees.at(k))
        status = np.where(r["count"] < 2, EstimateStatus.INSUFFICIENT,
                          np.where(r["rcond"] < EstimatorConfig.degeneracy_threshold,
                                   EstimateStatus.DEGENERATE,
                                   np.where(r["sign_ok"] & r["consistent"], EstimateStatus.OK,
                                            EstimateStatus.AMBIGUOUS)))
        s = r["direction"]
        az_sd, el_sd = info.azimuth_elevation_stddev(s, r["covariance"])
        az, el = azimuth_elevation(s)
        for name, value in zip(("direction", "azimuth", "elevation", "azimuth_stddev",
                                "elevation_stddev", "status"), (s, az, el, az_sd, el_sd, status)):
            getattr(out, name)[k] = value
    return out


def sky_config() -> SkyFitConfig:
    """The sky fit of the sky_* methods: `rayleigh` without model error (the simulated sky is
    Rayleigh; with the 1.5° default the two sensors' dusk elevation is too uncertain for a sign
    and nearly every cycle is AMBIGUOUS), the other settings the estimator's defaults."""
    return EstimatorConfig(fit_sky_model="rayleigh", model_error_deg=0.0).sky_fit_config()


def ml_estimates(batch: SimBatch, u1: np.ndarray, u2: np.ndarray, sigma: float,
                 window: int, sky_fit: bool = False, ephemeris: bool = False) -> Estimates:
    """polsun's SunEstimator, one run per trial (reset between trials, positions in order);
    with a window or `ephemeris`, each cycle also gets the head orientation (and with
    `ephemeris` the ephemeris sun's elevation, as the node's `ephemeris_sign` gives it).
    `sky_fit`: through the sky fit (`sky_config`)."""
    sky = sky_config() if sky_fit else None
    config = EstimatorConfig(solver="ml", voltage_noise_stddev=sigma, window_cycles=window,
                             fit_sky_model=sky.sky_model if sky else "",
                             model_error_deg=sky.model_error_deg if sky else -1.0,
                             sun_elevation_stddev=EPHEMERIS_STDDEV_RAD)
    reference = np.arcsin(batch.sun_enu[:, 2]).tolist() if ephemeris else [None] * len(batch.status)
    estimator = SunEstimator(GEOMETRY, config)
    trials, positions = u1.shape[:2]
    out = Estimates(np.empty((trials, positions, 3)), *(np.empty((trials, positions))
                                                         for _ in range(4)),
                    np.empty((trials, positions), dtype=np.int64))
    status = batch.status
    for k in range(trials):
        estimator.reset()
        if window == 1 and not ephemeris:
            r = estimator.estimate_batch(u1[k], u2[k], status)
            fields = (r.direction, r.azimuth, r.elevation, r.azimuth_stddev,
                      r.elevation_stddev, r.status)
        else:
            cycles = [estimator.estimate(GEOMETRY.sensor_ids, u1[k, j], u2[k, j], status[j],
                                         batch.attitude[j], reference[j]) for j in range(positions)]
            fields = (np.array([e.direction for e in cycles]),
                      *(np.array([getattr(e, name) for e in cycles])
                        for name in ("azimuth", "elevation", "azimuth_stddev",
                                     "elevation_stddev", "status")))
        for name, value in zip(("direction", "azimuth", "elevation", "azimuth_stddev",
                                "elevation_stddev", "status"), fields):
            getattr(out, name)[k] = value
    return out


def estimate_all(batch: SimBatch, u1: np.ndarray, u2: np.ndarray, sigma: float
                 ) -> dict[str, Estimates]:
    """Every method on the same noisy voltages."""
    return {m.key: seed_estimates(batch, u1, u2, sigma, previous=m.window > 1) if m.seed
            else ephemeris_estimates(batch, u1, u2, sigma) if m.ephemeris and m.sky_fit
            else ml_estimates(batch, u1, u2, sigma, m.window, m.sky_fit, m.ephemeris)
            for m in METHODS}


def monte_carlo(run_index: int, sigma_mv: float, trials: int, seed: int
                ) -> tuple[int, float, dict[str, Estimates]]:
    """One (run, σ_U) job; its own random stream, so results do not depend on scheduling."""
    batch = simulate(RUNS[run_index])
    rng = np.random.default_rng(np.random.SeedSequence([seed, run_index, round(sigma_mv * 1000)]))
    u1, u2 = noisy_voltages(batch, sigma_mv * 1e-3, trials, rng)
    return run_index, sigma_mv, estimate_all(batch, u1, u2, sigma_mv * 1e-3)


# --- metrics -----------------------------------------------------------------------------------
@dataclass
class Errors:
    """Errors (deg) against the reference sun, NaN where the method flagged the estimate."""

    azimuth: np.ndarray
    elevation: np.ndarray
    angle: np.ndarray
    flagged: np.ndarray
    degenerate: np.ndarray
    ambiguous: np.ndarray


def errors(est: Estimates, batch: SimBatch, flags: bool) -> Errors:
    true_az, true_el = azimuth_elevation(batch.sun_head)
    flagged = (est.status != EstimateStatus.OK) if flags else np.zeros(est.status.shape, dtype=bool)
    d_az = np.degrees(np.angle(np.exp(1j * (est.azimuth - true_az))))
    d_el = np.degrees(est.elevation - true_el)
    # The signed vector: a wrong sign is a ~180° error, not a small one.
    cos = np.clip(np.einsum("tpi,pi->tp", est.direction, batch.sun_head), -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    keep = ~flagged
    return Errors(np.where(keep, d_az, np.nan), np.where(keep, d_el, np.nan),
                  np.where(keep, angle, np.nan), flagged,
                  est.status == EstimateStatus.DEGENERATE, est.status == EstimateStatus.AMBIGUOUS)


def _run_max(values: np.ndarray) -> float:
    """Median over trials of the largest |error| of a run: the seed's 'within X°' of one run."""
    with np.errstate(all="ignore"):
        per_run = np.nanmax(np.where(np.isnan(values), -np.inf, np.abs(values)), axis=1)
    per_run = per_run[np.isfinite(per_run)]
    return float(np.median(per_run)) if per_run.size else math.nan


def _rms(values: np.ndarray) -> float:
    v = values[np.isfinite(values)]
    return float(np.sqrt(np.mean(v**2))) if v.size else math.nan


def summarize(err: Errors) -> dict:
    away = turntable_deg() != SINGULAR_DEG
    trials = err.azimuth.shape[0]
    mostly = turntable_deg()[err.flagged.mean(axis=0) > 0.5]
    return {
        "az_max": _run_max(err.azimuth), "az_rms": _rms(err.azimuth),
        "el_max": _run_max(err.elevation), "el_rms": _rms(err.elevation),
        "az_max_away": _run_max(err.azimuth[:, away]),
        "el_max_away": _run_max(err.elevation[:, away]),
        "degenerate": int(err.degenerate.sum()), "ambiguous": int(err.ambiguous.sum()),
        "estimates": err.flagged.size, "trials": trials,
        "positions_flagged": [int(x) for x in mostly],
        "gross": int(np.sum(err.angle > GROSS_ERROR_DEG)),
        "wrong_sign": int(np.sum(err.angle > 90.0)),
    }


def per_position(est: Estimates, err: Errors) -> dict[str, np.ndarray]:
    """Per-position RMS error, median reported 1σ and flag rate (deg); NaN where all flagged."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return {
            "az_rms": np.sqrt(np.nanmean(err.azimuth**2, axis=0)),
            "el_rms": np.sqrt(np.nanmean(err.elevation**2, axis=0)),
            "az_sd": np.degrees(np.nanmedian(np.where(err.flagged, np.nan, est.azimuth_stddev), 0)),
            "el_sd": np.degrees(np.nanmedian(np.where(err.flagged, np.nan, est.elevation_stddev), 0)),
            "flag_rate": err.flagged.mean(axis=0),
        }


# --- figures -----------------------------------------------------------------------------------
COLORS = {"seed_two": "tab:blue", "seed_multi": "tab:blue", "ml_two": "tab:orange",
          "ml_window": "tab:orange", "ml_window3": "tab:green", "sky_two": "tab:red",
          "sky_window": "tab:red", "sky_window3": "tab:purple", "sky_two_ephemeris": "tab:brown",
          "ml_two_ephemeris": "tab:olive"}
MARKERS = {"seed_two": "o", "seed_multi": "o", "ml_two": "s", "ml_window": "s",
           "ml_window3": "^", "sky_two": "D", "sky_window": "D", "sky_window3": "v",
           "sky_two_ephemeris": "x", "ml_two_ephemeris": "+"}


def _plot_errors(plt, results: dict, batches: list[SimBatch], methods: tuple[str, ...],
                 bounds: tuple[float, float], title: str, path: Path) -> None:
    """Seed Fig. 6/7 style: one simulated run's errors, the estimator's ±1σ, the MC ±RMS."""
    x = turntable_deg()
    fig, axes = plt.subplots(2, len(RUNS), figsize=(12, 7.5), sharex=True)
    limits = (3.0 * bounds[0], 3.0 * bounds[1])
    for col, run in enumerate(RUNS):
        for row, (field, name) in enumerate((("azimuth", "Δλ_s"), ("elevation", "Δθ_s"))):
            ax = axes[row, col]
            lim = limits[row]
            for key in methods:
                est, err = results[col][key]
                stats = per_position(est, err)
                color, marker, short = COLORS[key], MARKERS[key], field[:2]
                sd = np.clip(stats[f"{short}_sd"], 0, lim)
                ax.fill_between(x, -sd, sd, color=color, alpha=0.15, lw=0)
                rms = np.clip(stats[f"{short}_rms"], 0, lim)
                ax.plot(x, rms, ":", color=color, lw=1.2)
                ax.plot(x, -rms, ":", color=color, lw=1.2)
                example = getattr(err, field)[0]
                shown = np.clip(example, -0.95 * lim, 0.95 * lim)
                ax.plot(x, shown, "-", marker=marker, color=color, ms=4, lw=1.0,
                        label=METHOD[key].label)
                for xi, value in zip(x, example):
                    if np.isfinite(value) and abs(value) > 0.95 * lim:
                        ax.annotate(f"{value:+.0f}°", (xi, math.copysign(0.95 * lim, value)),
                                    textcoords="offset points", xytext=(4, -10 if value > 0 else 4),
                                    color=color, fontsize=8)
                flagged = err.flagged[0]
                if flagged.any():
                    ax.plot(x[flagged], np.zeros(flagged.sum()), "x", color="k", ms=9, mew=2,
                            label=f"{METHOD[key].label}: flagged" if row == 0 and col == 0 else None)
            ax.axhline(bounds[row], color="0.4", ls="--", lw=0.8)
            ax.axhline(-bounds[row], color="0.4", ls="--", lw=0.8)
            ax.set_ylim(-lim, lim)
            ax.set_ylabel(f"{name} error (°)")
            ax.grid(alpha=0.3)
            if row == 0:
                el = np.degrees(azimuth_elevation(batches[col].sun_head)[1])
                ax.set_title(f"({run.figure}) {run.key} Beijing time, sun elevation "
                             f"{el[0]:.1f}° → {el[-1]:.1f}°", fontsize=10)
            else:
                ax.set_xlabel("turntable angle Δφ_P (°)")
            ax.set_xticks(np.arange(0, 181, 30))
    axes[0, 0].legend(fontsize=8, loc="lower left")
    fig.suptitle(f"{title}\nline: one simulated run; shaded: the estimator's ±1σ; dotted: Monte "
                 f"Carlo ±RMS; dashed: the seed's bound (±{bounds[0]}°, ±{bounds[1]}°)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _polar(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ENU direction(s) → (compass azimuth rad, zenith angle deg) for a north-up sky plot."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return np.arctan2(d[..., 0], d[..., 1]), np.degrees(np.arccos(np.clip(d[..., 2], -1, 1)))


def _plot_sky(plt, batches: list[SimBatch], path: Path) -> None:
    """AoP and DoP over the dome at Δφ_P = 90°, the sensors' views and their E-vectors."""
    sky = RayleighSky(MAX_DEGREE)
    zen = np.radians(np.linspace(0.0, 90.0, 91))
    azi = np.radians(np.linspace(0.0, 360.0, 181))
    zz, aa = np.meshgrid(zen, azi, indexing="ij")
    views = np.stack([np.sin(zz) * np.sin(aa), np.sin(zz) * np.cos(aa), np.cos(zz)], -1)
    # Local basis: towards the zenith along the meridian, and towards increasing compass azimuth.
    up = np.stack([-np.cos(zz) * np.sin(aa), -np.cos(zz) * np.cos(aa), np.sin(zz)], -1)
    east = np.stack([np.cos(aa), -np.sin(aa), np.zeros_like(aa)], -1)
    j = int(SINGULAR_DEG / STEP_DEG)
    sensor_views_head = view_direction(GEOMETRY.mount_azimuth, GEOMETRY.mount_elevation)
    fig, axes = plt.subplots(len(RUNS), 2, figsize=(10.5, 10), subplot_kw={"projection": "polar"})
    for row, (run, batch) in enumerate(zip(RUNS, batches)):
        sun = batch.sun_enu[j]
        degree, e = sky.polarization(sun, views)
        aop = np.degrees(wrap_half_turn(np.arctan2(np.sum(e * east, -1), np.sum(e * up, -1))))
        sun_az, sun_zen = _polar(sun)
        views_enu = np.einsum("pij,nj->pni", batch.rotation, sensor_views_head)
        for col, (field, cmap, vmin, vmax, label) in enumerate((
                (aop, "twilight", -90.0, 90.0, "AoP from the local meridian (°)"),
                (degree, "viridis", 0.0, MAX_DEGREE, "degree of polarization d"))):
            ax = axes[row, col]
            ax.set_theta_zero_location("N")
            ax.set_theta_direction(-1)
            mesh = ax.pcolormesh(aa, np.degrees(zz), field, cmap=cmap, vmin=vmin, vmax=vmax,
                                 shading="auto")
            fig.colorbar(mesh, ax=ax, shrink=0.75, pad=0.1, label=label)
            ax.plot([sun_az] * 2, [0.0, 90.0], "w--", lw=1)
            ax.plot([sun_az + np.pi] * 2, [0.0, 90.0], "w--", lw=1)
            ax.plot(sun_az, sun_zen, "*", color="gold", ms=16, mec="k", label="sun")
            a2_az, a2_zen = _polar(views_enu[:, 1])
            ax.plot(a2_az, a2_zen, "o", color="w", mec="k", ms=4, label="A2 view, 0°–180°")
            for pos, mark in ((0, "A2 @ 0°"), (j, "A2 @ 90°")):
                ax.annotate(mark, (a2_az[pos], a2_zen[pos]), color="w", fontsize=8,
                            textcoords="offset points", xytext=(5, 5))
            # E-vectors (noise-free φ) at A1 and at A2 for Δφ_P = 0° and 90°, drawn as short
            # arcs along u through each view.
            for pos, sensor in ((j, 0), (0, 1), (j, 1)):
                u_head = e_vector_head(batch.phi[pos, sensor], GEOMETRY.mount_azimuth[sensor],
                                       GEOMETRY.mount_elevation[sensor])
                u = batch.rotation[pos] @ u_head
                t = np.linspace(-0.18, 0.18, 21)[:, None]
                stick_az, stick_zen = _polar(views_enu[pos, sensor] + t * u)
                ax.plot(stick_az, stick_zen, "-", color="r" if pos == j else "m", lw=2.5)
            ax.set_rlim(0, 90)
            ax.set_rticks([30, 60, 90])
            ax.set_rlabel_position(157.5)
            ax.set_yticklabels(["30°", "60°", "90°"], fontsize=7)
            ax.set_title(f"({run.figure}) {run.key}, Δφ_P = 90°: sun elevation "
                         f"{90 - sun_zen:.1f}°", fontsize=9)
        axes[row, 0].legend(fontsize=7, loc="lower left", bbox_to_anchor=(-0.25, -0.12))
    fig.suptitle("Rayleigh sky over the dome (north up, east right; radius = zenith angle).\n"
                 "Red: E-vectors of A1 (zenith) and A2 at Δφ_P = 90° — parallel, the sun in "
                 "the plane of both views (dashed: solar meridian); magenta: A2 at 0°.",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_sweep(plt, sweep: dict, path: Path) -> None:
    """Per-position RMS error against Δφ_P for each σ_U: seed two-sensor vs polsun window."""
    x = turntable_deg()
    fig, axes = plt.subplots(2, len(RUNS), figsize=(12, 7.5), sharex=True)
    cmap = plt.get_cmap("plasma")
    sigmas = sorted({s for (_, s) in sweep})
    for col, run in enumerate(RUNS):
        for row, (field, name, bound6, bound7) in enumerate((
                ("az_rms", "Δλ_s", SEED_FIG6_BOUND_DEG[0], SEED_FIG7_BOUND_DEG[0]),
                ("el_rms", "Δθ_s", SEED_FIG6_BOUND_DEG[1], SEED_FIG7_BOUND_DEG[1]))):
            ax = axes[row, col]
            for i, sigma in enumerate(sigmas):
                color = cmap(0.85 * i / max(len(sigmas) - 1, 1))
                for key, style in (("seed_two", "-o"), ("ml_window", "--s")):
                    est, err = sweep[(col, sigma)][key]
                    ax.semilogy(x, per_position(est, err)[field], style, color=color, ms=3.5,
                                lw=1.1, label=f"{METHOD[key].label}, σ_U = {sigma:g} mV"
                                if row == 0 and col == 0 else None)
            ax.axhline(bound6, color="0.4", ls="--", lw=0.8)
            ax.axhline(bound7, color="0.4", ls=":", lw=0.8)
            ax.set_ylabel(f"RMS {name} error (°)")
            ax.grid(alpha=0.3, which="both")
            ax.set_xticks(np.arange(0, 181, 30))
            if row == 0:
                ax.set_title(f"({run.figure}) {run.key} Beijing time", fontsize=10)
            else:
                ax.set_xlabel("turntable angle Δφ_P (°)")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="lower center", ncol=len(sigmas),
               fontsize=8)
    fig.suptitle("Monte Carlo RMS error per position against the channel noise σ_U "
                 "(flagged estimates of polsun excluded)\ndashed/dotted grey: the seed's Fig. 6 / "
                 "Fig. 7 bounds", fontsize=10)
    fig.tight_layout(rect=(0.0, 0.08, 1.0, 1.0))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def make_figures(results: dict, sweep: dict, batches: list[SimBatch], figures: Path) -> list[Path]:
    # Imported here so that the simulation part of this module imports without matplotlib.
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures.mkdir(parents=True, exist_ok=True)
    paths = [figures / name for name in ("seed_fig6_two_sensors.png",
                                         "seed_fig7_multi_sensor.png", "seed_sky.png",
                                         "seed_sigma_sweep.png")]
    sigma = CHOSEN_SIGMA_MV
    _plot_errors(plt, results, batches, ("seed_two", "ml_two"), SEED_FIG6_BOUND_DEG,
                 f"Two sensors (seed Fig. 6), σ_U = {sigma:g} mV", paths[0])
    _plot_errors(plt, results, batches, ("seed_multi", "ml_window", "ml_window3"),
                 SEED_FIG7_BOUND_DEG,
                 f"Current + previous positions (seed Fig. 7), σ_U = {sigma:g} mV", paths[1])
    _plot_sky(plt, batches, paths[2])
    _plot_sweep(plt, sweep, paths[3])
    return paths


# --- the markdown ------------------------------------------------------------------------------
def _fmt(value: float) -> str:
    return "—" if not math.isfinite(value) else f"{value:.2f}" if value < 10 else f"{value:.0f}"


def _table(rows: list[tuple[str, str, str, dict, bool]]) -> list[str]:
    lines = ["| run | σ_U | method | max \\|Δλ\\| | RMS Δλ | max \\|Δθ\\| | RMS Δθ "
             "| max \\|Δλ\\|, \\|Δθ\\| away from 90° | flagged DEG / AMB | positions flagged "
             "| unflagged errors > 5° | of them wrong signs |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for run, sigma, label, s, flags in rows:
        flagged = (f"{s['degenerate']} / {s['ambiguous']} of {s['estimates']}" if flags
                   else "— (no flags)")
        positions = (", ".join(f"{p}°" for p in s["positions_flagged"]) or "none") if flags \
            else "—"
        lines.append(
            f"| {run} | {sigma} | {label} | {_fmt(s['az_max'])}° | {_fmt(s['az_rms'])}° "
            f"| {_fmt(s['el_max'])}° | {_fmt(s['el_rms'])}° "
            f"| {_fmt(s['az_max_away'])}°, {_fmt(s['el_max_away'])}° | {flagged} | {positions} "
            f"| {s['gross']} | {s['wrong_sign']} |")
    return lines


def target_met(s: dict) -> bool:
    return (s["az_max"] < SEED_FIG7_BOUND_DEG[0] and s["el_max"] < SEED_FIG7_BOUND_DEG[1]
            and s["gross"] == 0)


def _target_line(method: Method, per_run: list[dict]) -> str:
    verdict = "met" if all(target_met(s) for s in per_run) else "**not met**"
    return (f"- {method.label}: {verdict}: max |Δλ| "
            + ", ".join(f"{s['az_max']:.2f}°" for s in per_run) + "; max |Δθ| "
            + ", ".join(f"{s['el_max']:.2f}°" for s in per_run) + "; unflagged errors > 5°: "
            + ", ".join(str(s["gross"]) for s in per_run) + " (the two runs).")


def markdown(summaries: dict, sweep_summaries: dict, batches: list[SimBatch], trials: int,
             sweep_trials: int) -> str:
    sigma = CHOSEN_SIGMA_MV
    elevations = []
    for run, batch in zip(RUNS, batches):
        el = np.degrees(azimuth_elevation(batch.sun_head)[1])
        elevations.append(f"| {run.key} ({run.figure}) | {run.start} | {el[0]:.2f}° "
                          f"| {el[-1]:.2f}° | {head_yaw_deg(run):.2f}° |")
    main_rows = [(RUNS[i].key, f"{sigma:g} mV", m.label, summaries[(i, m.key)], not m.seed)
                 for i in range(len(RUNS)) for m in METHODS]
    sweep_rows = [(RUNS[i].key, f"{s:g} mV", METHOD[key].label, sweep_summaries[(i, s, key)],
                   not METHOD[key].seed)
                  for s in sorted({k[1] for k in sweep_summaries} - {CHOSEN_SIGMA_MV})
                  for i in range(len(RUNS))
                  for key in [m.key for m in METHODS]]
    lines = [
        "# The seed's turntable experiment, reproduced in simulation",
        "",
        "Generated by `python scripts/reproduce_seed.py` (figures in `docs/figures/seed_*.png`); "
        "do not edit by hand.",
        "",
        "Yang, Zhou and Huang (Acta Photonica Sinica 47(2), 2018), section 3: sensors A1 at "
        "(λ, θ) = (0°, 90°) and A2 at (0°, 60°) on a level turntable at 108°32′48″E, 34°8′41″N, "
        "turned clockwise from 0° to 180° in 10° steps (19 data sets) on 2015-07-06 "
        "19:40:28–19:44:19 and on 2015-07-07 from 07:35:18 Beijing time (UTC+8). Here: the "
        "simulated head (`polsun_core.head_sim`, Rayleigh sky with d_max = "
        f"{MAX_DEGREE}, α = {UNIT_ANGLE_DEG:g}°, altitude {ALTITUDE_M:g} m), one cycle per "
        f"position, {SPACING_S:.3f} s apart (the first run's 231 s over 18 steps; the second run "
        "the same spacing), reference sun = ephemeris (NREL SPA, no refraction) → ENU → head "
        f"frame. Monte Carlo: {trials} trials per position at the chosen σ_U, {sweep_trials} in "
        "the sweep, the same noisy voltages for every method.",
        "",
        "| run | start | sun elevation at 0° | at 180° | head yaw at 0° (ENU, from east) |",
        "|---|---|---|---|---|",
        *elevations,
        "",
        "**The dusk run's sun is above the horizon, but barely**: 2.9° at the first position and "
        "2.2° at the last (geometric; refraction would add ~0.3°). The seed's measurements were "
        "at dusk; the Rayleigh model applies unchanged. Polsun takes the sign from the "
        "probability that it is wrong (`polsun_core.signs`: the sun's elevation against its own "
        "1σ, the hemisphere prior, continuity re-checked), at most `max_sign_error_probability` "
        "(1e-3), else AMBIGUOUS: with two sensors at dusk the 1σ is of the order of the "
        "elevation, so this run is where AMBIGUOUS flags start.",
        "",
        "The turntable's heading is not in the seed. Fig. 6 jumps at Δφ_P = 90°, where the two "
        "E-vectors are parallel, i.e. the sun lies in the plane of both views (the head's x-z "
        "plane); the head yaw is chosen so that at 90° the sun is at head azimuth 0 (A2 looks "
        "towards the sun's azimuth).",
        "",
        "## Methods",
        "",
        "- **seed eq. 15, two sensors**: `solvers.seed_lsq` on the two E-vectors, bare as in the "
        "seed: no gating, no outlier test, no status, z_s = 1 picks the sign.",
        "- **seed eq. 15, 4 E-vectors**: the seed's multi-sensor result (Fig. 7): the same on the "
        "E-vectors of the current and the previous position, the previous rotated into the "
        "current head frame with the turntable angle. Position 0 has no previous reading.",
        "- **polsun ml, two sensors**: `SunEstimator(solver=ml)`, statuses DEGENERATE / "
        "AMBIGUOUS instead of a wrong answer.",
        "- **polsun ml, window of 2 positions**: `SunEstimator(solver=ml, window_cycles=2)` with "
        "the head orientation of each cycle (multi-epoch fusion): the seed's Fig. 7 readings.",
        "- **polsun ml, window of 3 positions**: the same with `window_cycles=3`.",
        "- **polsun ml, two sensors, sign from the ephemeris**: `SunEstimator(solver=ml)` given "
        "each cycle's head orientation and the ephemeris sun's elevation (the estimator node's "
        "`ephemeris_sign`), which replace the hemisphere prior as the sign's evidence.",
        "- **polsun sky fit, …**: the same three with `SunEstimator(fit_sky_model=rayleigh, "
        "model_error_deg=0)` (no model error, as the simulated sky is Rayleigh; soft weights; the "
        "same sign rule on the fit's covariance; also flagged AMBIGUOUS when the residuals fail "
        "their χ² test); *sign from the "
        "ephemeris*: the evidence for the sign is the ephemeris sun's elevation (site, time and "
        "the level head known) instead of the hemisphere prior.",
        "",
        "The seed's methods are run bare, not through `SunEstimator(solver=seed_lsq)`: the "
        "pipeline's χ² outlier test, fed the unweighted seed_lsq estimate near the singularity, "
        "rejects good readings (often the one that breaks the degeneracy) and makes the "
        "seed's method look worse than it is.",
        "",
        "Metrics: *max* is the largest |error| over the 19 positions of one run (what the "
        "seed reports), median over the trials; *RMS* is over all estimates; both leave out "
        "polsun's flagged estimates (the seed's methods have none). *Away from 90°* leaves out "
        "the singular position. *Positions flagged*: flagged in more than half of the trials. "
        "*Unflagged errors > 5°*: angle between the estimated and the true sun vector (a "
        "wrong sign counts). The 1σ in the figures is the estimator's own first-order "
        "covariance (for the seed's methods polsun's covariance at the seed's estimate).",
        "",
        f"## Results at σ_U = {sigma:g} mV",
        "",
        *_table(main_rows),
        "",
        f"**Target**: polsun's multi-epoch errors below the seed's Fig. 7 (0.2° azimuth, 1.0° "
        f"elevation) at σ_U = {sigma:g} mV, and no unflagged error > 5°:",
        "",
        *[_target_line(METHOD[key], [summaries[(i, key)] for i in range(len(RUNS))])
          for key in ("ml_window", "ml_window3")],
        "",
        "With the seed's own readings (window of 2) ML is no better than eq. 15: the fused "
        "estimate at 90° rests on A2 at 80° and 90°, as weak in elevation as two sensors at 80°, "
        "so the morning run's typical maximum is 1.2°, not 1.0°. A third position (20° of "
        "baseline) meets the target; the seed's 1.0° suggests its σ_U was nearer 0.4 mV.",
        "",
        "![two sensors](figures/seed_fig6_two_sensors.png)",
        "",
        "![multi-sensor](figures/seed_fig7_multi_sensor.png)",
        "",
        "![sky](figures/seed_sky.png)",
        "",
        "## σ_U",
        "",
        "The seed does not give its noise. σ_U is chosen as the largest of the swept values at "
        "which the seed's two-sensor method behaves as in its Fig. 6 in both runs: a typical "
        "run (median over the trials) stays within 0.5° azimuth and 2° elevation away from "
        "Δφ_P = 90°, and jumps at 90°. The error grows linearly with σ_U (log scale below); "
        "it is largest next to the singularity (80° and 100°), where two sensors constrain the "
        "elevation worst.",
        "",
        "| σ_U | run | seed two sensors: max \\|Δλ\\| away from 90° | max \\|Δθ\\| away from 90° "
        "| at 90°: max \\|Δλ\\|, \\|Δθ\\| | Fig. 6 behaviour |",
        "|---|---|---|---|---|---|",
        *[f"| {s:g} mV | {RUNS[i].key} | {_fmt(x['az_max_away'])}° | {_fmt(x['el_max_away'])}° "
          f"| {_fmt(x['az_max'])}°, {_fmt(x['el_max'])}° | "
          + ("yes" if x["az_max_away"] <= SEED_FIG6_BOUND_DEG[0]
             and x["el_max_away"] <= SEED_FIG6_BOUND_DEG[1] else "no") + " |"
          for s in SWEEP_SIGMA_MV for i in range(len(RUNS))
          for x in [sweep_summaries[(i, s, "seed_two")]]],
        "",
        "![sigma sweep](figures/seed_sigma_sweep.png)",
        "",
        "All methods at the other σ_U of the sweep. From 1 mV on, polsun has unflagged errors "
        "> 5°: elevation errors of 2.5σ and more next to the singularity, where its own 1σ is "
        "already ~2°. At dusk (the sun 2.5° up) a fixed 2° horizon margin (polsun before the sign "
        "rule of `polsun_core.signs`) let wrong signs out as OK, which continuity then carried "
        "on. The seed's z_s = 1 sign rule fails the same way at dusk, already at 0.5 mV for the "
        "4-E-vector fit.",
        "",
        *_table(sweep_rows),
        "",
        "**Wrong signs published as OK, and the estimates flagged AMBIGUOUS instead** (sum over "
        "both runs, wrong / AMBIGUOUS; every polsun method takes the sign from the probability "
        "of a wrong sign, `polsun_core.signs`, at most 1e-3, and re-checks continuity against "
        "it):",
        "",
        "| method | " + " | ".join(f"{s:g} mV" for s in SWEEP_SIGMA_MV) + " |",
        "|---|" + "---|" * len(SWEEP_SIGMA_MV),
        *[f"| {m.label} | " + " | ".join(
            " / ".join(str(sum((summaries if s == CHOSEN_SIGMA_MV else {
                k[:1] + k[2:]: v for k, v in sweep_summaries.items() if k[1] == s})[(i, m.key)][field]
                for i in range(len(RUNS)))) for field in ("wrong_sign", "ambiguous"))
            for s in SWEEP_SIGMA_MV) + " |"
          for m in METHODS if not m.seed],
        "",
    ]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=500,
                        help="Monte Carlo trials per position at the chosen σ_U")
    parser.add_argument("--sweep-trials", type=int, default=200,
                        help="trials per position at the other σ_U of the sweep")
    parser.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1),
                        help="worker processes")
    parser.add_argument("--seed", type=int, default=2015, help="Monte Carlo seed")
    parser.add_argument("--docs", type=Path, default=ROOT / "docs",
                        help="where seed_reproduction.md and figures/ go")
    args = parser.parse_args()
    if args.trials < 1 or args.sweep_trials < 1 or args.jobs < 1:
        parser.error("--trials, --sweep-trials and --jobs must be >= 1")
    started = time.monotonic()
    batches = [simulate(run) for run in RUNS]
    jobs = [(i, CHOSEN_SIGMA_MV, args.trials) for i in range(len(RUNS))]
    jobs += [(i, s, args.sweep_trials) for s in SWEEP_SIGMA_MV if s != CHOSEN_SIGMA_MV
             for i in range(len(RUNS))]
    # The longest jobs first, so that two workers finish together.
    jobs.sort(key=lambda job: -job[2])
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        done = list(pool.map(monte_carlo, *zip(*jobs), [args.seed] * len(jobs)))
    results: dict[int, dict] = {}
    sweep: dict[tuple[int, float], dict] = {}
    summaries: dict = {}
    sweep_summaries: dict = {}
    for run_index, sigma_mv, estimates in done:
        pairs = {key: (est, errors(est, batches[run_index], not METHOD[key].seed))
                 for key, est in estimates.items()}
        sweep[(run_index, sigma_mv)] = pairs
        for key, (_, err) in pairs.items():
            sweep_summaries[(run_index, sigma_mv, key)] = summarize(err)
        if sigma_mv == CHOSEN_SIGMA_MV:
            results[run_index] = pairs
            for key, (_, err) in pairs.items():
                summaries[(run_index, key)] = summarize(err)
    figures = make_figures(results, sweep, batches, args.docs / "figures")
    doc = args.docs / "seed_reproduction.md"
    doc.write_text(markdown(summaries, sweep_summaries, batches, args.trials, args.sweep_trials))
    print(doc.read_text().split("## Results")[1].split("![")[0].strip())
    for path in (doc, *figures):
        print(f"wrote {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}")
    print(f"elapsed {time.monotonic() - started:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
