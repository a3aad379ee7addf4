"""Lens models of sensor_msgs/CameraInfo (pixel ↔ ray) and the E-vector's transport through an
ideal lens."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from polsun_core.geometry import matrix_from_quaternion
from polsun_core.lens import Intrinsics, meridional_rows
from polsun_core.sky import RayleighSky

DATA = Path(__file__).resolve().parents[1] / "data"

PINHOLE = Intrinsics(1280, 1024, (1100.0, 0.0, 643.2, 0.0, 1096.0, 509.7, 0.0, 0.0, 1.0),
                     (-0.31, 0.11, 0.0009, -0.0012, -0.018), "plumb_bob")
FISHEYE = Intrinsics(2448, 2048, (640.0, 0.0, 1226.3, 0.0, 641.5, 1021.8, 0.0, 0.0, 1.0),
                     (0.021, -0.0042, 0.0011, -0.00012), "equidistant")
"""A distorted pinhole, and a fisheye whose image circle reaches ~190°."""


def _axial_deg(a, b):
    return np.degrees(np.abs(np.mod(a - b + 0.5 * np.pi, np.pi) - 0.5 * np.pi))


def _rays(n, max_angle_deg, seed):
    rng = np.random.default_rng(seed)
    theta = np.radians(max_angle_deg) * np.sqrt(rng.random(n))
    azimuth = 2.0 * np.pi * rng.random(n)
    return np.stack([np.sin(theta) * np.cos(azimuth), np.sin(theta) * np.sin(azimuth), np.cos(theta)], -1)


def _image_pixels(intrinsics, step=7.3):
    u, v = np.meshgrid(np.arange(0.0, intrinsics.width, step), np.arange(0.0, intrinsics.height, step))
    return np.stack([u, v], axis=-1).reshape(-1, 2)


@pytest.mark.parametrize("intrinsics", [PINHOLE, FISHEYE], ids=["plumb_bob", "equidistant"])
def test_pixel_to_ray_to_pixel_over_the_whole_image(intrinsics):
    pixels = _image_pixels(intrinsics)
    rays = intrinsics.rays(pixels)
    inside = np.all(np.isfinite(rays), axis=-1)
    assert inside.all()  # every pixel of these images has a ray
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(intrinsics.project(rays), pixels, atol=1e-9)


def test_the_fisheye_covers_more_than_a_hemisphere():
    angles = np.degrees(np.arccos(FISHEYE.rays(_image_pixels(FISHEYE))[:, 2]))
    assert angles.max() > 95.0  # the corners look behind the camera's plane


@pytest.mark.parametrize(("intrinsics", "max_angle_deg"), [(PINHOLE, 40.0), (FISHEYE, 95.0)],
                         ids=["plumb_bob", "equidistant"])
def test_ray_to_pixel_to_ray(intrinsics, max_angle_deg):
    rays = _rays(5000, max_angle_deg, 1)
    rays = np.concatenate([rays, [[0.0, 0.0, 1.0]]])  # and the axis itself
    back = intrinsics.rays(intrinsics.project(rays))
    angle = np.arctan2(np.linalg.norm(np.cross(back, rays), axis=-1), np.sum(back * rays, axis=-1))
    assert angle.max() < 1e-9


def test_projection_is_opencvs():
    # independent: OpenCV's projectPoints and fisheye.projectPoints (test/data/make_references.py)
    reference = json.loads((DATA / "opencv_projections.json").read_text())
    for case in reference["cases"]:
        intrinsics = Intrinsics(640, 480, tuple(case["k"]), tuple(case["d"]), case["distortion_model"])
        np.testing.assert_allclose(intrinsics.project(np.array(case["rays"])), case["pixels"], atol=1e-9)


def test_an_undistorted_pinhole_is_k_inverse():
    pinhole = Intrinsics.ideal_pinhole(640, 480, 70.0)
    pixels = _image_pixels(pinhole, 31.0)
    homogeneous = np.concatenate([pixels, np.ones((len(pixels), 1))], axis=-1)
    homogeneous = homogeneous @ np.linalg.inv(pinhole.matrix).T
    np.testing.assert_allclose(pinhole.rays(pixels),
                               homogeneous / np.linalg.norm(homogeneous, axis=-1, keepdims=True), atol=1e-15)


def test_an_undistorted_fisheye_is_equidistant():
    fisheye = Intrinsics.ideal_fisheye(640, 512, 185.0)
    rays = fisheye.rays(np.array([[0.5 * 639 + 256.0, 0.5 * 511], [0.5 * 639, 0.5 * 511]]))
    np.testing.assert_allclose(np.degrees(np.arccos(rays[:, 2])), [92.5, 0.0], atol=1e-12)


def test_beyond_where_the_distortion_folds_there_is_no_ray():
    # k1 < 0 alone: r (1 + k1 r²) peaks at r = 1/√(−3 k1)
    folding = Intrinsics(640, 480, (300.0, 0.0, 320.0, 0.0, 300.0, 240.0, 0.0, 0.0, 1.0), (-0.2,),
                         "plumb_bob")
    assert folding.max_radius == pytest.approx(1.0 / np.sqrt(0.6), rel=1e-9)
    inside, beyond = 0.99 * folding.max_radius, 1.01 * folding.max_radius
    rays = np.array([[inside, 0.0, 1.0], [beyond, 0.0, 1.0], [0.0, 0.0, -1.0]])
    pixels = folding.project(rays)
    assert np.isfinite(pixels[0]).all() and np.isnan(pixels[1:]).all()
    # the folded map's top is the image radius of max_radius: pixels beyond it have no ray
    top = 300.0 * folding.max_radius * (1.0 - 0.2 * folding.max_radius**2)
    assert np.isnan(folding.rays(np.array([[320.0 + 1.01 * top, 240.0]]))).all()


def test_settings_are_checked_by_name():
    k = (500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0)
    cases = [({"distortion_model": "rational_polynomial"}, "distortion_model"),
             ({"k": (0.0,) * 9}, "k"), ({"k": k[:8]}, "k"),
             ({"k": (500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.1, 1.0)}, "k"),
             ({"d": (0.1,) * 6}, "d"), ({"distortion_model": "equidistant", "d": (0.1,) * 5}, "d"),
             ({"width": 0}, "width"), ({"height": 2.5}, "height")]
    for change, name in cases:
        fields = {"width": 640, "height": 480, "k": k, "d": (), "distortion_model": "plumb_bob", **change}
        with pytest.raises(ValueError, match=rf"^{name}:"):
            Intrinsics(**fields)
    assert Intrinsics(640, 480, k, (0.1, 0.01, 0.0, 0.0)).d == (0.1, 0.01, 0.0, 0.0, 0.0)


def test_camera_info_region_of_interest_and_binning():
    k = (500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0)
    full = Intrinsics.from_camera_info(640, 480, k, [], "plumb_bob")
    crop = Intrinsics.from_camera_info(640, 480, k, [], "plumb_bob", roi=(100, 60, 200, 120))
    assert (crop.width, crop.height) == (200, 120)
    # a pixel of the crop looks where the same pixel of the full frame does
    np.testing.assert_allclose(crop.rays(np.array([[10.0, 20.0]])), full.rays(np.array([[110.0, 80.0]])))
    with pytest.raises(ValueError, match=r"^roi:"):
        Intrinsics.from_camera_info(640, 480, k, [], "plumb_bob", roi=(101, 60, 200, 120))
    with pytest.raises(ValueError, match=r"^binning_x:"):
        Intrinsics.from_camera_info(640, 480, k, [], "plumb_bob", binning_x=2)


def test_meridional_rows_are_the_rotation_taking_the_ray_onto_the_axis():
    rays = _rays(2000, 120.0, 2)
    a, b = meridional_rows(rays)
    m = np.stack([a, b, rays], axis=-2)
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), m.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(a, b), rays, atol=1e-12)
    # independent path: the unit quaternion of the shortest arc from r to z, (r × z, 1 + r·z)
    z = np.array([0.0, 0.0, 1.0])
    q = np.concatenate([np.cross(rays, z), 1.0 + rays @ z[:, None]], axis=-1)
    np.testing.assert_allclose(m, matrix_from_quaternion(q), atol=1e-12)
    # and a minimal rotation leaves its axis r × z alone
    axis = np.cross(rays, z)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", m, axis), axis, atol=1e-12)


def test_a_ray_straight_back_has_no_rows():
    a, b = meridional_rows(np.array([[0.0, 0.0, -1.0]]))
    assert np.isnan(a).all() and np.isnan(b).all()


def _sky_camera(n, max_angle_deg, seed):
    """A zenith-looking camera under a Rayleigh sky (camera frame = sky frame, z up)."""
    sun_elevation, sun_azimuth = np.radians(35.0), np.radians(20.0)
    sun = np.array([np.cos(sun_elevation) * np.cos(sun_azimuth),
                    np.cos(sun_elevation) * np.sin(sun_azimuth), np.sin(sun_elevation)])
    rays = _rays(n, max_angle_deg, seed)
    _, e = RayleighSky().polarization(sun, rays)
    a, b = meridional_rows(rays)
    on_sensor = np.arctan2(np.sum(b * e, axis=-1), np.sum(a * e, axis=-1))
    return sun_elevation, sun_azimuth, rays, e, on_sensor


def test_the_transported_angle_is_py_sky_polarizations_meridian_angle():
    # github ThomasKronland/py-sky-polarization, Polarization_Simulation_Package: the AoP to the
    # local meridian, tan AoP_l = (sin e_p cos e_s cos(a_s − a_p) − sin e_s cos e_p)
    # / (cos e_s sin(a_p − a_s)), and in the image AoP_g = AoP_l + a_p (a zenith-looking camera,
    # angles from x towards y)
    e_s, a_s, rays, _, on_sensor = _sky_camera(5000, 89.0, 3)
    e_p = np.arcsin(rays[:, 2])
    a_p = np.arctan2(rays[:, 1], rays[:, 0])
    tan_local = ((np.sin(e_p) * np.cos(e_s) * np.cos(a_s - a_p) - np.sin(e_s) * np.cos(e_p))
                 / (np.cos(e_s) * np.sin(a_p - a_s)))
    assert _axial_deg(on_sensor, np.arctan(tan_local) + a_p).max() < 1e-9


def test_projecting_the_e_vector_onto_the_image_plane_is_another_convention():
    # the s/p-preserving transport and the projection of e onto the image plane agree on the
    # axis and differ off it: at 45° by up to atan(1/√cos 45°) − atan(√cos 45°) = 9.88°
    _, _, rays, e, on_sensor = _sky_camera(20000, 45.0, 4)
    projected = np.arctan2(e[:, 1], e[:, 0])
    angle = np.degrees(np.arccos(rays[:, 2]))
    difference = _axial_deg(on_sensor, projected)
    near_axis, at_45 = angle < 2.0, angle > 44.0
    assert difference[near_axis].max() < 0.05
    bound = np.degrees(np.arctan(1.0 / np.sqrt(np.cos(np.radians(45.0))))
                       - np.arctan(np.sqrt(np.cos(np.radians(45.0)))))
    assert 9.0 < difference[at_45].max() <= bound + 1e-9
