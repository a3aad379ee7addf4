"""Accuracy and honesty on a Berry sky: RMS error / Berry CRLB and mean NEES against sun elevation.

The head of config/polsun.yaml, a Berry, Dennis & Lee (2004) sky (polsun_core.sky, the
simulator's) with d_max = 0.6 and neutral points 20° from the sun, Gaussian channel noise.
Per sun elevation (5–80°) several runs, each a static sun at a random azimuth for --cycles
cycles (the window trackers start fresh each run and see the cycles in batches of --batch).
Estimators: the single-scattering `SunEstimator` (hard gates) with model_error never (no check
of its own model), auto and always (polsun_core.model_error), and the sky fit
(polsun_core.sky_fit) with sky_model rayleigh and berry (the default: δ fitted from 20° +
--delta-offset; and δ known). The CRLB is the Berry model's (information.crlb_model) at the
true sun, every sensor, δ known.
Usage: python bench/sky_accuracy.py [--runs 6] [--cycles 200] [--sigma-mv 2] [--seed 1]
       python bench/sky_accuracy.py --single-scattering      (the single-scattering rows only)
       python bench/sky_accuracy.py --default-estimator      (the default, three heads, δ 15–30°)
       python bench/sky_accuracy.py --model-error-tests
       python bench/sky_accuracy.py --model-error-profile
       python bench/sky_accuracy.py --random-layouts 20 --sigma-mv 2
       python bench/sky_accuracy.py --throughput
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src" / "polsun_core"))

from polsun_core import geometry as g  # noqa: E402
from polsun_core import information as info  # noqa: E402
from polsun_core import sensor_model as sm  # noqa: E402
from polsun_core.head import EstimateStatus, HeadGeometry  # noqa: E402
from polsun_core.pipeline import EstimatorConfig, SunEstimator  # noqa: E402
from polsun_core.sky import BerrySky, RayleighSky, SkyModel, predicted_angles  # noqa: E402
from polsun_core.sky_window import NEUTRAL_POINT_PRIOR_INFORMATION  # noqa: E402

D_MAX = 0.6
DELTA_DEG = 20.0
ELEVATIONS_DEG = tuple(range(5, 81, 5))


def config_head() -> HeadGeometry:
    params = yaml.safe_load((ROOT / "config" / "polsun.yaml").read_text())["/**"]["ros__parameters"]
    return HeadGeometry.from_degrees(params["sensor_ids"], params["mount_azimuth_deg"],
                                     params["mount_elevation_deg"], params["unit_angle_deg"])


def tangent_errors(estimate: np.ndarray, truth: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Squared angular error (sign-free) and NEES e^T C^+ e on the estimate's tangent plane."""
    err2 = np.arctan2(np.linalg.norm(np.cross(estimate, truth), axis=-1),
                      np.abs(np.sum(estimate * truth, axis=-1))) ** 2
    sign = np.where(np.sum(estimate * truth, axis=-1) < 0, -1.0, 1.0)[..., None]
    basis = info.tangent_basis(estimate)
    e = np.einsum("nij,ni->nj", basis, sign * truth)
    c2 = np.einsum("nia,nij,njb->nab", basis, cov.reshape(-1, 3, 3), basis)
    return err2, np.einsum("na,nab,nb->n", e, np.linalg.inv(c2), e)


def simulate(head: HeadGeometry, sun: np.ndarray, cycles: int, sigma: float, rng: np.random.Generator,
             sky: SkyModel | None = None):
    """Noisy voltages of a static sun under `sky` (default: the Berry sky of this benchmark)."""
    a, b = head.rows[:, 0], head.rows[:, 1]
    phi, degree = predicted_angles(sky or BerrySky(D_MAX, DELTA_DEG), sun, a, b)
    u1, u2 = sm.forward(phi, degree, head.unit_angle)
    noise = rng.normal(0.0, sigma, (2, cycles, head.size))
    return phi, degree, u1 + noise[0], u2 + noise[1]


SINGLE_SCATTERING = {
    "single scattering, model_error never": {"fit_sky_model": "", "model_error": "never"},
    "single scattering, model_error auto": {"fit_sky_model": "", "model_error": "auto"},
    "single scattering, model_error always": {"fit_sky_model": "", "model_error": "always"}}
SKY_FITS = {
    "sky fit, sky_model rayleigh": {"fit_sky_model": "rayleigh"},
    "sky fit, sky_model berry (δ fitted; the default)": {"fit_sky_model": "berry"},
    "sky fit, sky_model berry (δ known)": {"fit_sky_model": "berry", "fit_neutral_point_distance": False}}
DEFAULT_HEADS = {
    "config/polsun.yaml (6)": None,
    "zenith + rings at 60 and 30° (12)": HeadGeometry.from_degrees(
        range(12), [0, *range(0, 360, 72), *range(36, 396, 60)], [90] + [60] * 5 + [30] * 6),
    "zenith + ring of 6 at 60/35° (7)": HeadGeometry.from_degrees(
        range(7), [0, 0, 60, 120, 180, 240, 300], [90, 60, 35, 60, 35, 60, 35])}
"""The heads of --default-estimator; the 7-sensor one alternates its ring's elevation so that
sensors at two distances from the zenith see the neutral points move."""
DEFAULT_ELEVATIONS_DEG = tuple(range(5, 76, 10))


def run(head: HeadGeometry, u1: np.ndarray, u2: np.ndarray, sigma: float, delta_offset: float,
        batch: int, estimators: dict[str, dict]) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """{estimator: (ok mask, direction, covariance)} for the cycles of one run, each estimator
    fresh and fed in batches of `batch` cycles."""
    status = np.zeros(u1.shape, dtype=int)
    out = {}
    for name, given in estimators.items():
        settings = dict(given)
        if settings.get("fit_sky_model") == "berry":
            fitted = settings.get("fit_neutral_point_distance", True)
            settings["neutral_point_distance_deg"] = DELTA_DEG + (delta_offset if fitted else 0.0)
        estimator = SunEstimator(head, EstimatorConfig(voltage_noise_stddev=sigma, **settings))
        parts = [estimator.estimate_batch(u1[k:k + batch], u2[k:k + batch], status[k:k + batch])
                 for k in range(0, u1.shape[0], batch)]
        out[name] = (np.concatenate([p.status == EstimateStatus.OK for p in parts]),
                     np.concatenate([p.direction for p in parts]),
                     np.concatenate([p.covariance.reshape(-1, 3, 3) for p in parts]))
    return out


def model_error_profile() -> None:
    """Rayleigh against Berry (δ = 20°): the angle difference and it times Rayleigh's d by distance
    from the sun (the shape information.model_error_variance assumes)."""
    rng = np.random.default_rng(0)
    print("| distance from the sun | RMS angle difference (deg) | RMS difference × d_Rayleigh (deg) |")
    print("|---|---|---|")
    rows = []
    for el in ELEVATIONS_DEG:
        sun = g.from_azimuth_elevation(0.0, math.radians(el))
        v = rng.normal(size=(4000, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        v[:, 2] = np.abs(v[:, 2])
        d_r, e_r = RayleighSky().polarization(sun, v)
        _, e_b = BerrySky(1.0, DELTA_DEG).polarization(sun, v)
        diff = np.degrees(np.arccos(np.clip(np.abs(np.sum(e_r * e_b, axis=1)), 0.0, 1.0)))
        rows.append((np.degrees(np.arccos(np.clip(v @ sun, -1, 1))), diff, d_r))
    gamma, diff, d_r = (np.concatenate(x) for x in zip(*rows))
    for lo in range(0, 180, 20):
        m = (gamma >= lo) & (gamma < lo + 20)
        print(f"| {lo}–{lo + 20}° | {math.sqrt(np.mean(diff[m] ** 2)):.2f} | "
              f"{math.sqrt(np.mean((diff[m] * d_r[m]) ** 2)):.2f} |")


def model_error_tests(runs: int, cycles: int, rng: np.random.Generator) -> None:
    """The single-scattering estimator's two model-error tests (polsun_core.model_error) per sky,
    noise and head: the window ratios at the end of each run (a fresh estimator, a static sun at
    a random azimuth and elevation 5–80°, one cycle at a time), the share of runs whose model
    error is on at the end, and the mean NEES with model_error never and auto."""
    heads = {"config/polsun.yaml (6)": config_head(),
             "seed dusk head (2)": HeadGeometry.from_degrees([1, 2], [0, 0], [90, 60], [45, 45])}
    print(f"{runs} runs × {cycles} cycles per row; ratios: min / median / max over the runs\n")
    print("| sky | head | σ_U (mV) | angle test ratio | degree test ratio | model error on | "
          "mean NEES never / auto |")
    print("|---|---|---|---|---|---|---|")
    for sky_name, sky in (("rayleigh", RayleighSky(D_MAX)), ("berry", BerrySky(D_MAX, DELTA_DEG))):
        for head_name, head in heads.items():
            for sigma_mv in (0.5, 2.0, 10.0):
                sigma = sigma_mv * 1e-3
                angle, degree, on, nees = [], [], [], {"never": [], "auto": []}
                for _ in range(runs):
                    sun = g.from_azimuth_elevation(rng.uniform(-math.pi, math.pi),
                                                   math.radians(rng.uniform(5.0, 80.0)))
                    phi, d = predicted_angles(sky, sun, head.rows[:, 0], head.rows[:, 1])
                    u1, u2 = sm.forward(phi, d, head.unit_angle)
                    noise = rng.normal(0.0, sigma, (2, cycles, head.size))
                    u1, u2 = u1 + noise[0], u2 + noise[1]
                    for mode in ("never", "auto"):
                        estimator = SunEstimator(head, EstimatorConfig(
                            voltage_noise_stddev=sigma, fit_sky_model="", model_error=mode))
                        out = [estimator.estimate(head.sensor_ids, a.tolist(), b.tolist(), [0] * head.size)
                               for a, b in zip(u1, u2)]
                        ok = [e for e in out if e.status == EstimateStatus.OK]
                        if ok:
                            _, n = tangent_errors(np.array([e.direction for e in ok]),
                                                  np.broadcast_to(sun, (len(ok), 3)),
                                                  np.array([e.covariance for e in ok]))
                            nees[mode].append(n)
                    state = estimator.model_error_state()
                    angle.append(state.chi2_per_dof)
                    degree.append(state.degree_chi2_per_dof)
                    on.append(state.active)

                def spread(values: list[float]) -> str:
                    v = np.array(values)
                    if np.all(np.isnan(v)):
                        return "—"
                    return f"{np.nanmin(v):.2f} / {np.nanmedian(v):.2f} / {np.nanmax(v):.2f}"
                print(f"| {sky_name} | {head_name} | {sigma_mv:g} | {spread(angle)} | {spread(degree)} | "
                      f"{100 * np.mean(on):.0f} % | {np.concatenate(nees['never']).mean():.2f} / "
                      f"{np.concatenate(nees['auto']).mean():.2f} |")


def learnt_delta_bounds(head: HeadGeometry, sun: np.ndarray, delta_deg: float, phi_stddev: np.ndarray,
                        cycles: int) -> np.ndarray:
    """The sun's CRLB (rad², tangent trace) of each of `cycles` cycles of a static sun when δ is not
    known but learnt as the estimator learns it: the joint Fisher information of the cycle's sun
    and q = δ², q's own information from the fit's prior and the cycles before it (each its
    Schur complement, the sun marginalised), forgotten as the estimator's window forgets. No
    estimator of each cycle's sun from the cycles so far does better (an efficient δ tracker
    reaches it); with δ known it is the Berry CRLB. dφ/dq by central differences of the model."""
    a, b = head.rows[:, 0], head.rows[:, 1]
    w = 1.0 / phi_stddev**2
    jac = info.model_residuals(BerrySky(1.0, delta_deg), np.zeros(head.size), a, b, sun).jacobian
    step = 0.01
    up, down = (predicted_angles(BerrySky(1.0, delta_deg + h), sun, a, b)[0] for h in (step, -step))
    dq = math.radians(delta_deg + step) ** 2 - math.radians(delta_deg - step) ** 2
    slope = g.wrap_half_turn(up - down) / dq
    f = jac.T @ (w[:, None] * jac)
    cross = jac.T @ (w * slope)
    own = float(slope @ (w * slope))
    per_cycle = own - cross @ np.linalg.solve(f, cross)
    forget = 1.0 - 1.0 / EstimatorConfig().nuisance_window_cycles
    counted = (1.0 - forget ** np.arange(cycles)) / (1.0 - forget)  # Σ λʲ over the cycles before
    before = NEUTRAL_POINT_PRIOR_INFORMATION + per_cycle * counted
    return np.array([np.trace(np.linalg.inv(f - np.outer(cross, cross) / (own + i))) for i in before])


def default_estimator(runs: int, cycles: int, batch: int, sigma: float, rng: np.random.Generator) -> None:
    """The estimator as it ships (`EstimatorConfig()`: the Berry sky fit, δ fitted from 20°) on
    Berry skies of δ uniform in 15–30° over three heads: per sun elevation `runs` runs of a
    static sun at a random azimuth for `cycles` cycles, a fresh estimator each run fed
    `batch` cycles at a time; against the Berry CRLB of the run's δ (every sensor), and against
    the bound with δ learnt (`learnt_delta_bounds`)."""
    print(f"the default estimator, Berry sky d_max = {D_MAX}, δ uniform in 15–30° per run, "
          f"σ_U = {sigma * 1e3:g} mV; {runs} runs × {cycles} cycles per elevation (static sun, random "
          f"azimuth), fed {batch} cycles at a time\n")
    print("| head | sun elevation | RMS error (deg) | RMS / Berry CRLB | RMS / bound, δ learnt | mean NEES "
          "| OK |")
    print("|---|---|---|---|---|---|---|")
    totals = {}
    for name, layout in DEFAULT_HEADS.items():
        head = layout or config_head()
        parts = []
        for el in DEFAULT_ELEVATIONS_DEG:
            per = []
            for _ in range(runs):
                delta = float(rng.uniform(15.0, 30.0))
                sky = BerrySky(D_MAX, delta)
                sun = g.from_azimuth_elevation(rng.uniform(-math.pi, math.pi), math.radians(el))
                phi, degree, u1, u2 = simulate(head, sun, cycles, sigma, rng, sky)
                sd = np.sqrt(sm.phi_variance_eq5(phi, degree, head.unit_angle, sigma))
                bound = float(info.crlb_model(BerrySky(1.0, delta), sun, head.rows[:, 0], head.rows[:, 1],
                                              sd))
                learnt = learnt_delta_bounds(head, sun, delta, sd, cycles)
                estimator = SunEstimator(head, EstimatorConfig(voltage_noise_stddev=sigma))
                status = np.zeros(u1.shape, dtype=int)
                out = [estimator.estimate_batch(u1[k:k + batch], u2[k:k + batch], status[k:k + batch])
                       for k in range(0, cycles, batch)]
                ok = np.concatenate([p.status == EstimateStatus.OK for p in out])
                s = np.concatenate([p.direction for p in out])[ok]
                cov = np.concatenate([p.covariance for p in out])[ok]
                err2, nees = tangent_errors(s, np.broadcast_to(sun, s.shape), cov)
                per.append((err2, nees, ok, np.full(err2.shape, bound), learnt[ok]))
            err2, nees, ok, bound, learnt = (np.concatenate(x) for x in zip(*per))
            parts.append((err2, nees, ok, bound, learnt))
            print(f"| {name} | {el}° | {math.degrees(math.sqrt(err2.mean())):.3f} | "
                  f"{math.sqrt(err2.mean() / bound.mean()):.3f} | "
                  f"{math.sqrt(err2.mean() / learnt.mean()):.3f} | {nees.mean():.2f} | "
                  f"{100 * ok.mean():.1f} % |")
        totals[name] = parts
    print("\nAll elevations (the ratio is RMS over all cycles / RMS of the CRLB over all cycles; worst "
          "elevation in brackets):\n")
    print("| head | RMS error (deg) | RMS / Berry CRLB (worst) | RMS / bound, δ learnt (worst) "
          "| mean NEES (lowest – highest) | OK |")
    print("|---|---|---|---|---|---|")
    for name, parts in totals.items():
        err2, nees, ok, bound, learnt = (np.concatenate(x) for x in zip(*parts))
        ratios = [math.sqrt(e.mean() / b.mean()) for e, _, _, b, _ in parts]
        learnt_ratios = [math.sqrt(e.mean() / b.mean()) for e, _, _, _, b in parts]
        means = [n.mean() for _, n, _, _, _ in parts]
        print(f"| {name} | {math.degrees(math.sqrt(err2.mean())):.3f} | "
              f"{math.sqrt(err2.mean() / bound.mean()):.3f} ({max(ratios):.3f}) | "
              f"{math.sqrt(err2.mean() / learnt.mean()):.3f} ({max(learnt_ratios):.3f}) | {nees.mean():.2f} "
              f"({min(means):.2f} – {max(means):.2f}) | {100 * ok.mean():.1f} % |")


RANDOM_ESTIMATORS = {
    "single scattering, min_degree_of_polarization 0.05": {"fit_sky_model": ""},
    "single scattering, min_degree_of_polarization 0": {"fit_sky_model": "",
                                                          "min_degree_of_polarization": 0.0},
    "the default (berry sky fit)": {}}


def random_layouts(layouts: int, sigma: float, rng: np.random.Generator, suns: int = 1000,
                   cloud_probability: float = 0.05) -> None:
    """Clear Rayleigh sky (d_max 0.7), random 5-sensor heads (azimuths uniform in [0, 360°),
    elevations uniform in [30°, 90°]), `suns` suns uniform over the sky above 15° per head, one
    estimator per head and estimator fed all of them: the single-scattering estimator with and
    without its degree gate, and the default. RMS / CRLB of every sensor, per head (each
    estimator over its OK cycles); then the same with clouds (each sensor and cycle clouded with
    `cloud_probability`: a random E-vector at d in [0.02, 0.1]), the CRLB of the clear sensors."""
    print(f"{layouts} random heads of 5 sensors (azimuth U[0, 360°), elevation U[30°, 90°]) × {suns} suns "
          f"uniform over elevation ≥ 15°, Rayleigh sky d_max = 0.7, σ_U = {sigma * 1e3:g} mV\n")
    sky = RayleighSky(0.7)
    rows: dict[str, list] = {}
    for _ in range(layouts):
        head = HeadGeometry.from_degrees(range(5), rng.uniform(0.0, 360.0, 5), rng.uniform(30.0, 90.0, 5))
        sun = g.from_azimuth_elevation(rng.uniform(-math.pi, math.pi, suns),
                                       np.arcsin(rng.uniform(math.sin(math.radians(15.0)), 1.0, suns)))
        a, b = head.rows[:, 0], head.rows[:, 1]
        phi, degree = predicted_angles(sky, sun, a, b)
        cloud = rng.random(phi.shape) < cloud_probability
        cloudy_phi = np.where(cloud, rng.uniform(-math.pi / 2, math.pi / 2, phi.shape), phi)
        cloudy_degree = np.where(cloud, rng.uniform(0.02, 0.1, phi.shape), degree)
        noise = rng.normal(0, sigma, (2, *phi.shape))
        sd = np.sqrt(sm.phi_variance_eq5(phi, degree, head.unit_angle, sigma))
        for clouds in (False, True):
            u1, u2 = sm.forward(cloudy_phi if clouds else phi, cloudy_degree if clouds else degree,
                                head.unit_angle)
            u1, u2 = u1 + noise[0], u2 + noise[1]
            bound = info.crlb_model(sky, sun, a, b, np.where(cloud, np.inf, sd) if clouds else sd)
            off = cloud & (np.abs(g.wrap_half_turn(cloudy_phi - phi)) > math.radians(15.0))
            for label, settings in RANDOM_ESTIMATORS.items():
                estimator = SunEstimator(head, EstimatorConfig(voltage_noise_stddev=sigma, **settings))
                out = estimator.estimate_batch(u1, u2, np.zeros(u1.shape, dtype=int))
                ok = out.status == EstimateStatus.OK
                err2, nees = tangent_errors(out.direction[ok], sun[ok], out.covariance.reshape(-1, 3, 3)[ok])
                caught = ~out.used[off]
                rows.setdefault((clouds, label), []).append(
                    (math.sqrt(err2.mean() / bound[ok].mean()), nees.mean(), ok.mean(),
                     caught.mean() if caught.size else math.nan, np.mean(~out.used[~cloud])))
    print("| sky | estimator | RMS / CRLB, worst head | median head | mean NEES | OK, worst head | all OK "
          "| clouded sensors dropped (off by > 15°) | clear sensors dropped |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (clouds, label), parts in rows.items():
        ratio, nees, ok, caught, lost = (np.array(x) for x in zip(*parts))
        print(f"| {'5 % clouded' if clouds else 'clear'} | {label} | {ratio.max():.3f} "
              f"| {np.median(ratio):.3f} "
              f"| {nees.mean():.2f} | {100 * ok.min():.1f} % | {100 * ok.mean():.2f} % "
              f"| {'—' if not clouds else f'{100 * np.nanmean(caught):.1f} %'} | {100 * lost.mean():.1f} % |")


def best_rate(estimator: SunEstimator, u1: np.ndarray, u2: np.ndarray, status: np.ndarray, single: bool,
              repeat: int, ids: list[int] | None = None) -> float:
    """Best of `repeat` 1-s runs: `estimate` calls/s on the cycles in turn (single), else
    `estimate_batch` cycles/s on all of them at once."""
    rows = (u1.tolist(), u2.tolist(), status.tolist())
    ids = ids if ids is not None else list(range(u1.shape[1]))
    best = 0.0
    for _ in range(repeat):
        cycles, start = 0, time.perf_counter()
        while time.perf_counter() - start < 1.0:
            if single:
                k = cycles % u1.shape[0]
                estimator.estimate(ids, rows[0][k], rows[1][k], rows[2][k])
                cycles += 1
            else:
                estimator.estimate_batch(u1, u2, status)
                cycles += u1.shape[0]
        best = max(best, cycles / (time.perf_counter() - start))
    return best


def throughput(repeat: int) -> None:
    """SunEstimator.estimate calls per second on single cycles and estimate_batch cycles per
    second on 1000 (head of config/polsun.yaml at 2 mV, best of `repeat` 1-s runs): the
    single-scattering estimator's model_error modes on a Rayleigh and the Berry sky (where
    `auto` is on), and the sky fits; then the Berry sky fit's cost against the single-scattering
    path's, their 1-s runs alternating, and the sky fit's two single-cycle kernels against the
    head's size."""
    head = config_head()
    sun = g.from_azimuth_elevation(0.3, math.radians(30.0))
    rng = np.random.default_rng(0)
    skies = {"rayleigh": simulate(head, sun, 1000, 0.002, rng, RayleighSky(D_MAX))[2:],
             "berry": simulate(head, sun, 1000, 0.002, rng)[2:]}
    status = np.zeros((1000, head.size), dtype=int)
    ids = list(head.sensor_ids)
    rows = [("rayleigh", {"fit_sky_model": "", "model_error": mode}) for mode in ("never", "auto", "always")]
    rows += [("berry", {"fit_sky_model": "", "model_error": "auto"}),
             ("berry", {"fit_sky_model": "rayleigh"}), ("rayleigh", {}), ("berry", {})]
    print("| sky | estimator | estimate, one cycle (calls/s) | estimate_batch of 1000 (cycles/s) |")
    print("|---|---|---|---|")
    for sky, settings in rows:
        u1, u2 = skies[sky]
        estimator = SunEstimator(head, EstimatorConfig(voltage_noise_stddev=0.002, **settings))
        rate = tuple(best_rate(estimator, u1, u2, status, single, repeat, ids) for single in (True, False))
        label = ("the default (fit_sky_model berry)" if not settings
                 else f"single scattering, model_error {settings['model_error']}" if "model_error" in settings
                 else f"fit_sky_model {settings['fit_sky_model']}")
        print(f"| {sky} | {label} | {rate[0]:,.0f} | {rate[1]:,.0f} |")
    # The two estimators' 1-s runs alternate, so that a change of the machine's load between the
    # rows above does not enter their ratio.
    compared = (("rayleigh", {"fit_sky_model": "", "model_error": "never"}), ("berry", {}))
    pair = [(SunEstimator(head, EstimatorConfig(voltage_noise_stddev=0.002, **settings)), skies[sky])
            for sky, settings in compared]
    best = [[0.0, 0.0], [0.0, 0.0]]
    for _ in range(repeat + 2):
        for k, single in enumerate((True, False)):
            for j, (estimator, (u1, u2)) in enumerate(pair):
                best[j][k] = max(best[j][k], best_rate(estimator, u1, u2, status, single, 1, ids))
    print("\nThe default (the Berry sky fit, δ fitted, on the Berry sky) against the single-scattering path "
          f"(model_error never, Rayleigh sky), their runs alternating, best of {repeat + 2}:\n")
    print("| | single scattering (cycles/s) | the default (cycles/s) | cost ratio | target |")
    print("|---|---|---|---|---|")
    for k, (name, target) in enumerate((("estimate, one cycle", 10), ("estimate_batch of 1000", 8))):
        plain, berry = best[0][k], best[1][k]
        print(f"| {name} | {plain:,.0f} | {berry:,.0f} | {plain / berry:.2f} × | ≤ {target} × |")
    print("\nOne cycle of the Berry sky fit by kernel (a zenith sensor and rings at 60° and 30°, "
          "the Berry sky, 2 mV; calls/s):\n")
    print("| sensors | fast (plain floats) | arrays (numpy) |")
    print("|---|---|---|")
    for n in (6, 12, 24, 48, 96, 192, 384):
        ring, outer = (n - 1) // 2, n - 1 - (n - 1) // 2
        azimuth = np.r_[0.0, np.linspace(0, 360, ring, endpoint=False),
                        np.linspace(10, 370, outer, endpoint=False)]
        elevation = np.r_[90.0, np.full(ring, 60.0), np.full(outer, 30.0)]
        layout = HeadGeometry.from_degrees(range(n), azimuth, elevation)
        u1, u2 = simulate(layout, sun, 100, 0.002, rng)[2:]
        kernels = [best_rate(SunEstimator(layout, EstimatorConfig(voltage_noise_stddev=0.002,
                                                                  fit_sky_model="berry"), kernel),
                             u1, u2, np.zeros(u1.shape, dtype=int), True, repeat)
                   for kernel in ("fast", "arrays")]
        print(f"| {n} | {kernels[0]:,.0f} | {kernels[1]:,.0f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=6, help="runs (random sun azimuths) per elevation")
    parser.add_argument("--cycles", type=int, default=200, help="cycles per run")
    parser.add_argument("--batch", type=int, default=20, help="cycles per fit call")
    parser.add_argument("--sigma-mv", type=float, default=2.0)
    parser.add_argument("--delta-offset", type=float, default=0.0,
                        help="deg added to the true δ as the fit's start")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--single-scattering", action="store_true",
                        help="only the single-scattering estimator's rows (fast)")
    parser.add_argument("--model-error-profile", action="store_true")
    parser.add_argument("--model-error-tests", action="store_true",
                        help="the single-scattering estimator's model-error tests per sky, head and noise")
    parser.add_argument("--random-layouts", type=int, default=0, metavar="HEADS",
                        help="Rayleigh sky on random 5-sensor heads instead, 1000 suns each")
    parser.add_argument("--default-estimator", action="store_true",
                        help="the default estimator on Berry skies of δ 15–30°, three heads")
    parser.add_argument("--throughput", action="store_true",
                        help="speed of the estimator with each fit_sky_model instead")
    args = parser.parse_args()
    if args.throughput:
        throughput(3)
        return
    if args.model_error_tests:
        model_error_tests(args.runs * 4, args.cycles, np.random.default_rng(args.seed))
        return
    if args.model_error_profile:
        model_error_profile()
        return
    if args.random_layouts:
        random_layouts(args.random_layouts, args.sigma_mv * 1e-3, np.random.default_rng(args.seed))
        return
    if args.default_estimator:
        default_estimator(args.runs, args.cycles, args.batch, args.sigma_mv * 1e-3,
                          np.random.default_rng(args.seed))
        return
    head = config_head()
    estimators = SINGLE_SCATTERING if args.single_scattering else {**SINGLE_SCATTERING, **SKY_FITS}
    sigma = args.sigma_mv * 1e-3
    rng = np.random.default_rng(args.seed)
    print(f"head of config/polsun.yaml ({head.size} sensors), Berry sky d_max = {D_MAX}, δ = {DELTA_DEG}°, "
          f"σ_U = {args.sigma_mv:g} mV; {args.runs} runs × {args.cycles} cycles per elevation "
          f"(static sun, random azimuth), fit in batches of {args.batch}; δ start "
          f"{DELTA_DEG + args.delta_offset:g}°\n")
    totals: dict[str, list] = {}
    print("| sun elevation | estimator | RMS error (deg) | RMS / Berry CRLB | mean NEES | OK |")
    print("|---|---|---|---|---|---|")
    for el in ELEVATIONS_DEG:
        per: dict[str, list] = {}
        bounds = []
        for _ in range(args.runs):
            sun = g.from_azimuth_elevation(rng.uniform(-math.pi, math.pi), math.radians(el))
            phi, degree, u1, u2 = simulate(head, sun, args.cycles, sigma, rng)
            sd = np.sqrt(sm.phi_variance_eq5(phi, degree, head.unit_angle, sigma))
            bounds.append(float(info.crlb_model(BerrySky(D_MAX, DELTA_DEG), sun, head.rows[:, 0],
                                                head.rows[:, 1], sd)))
            for name, (ok, s, cov) in run(head, u1, u2, sigma, args.delta_offset, args.batch,
                                          estimators).items():
                err2, nees = tangent_errors(s[ok], np.broadcast_to(sun, s[ok].shape), cov[ok])
                per.setdefault(name, []).append((err2, nees, ok, np.full(err2.shape, bounds[-1])))
        for name, parts in per.items():
            err2, nees, ok, bound = (np.concatenate(x) for x in zip(*parts))
            totals.setdefault(name, []).append((err2, nees, ok, bound))
            print(f"| {el}° | {name} | {math.degrees(math.sqrt(err2.mean())):.3f} | "
                  f"{math.sqrt(err2.mean() / bound.mean()):.3f} | {nees.mean():.2f} | "
                  f"{100 * ok.mean():.1f} % |")
    print("\nAll elevations 5–80° (the ratio is RMS over all cycles / RMS of the CRLB over all cycles):\n")
    print("| estimator | RMS error (deg) | RMS / Berry CRLB | mean NEES | OK |")
    print("|---|---|---|---|---|")
    for name, parts in totals.items():
        err2, nees, ok, bound = (np.concatenate(x) for x in zip(*parts))
        print(f"| {name} | {math.degrees(math.sqrt(err2.mean())):.3f} | "
              f"{math.sqrt(err2.mean() / bound.mean()):.3f} | {nees.mean():.2f} | {100 * ok.mean():.1f} % |")


if __name__ == "__main__":
    main()
