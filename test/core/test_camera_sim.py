"""The simulated polarization camera: determinism, truth, sky radiance, clouds, and the
Cramér–Rao bound of its blocks against Monte Carlo."""
from __future__ import annotations

import numpy as np
import pytest

from polsun_core import solvers
from polsun_core.camera import CameraConfig, CameraHead
from polsun_core.camera_sim import (
    GAUSSIAN_SHOT_NOISE_E,
    GROUND_RADIANCE,
    SUN_RADIANCE,
    SUN_RADIUS,
    CameraSimConfig,
    CameraSimulator,
    clear_sky_radiance,
    sky_step_for,
    sun_crlb,
)
from polsun_core.ephemeris import sun_direction_enu
from polsun_core.geometry import from_azimuth_elevation, quaternion_from_matrix, rotation_from_ypr
from polsun_core.head_sim import parse_utc_iso8601
from polsun_core.lens import Intrinsics
from polsun_core.sky import RayleighSky

SMALL = Intrinsics.ideal_fisheye(320, 256, 185.0)


def test_the_same_seed_gives_the_same_frames():
    first = CameraSimulator(CameraSimConfig(seed=3, cloud_count=4), SMALL)
    second = CameraSimulator(CameraSimConfig(seed=3, cloud_count=4), SMALL)
    other = CameraSimulator(CameraSimConfig(seed=4, cloud_count=4), SMALL)
    a, b, c = first.render(), second.render(), other.render()
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(first.render(1.0).image, second.render(1.0).image)
    assert np.any(a.image != c.image)
    assert np.any(a.noiseless != c.noiseless)  # other clouds
    assert a.image.dtype == np.uint16 and a.encoding == "mono16" and a.image.max() <= 4095


def test_the_truth():
    config = CameraSimConfig(sim_start_time="2018-06-21T02:00:00")
    frame = CameraSimulator(config, SMALL).render(30.0)
    time = parse_utc_iso8601("2018-06-21T02:00:00") + 30.0
    assert frame.time == time
    np.testing.assert_allclose(frame.sun_enu, sun_direction_enu(time, config.latitude_deg,
                                                                config.longitude_deg, config.altitude_m))
    # the default camera looks at the zenith, image +x east and image down north
    np.testing.assert_allclose(frame.rotation, np.eye(3))
    np.testing.assert_allclose(frame.sun_camera, frame.sun_enu)
    # a tilted camera sees the sun where its own rotation puts it
    looking = rotation_from_ypr(0.3, -0.2, 0.1)
    config = CameraSimConfig(attitude_xyzw=tuple(quaternion_from_matrix(looking)))
    tilted = CameraSimulator(config, SMALL).render()
    np.testing.assert_allclose(tilted.sun_camera, looking.T @ tilted.sun_enu, atol=1e-12)
    np.testing.assert_allclose(tilted.zenith_camera, looking.T @ [0.0, 0.0, 1.0], atol=1e-12)


def test_the_sun_is_where_the_lens_puts_it_and_saturates():
    simulator = CameraSimulator(CameraSimConfig(), SMALL)
    frame = simulator.render()
    u, v = np.rint(SMALL.project(frame.sun_camera)).astype(int)
    assert np.all(frame.noiseless[v - 1:v + 2, u - 1:u + 2] == simulator.config.top_code)
    assert np.median(frame.noiseless) < 0.5 * simulator.config.top_code


def test_clear_sky_radiance_is_brighter_near_the_sun_and_the_horizon():
    zenith = np.array([0.0, 0.0, 1.0])
    sun = from_azimuth_elevation(0.0, np.radians(40.0))
    assert clear_sky_radiance(sun, zenith, zenith) == pytest.approx(1.0)
    near_sun = from_azimuth_elevation(0.0, np.radians(45.0))
    away = from_azimuth_elevation(np.radians(180.0), np.radians(50.0))  # 90° from the sun
    horizon = from_azimuth_elevation(np.radians(180.0), np.radians(3.0))
    radiance = clear_sky_radiance(sun, np.stack([near_sun, away, horizon, sun, -zenith]), zenith)
    assert radiance[0] > 3.0 * radiance[1] and radiance[2] > radiance[1]
    assert radiance[3] == SUN_RADIANCE and radiance[4] == GROUND_RADIANCE


def test_nothing_reaches_the_sensor_beyond_the_field_stop():
    simulator = CameraSimulator(CameraSimConfig(field_of_view_deg=120.0, black_level_dn=50.0), SMALL)
    frame = simulator.render()
    v, u = np.mgrid[0:SMALL.height, 0:SMALL.width]
    off_axis = np.degrees(np.arccos(SMALL.rays(np.stack([u, v], axis=-1).astype(float))[..., 2]))
    assert np.all(frame.noiseless[off_axis > 60.5] == 50)
    assert np.all(frame.noiseless[off_axis < 59.5] > 100)


def test_clouds_are_weakly_polarized_patches():
    simulator = CameraSimulator(CameraSimConfig(cloud_count=3, cloud_radius_deg=12.0, seed=2), SMALL)
    frame = simulator.render()
    m = CameraHead(CameraConfig(block_size=4, saturation_dn=4095.0)).measure(frame.noiseless, frame.encoding,
                                                                            SMALL, noise=frame.noise)
    views = m.view @ frame.rotation.T
    inside = np.zeros(m.status.size, dtype=bool)
    for centre in simulator.cloud_centres:
        inside |= views @ centre > np.cos(np.radians(10.0))
    inside &= m.ok
    clear = m.ok & np.all(views @ simulator.cloud_centres.T < np.cos(np.radians(15.0)), axis=-1)
    assert inside.sum() > 20 and clear.sum() > 200
    low, high = simulator.config.cloud_degree_range
    assert np.all((m.degree[inside] > low - 0.005) & (m.degree[inside] < high + 0.005))
    assert np.median(m.degree[clear]) > 0.3


def test_the_blocks_reach_the_cramer_rao_bound():
    # Monte Carlo of the sun from the camera's blocks (maximum likelihood, the frame's own σ_φ):
    # its mean squared error is the bound's trace F⁻¹ (2 dof per frame). A dim exposure: at 320
    # pixels across a 185° fisheye a block is 6° wide, and the second-order difference between a
    # block's mean Stokes vector and its centre's, coherent over the sky, would show at high SNR.
    simulator = CameraSimulator(CameraSimConfig(field_of_view_deg=170.0, zenith_level=0.02, seed=8), SMALL)
    head = CameraHead(CameraConfig(block_size=4, saturation_dn=4095.0))
    errors, bounds = [], []
    for k in range(16):
        frame = simulator.render()
        m = head.measure(frame.image, frame.encoding, frame.intrinsics)
        ok = m.ok
        sun = solvers.solve("ml", m.a[ok], m.b[ok], m.phi[ok], 1.0 / m.phi_stddev[ok] ** 2)
        sun = sun * np.sign(sun @ frame.sun_camera)
        errors.append(np.arccos(min(1.0, float(sun @ frame.sun_camera))) ** 2)
        if k == 0:
            bounds.append(sun_crlb(frame, head, simulator.sky))
    ratio = np.mean(errors) / bounds[0]
    # χ²(32)/32 lies within [0.55, 1.55] 98 % of the time
    assert 0.55 < ratio < 1.55
    assert np.degrees(np.sqrt(bounds[0])) < 0.1


def test_the_bound_under_the_berry_model():
    simulator = CameraSimulator(CameraSimConfig(sky_model="berry", field_of_view_deg=170.0), SMALL)
    frame = simulator.render()
    head = CameraHead(CameraConfig(block_size=8, saturation_dn=4095.0))
    berry = sun_crlb(frame, head, simulator.sky)
    rayleigh = sun_crlb(frame, head, RayleighSky(simulator.config.max_degree_of_polarization))
    assert np.isfinite(berry) and 0.2 < berry / rayleigh < 5.0


def test_settings_are_checked_by_name():
    for change, name in (({"sim_start_time": "noon"}, "sim_start_time"), ({"sky_model": "mie"}, "sky_model"),
                         ({"attitude_xyzw": (0.0, 0.0, 0.0, 0.0)}, "attitude_xyzw"),
                         ({"field_of_view_deg": 0.0}, "field_of_view_deg"), ({"bit_depth": 17}, "bit_depth"),
                         ({"black_level_dn": 5000.0}, "black_level_dn"),
                         ({"gain_e_per_dn": 0.0}, "gain_e_per_dn"),
                         ({"zenith_level": 0.0}, "zenith_level"), ({"cloud_count": -1}, "cloud_count"),
                         ({"cloud_degree_range": (0.5, 0.1)}, "cloud_degree_range")):
        with pytest.raises(ValueError, match=rf"^{name}:"):
            CameraSimConfig(**change)
    assert CameraSimConfig(bit_depth=8).encoding == "mono8"


def test_the_interpolated_sky_is_the_pixel_by_pixel_sky():
    # the oracle: every pixel's own ray (sky_step=1) against the sky grid the simulator chooses
    pinhole = Intrinsics(640, 480, (520.0, 0.0, 322.0, 0.0, 518.0, 236.0, 0.0, 0.0, 1.0),
                         (-0.12, 0.03, 0.0004, -0.0003, 0.0), "plumb_bob")
    assert sky_step_for(pinhole) == 4 and sky_step_for(SMALL) == 1
    looking = rotation_from_ypr(np.radians(30.0), np.radians(-20.0), 0.0)
    for model in ("rayleigh", "berry"):
        config = CameraSimConfig(sky_model=model, bit_depth=16, zenith_level=0.5,
                                 attitude_xyzw=tuple(quaternion_from_matrix(looking)))
        exact, grid = CameraSimulator(config, pinhole, sky_step=1), CameraSimulator(config, pinhole)
        frame = exact.render()
        truth = exact._expected(frame.sun_enu, frame.sun_camera)
        interpolated = grid._expected(frame.sun_enu, frame.sun_camera)
        v, u = np.mgrid[0:pinhole.height, 0:pinhole.width]
        rays = pinhole.rays(np.stack([u, v], axis=-1).astype(float)) @ frame.rotation.T
        away = (np.degrees(np.arccos(np.clip(rays @ frame.sun_enu, -1.0, 1.0))) > 5.0) & (rays[..., 2] > 0.02)
        assert away.mean() > 0.5
        relative = np.abs(interpolated - truth)[away] / truth[away]
        assert relative.max() < 1e-3 and np.median(relative) < 1e-4, model
        # the sun's disc is pixel by pixel on either path
        np.testing.assert_array_equal(interpolated >= 0.9 * SUN_RADIANCE, truth >= 0.9 * SUN_RADIANCE)


def test_the_suns_disc_is_rendered_pixel_by_pixel_on_a_fine_camera():
    fine = Intrinsics.ideal_fisheye(1600, 1280, 185.0)
    simulator = CameraSimulator(CameraSimConfig(zenith_level=0.02), fine)
    assert simulator.sky_step > 1
    frame = simulator.render()
    u, v = np.rint(fine.project(frame.sun_camera)).astype(int)
    window = np.stack(np.meshgrid(np.arange(u - 10, u + 11), np.arange(v - 10, v + 11)), axis=-1)
    disc = fine.rays(window.astype(float)) @ frame.sun_camera > np.cos(SUN_RADIUS)
    assert disc.sum() >= 9
    np.testing.assert_array_equal(frame.noiseless[v - 10:v + 11, u - 10:u + 11] == simulator.config.top_code,
                                  disc)


@pytest.mark.parametrize("zenith_level", [0.0004, 0.4])
def test_the_pixel_noise_is_the_stated_noise(zenith_level):
    # a dim exposure (Poisson shot noise, under GAUSSIAN_SHOT_NOISE_E electrons) and a bright one
    # (its Gaussian): the variance of image − noiseless against slope·x + intercept
    config = CameraSimConfig(field_of_view_deg=150.0, zenith_level=zenith_level, bit_depth=16, seed=3)
    simulator = CameraSimulator(config, Intrinsics.ideal_fisheye(640, 512, 185.0))
    frame = simulator.render()
    electrons = frame.noiseless.astype(float) * config.gain_e_per_dn
    lit = (frame.noiseless > 0) & (frame.noiseless < 0.8 * config.top_code)  # not clipped
    assert (np.median(electrons[lit]) < GAUSSIAN_SHOT_NOISE_E) == (zenith_level < 0.001)
    residual = frame.image.astype(float) - frame.noiseless
    # 1/12 DN² of the noiseless image's own rounding
    expected = simulator.noise.variance(frame.noiseless.astype(float), 1.0) + 1.0 / 12.0
    z2 = residual[lit] ** 2 / expected[lit]
    assert z2.size > 100_000
    assert abs(z2.mean() - 1.0) < 0.02
