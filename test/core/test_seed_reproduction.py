"""The seed's turntable experiment (scripts/reproduce_seed.py) on the core, with few trials:
seed_lsq jumps at Δφ_P = 90°, ml flags it instead, multi-epoch ml beats the seed's Fig. 7."""
from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from polsun_core.geometry import azimuth_elevation
from polsun_core.head import EstimateStatus

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "reproduce_seed.py"
TRIALS = 40
SINGULAR = 9  # index of Δφ_P = 90°


def _load_script():
    spec = importlib.util.spec_from_file_location("reproduce_seed", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    # dataclasses resolve the module's annotations through sys.modules.
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


rs = _load_script()


@pytest.fixture(scope="module")
def runs():
    """(batch, {method: (estimates, errors, summary)}) per run at the chosen σ_U."""
    out = []
    for index, run in enumerate(rs.RUNS):
        batch = rs.simulate(run)
        _, _, estimates = rs.monte_carlo(index, rs.CHOSEN_SIGMA_MV, TRIALS, seed=11)
        results = {}
        for key, est in estimates.items():
            err = rs.errors(est, batch, not rs.METHOD[key].seed)
            results[key] = (est, err, rs.summarize(err))
        out.append((batch, results))
    return out


def test_the_runs_are_the_seeds_geometry():
    dusk, morning = (rs.simulate(run) for run in rs.RUNS)
    np.testing.assert_allclose(np.degrees(dusk.turntable_angle), rs.turntable_deg())
    # 19:40:28 to 19:44:19 Beijing time; the morning run with the same spacing.
    assert dusk.time[-1] - dusk.time[0] == pytest.approx(231.0)
    assert morning.time[0] == pytest.approx(1436225718.0)  # 2015-07-06T23:35:18Z
    el_dusk = np.degrees(azimuth_elevation(dusk.sun_head)[1])
    el_morning = np.degrees(azimuth_elevation(morning.sun_head)[1])
    # The dusk sun is low but above the horizon (geometric); the morning one ~22°.
    assert 2.0 < el_dusk.min() < el_dusk.max() < 3.0
    assert 21.0 < el_morning.min() < el_morning.max() < 22.5
    for batch in (dusk, morning):
        # At 90° the sun is in the plane of both views (head x-z), at A2's azimuth.
        az = math.degrees(math.atan2(batch.sun_head[SINGULAR, 1], batch.sun_head[SINGULAR, 0]))
        assert az == pytest.approx(0.0, abs=1e-6)


def test_seed_lsq_jumps_at_90_and_stays_within_fig6_elsewhere(runs):
    for _, results in runs:
        _est, err, summary = results["seed_two"]
        # Elevation undetermined at 90°: every trial is far off there.
        assert np.all(err.angle[:, SINGULAR] > 5.0)
        assert summary["gross"] >= TRIALS
        assert summary["el_max"] > 20.0
        assert summary["az_max_away"] < rs.SEED_FIG6_BOUND_DEG[0]
        assert summary["el_max_away"] < rs.SEED_FIG6_BOUND_DEG[1]
        # Elsewhere the typical error is small: the jump is the singular position's alone.
        assert np.all(np.median(np.delete(err.angle, SINGULAR, axis=1), axis=0) < 1.0)


def test_ml_flags_the_singularity_instead_of_jumping(runs):
    for _, results in runs:
        est, _err, summary = results["ml_two"]
        assert np.all(est.status[:, SINGULAR] == EstimateStatus.DEGENERATE)
        assert np.all(np.delete(est.status, SINGULAR, axis=1) == EstimateStatus.OK)
        assert summary["positions_flagged"] == [90]
        assert summary["gross"] == 0


def test_multi_epoch_ml_has_no_gross_errors_and_beats_the_seeds_fig7(runs):
    for _, results in runs:
        for key in ("ml_window", "ml_window3"):
            est, _, summary = results[key]
            assert np.all(est.status == EstimateStatus.OK), key
            assert summary["gross"] == 0, key
        assert rs.target_met(results["ml_window3"][2])
        # The seed's own multi-sensor method has no jump either; only its z_s = 1 sign rule
        # fails now and then with the dusk sun 2.6° up (a 180° error, < 1% of the estimates).
        seed_multi = results["seed_multi"][2]
        assert seed_multi["gross"] <= 0.01 * seed_multi["estimates"]


def test_the_estimators_one_sigma_matches_the_monte_carlo_spread(runs):
    for _, results in runs:
        est, err, _ = results["ml_window3"]
        stats = rs.per_position(est, err)
        ratio = stats["el_rms"] / stats["el_sd"]
        # 40 trials: the RMS of each position is known to ~±11% (1σ).
        assert 0.8 < np.median(ratio) < 1.25
        assert np.all((ratio > 0.55) & (ratio < 1.6))


def test_one_millivolt_is_already_beyond_fig6():
    """Why σ_U = 0.5 mV: at the next swept value the two-sensor method leaves the seed's bounds."""
    worst = []
    for index, run in enumerate(rs.RUNS):
        batch = rs.simulate(run)
        u1, u2 = rs.noisy_voltages(batch, 1e-3, 200, np.random.default_rng(index))
        est = rs.seed_estimates(batch, u1, u2, 1e-3, previous=False)
        worst.append(rs.summarize(rs.errors(est, batch, flags=False))["el_max_away"])
    assert rs.CHOSEN_SIGMA_MV == 0.5
    assert max(worst) > rs.SEED_FIG6_BOUND_DEG[1]


def test_the_dusk_run_publishes_no_wrong_sign_as_ok_through_the_sky_fit():
    """The sun 2.5° up: SunEstimator's fixed 2° margin lets wrong signs out at 5 mV (the
    oracle that the count can fail); the wrong-sign probability of the sky fit flags them."""
    batch = rs.simulate(rs.RUNS[0])
    u1, u2 = rs.noisy_voltages(batch, 5e-3, TRIALS, np.random.default_rng(7))
    wrong = {}
    for key, window in (("ml_two", 1), ("sky_two", 1), ("sky_window", 2), ("sky_window3", 3)):
        est = rs.ml_estimates(batch, u1, u2, 5e-3, window, sky_fit=key.startswith("sky"))
        summary = rs.summarize(rs.errors(est, batch, True))
        wrong[key] = summary["wrong_sign"]
        # not by flagging everything:
        published = summary["estimates"] - summary["ambiguous"] - summary["degenerate"]
        assert published > 0.3 * summary["estimates"]
    assert wrong["ml_two"] > 0
    assert wrong["sky_two"] == wrong["sky_window"] == wrong["sky_window3"] == 0


def test_the_ephemeris_sign_publishes_more_of_the_dusk_run_and_still_no_wrong_sign():
    """The ephemeris' sun elevation (site, time and a level head known) is far stronger evidence
    of the sign than the hemisphere prior when the sun is 2.5° up."""
    batch = rs.simulate(rs.RUNS[0])
    u1, u2 = rs.noisy_voltages(batch, 5e-3, TRIALS, np.random.default_rng(8))
    flagged = {}
    for ephemeris in (False, True):
        est = (rs.ephemeris_estimates(batch, u1, u2, 5e-3) if ephemeris else
               rs.ml_estimates(batch, u1, u2, 5e-3, 1, sky_fit=True))
        summary = rs.summarize(rs.errors(est, batch, True))
        assert summary["wrong_sign"] == 0
        flagged[ephemeris] = summary["ambiguous"]
    assert flagged[True] < 0.2 * flagged[False]
