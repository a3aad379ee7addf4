"""Field calibration fit: drawn errors recovered within their σ, undetermined parameters held,
under the sky the estimator assumes (Rayleigh, or Berry with δ fitted)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.stats import chi2

from polsun_core import calibration as cal
from polsun_core import calibration_fit as cf
from polsun_core.head import ChannelStatus, HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator

HEAD = HeadGeometry.from_degrees(range(6), [0, 0, 72, 144, 216, 288], [90, 60, 60, 60, 60, 60], 45.0)
SITE = cf.Site(34.144722, 108.546667, 400.0)
SIGMA_U = 0.002
# the calibration benchmark's head: polarizer 1°, α 0.5°, gains 2 %, offsets 5 mV, mounts 0.5° (and roll 0.5°)
DRAWN = HeadSimConfig(
    sim_start_time="2015-07-07T01:00:00Z", rate_hz=5.0, turntable_step_deg=30.0,
    turntable_dwell_s=5.0, turntable_max_deg=330.0, voltage_noise_stddev=SIGMA_U,
    mount_error_stddev_deg=0.5, roll_error_stddev_deg=0.5, polarizer_offset_stddev_deg=1.0,
    unit_angle_error_stddev_deg=0.5, gain_error_stddev=0.02, offset_error_stddev_v=0.005,
    cloud_probability=0.1, latitude_deg=SITE.latitude_deg, longitude_deg=SITE.longitude_deg,
    altitude_m=SITE.altitude_m, seed=2)
# the prior is what the drawings promise, i.e. the stddevs the errors were drawn with
PRIOR = cf.Prior.default(6, mount_azimuth=math.radians(0.5), mount_elevation=math.radians(0.5),
                         roll=math.radians(0.5), polarizer_offset=math.radians(1.0),
                         unit_angle=math.radians(0.5), gain_u1=0.02, gain_u2=0.02, offset_u1=0.005,
                         offset_u2=0.005)


def _record(config: HeadSimConfig, seconds: float) -> tuple[HeadSimulator, cf.FieldData, np.ndarray]:
    sim = HeadSimulator(config, HEAD)
    b = sim.simulate_batch(int(seconds * config.rate_hz))
    return sim, cf.FieldData(b.time, b.rotation, b.u1, b.u2, b.status == ChannelStatus.OK), b.clouded


@pytest.fixture(scope="module")
def turntable():
    return _record(DRAWN, 120.0)


@pytest.fixture(scope="module")
def turntable_fit(turntable):
    sim, data, clouded = turntable
    return sim, cf.fit_field(HEAD, data, SITE, SIGMA_U, PRIOR), clouded


def effective(errors: cal.SensorErrors) -> cal.SensorErrors:
    """The truth as the fit can know it: a roll, and a zenith sensor's azimuth (which is a roll),
    absorbed into both polarizer angles (test_calibration proves the equivalences)."""
    turn = errors.roll + np.where(np.isclose(HEAD.mount_elevation, np.pi / 2), errors.mount_azimuth, 0.0)
    zenith = np.isclose(HEAD.mount_elevation, np.pi / 2)
    return dataclasses.replace(errors, roll=np.zeros(6), polarizer_offset=errors.polarizer_offset - turn,
                               unit_angle=errors.unit_angle - turn,
                               mount_azimuth=np.where(zenith, 0.0, errors.mount_azimuth))


def _parameter_nees(result: cf.FitResult, truth: np.ndarray, without: tuple[str, ...] = ()
                    ) -> tuple[float, int, np.ndarray]:
    """NEES of the fitted parameters against the truth (absorbed and `without` left out), their
    count and standardized errors."""
    absorbed = [result.names.index(h.name) for h in result.held if h.absorbed]
    keep = np.setdiff1d(np.arange(truth.size), absorbed + [result.names.index(n) for n in without])
    error = (result.vector - truth)[keep]
    nees = float(error @ np.linalg.solve(result.covariance[np.ix_(keep, keep)], error))
    return nees, keep.size, error / result.stddev[keep]


def test_turntable_recovers_drawn_errors_within_their_sigma(turntable_fit):
    sim, result, _ = turntable_fit
    truth = np.append(effective(sim.errors).as_matrix().ravel(), 0.6)
    assert sum(h.absorbed for h in result.held) == 7
    nees, p, z = _parameter_nees(result, truth)
    assert np.sum(np.abs(z) > 3.0) <= 1, z
    assert chi2.ppf(0.001, p) < nees < chi2.ppf(0.999, p), nees
    assert result.sky_model == "rayleigh" and math.isnan(result.neutral_point_distance)
    # the data, not the prior, determine the mounts, gains and offsets: far below the prior's σ
    sd = result.stddev[:-1].reshape(6, len(cal.KINDS))
    prior_sd = PRIOR.stddev
    for kind in ("mount_elevation", "gain_u1", "gain_u2", "offset_u1", "offset_u2"):
        j = cal.KINDS.index(kind)
        assert np.all(sd[:, j] < 0.2 * prior_sd[:, j]), kind
    assert abs(result.rms_after_v - SIGMA_U) < 0.1 * SIGMA_U
    assert result.rms_before_v > 2 * result.rms_after_v
    assert 0.9 < result.chi2_per_dof < 1.1


def test_roll_and_zenith_azimuth_are_reported_and_held(turntable_fit):
    _, result, _ = turntable_fit
    held = {h.name: h.reason for h in result.held}
    assert set(held) == {*(f"roll[{i}]" for i in range(6)), "mount_azimuth[0]"}
    assert "exactly like" in held["roll[3]"] and "polarizer_offset[3]" in held["roll[3]"]
    assert "unit_angle[0]" in held["mount_azimuth[0]"]
    for name in held:
        assert result.vector[result.names.index(name)] == 0.0  # the prior, untouched
        assert result.stddev[result.names.index(name)] == 0.0  # absorbed: no σ of its own
    # the polarizer angles are then the effective ones, known to far better than their prior
    j = result.names.index("polarizer_offset[3]")
    assert result.stddev[j] < 0.1 * math.radians(1.0)


def test_clouded_samples_are_rejected_not_fitted(turntable_fit):
    _, result, clouded = turntable_fit
    assert result.samples_rejected >= 0.9 * clouded.sum()
    assert result.samples_rejected <= clouded.sum() + 0.01 * clouded.size
    assert result.samples_used + result.samples_rejected == clouded.size


def test_static_head_holds_what_it_cannot_see():
    static = dataclasses.replace(DRAWN, turntable_step_deg=0.0, cloud_probability=0.0, seed=4)
    _, data, _ = _record(static, 60.0)
    result = cf.fit_field(HEAD, data, SITE, SIGMA_U, PRIOR)
    held = {h.name for h in result.held}
    for i in range(6):
        for kind in ("mount_azimuth", "mount_elevation", "polarizer_offset", "unit_angle", "roll"):
            assert f"{kind}[{i}]" in held, (kind, i)
    for h in result.held:
        assert ("held at its prior" in h.reason) != h.absorbed and "moves the voltages" in h.reason
        assert result.vector[result.names.index(h.name)] == 0.0
    # what stays free still explains this one orientation
    assert abs(result.rms_after_v - SIGMA_U) < 0.15 * SIGMA_U


def test_fixed_polarizer_angles_make_the_roll_measurable():
    sim, data, _ = _record(dataclasses.replace(DRAWN, seed=5), 120.0)
    truth = sim.errors
    # the lab measured both pairs' angles: fixed at the truth
    mean = dataclasses.replace(cal.SensorErrors.zeros(6), polarizer_offset=truth.polarizer_offset,
                               unit_angle=truth.unit_angle)
    stddev = PRIOR.stddev.copy()
    for kind in ("polarizer_offset", "unit_angle"):
        stddev[:, cal.KINDS.index(kind)] = 0.0
    result = cf.fit_field(HEAD, data, SITE, SIGMA_U, cf.Prior(mean, stddev))
    assert {h.name for h in result.held} == {"roll[0]"}  # the zenith sensor: its azimuth is its roll
    assert len(result.fixed) == 12
    roll = result.errors.roll[1:]
    sd = result.stddev[[result.names.index(f"roll[{i}]") for i in range(1, 6)]]
    assert np.all(np.abs(roll - truth.roll[1:]) < 3.5 * sd)
    assert np.all(sd < math.radians(0.1))


@pytest.mark.parametrize("sky", [cf.FieldSky(), cf.FieldSky("berry")], ids=["rayleigh", "berry"])
def test_jacobian_sparsity_covers_the_numeric_jacobian(sky):
    _, data, _ = _record(dataclasses.replace(DRAWN, cloud_probability=0.0, sky_model=sky.sky_model), 12.0)
    light = cf.SkyLight(HEAD, cf.sun_at(data.time, SITE), data.rotation, sky)
    model = cf._Model(HEAD, light, data.u1, data.u2, data.usable, np.asarray(SIGMA_U))
    nuisance = len(sky.names)
    x = np.concatenate([np.random.default_rng(0).normal(0, 0.01, 6 * len(cal.KINDS)), [0.6],
                        np.radians([15.0] * nuisance)])
    jac = cf._jacobian(model.residuals, x, np.full(x.size, 1e-6))
    pattern = cf._sparsity(HEAD, model, np.ones(model.measured.size, dtype=bool), nuisance).toarray() > 0
    samples = model.measured.size
    # rounding in the differences is ~1e-10 of a column's scale; a real dependence is not
    nonzero = np.abs(jac) > 1e-6 * np.max(np.abs(jac), axis=0)
    assert not np.any(nonzero & ~pattern[:samples])
    assert np.mean(nonzero[pattern[:samples]]) > 0.95  # and is not just everything
    # δ is dense: every sample, and its prior's own row
    assert np.all(nonzero[:, 6 * len(cal.KINDS) + 1:])
    np.testing.assert_array_equal(pattern[samples:], np.eye(x.size, dtype=bool)[x.size - nuisance:])


BERRY_DELTA_DEG = 15.0
BERRY = dataclasses.replace(DRAWN, sky_model="berry", max_degree_of_polarization=0.6,
                            neutral_point_distance_deg=BERRY_DELTA_DEG, seed=3)


@pytest.fixture(scope="module")
def berry_turntable():
    return _record(BERRY, 120.0)


def test_berry_sky_fit_recovers_drawn_errors_and_delta_within_their_sigma(berry_turntable):
    sim, data, _ = berry_turntable
    result = cf.fit_field(HEAD, data, SITE, SIGMA_U, PRIOR, sky=cf.FieldSky("berry", 20.0))
    assert result.sky_model == "berry" and result.names[-1] == cf.NEUTRAL_POINT_DISTANCE
    truth = np.concatenate([effective(sim.errors).as_matrix().ravel(), [0.6], np.radians([BERRY_DELTA_DEG])])
    nees, p, z = _parameter_nees(result, truth)
    assert np.sum(np.abs(z) > 3.0) <= 1, z
    assert chi2.ppf(0.001, p) < nees < chi2.ppf(0.999, p), nees
    # δ from the data, not its prior (20° ± 5°): within 3σ of the sky's, σ far below 5°
    sd = result.stddev_of(cf.NEUTRAL_POINT_DISTANCE)
    assert abs(result.neutral_point_distance - math.radians(BERRY_DELTA_DEG)) < 3.0 * sd
    assert math.degrees(sd) < 0.5
    assert 0.9 < result.chi2_per_dof < 1.1
    assert "sky berry" in cf.summary(result)[2] and "neutral points" in cf.summary(result)[2]
    # the file's covariance is the head's block of the joint one
    head = HEAD.size * len(cal.KINDS)
    np.testing.assert_array_equal(result.head_covariance, result.covariance[:head, :head])


def test_rayleigh_fit_of_a_berry_sky_is_biased(berry_turntable):
    """The converse: single scattering fitted to Berry's sky puts the sky into the head."""
    sim, data, _ = berry_turntable
    result = cf.fit_field(HEAD, data, SITE, SIGMA_U, PRIOR)
    truth = np.append(effective(sim.errors).as_matrix().ravel(), 0.6)
    # without the d scale, which there also absorbs Berry's lower peak degree
    nees, p, _ = _parameter_nees(result, truth, without=(cf.DOP_SCALE,))
    assert nees > 10 * chi2.ppf(0.999, p)
    assert result.chi2_per_dof > 1.2


def test_berry_fit_of_a_rayleigh_sky_is_the_rayleigh_fit(turntable, turntable_fit):
    sim, data, _ = turntable
    _, rayleigh, _ = turntable_fit
    sd = np.where(rayleigh.stddev > 0.0, rayleigh.stddev, 1.0)
    # δ held at 0 (a prior of 1e-6°): Berry's pattern is single scattering's, the fit is too
    pinned = cf.fit_field(HEAD, data, SITE, SIGMA_U, PRIOR, sky=cf.FieldSky("berry", 0.0, 1e-6))
    assert {h.name for h in pinned.held} == {h.name for h in rayleigh.held}
    # to the solver's tolerance, a hundredth of each σ (the gains' common direction is flat)
    np.testing.assert_allclose((pinned.vector[:-1] - rayleigh.vector) / sd, 0.0, atol=1e-2)
    np.testing.assert_allclose(pinned.covariance[:-1, :-1] / np.outer(sd, sd),
                               rayleigh.covariance / np.outer(sd, sd), atol=1e-2)
    # δ free from the estimator's default 20° ± 5°: it goes to a few degrees, where the sky
    # changes as δ² (below the data's reach), and the head is as honest as the Rayleigh fit's
    steps: list[str] = []
    free = cf.fit_field(HEAD, data, SITE, SIGMA_U, PRIOR, progress=steps.append,
                        sky=cf.FieldSky("berry", 20.0))
    # every solve converged on its tolerance, δ pulled towards 0 against its prior
    solves = [s for s in steps if "evaluations" in s]
    assert solves and all("termination condition is satisfied" in s for s in solves), solves
    assert math.degrees(free.neutral_point_distance) < 5.0
    assert {h.name for h in free.held} == {h.name for h in rayleigh.held}
    truth = np.concatenate([effective(sim.errors).as_matrix().ravel(), [0.6]])
    nees, p, _ = _parameter_nees(free, np.append(truth, 0.0), without=(cf.NEUTRAL_POINT_DISTANCE,))
    assert chi2.ppf(0.001, p) < nees < chi2.ppf(0.999, p), nees
    assert free.chi2_per_dof == pytest.approx(rayleigh.chi2_per_dof, abs=0.01)


def test_berry_light_is_even_in_delta_and_rayleigh_at_zero(turntable):
    """What the fit's differences at δ = 0 rely on: BerrySky at δ = 0 is single scattering,
    and away from it changes as δ² (its neutral points swap with the sign of δ)."""
    _, data, _ = turntable
    sun = cf.sun_at(data.time[:200], SITE)
    errors = cal.SensorErrors.zeros(6)
    rayleigh = cf.SkyLight(HEAD, sun, data.rotation[:200])(errors)
    berry = cf.SkyLight(HEAD, sun, data.rotation[:200], cf.FieldSky("berry"))
    phi0, d0 = berry(errors, np.zeros(1))
    np.testing.assert_allclose(phi0, rayleigh[0], atol=1e-12)
    np.testing.assert_allclose(d0, rayleigh[1], atol=1e-12)
    change = [np.max(np.abs(berry(errors, np.radians([h]))[0] - phi0)) for h in (0.5, 1.0)]
    assert change[1] / change[0] == pytest.approx(4.0, rel=0.05)


def test_field_sky_is_the_estimators_and_refuses_bad_settings():
    assert cf.FieldSky.of_estimator("", 20.0) == cf.FieldSky("rayleigh", 20.0)
    assert cf.FieldSky.of_estimator("berry", 17.0).names == (cf.NEUTRAL_POINT_DISTANCE,)
    assert cf.FieldSky().names == ()
    with pytest.raises(ValueError, match=r"^fit_sky_model: "):
        cf.FieldSky.of_estimator("mie", 20.0)
    with pytest.raises(ValueError, match=r"^sky_model: "):
        cf.FieldSky("mie")
    with pytest.raises(ValueError, match=r"^neutral_point_distance_deg: "):
        cf.FieldSky("berry", 60.0)
    with pytest.raises(ValueError, match=r"^neutral_point_distance_stddev_deg: "):
        cf.FieldSky("berry", 20.0, 0.0)


def test_sun_interpolation_matches_the_ephemeris():
    from polsun_core.ephemeris import sun_direction_enu

    t = 1436230800.0 + np.sort(np.random.default_rng(1).uniform(0, 600, 50))
    exact = sun_direction_enu(t, SITE.latitude_deg, SITE.longitude_deg, SITE.altitude_m)
    assert np.max(np.linalg.norm(exact - cf.sun_at(t, SITE), axis=1)) < 1e-8


def test_bad_input_is_refused_with_its_name():
    _, data, _ = _record(DRAWN, 4.0)
    with pytest.raises(ValueError, match="voltages: 6 sensors, the head has 3"):
        cf.fit_field(HeadGeometry.from_degrees([0, 1, 2], [0, 0, 90], [90, 60, 60]), data, SITE, SIGMA_U)
    with pytest.raises(ValueError, match="rotation"):
        cf.FieldData(data.time, data.rotation[:-1], data.u1, data.u2, data.usable)
    with pytest.raises(ValueError, match="prior: unknown kinds"):
        cf.Prior.default(6, tilt=0.1)


def test_lab_sweep_gives_polarizer_angles_to_five_hundredths_of_a_degree():
    """One 360° turn of a reference polarizer (d 0.98) over every sensor, 720 samples."""
    rng = np.random.default_rng(21)
    truth = cal.draw_errors(rng, 6, polarizer_offset_stddev=math.radians(1.0), roll_stddev=math.radians(0.5),
                            unit_angle_stddev=math.radians(0.5), gain_stddev=0.02, offset_stddev=0.005)
    stage = np.linspace(0.0, 2 * np.pi, 720, endpoint=False)
    phi = np.repeat(stage[:, None], 6, axis=1) + truth.roll  # the stage turns in the housing
    u1, u2 = cal.forward(phi, np.full(phi.shape, 0.98), HEAD, truth)
    u1 = u1 + rng.normal(0, SIGMA_U, u1.shape)
    u2 = u2 + rng.normal(0, SIGMA_U, u2.shape)
    result = cf.fit_lab(HEAD, stage, u1, u2, np.ones(u1.shape, dtype=bool), SIGMA_U, PRIOR)
    held = {h.name: h for h in result.held}
    for i in range(6):
        for kind in ("mount_azimuth", "mount_elevation", "roll"):
            assert "out of these data's reach" in held[f"{kind}[{i}]"].reason
    assert len(held) == 18
    for kind in ("polarizer_offset", "unit_angle"):
        got = getattr(result.errors, kind)
        want = getattr(truth, kind)
        sd = result.stddev[[result.names.index(f"{kind}[{i}]") for i in range(6)]]
        assert np.all(np.abs(np.degrees(got - want)) <= 0.05), kind
        assert np.all(np.abs(got - want) < 3.5 * sd) and np.all(np.degrees(sd) < 0.05), kind
    np.testing.assert_allclose(result.errors.gain, truth.gain, atol=5e-3)
    np.testing.assert_allclose(result.errors.offset, truth.offset, atol=5e-4)
    assert result.dop_scale == pytest.approx(0.98, abs=5e-3)

