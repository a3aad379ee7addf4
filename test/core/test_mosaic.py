"""The polarizer mosaic: encodings, layouts and flips, superpixels and blocks, Stokes, the
variances of φ and d, and the noise measured from the frame."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from polsun_core import mosaic
from polsun_core.mosaic import MosaicLayout, NoiseModel

LAYOUTS = {
    "sony": MosaicLayout(),
    "reverse_x": MosaicLayout().flipped(True, False),
    "reverse_y": MosaicLayout().flipped(False, True),
    "reverse_xy": MosaicLayout().flipped(True, True),
    "clockwise_rotated": MosaicLayout((0.0, 45.0, 135.0, 90.0), "clockwise", 7.5),
    "three_angles": MosaicLayout((0.0, 60.0, 120.0, 0.0), "counter_clockwise", -20.0),
}


def _axial(a, b):
    """|a − b| for axial angles (period π), in radians."""
    return np.abs(np.mod(a - b + 0.5 * np.pi, np.pi) - 0.5 * np.pi)


def _axes(layout):
    """Polarizer axes counter-clockwise on the displayed image, from the layout's definition."""
    sense = 1.0 if layout.direction == "counter_clockwise" else -1.0
    return sense * np.radians(np.asarray(layout.angles_deg) + layout.grid_angle_deg)


def _loop_planes(raw):
    """The reference: every superpixel's four pixels, one at a time."""
    height, width = raw.shape
    out = np.zeros((4, height // 2, width // 2))
    for i in range(height // 2):
        for j in range(width // 2):
            for p in (0, 1):
                for q in (0, 1):
                    out[2 * p + q, i, j] = raw[2 * i + p, 2 * j + q]
    return out


@pytest.mark.parametrize("encoding", sorted(mosaic.ENCODINGS))
def test_superpixels_of_every_encoding_against_a_loop(encoding):
    rng = np.random.default_rng(len(encoding))
    dtype = mosaic.ENCODINGS[encoding]
    top = np.iinfo(dtype).max
    image = rng.integers(0, top, size=(24, 38), endpoint=True).astype(dtype)
    # as the message carries it: rows padded to a step, 16-bit both ways round
    for bigendian in (False, True):
        stored = image.astype(np.dtype(dtype).newbyteorder(">" if bigendian else "<"))
        step = image.shape[1] * image.itemsize + 6
        padded = np.zeros((image.shape[0], step), dtype=np.uint8)
        padded[:, :image.shape[1] * image.itemsize] = stored.view(np.uint8).reshape(image.shape[0], -1)
        raw = mosaic.image_array(padded.tobytes(), encoding, image.shape[0], image.shape[1], step, bigendian)
        np.testing.assert_array_equal(raw, image)
        planes = mosaic.superpixel_planes(mosaic.raw_mosaic(raw, encoding))
        assert planes.dtype == np.float32
        np.testing.assert_array_equal(planes, _loop_planes(image))
    assert mosaic.top_code(encoding) == top


def test_bad_images_are_named():
    with pytest.raises(ValueError, match=r"^image: .*even width and height.*39 x 24"):
        mosaic.raw_mosaic(np.zeros((24, 39), np.uint16), "mono16")
    with pytest.raises(ValueError, match=r"^image: mono8 needs a 2-D uint8"):
        mosaic.raw_mosaic(np.zeros((24, 38), np.uint16), "mono8")
    with pytest.raises(ValueError, match=r"^encoding:"):
        mosaic.raw_mosaic(np.zeros((24, 38), np.uint8), "rgb8")
    with pytest.raises(ValueError, match=r"^image: 100 bytes"):
        mosaic.image_array(bytes(100), "mono8", 10, 12, 12)


def test_layouts_are_checked_by_name():
    with pytest.raises(ValueError, match=r"^layout_deg: needs three different"):
        MosaicLayout((0.0, 90.0, 180.0, 270.0))
    with pytest.raises(ValueError, match=r"^layout_deg:"):
        MosaicLayout((0.0, 45.0, 90.0))
    with pytest.raises(ValueError, match=r"^angle_direction:"):
        MosaicLayout(direction="anticlockwise")
    with pytest.raises(ValueError, match=r"^grid_angle_deg:"):
        MosaicLayout(grid_angle_deg=math.nan)


def test_the_default_is_sonys_unit_and_its_stokes():
    layout = MosaicLayout()
    assert layout.angles_deg == (90.0, 45.0, 135.0, 0.0) and layout.direction == "counter_clockwise"
    # positions (0,0) (0,1) (1,0) (1,1) hold I90, I45, I135, I0
    np.testing.assert_allclose(layout.stokes_matrix, [[0.5, 0.5, 0.5, 0.5], [-1.0, 0.0, 0.0, 1.0],
                                                      [0.0, 1.0, -1.0, 0.0]], atol=1e-12)
    # the redundancy ½(I0 + I90 − I45 − I135): the 2x2 checkerboard
    np.testing.assert_allclose(np.abs(layout.redundancy), 0.5, atol=1e-12)
    np.testing.assert_allclose(layout.redundancy * layout.redundancy[0], [0.25, -0.25, -0.25, 0.25],
                               atol=1e-12)


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_redundancy_is_blind_to_light(name):
    layout = LAYOUTS[name]
    design = 0.5 * np.stack([np.ones(4), np.cos(2 * _axes(layout)), np.sin(2 * _axes(layout))], axis=-1)
    np.testing.assert_allclose(layout.redundancy @ design, 0.0, atol=1e-12)
    assert np.linalg.norm(layout.redundancy) == pytest.approx(1.0)


def test_flips_move_the_polarizers_and_reverse_the_direction():
    sony = MosaicLayout()
    expected = {(True, False): ((45.0, 90.0, 0.0, 135.0), "clockwise"),
                (False, True): ((135.0, 0.0, 90.0, 45.0), "clockwise"),
                (True, True): ((0.0, 135.0, 45.0, 90.0), "counter_clockwise"),
                (False, False): ((90.0, 45.0, 135.0, 0.0), "counter_clockwise")}
    for flips, (angles, direction) in expected.items():
        flipped = sony.flipped(*flips)
        assert (flipped.angles_deg, flipped.direction) == (angles, direction)
        assert flipped.flipped(*flips) == sony


def _scene(height, width, layout, seed=0):
    """A raw mosaic of a smooth polarized scene drawn on the displayed image: every pixel's
    intensity I = S0/2 (1 + d cos 2(ψ − β)) at its own position, ψ counter-clockwise on screen."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:height, 0:width].astype(float)
    psi = 0.9 * np.sin(u / 23.0 + 0.3) + 0.7 * np.cos(v / 17.0) + rng.uniform(-np.pi, np.pi)
    degree = 0.3 + 0.25 * np.sin(u / 31.0) * np.cos(v / 29.0)
    s0 = 1500.0 + 600.0 * np.cos(u / 40.0 + v / 50.0)
    beta = np.tile(_axes(layout).reshape(2, 2), (height // 2, width // 2))
    return np.rint(0.5 * s0 * (1.0 + degree * np.cos(2.0 * (psi - beta)))).astype(np.uint16)


def test_a_mirrored_readout_with_the_flipped_layout_sees_the_mirrored_sky():
    sony = MosaicLayout()
    raw = _scene(64, 96, sony)
    aolp = mosaic.polarization_images(mosaic.superpixel_planes(raw), sony).aolp
    # a mirror image turns every angle into its negative; a half turn keeps it (axial)
    for flips, axes, sign in (((True, False), (1,), -1.0), ((False, True), (0,), -1.0),
                              ((True, True), (0, 1), 1.0)):
        flipped_raw = np.ascontiguousarray(np.flip(raw, axis=axes))
        seen = mosaic.polarization_images(mosaic.superpixel_planes(flipped_raw), sony.flipped(*flips)).aolp
        assert _axial(seen, sign * np.flip(aolp, axis=axes)).max() < 1e-5
        # ignoring the flip would be wrong by far more than rounding
        wrong = mosaic.polarization_images(mosaic.superpixel_planes(flipped_raw), sony).aolp
        assert np.median(_axial(wrong, sign * np.flip(aolp, axis=axes))) > 0.1


def _fit(intensity, axes):
    """The oracle: I = ½ S0 (1 + d cos 2(β − ψ)) fitted per superpixel by nonlinear least squares."""
    def residual(x):
        s0, d, psi = x
        return 0.5 * s0 * (1.0 + d * np.cos(2.0 * (axes - psi))) - intensity
    best = None
    for start in np.linspace(-1.2, 1.5, 4):  # a few starts: ψ's residual is periodic
        fit = least_squares(residual, [2.0 * intensity.mean(), 0.3, start], method="lm", xtol=1e-15,
                            ftol=1e-15)
        if best is None or fit.cost < best.cost:
            best = fit
    s0, d, psi = best.x
    if d < 0.0:
        d, psi = -d, psi + 0.5 * np.pi
    return s0, d, psi


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_angle_and_degree_against_a_least_squares_fit(name):
    layout = LAYOUTS[name]
    raw = _scene(16, 24, layout, seed=3)
    planes = mosaic.superpixel_planes(raw)
    images = mosaic.polarization_images(planes, layout, black_level=0.0)
    blocks = mosaic.block_polarization(mosaic.block_sums(planes, 1).plain.reshape(4, -1), 1, layout,
                                       NoiseModel(0.4, 1.0))
    loop = _loop_planes(raw)
    for i in range(loop.shape[1]):
        for j in range(loop.shape[2]):
            s0, d, psi = _fit(loop[:, i, j], _axes(layout))
            k = i * loop.shape[2] + j
            assert _axial(images.aolp[i, j], psi) < 2e-6 and _axial(blocks.aolp[k], psi) < 1e-8
            assert images.dolp[i, j] == pytest.approx(d, abs=1e-6)
            assert images.intensity[i, j] == pytest.approx(s0, rel=1e-6)
            assert blocks.dolp[k] == pytest.approx(d, abs=1e-8)
            assert blocks.intensity[k] == pytest.approx(s0, rel=1e-8)


def _loop_blocks(raw, block_size):
    """Per block and channel: sums, min/max raw, and a plane fitted to the channel's samples at
    their own pixel positions, evaluated at the block centre (numpy's lstsq, one at a time)."""
    planes = _loop_planes(raw)
    b = block_size
    rows, columns = planes.shape[1] // b, planes.shape[2] // b
    plain, centre, residual = (np.zeros((4, rows, columns)) for _ in range(3))
    low, high = np.zeros((rows, columns)), np.zeros((rows, columns))
    for i in range(rows):
        for j in range(columns):
            tile = raw[2 * b * i:2 * b * (i + 1), 2 * b * j:2 * b * (j + 1)]
            low[i, j], high[i, j] = tile.min(), tile.max()
            centre_u, centre_v = 2 * b * j + b - 0.5, 2 * b * i + b - 0.5
            for k in range(4):
                p, q = divmod(k, 2)
                samples = planes[k, b * i:b * (i + 1), b * j:b * (j + 1)]
                plain[k, i, j] = samples.sum()
                v, u = np.mgrid[0:b, 0:b]
                u, v = 2 * (b * j + u) + q, 2 * (b * i + v) + p  # the samples' pixels
                if b == 1:  # no plane through one sample
                    centre[k, i, j] = samples.sum()
                    continue
                design = np.stack([np.ones(b * b), (u - centre_u).ravel(), (v - centre_v).ravel()], -1)
                coefficients, ssr, *_ = np.linalg.lstsq(design, samples.ravel(), rcond=None)
                centre[k, i, j] = b * b * coefficients[0]
                residual[k, i, j] = ssr[0] if ssr.size else 0.0
    return plain, centre, residual, low, high


@pytest.mark.parametrize("block_size", [1, 2, 3, 4])
def test_blocks_against_a_loop(block_size):
    rng = np.random.default_rng(block_size)
    # 44 x 54: the partial blocks at the right and bottom edges are dropped
    raw = rng.integers(0, 4096, size=(44, 54)).astype(np.uint16)
    plain, centre, residual, low, high = _loop_blocks(raw, block_size)
    planes = mosaic.superpixel_planes(raw)
    sums = mosaic.block_sums(planes, block_size)
    assert mosaic.block_grid(raw.shape, block_size) == plain.shape[1:]
    np.testing.assert_array_equal(sums.plain, plain)  # exact: integers all the way
    np.testing.assert_allclose(sums.centre, centre, rtol=1e-6)
    np.testing.assert_allclose(sums.plane_residual, residual, rtol=1e-4, atol=1e-3 * residual.mean())
    block_low, block_high = mosaic.block_range(raw, block_size)
    np.testing.assert_array_equal(block_low, low)
    np.testing.assert_array_equal(block_high, high)
    redundancy = mosaic.redundancy(planes, MosaicLayout())
    loop_total = np.array([[redundancy[block_size * i:block_size * (i + 1),
                                      block_size * j:block_size * (j + 1)].sum()
                            for j in range(plain.shape[2])] for i in range(plain.shape[1])])
    np.testing.assert_allclose(mosaic.block_total(redundancy, block_size), loop_total, rtol=1e-6)


def _polarized_sums(s0, degree, psi, layout, count):
    """Expected channel sums of `count` pixels each."""
    return count * 0.5 * s0 * (1.0 + degree * np.cos(2.0 * (psi - layout.axes)))


@pytest.mark.parametrize(("name", "degree", "psi"), [("sony", 0.4, 0.3), ("sony", 0.08, -1.2),
                                                     ("clockwise_rotated", 0.25, 1.0),
                                                     ("three_angles", 0.5, -0.4)])
def test_first_order_variances_against_monte_carlo(name, degree, psi):
    layout = LAYOUTS[name]
    noise = NoiseModel(0.4, 2.0)
    count = 16
    mean = _polarized_sums(800.0, degree, psi, layout, count)
    rng = np.random.default_rng(11)
    trials = 40000
    draws = mean[:, None] + np.sqrt(noise.variance(mean, count))[:, None] * rng.standard_normal((4, trials))
    predicted = mosaic.block_polarization(mean[:, None], count, layout, noise)
    measured = mosaic.block_polarization(draws, count, layout, noise)
    spread = np.mod(measured.aolp - psi + 0.5 * np.pi, np.pi) - 0.5 * np.pi
    # sample variance of 40000 draws: 0.7 % standard error, first order to (σ_ψ)² ~ 1e-4
    assert np.var(spread) == pytest.approx(predicted.aolp_variance[0], rel=0.04)
    assert np.var(measured.dolp) == pytest.approx(predicted.dolp_variance[0], rel=0.04)
    assert np.var(measured.intensity) == pytest.approx(predicted.intensity_variance[0], rel=0.04)


def test_the_closed_form_for_the_default_layout():
    # ideal polarizers, equal channel variance v: var ψ = v / (2 L²) with L = d S0 (sums)
    layout = MosaicLayout()
    mean = _polarized_sums(1000.0, 0.3, 0.7, layout, 1)
    flat = NoiseModel(0.0, 5.0)
    predicted = mosaic.block_polarization(mean[:, None], 1, layout, flat)
    assert predicted.aolp_variance[0] == pytest.approx(5.0 / (2.0 * (0.3 * 1000.0) ** 2), rel=1e-12)


def test_centre_sums_variance_against_monte_carlo():
    # blocks of a sky with a gradient, every pixel with its own noise: the centre sums'
    # variance is the plain sums' times centre_variance_factor
    b, trials = 4, 6000
    layout = MosaicLayout()
    v, u = np.mgrid[0:2 * b, 0:2 * b].astype(float)
    s0 = 1200.0 * (1.0 + 0.02 * (u - b) - 0.015 * (v - b))
    beta = np.tile(layout.axes.reshape(2, 2), (b, b))
    clean = 0.5 * s0 * (1.0 + 0.35 * np.cos(2.0 * (0.4 - beta)))
    noise = NoiseModel(0.5, 3.0)
    rng = np.random.default_rng(5)
    stack = clean + np.sqrt(noise.variance(clean, 1.0)) * rng.standard_normal((trials, 2 * b, 2 * b))
    planes = mosaic.superpixel_planes(stack.reshape(trials * 2 * b, 2 * b).astype(np.float32))
    sums = mosaic.block_sums(planes, b).centre.reshape(4, -1)
    measured = mosaic.block_polarization(sums, b * b, layout, noise)
    predicted = mosaic.block_polarization(np.mean(sums, axis=1, keepdims=True), b * b, layout, noise,
                                          variance_factor=mosaic.centre_variance_factor(b))
    assert np.var(measured.aolp) == pytest.approx(predicted.aolp_variance[0], rel=0.06)
    # and the centre's value is the clean block's: no bias from the gradient
    clean_planes = mosaic.superpixel_planes(clean.astype(np.float32))
    centre_psi = mosaic.block_polarization(mosaic.block_sums(clean_planes, b).centre.reshape(4, -1),
                                           b * b, layout, noise).aolp
    plain_psi = mosaic.block_polarization(mosaic.block_sums(clean_planes, b).plain.reshape(4, -1),
                                          b * b, layout, noise).aolp
    assert abs(centre_psi[0] - 0.4) < 1e-4 < abs(plain_psi[0] - 0.4)


def _noisy_sky(rng, noise, shape=(512, 640), edges=0.0):
    """A polarized scene from 30 to 3000 DN with the given pixel noise; with `edges`, that share of
    superpixels holds a sharp random step."""
    v, u = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    s0 = 60.0 + 5900.0 * (u / shape[1]) ** 2 * (0.6 + 0.4 * v / shape[0])
    psi = 0.002 * u - 0.003 * v
    beta = np.tile(MosaicLayout().axes.reshape(2, 2), (shape[0] // 2, shape[1] // 2))
    clean = 0.5 * s0 * (1.0 + 0.4 * np.cos(2.0 * (psi - beta)))
    if edges:
        hit = np.repeat(np.repeat(rng.random((shape[0] // 2, shape[1] // 2)) < edges, 2, 0), 2, 1)
        step = rng.uniform(0.3, 1.0, shape) * clean * (rng.random(shape) < 0.5)
        clean = np.where(hit, clean + step, clean)
    noisy = clean + np.sqrt(noise.variance(clean, 1.0)) * rng.standard_normal(shape)
    return np.clip(np.rint(noisy), 0, 65535).astype(np.uint16)


@pytest.mark.parametrize(("edges", "tolerance"), [(0.0, 0.06), (0.1, 0.2), (0.3, 0.5)])
def test_noise_from_the_frame(edges, tolerance):
    # a clean frame to a few per cent; a tenth, or even a third, of the superpixels holding
    # sharp structure inflates it by a fraction, not by their own size (tens of σ)
    truth = NoiseModel(0.4, 9.0)
    for seed in (2, 5, 9):
        raw = _noisy_sky(np.random.default_rng(seed), truth, edges=edges)
        planes = mosaic.superpixel_planes(raw)
        layout = MosaicLayout()
        residual = mosaic.redundancy(planes, layout)
        found = mosaic.frame_noise(planes, residual, layout, 0.0, 65535.0)
        assert found is not None and found.samples > 8000
        for level in (100.0, 1000.0, 3000.0):
            assert found.variance(level, 1.0) == pytest.approx(truth.variance(level, 1.0), rel=tolerance)
    if edges:  # the structure itself is far above the noise
        raw_variance = np.mean(residual**2) / np.mean(truth.variance(0.25 * planes.sum(axis=0), 1.0))
        assert raw_variance > 10.0


def test_noise_needs_enough_usable_superpixels():
    truth = NoiseModel(0.4, 9.0)
    raw = _noisy_sky(np.random.default_rng(3), truth, shape=(128, 160))
    planes = mosaic.superpixel_planes(raw)
    layout = MosaicLayout()
    residual = mosaic.redundancy(planes, layout)
    assert mosaic.frame_noise(planes, residual, layout, 0.0, 65535.0) is not None
    covered = np.ones(residual.shape, dtype=bool)
    covered[:20, :20] = False
    assert mosaic.frame_noise(planes, residual, layout, 0.0, 65535.0, excluded=covered) is None
    # saturated or clipped at zero, a superpixel says nothing about the noise
    assert mosaic.frame_noise(planes, residual, layout, 0.0, 50.0) is None
    dark = mosaic.superpixel_planes(np.zeros((128, 160), np.uint16))
    assert mosaic.frame_noise(dark, mosaic.redundancy(dark, layout), layout, 0.0, 65535.0) is None


def test_sensor_noise_from_gain_and_read_noise():
    noise = mosaic.sensor_noise(2.5, 3.0)
    assert noise.slope == pytest.approx(0.4) and noise.samples == 0
    assert noise.intercept == pytest.approx((3.0 / 2.5) ** 2 + 1.0 / 12.0)
    with pytest.raises(ValueError, match=r"^gain_e_per_dn:"):
        mosaic.sensor_noise(0.0, 3.0)
    with pytest.raises(ValueError, match=r"^read_noise_e:"):
        mosaic.sensor_noise(2.5, -1.0)


@pytest.mark.parametrize(("gain", "read"), [(2.5, 3.0), (0.3, 0.0), (40.0, 12.0)])
def test_a_noise_says_its_gain_and_read_noise(gain, read):
    # the inverse of sensor_noise
    noise = mosaic.sensor_noise(gain, read)
    assert noise.gain_e_per_dn == pytest.approx(gain, rel=1e-12)
    assert noise.read_noise_e == pytest.approx(read, rel=1e-12, abs=1e-12)
    flat = mosaic.NoiseModel(0.0, 2.0)  # no shot noise: no gain to speak of
    assert flat.gain_e_per_dn == math.inf and math.isnan(flat.read_noise_e)
