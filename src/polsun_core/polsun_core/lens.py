"""A camera's lens as sensor_msgs/CameraInfo describes it: pixel ↔ ray, and how the lens carries
an E-vector from a ray onto the sensor.

Rays are unit vectors in the camera's optical frame (REP-103: x right, y down, z forward along
the optical axis). Pixel coordinates are OpenCV's: (u, v) = (column, row), the centre of pixel
(0, 0) at (0, 0). Two distortion models, chosen by CameraInfo's ``distortion_model``:

* ``plumb_bob`` (pinhole, D = k1 k2 p1 p2 k3; OpenCV ``projectPoints``): x = X/Z, y = Y/Z,
  r² = x² + y², x_d = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2x²),
  y_d = y (1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2y²) + 2 p2 x y.
* ``equidistant`` (fisheye, D = k1..k4; OpenCV ``fisheye::projectPoints``): θ the angle from
  the axis, θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸), (x_d, y_d) = θ_d (X, Y)/√(X² + Y²).
  θ = atan2(√(X² + Y²), Z) rather than OpenCV's atan(r), so rays at and beyond 90° (a 180°+
  fisheye) project too.

Then u = f_x x_d + K₀₁ y_d + c_x, v = f_y y_d + c_y. The inverse undistorts by Newton's method
(2-D for plumb_bob, 1-D in θ for equidistant), vectorised. Each model is used only where its
radial map is increasing (up to :attr:`Intrinsics.max_radius`): beyond it the polynomial folds
back and a pixel has no unique ray, so both directions give NaN there.

The E-vector: an ideal, rotationally symmetric lens keeps a ray's s and p components (normal to
and in its meridional plane, the plane of the ray and the axis), so the field reaches the sensor
turned by the minimal rotation that takes the ray onto the optical axis (about r × z).
:func:`meridional_rows` gives that rotation's rows.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike

from polsun_core.validation import invalid

NEWTON_ITERATIONS = 50
NEWTON_TOLERANCE = 1e-14
"""Newton stops once every point's distorted-coordinate residual is below this; it converges
quadratically, so a point that does not reach it within NEWTON_ITERATIONS has no ray (NaN)."""

_RADIUS_SCAN = 4096
"""Samples of the radial map's derivative when searching where it stops increasing."""


def _plumb_bob_distort(d: np.ndarray, x: np.ndarray, y: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distorted (x_d, y_d) and the 2x2 Jacobian (..., 2, 2) of undistorted (x, y)."""
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    slope = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r²
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    jac = np.empty((*np.shape(x), 2, 2))
    jac[..., 0, 0] = radial + 2.0 * x * x * slope + 2.0 * p1 * y + 6.0 * p2 * x
    jac[..., 0, 1] = 2.0 * x * y * slope + 2.0 * p1 * x + 2.0 * p2 * y
    jac[..., 1, 0] = jac[..., 0, 1]
    jac[..., 1, 1] = radial + 2.0 * y * y * slope + 6.0 * p1 * y + 2.0 * p2 * x
    return xd, yd, jac


def _plumb_bob_project(d: np.ndarray, max_radius: float, rays: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    z = rays[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = rays[..., 0] / z, rays[..., 1] / z
    xd, yd, _ = _plumb_bob_distort(d, x, y)
    bad = ~(z > 0.0) | ~(x * x + y * y < max_radius * max_radius)
    return np.where(bad, np.nan, xd), np.where(bad, np.nan, yd)


def _plumb_bob_rays(d: np.ndarray, max_radius: float, xd: np.ndarray, yd: np.ndarray) -> np.ndarray:
    x, y = xd.copy(), yd.copy()
    pending = np.ones(x.shape, dtype=bool)
    for _ in range(NEWTON_ITERATIONS):
        fx, fy, jac = _plumb_bob_distort(d, x[pending], y[pending])
        ex, ey = fx - xd[pending], fy - yd[pending]
        det = jac[..., 0, 0] * jac[..., 1, 1] - jac[..., 0, 1] * jac[..., 1, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            x[pending] -= (jac[..., 1, 1] * ex - jac[..., 0, 1] * ey) / det
            y[pending] -= (jac[..., 0, 0] * ey - jac[..., 1, 0] * ex) / det
        done = np.abs(ex) + np.abs(ey) <= NEWTON_TOLERANCE
        pending[pending] = ~done
        if not pending.any():
            break
    bad = pending | ~(x * x + y * y < max_radius * max_radius)
    rays = np.stack([x, y, np.ones_like(x)], axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    return np.where(bad[..., None], np.nan, rays)


def _theta_d(d: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """θ_d(θ) of the equidistant model and its derivative."""
    k1, k2, k3, k4 = d
    t2 = theta * theta
    poly = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
    slope = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
    return theta * poly, slope


def _equidistant_project(d: np.ndarray, max_radius: float, rays: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    rho = np.hypot(rays[..., 0], rays[..., 1])
    theta = np.arctan2(rho, rays[..., 2])
    theta_d, _ = _theta_d(d, theta)
    # on the axis the direction is arbitrary and θ_d = 0
    scale = np.where(rho > 0.0, theta_d / np.where(rho > 0.0, rho, 1.0), 0.0)
    bad = ~(theta < max_radius)
    return (np.where(bad, np.nan, scale * rays[..., 0]), np.where(bad, np.nan, scale * rays[..., 1]))


def _equidistant_rays(d: np.ndarray, max_radius: float, xd: np.ndarray, yd: np.ndarray) -> np.ndarray:
    theta_d = np.hypot(xd, yd)
    theta = theta_d.copy()
    pending = np.ones(theta.shape, dtype=bool)
    for _ in range(NEWTON_ITERATIONS):
        value, slope = _theta_d(d, theta[pending])
        error = value - theta_d[pending]
        theta[pending] -= error / slope
        pending[pending] = ~(np.abs(error) <= NEWTON_TOLERANCE)
        if not pending.any():
            break
    sin_t = np.sin(theta)
    scale = np.where(theta_d > 0.0, sin_t / np.where(theta_d > 0.0, theta_d, 1.0), 0.0)
    rays = np.stack([scale * xd, scale * yd, np.cos(theta)], axis=-1)
    bad = pending | ~(theta < max_radius) | ~(theta >= 0.0)
    return np.where(bad[..., None], np.nan, rays)


def _plumb_bob_radial_slope(d: np.ndarray, r: np.ndarray) -> np.ndarray:
    """d/dr of r (1 + k1 r² + k2 r⁴ + k3 r⁶), the radial part of plumb_bob."""
    k1, k2, _, _, k3 = d
    r2 = r * r
    return 1.0 + r2 * (3.0 * k1 + r2 * (5.0 * k2 + r2 * 7.0 * k3))


@dataclass(frozen=True)
class _Model:
    """One distortion model: its coefficient count, where its radial map may increase up to
    (r = tan θ for plumb_bob, θ for equidistant), and its two directions."""

    coefficients: int
    radius_limit: float
    radial_slope: Callable[[np.ndarray, np.ndarray], np.ndarray]
    project: Callable[[np.ndarray, float, np.ndarray], tuple[np.ndarray, np.ndarray]]
    rays: Callable[[np.ndarray, float, np.ndarray, np.ndarray], np.ndarray]


DISTORTION_MODELS: dict[str, _Model] = {
    # 89.9°: a pinhole's r = tan θ grows without bound towards 90°
    "plumb_bob": _Model(5, math.tan(math.radians(89.9)), _plumb_bob_radial_slope,
                        _plumb_bob_project, _plumb_bob_rays),
    "equidistant": _Model(4, math.pi, lambda d, t: _theta_d(d, t)[1],
                          _equidistant_project, _equidistant_rays),
}
"""The CameraInfo distortion models this module knows, by their REP-104 names."""


@dataclass(frozen=True)
class Intrinsics:
    """A camera's raw-image intrinsics, the fields of sensor_msgs/CameraInfo that fix a pixel's
    ray: ``k`` (3x3 row-major), ``d`` and ``distortion_model``, at ``width`` × ``height``.

    Hashable, so per-camera tables can be cached on it. ``d`` may be shorter than the model's
    count (plumb_bob is also published with 4 or 0 coefficients); the rest are zero.
    """

    width: int
    height: int
    k: tuple[float, ...]
    d: tuple[float, ...] = ()
    distortion_model: str = "plumb_bob"

    def __post_init__(self) -> None:
        if self.distortion_model not in DISTORTION_MODELS:
            invalid("distortion_model",
                    f"must be one of {sorted(DISTORTION_MODELS)}, got {self.distortion_model!r}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                invalid(name, f"must be a positive integer, got {value}")
        k = tuple(float(v) for v in self.k)
        if len(k) != 9 or not all(math.isfinite(v) for v in k):
            invalid("k", f"expected 9 finite values (3x3 row-major), got {list(self.k)}")
        if k[0] <= 0.0 or k[4] <= 0.0:
            invalid("k", f"f_x and f_y must be positive (an all-zero K is an uncalibrated camera), "
                         f"got {k[0]}, {k[4]}")
        if (k[3], k[6], k[7], k[8]) != (0.0, 0.0, 0.0, 1.0):
            invalid("k", f"must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {list(k)}")
        count = DISTORTION_MODELS[self.distortion_model].coefficients
        d = tuple(float(v) for v in self.d)
        if len(d) > count or not all(math.isfinite(v) for v in d):
            invalid("d", f"{self.distortion_model} takes up to {count} finite coefficients, "
                         f"got {list(self.d)}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "k", k)
        object.__setattr__(self, "d", d + (0.0,) * (count - len(d)))

    @classmethod
    def from_camera_info(cls, width: int, height: int, k: Sequence[float], d: Sequence[float],
                         distortion_model: str, binning_x: int = 0, binning_y: int = 0,
                         roi: tuple[int, int, int, int] = (0, 0, 0, 0)) -> Intrinsics:
        """From CameraInfo's fields (REP-104); ``roi`` = (x_offset, y_offset, width, height),
        all zero for the full frame.

        The rays of the raw mosaic come from K and D alone. R and P describe the rectified
        image, which a polarization mosaic never is (rectifying interpolates across the
        polarizer mosaic), so they are not taken. K is for the full-resolution frame: a region
        of interest moves the principal point by its offset, which must be even so that the
        mosaic's layout is unchanged. Binning adds up pixels behind different polarizers and is
        refused.
        """
        for name, value in (("binning_x", binning_x), ("binning_y", binning_y)):
            if value not in (0, 1):
                invalid(name, f"binning mixes the polarizer mosaic; must be 0 or 1, got {value}")
        x_offset, y_offset, roi_width, roi_height = (int(v) for v in roi)
        if x_offset % 2 or y_offset % 2:
            invalid("roi", f"offsets must be even to keep the polarizer layout, got {x_offset}, {y_offset}")
        matrix = [float(v) for v in k]
        if len(matrix) == 9 and (roi_width or roi_height):
            matrix[2] -= x_offset
            matrix[5] -= y_offset
            width, height = roi_width or width, roi_height or height
        return cls(width, height, tuple(matrix), tuple(d), distortion_model)

    @classmethod
    def ideal_fisheye(cls, width: int, height: int, field_of_view_deg: float) -> Intrinsics:
        """An equidistant lens without distortion centred on the sensor whose field of view
        just fills its shorter side (a simulated all-sky camera)."""
        focal = 0.5 * min(width, height) / math.radians(0.5 * field_of_view_deg)
        return cls(width, height, (focal, 0.0, 0.5 * (width - 1), 0.0, focal, 0.5 * (height - 1),
                                   0.0, 0.0, 1.0), (), "equidistant")

    @classmethod
    def ideal_pinhole(cls, width: int, height: int, horizontal_fov_deg: float) -> Intrinsics:
        """A pinhole without distortion centred on the sensor, of the given horizontal field."""
        focal = 0.5 * width / math.tan(math.radians(0.5 * horizontal_fov_deg))
        return cls(width, height, (focal, 0.0, 0.5 * (width - 1), 0.0, focal, 0.5 * (height - 1),
                                   0.0, 0.0, 1.0), (), "plumb_bob")

    @property
    def matrix(self) -> np.ndarray:
        """K (3, 3)."""
        return np.asarray(self.k).reshape(3, 3)

    @cached_property
    def max_radius(self) -> float:
        """Where the model's radial map stops increasing (r = tan θ for plumb_bob, θ for
        equidistant), capped at the model's own limit: the models are used inside it only."""
        model = DISTORTION_MODELS[self.distortion_model]
        radius = np.linspace(0.0, model.radius_limit, _RADIUS_SCAN)
        falling = np.nonzero(model.radial_slope(np.asarray(self.d), radius) <= 0.0)[0]
        if falling.size == 0:
            return model.radius_limit
        lo, hi = float(radius[falling[0] - 1]), float(radius[falling[0]])
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if model.radial_slope(np.asarray(self.d), np.asarray(mid)) > 0.0:
                lo = mid
            else:
                hi = mid
        return lo

    def project(self, rays: ArrayLike) -> np.ndarray:
        """Pixel coordinates (..., 2) = (u, v) of rays (..., 3) (any length); NaN where the
        model has no image of the ray (behind a pinhole, beyond :attr:`max_radius`)."""
        rays = np.asarray(rays, dtype=float)
        model = DISTORTION_MODELS[self.distortion_model]
        xd, yd = model.project(np.asarray(self.d), self.max_radius, rays)
        fx, skew, cx, _, fy, cy = self.k[:6]
        return np.stack([fx * xd + skew * yd + cx, fy * yd + cy], axis=-1)

    def rays(self, pixels: ArrayLike) -> np.ndarray:
        """Unit rays (..., 3) of pixel coordinates (..., 2) = (u, v); NaN where the model has
        no ray (beyond :attr:`max_radius`, or Newton's method does not converge)."""
        pixels = np.asarray(pixels, dtype=float)
        flat = pixels.reshape(-1, 2)  # Newton updates the points still pending in place
        fx, skew, cx, _, fy, cy = self.k[:6]
        yd = (flat[:, 1] - cy) / fy
        xd = (flat[:, 0] - cx - skew * yd) / fx
        model = DISTORTION_MODELS[self.distortion_model]
        return model.rays(np.asarray(self.d), self.max_radius, xd, yd).reshape(*pixels.shape[:-1], 3)


def meridional_rows(rays: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Rows a, b (..., 3) of the minimal rotation M that takes each unit ray r onto the optical
    axis z (about r × z): M = [a; b; r], so a × b = r.

    An ideal lens keeps a ray's s and p components, so an E-vector e (⊥ r) reaches the sensor
    as M e = (a·e, b·e, 0) in the optical frame's x and y. Written out (Rodrigues with axis
    r × z and cos = r_z), a = (1 − x²/(1+z), −xy/(1+z), −x), b = (−xy/(1+z), 1 − y²/(1+z), −y);
    NaN for a ray straight back along −z, which no lens images.
    """
    r = np.asarray(rays, dtype=float)
    imaged = r[..., 2] > -1.0 + 1e-12
    x, y = np.where(imaged, r[..., 0], np.nan), np.where(imaged, r[..., 1], np.nan)
    q = 1.0 / (1.0 + np.where(imaged, r[..., 2], np.nan))
    a = np.stack([1.0 - x * x * q, -x * y * q, -x], axis=-1)
    b = np.stack([-x * y * q, 1.0 - y * y * q, -y], axis=-1)
    return a, b
