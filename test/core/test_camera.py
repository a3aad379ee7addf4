"""The camera head: raw mosaics → per-block measurements in polsun's sensor-frame convention,
checked against the sky models' E-vectors, the statuses, and polanalyser on a real mosaic."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from polsun_core import mosaic
from polsun_core.camera import BlockStatus, CameraConfig, CameraHead, block_centres
from polsun_core.camera_sim import CameraSimConfig, CameraSimulator
from polsun_core.geometry import quaternion_from_matrix, rotation_from_ypr, wrap_half_turn
from polsun_core.lens import Intrinsics
from polsun_core.sky import predicted_angles

DATA = Path(__file__).resolve().parents[1] / "data"
FISHEYE = Intrinsics.ideal_fisheye(640, 512, 185.0)


def _frame(intrinsics=FISHEYE, **settings):
    simulator = CameraSimulator(CameraSimConfig(**settings), intrinsics)
    return simulator, simulator.render()


def _head(simulator, **settings):
    return CameraHead(CameraConfig(saturation_dn=simulator.config.top_code,
                                   black_level_dn=simulator.config.black_level_dn, **settings))


def _normalized_residuals(simulator, frame, measurement):
    ok = measurement.ok
    phi, _ = predicted_angles(simulator.sky, frame.sun_camera, measurement.a[ok], measurement.b[ok],
                              frame.zenith_camera)
    return wrap_half_turn(measurement.phi[ok] - phi) / measurement.phi_stddev[ok]


def test_settings_are_checked_by_name():
    for change, name in (({"layout_deg": (0.0, 0.0, 90.0, 90.0)}, "layout_deg"),
                         ({"angle_direction": "left"}, "angle_direction"), ({"block_size": 0}, "block_size"),
                         ({"block_size": 300}, "block_size"), ({"black_level_dn": -1.0}, "black_level_dn"),
                         ({"saturation_dn": 0.0}, "saturation_dn"),
                         ({"min_intensity_snr": -1.0}, "min_intensity_snr"),
                         ({"inconsistency_significance": 0.0}, "inconsistency_significance"),
                         ({"gain_e_per_dn": 2.0}, "gain_e_per_dn"),
                         ({"gain_e_per_dn": 2.0, "read_noise_e": -1.0}, "read_noise_e"),
                         ({"mask": np.zeros(5)}, "mask")):
        with pytest.raises(ValueError, match=rf"^{name}:"):
            CameraConfig(**change)


def test_block_centres_are_the_centroids_of_their_pixels():
    b = 3
    centres = block_centres((40, 58), b)
    assert centres.shape == (40 // 6, 58 // 6, 2)
    for i in range(centres.shape[0]):
        for j in range(centres.shape[1]):
            v, u = np.mgrid[6 * i:6 * i + 6, 6 * j:6 * j + 6]
            np.testing.assert_allclose(centres[i, j], [u.mean(), v.mean()])


def test_a_rendered_clear_sky_comes_back_within_noise():
    simulator, frame = _frame(field_of_view_deg=170.0, seed=1)
    for block_size in (4, 8):
        measurement = _head(simulator, block_size=block_size).measure(frame.image, frame.encoding,
                                                                      frame.intrinsics)
        z = _normalized_residuals(simulator, frame, measurement)
        assert z.size > 500
        # the angle's first-order σ from the frame's own noise is honest
        assert abs(np.mean(z)) < 0.1 and 0.9 < np.sqrt(np.mean(z**2)) < 1.1 and np.abs(z).max() < 5.0


def test_single_scattering_e_vectors_are_perpendicular_to_the_sun():
    simulator, frame = _frame(field_of_view_deg=170.0, seed=2)
    m = _head(simulator, block_size=4).measure(frame.image, frame.encoding, frame.intrinsics)
    ok = m.ok
    u = -np.sin(m.phi[ok])[:, None] * m.a[ok] + np.cos(m.phi[ok])[:, None] * m.b[ok]
    np.testing.assert_allclose(np.sum(u * m.view[ok], axis=-1), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(m.a[ok], m.b[ok]), m.view[ok], atol=1e-12)
    # u·s = ρ sin(error) with ρ the sun's distance from the view axis: within its noise
    sun = frame.sun_camera
    rho = np.linalg.norm(np.cross(m.view[ok], sun), axis=-1)
    z = (u @ sun) / (rho * m.phi_stddev[ok])
    assert 0.9 < np.sqrt(np.mean(z**2)) < 1.1


def test_a_berry_sky_through_a_tilted_pinhole():
    pinhole = Intrinsics(640, 480, (520.0, 0.0, 322.0, 0.0, 518.0, 236.0, 0.0, 0.0, 1.0),
                         (-0.12, 0.03, 0.0004, -0.0003, 0.0), "plumb_bob")
    # optical axis 40° above the horizon towards the south-west, image right pointing up-ish
    looking = rotation_from_ypr(np.radians(-135.0), np.radians(-40.0), 0.0) @ np.array(
        [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    simulator, frame = _frame(pinhole, sky_model="berry", sim_start_time="2018-06-21T08:30:00", seed=4,
                              attitude_xyzw=tuple(quaternion_from_matrix(looking)))
    m = _head(simulator, block_size=8).measure(frame.image, frame.encoding, frame.intrinsics)
    z = _normalized_residuals(simulator, frame, m)
    assert z.size > 800
    assert abs(np.mean(z)) < 0.1 and 0.9 < np.sqrt(np.mean(z**2)) < 1.1


def test_statuses():
    # a black level, so that the unlit pixels are noise around it rather than clipped at zero
    simulator, frame = _frame(field_of_view_deg=170.0, black_level_dn=64.0, seed=5)
    mask = np.zeros((FISHEYE.height, FISHEYE.width), dtype=np.uint8)
    mask[300:360, 100:220] = 255  # a mast
    head = _head(simulator, block_size=8, mask=mask)
    m = head.measure(frame.image, frame.encoding, frame.intrinsics)
    counts = m.counts()
    assert sum(counts.values()) == m.status.size == 32 * 40
    centres = m.centres
    masked = (centres[:, 0] > 100 - 8) & (centres[:, 0] < 220 + 8) & (centres[:, 1] > 300 - 8) & (
        centres[:, 1] < 360 + 8)
    np.testing.assert_array_equal(m.status == BlockStatus.MASKED, masked)
    # the sun's glare saturates the blocks around its image
    sun_pixel = frame.intrinsics.project(frame.sun_camera)
    near_sun = np.linalg.norm(centres - sun_pixel, axis=-1) < 8
    assert np.all(m.status[near_sun] == BlockStatus.SATURATED)
    # no light beyond the field stop: dark; straddling it: inconsistent
    off_axis = np.degrees(np.arccos(m.view[:, 2]))
    assert np.all(m.status[off_axis > 90.0] == BlockStatus.DARK)
    edge = (off_axis > 84.0) & (off_axis < 86.0) & ~masked
    assert np.mean(m.status[edge] == BlockStatus.INCONSISTENT) > 0.5
    assert np.all(m.status[off_axis < 80.0][~masked[off_axis < 80.0] & ~near_sun[off_axis < 80.0]]
                  != BlockStatus.DARK)
    assert np.all(np.isnan(m.phi[~m.ok])) and np.all(np.isfinite(m.phi[m.ok]))


def test_pixels_clipped_at_zero_make_a_block_dark():
    # without a black level the unlit pixels are read noise clipped at 0: the blocks holding
    # any of them are dark, though their counts, biased up, would pass the S0 test
    simulator, frame = _frame(field_of_view_deg=170.0, seed=5)
    m = _head(simulator, block_size=8).measure(frame.image, frame.encoding, frame.intrinsics)
    off_axis = np.degrees(np.arccos(m.view[:, 2]))
    clipped = mosaic.block_range(frame.image, 8)[0].reshape(-1) == 0
    assert clipped[off_axis > 84.0].mean() > 0.9
    np.testing.assert_array_equal(m.status[clipped], BlockStatus.DARK)


def test_without_enough_sky_there_is_no_noise_and_no_measurement():
    simulator, frame = _frame(seed=6)
    mask = np.ones((FISHEYE.height, FISHEYE.width), dtype=np.uint8)
    mask[250:270, 300:330] = 0
    m = _head(simulator, block_size=2, mask=mask).measure(frame.image, frame.encoding, frame.intrinsics)
    assert m.noise is None and m.counts()["ok"] == 0 and m.counts()["no_noise"] > 0


def test_the_cameras_stated_noise_replaces_the_frames():
    simulator, frame = _frame(field_of_view_deg=170.0, seed=7)
    head = _head(simulator, block_size=4, gain_e_per_dn=simulator.config.gain_e_per_dn,
                 read_noise_e=simulator.config.read_noise_e)
    m = head.measure(frame.image, frame.encoding, frame.intrinsics)
    assert m.noise == simulator.noise
    z = _normalized_residuals(simulator, frame, m)
    assert 0.9 < np.sqrt(np.mean(z**2)) < 1.1
    # and the frame's own measure agrees with it where the sky is
    measured = _head(simulator, block_size=4).measure(frame.image, frame.encoding, frame.intrinsics).noise
    for level in (300.0, 1000.0, 3000.0):
        assert measured.variance(level, 1.0) == pytest.approx(simulator.noise.variance(level, 1.0), rel=0.06)


def test_rays_and_rows_are_computed_once_per_camera_info():
    head = CameraHead(CameraConfig(block_size=8))
    first = head.geometry(FISHEYE)
    again = Intrinsics(FISHEYE.width, FISHEYE.height, FISHEYE.k, FISHEYE.d, FISHEYE.distortion_model)
    assert head.geometry(again) is first
    for width in (320, 480, 800, 960):
        head.geometry(Intrinsics.ideal_fisheye(width, 512, 185.0))
    assert head.geometry(FISHEYE) is not first  # evicted, recomputed


def test_mismatched_inputs_are_named():
    simulator, frame = _frame(seed=8)
    head = _head(simulator)
    with pytest.raises(ValueError, match=r"^image: 640 x 512 does not match"):
        head.measure(frame.image, frame.encoding, Intrinsics.ideal_fisheye(320, 256, 185.0))
    with pytest.raises(ValueError, match=r"^mask: shape"):
        _head(simulator, mask=np.zeros((10, 10))).measure(frame.image, frame.encoding, frame.intrinsics)


def test_a_mirrored_readout_measures_the_mirrored_sky():
    # ReverseX: the image, and its calibration, are the mirror of the unflipped camera's; with
    # reverse_x the head sees the mirrored E-vectors, u' = diag(−1, 1, 1) u, at the mirrored block
    simulator, frame = _frame(field_of_view_deg=170.0, seed=9)
    straight = _head(simulator, block_size=8).measure(frame.image, frame.encoding, frame.intrinsics)
    k = list(frame.intrinsics.k)
    k[2] = frame.intrinsics.width - 1 - k[2]
    mirrored_intrinsics = Intrinsics(frame.intrinsics.width, frame.intrinsics.height, tuple(k), (),
                                     "equidistant")
    mirrored_image = np.ascontiguousarray(frame.image[:, ::-1])
    mirrored = _head(simulator, block_size=8, reverse_x=True).measure(mirrored_image, frame.encoding,
                                                                      mirrored_intrinsics)
    rows, columns = straight.grid_shape
    order = np.arange(rows * columns).reshape(rows, columns)[:, ::-1].reshape(-1)
    ok = straight.ok & mirrored.ok[order]
    assert ok.sum() > 500

    def e_vectors(m, index):
        return -np.sin(m.phi[index])[:, None] * m.a[index] + np.cos(m.phi[index])[:, None] * m.b[index]

    u = e_vectors(straight, np.nonzero(ok)[0]) * np.array([-1.0, 1.0, 1.0])
    u_mirrored = e_vectors(mirrored, order[ok])
    difference = np.degrees(np.arccos(np.clip(np.abs(np.sum(u * u_mirrored, axis=-1)), 0.0, 1.0)))
    assert np.median(difference) < 0.05  # rounding: the same pixels, summed in another order
    # without reverse_x the angles are mirrored the wrong way
    wrong = _head(simulator, block_size=8).measure(mirrored_image, frame.encoding, mirrored_intrinsics)
    assert np.median(np.degrees(np.abs(wrap_half_turn(wrong.phi[order[ok]] - mirrored.phi[order[ok]])))) > 5.0


def test_the_default_convention_is_polanalysers_on_a_real_mosaic():
    # a 64 x 64 crop of polanalyser's images/polarizer_IMX250MZR.png (MIT, see test/data/README.md)
    # and polanalyser 3.0.0's AoLP and DoLP of its superpixels (test/data/make_references.py)
    raw = np.load(DATA / "imx250mzr_polarizer_crop.npy")
    reference = np.load(DATA / "imx250mzr_polarizer_crop_polanalyser.npz")
    head = CameraHead(CameraConfig(block_size=1))
    images = head.measure(raw, "mono8", Intrinsics.ideal_pinhole(64, 64, 60.0), images=True).images
    polarized = reference["dolp"] > 1e-3  # where the angle is defined (3 superpixels are exactly 0)
    assert polarized.sum() > 1000 and np.median(reference["dolp"]) > 0.3
    np.testing.assert_allclose(images.dolp, reference["dolp"], atol=1e-6)
    difference = np.abs(wrap_half_turn(images.aolp.astype(np.float64) - reference["aolp"]))
    assert difference[polarized].max() < 1e-6
    # the 45° filter: a mirrored convention (clockwise) would read −45°
    mirrored = CameraHead(CameraConfig(block_size=1, angle_direction="clockwise")).measure(
        raw, "mono8", Intrinsics.ideal_pinhole(64, 64, 60.0), images=True).images
    assert np.median(np.abs(wrap_half_turn(mirrored.aolp[polarized] - reference["aolp"][polarized]))) > 1.0


def test_the_images_say_which_superpixels_are_valid():
    # the sun saturates, the unlit rim is clipped at 0, a mast is masked: against a loop over
    # the superpixels' own pixels
    simulator, frame = _frame(field_of_view_deg=170.0, seed=10)
    mask = np.zeros((FISHEYE.height, FISHEYE.width), dtype=np.uint8)
    mask[301:363, 101:223] = 1
    m = _head(simulator, block_size=4, mask=mask).measure(frame.image, frame.encoding, frame.intrinsics,
                                                          images=True)
    top = simulator.config.top_code
    expected = np.zeros(m.images.valid.shape, dtype=bool)
    for i in range(expected.shape[0]):
        for j in range(expected.shape[1]):
            pixels = frame.image[2 * i:2 * i + 2, 2 * j:2 * j + 2]
            expected[i, j] = (pixels.min() > 0 and pixels.max() < top
                              and not mask[2 * i:2 * i + 2, 2 * j:2 * j + 2].any())
    assert 0.3 < expected.mean() < 0.9 and not expected.all()
    np.testing.assert_array_equal(m.images.valid, expected)
    assert np.all(np.isfinite(m.images.dolp[m.images.valid]))


def test_a_black_frame_is_dark_and_a_white_one_saturated():
    # neither has the noise measured from it, but a pixel at 0 or at the top says enough
    head = CameraHead(CameraConfig(block_size=4, saturation_dn=4095.0))
    for value, status in ((0, BlockStatus.DARK), (4095, BlockStatus.SATURATED)):
        m = head.measure(np.full((FISHEYE.height, FISHEYE.width), value, np.uint16), "mono16", FISHEYE)
        assert m.noise is None
        np.testing.assert_array_equal(m.status[~np.isnan(m.view[:, 0])], status)
