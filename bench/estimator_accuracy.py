"""Monte Carlo accuracy of the sun estimator: RMS angular error / CRLB and mean NEES per solver.

Runs the full pipeline (SunEstimator.estimate_batch) on simulated voltages: Rayleigh sky
(polsun_core.sky), random suns above the head's horizon, Gaussian channel noise; the
single-scattering estimator's solvers, the sky fit under the Rayleigh model and the default
(the sky fit under the Berry model, δ fitted), each one estimator over all trials.
Usage: python bench/estimator_accuracy.py [--trials 10000] [--seed 1]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src" / "polsun_core"))

from estimator_throughput import set_step_tolerance

from polsun_core import geometry as g
from polsun_core import information as info
from polsun_core import sensor_model as sm
from polsun_core import solvers
from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.pipeline import EstimatorConfig, SunEstimator
from polsun_core.sky import RayleighSky

SIGMA_U = 0.003  # V
LAYOUTS = {
    "3 sensors (zenith + 2 at 45 deg)": HeadGeometry.from_degrees([1, 2, 3], [0, 0, 120], [90, 45, 45]),
    "6 sensors (zenith + ring of 5 at 45 deg)": HeadGeometry.from_degrees(
        range(6), [0, 0, 72, 144, 216, 288], [90, 45, 45, 45, 45, 45]),
    "12 sensors (zenith + rings at 60 and 30 deg)": HeadGeometry.from_degrees(
        range(12), [0, *list(range(0, 360, 72)), *list(range(36, 396, 60))], [90] + [60] * 5 + [30] * 6),
}


ROWS = {
    "ml (single scattering)": {"fit_sky_model": "", "solver": "ml"},
    "eigen (single scattering)": {"fit_sky_model": "", "solver": "eigen"},
    "seed_lsq (single scattering)": {"fit_sky_model": "", "solver": "seed_lsq"},
    # without model error: this sky is Rayleigh's (docs/sky.md)
    "ml, fit_sky_model rayleigh": {"fit_sky_model": "rayleigh", "model_error_deg": 0.0},
    # Berry's with δ = 0, which the default fits from its 20° start
    "the default (ml, fit_sky_model berry)": {}}
"""The rows of each layout: EstimatorConfig settings besides the noise."""


def simulate(head: HeadGeometry, trials: int, rng: np.random.Generator):
    az = rng.uniform(-np.pi, np.pi, trials)
    el = np.arcsin(rng.uniform(math.sin(math.radians(5.0)), 1.0, trials))  # uniform over the dome
    suns = g.from_azimuth_elevation(az, el)
    views = g.view_direction(head.mount_azimuth, head.mount_elevation)
    degree, _ = RayleighSky(max_degree_of_polarization=0.7).polarization(
        suns[:, None, :], np.broadcast_to(views, (trials, *views.shape)))
    phi = np.stack([g.phi_from_sun(s, head.mount_azimuth, head.mount_elevation) for s in suns])
    u1, u2 = sm.forward(phi, degree, head.unit_angle)
    u1 = u1 + rng.normal(0, SIGMA_U, u1.shape)
    u2 = u2 + rng.normal(0, SIGMA_U, u2.shape)
    return suns, phi, degree, u1, u2


def evaluate(head, config, suns, phi, degree, u1, u2):
    batch = SunEstimator(head, config).estimate_batch(u1, u2, np.zeros(u1.shape, dtype=int))
    ok = batch.status == EstimateStatus.OK
    s, truth = batch.direction[ok], suns[ok]
    err2 = np.arctan2(np.linalg.norm(np.cross(s, truth), axis=1), np.abs(np.sum(s * truth, axis=1))) ** 2
    # NEES e^T F e from the rank-2 covariance: F restricted to the tangent plane = pinv(C).
    sign = np.where(np.sum(s * truth, axis=1) < 0, -1.0, 1.0)[:, None]
    basis = info.tangent_basis(s)
    e = np.einsum("nij,ni->nj", basis, sign * truth)
    c2 = np.einsum("nia,nij,njb->nab", basis, batch.covariance[ok].reshape(-1, 3, 3), basis)
    nees = np.einsum("na,nab,nb->n", e, np.linalg.inv(c2), e)
    # CRLB at the true sun and true phi, d with the same gating as the estimator.
    used = batch.used[ok]
    m = head.rows
    sigma_true = np.sqrt(sm.phi_variance_eq5(phi[ok], degree[ok], head.unit_angle, SIGMA_U))
    sigma_true = np.where(used, sigma_true, np.inf)
    bound = info.crlb(truth, np.broadcast_to(m[:, 0], (*used.shape, 3)),
                      np.broadcast_to(m[:, 1], (*used.shape, 3)), sigma_true)
    return (math.sqrt(np.mean(err2) / np.mean(bound)), float(np.mean(nees)), float(np.mean(ok)),
            math.degrees(math.sqrt(np.mean(err2))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=10000, help="trials per layout")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--step-tolerance", type=float, default=solvers.ML_STEP_TOLERANCE,
                        help="Gauss-Newton's stop (rad), to compare the table at other values")
    args = parser.parse_args()
    set_step_tolerance(args.step_tolerance)
    rng = np.random.default_rng(args.seed)
    print(f"{args.trials} trials per layout, sigma_U = {SIGMA_U * 1e3:g} mV, Rayleigh sky d_max = 0.7, "
          f"suns uniform over elevation >= 5 deg\n")
    print("| layout | solver | RMS error (deg) | RMS error / CRLB | mean NEES (2 DOF) | status OK |")
    print("|---|---|---|---|---|---|")
    for label, head in LAYOUTS.items():
        data = simulate(head, args.trials, rng)
        for name, settings in ROWS.items():
            ratio, nees, ok, rms = evaluate(head, EstimatorConfig(voltage_noise_stddev=SIGMA_U, **settings),
                                            *data)
            print(f"| {label} | {name} | {rms:.3f} | {ratio:.3f} | {nees:.3f} | {100 * ok:.1f} % |")


if __name__ == "__main__":
    main()
