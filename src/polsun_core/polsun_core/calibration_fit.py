"""Field calibration: one joint nonlinear least-squares fit of a head's errors from the sky.

Input: voltages and the head's orientation (head → ENU) at a known site; the sun comes from
:mod:`polsun_core.ephemeris` at each stamp. The sky is the one the estimator assumes
(:class:`FieldSky`): single scattering (seed eq. 1), or Berry's (polsun_core.sky.BerrySky) with
the neutral-point distance δ a nuisance of the fit, one δ for the recording with the estimator's
prior about the configured δ; either with its degree-of-polarization scale a nuisance. The
forward model is the simulator's (:func:`calibration.sensor_polarization`: the sky in ENU,
each cycle's views through its orientation). The unknowns are the errors of
:mod:`polsun_core.calibration` for every sensor.

Steps (:func:`fit_field`):

1. Identifiability, at the prior: the Jacobian scaled by the prior's stddevs; while its
   smallest singular value is below :data:`IDENTIFIABLE_SINGULAR_VALUE` (the data know that
   direction less well than the prior does), the parameter of that direction first in
   :data:`HOLD_ORDER` is held at its prior, and the reason is recorded.
2. A robust fit (``soft_l1``) of the rest: scipy's ``least_squares`` with the Jacobian's
   sparsity (each sensor's parameters touch only that sensor's channels; the sky's nuisances
   every sample, a dense column each, one more evaluation per Jacobian). δ's prior is a
   residual of its own, so δ is always fitted, never held: where the data say little of it
   the prior carries it. Berry's sky is even in δ (its neutral points swap with δ's sign), so
   near δ = 0 it changes as δ²: the solver steps in δ² (for a prior above 0), in which
   Gauss-Newton converges there too; the identifiability and the covariance stay in δ.
3. Samples (one sensor in one cycle) whose residual is an outlier (clouds, occlusion) are
   rejected; a plain least-squares fit of the inliers follows, and identifiability is checked
   again at its solution.
4. Covariance: the inverse information of the fitted parameters scaled by the residual
   χ²/dof, plus what the held parameters' prior uncertainty does to them (a consider
   covariance), so the joint covariance of fitted and held parameters is honest.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix
from scipy.stats import chi2

from polsun_core import calibration as cal
from polsun_core import sensor_model as sm
from polsun_core.ephemeris import sun_direction_enu
from polsun_core.head import HeadGeometry
from polsun_core.sky import SKY_MODELS, BerrySky, RayleighSky, SkyModel
from polsun_core.sky_window import NEUTRAL_POINT_RANGE_DEG
from polsun_core.validation import invalid

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

DOP_SCALE = "dop_scale"
NEUTRAL_POINT_DISTANCE = "neutral_point_distance"
"""Berry's δ (rad), the sky's nuisance besides d's scale."""
NEUTRAL_POINT_PRIOR_STDDEV_DEG = 5.0
"""The fit's prior on δ about the estimator's `neutral_point_distance_deg`: it keeps a short
recording's δ near the configured one and is weak against a long one's (±0.05° from 20 min)."""
IDENTIFIABLE_SINGULAR_VALUE = 1.0
"""Scaled singular value below which a direction is left to the prior (data σ > prior σ)."""
EXACTLY_DEGENERATE = 1e-5
"""Scaled singular values below this are structural degeneracies (the model itself)."""
HOLD_ORDER = ("roll", "mount_azimuth", "mount_elevation", "unit_angle", "polarizer_offset",
              "gain_u1", "gain_u2", "offset_u1", "offset_u2", DOP_SCALE)
"""Which parameter of an undetermined direction is held first (the sky's δ is never held)."""
OUTLIER_PROBABILITY = 1e-4
"""A sample whose two standardized residuals exceed χ²₂ at 1 − this is rejected."""
_DIRECTION_SHARE = 0.3  # parameters with at least this share of a weak direction are involved
_KNOT_S = 1.0  # ephemeris knots; the sun moves 7e-5 rad/s, interpolation error ~1e-9 rad
_NONE = np.zeros(0)  # no nuisance of the sky
_NONE.setflags(write=False)
_UNITS = {"gain_u1": (100.0, "%"), "gain_u2": (100.0, "%"), "offset_u1": (1e3, " mV"),
          "offset_u2": (1e3, " mV"), DOP_SCALE: (1.0, "")}

DEFAULT_PRIOR_STDDEV = {"mount_azimuth": math.radians(1.0), "mount_elevation": math.radians(1.0),
                        "roll": math.radians(1.0), "polarizer_offset": math.radians(2.0),
                        "unit_angle": math.radians(1.0), "gain_u1": 0.05, "gain_u2": 0.05,
                        "offset_u1": 0.02, "offset_u2": 0.02}
"""Prior 1σ per kind (rad, relative, V): what a head's drawings and parts promise."""
_DOP_PRIOR_STDDEV = 1.0  # a nuisance: no prior worth the name


@dataclass(frozen=True)
class Site:
    latitude_deg: float
    longitude_deg: float
    altitude_m: float


@dataclass(frozen=True)
class FieldData:
    """K cycles: POSIX stamps (K,), head → ENU rotations (K, 3, 3), voltages (K, n) in the
    geometry's sensor order, and which samples are usable (channel OK, both voltages finite)."""

    time: FloatArray
    rotation: FloatArray
    u1: FloatArray
    u2: FloatArray
    usable: BoolArray

    def __post_init__(self) -> None:
        k = np.shape(self.time)[0] if np.ndim(self.time) == 1 else -1
        shapes = {"rotation": (k, 3, 3), "u1": np.shape(self.u2), "usable": np.shape(self.u1)}
        for name, shape in shapes.items():
            if np.shape(getattr(self, name)) != shape or k < 1:
                raise ValueError(f"{name}: expected shape {shape}, got {np.shape(getattr(self, name))}")
        if np.shape(self.u1)[0] != k:
            raise ValueError(f"u1: expected {k} cycles, got {np.shape(self.u1)[0]}")


@dataclass(frozen=True)
class Prior:
    """Prior mean (errors) and 1σ (n, 9) in the columns of :data:`calibration.KINDS`; a zero
    σ fixes that parameter (e.g. polarizer angles from the lab)."""

    errors: cal.SensorErrors
    stddev: FloatArray

    @classmethod
    def default(cls, n: int, **stddev: float) -> Prior:
        """Zero errors with :data:`DEFAULT_PRIOR_STDDEV`, overridden per kind by ``stddev``."""
        per_kind = {**DEFAULT_PRIOR_STDDEV, **stddev}
        unknown = set(per_kind) - set(cal.KINDS)
        if unknown:
            raise ValueError(f"prior: unknown kinds {sorted(unknown)}, expected some of {cal.KINDS}")
        return cls(cal.SensorErrors.zeros(n), np.tile([per_kind[k] for k in cal.KINDS], (n, 1)))


@dataclass(frozen=True)
class FieldSky:
    """The sky a field fit assumes: ``rayleigh`` (single scattering) or ``berry``, whose
    neutral-point distance δ is fitted (one for the recording) with a Gaussian prior of
    ``neutral_point_distance_stddev_deg`` about ``neutral_point_distance_deg``, as the
    estimator's sky fit starts from. The degree's scale is fitted under either."""

    sky_model: str = "rayleigh"
    neutral_point_distance_deg: float = 20.0
    neutral_point_distance_stddev_deg: float = NEUTRAL_POINT_PRIOR_STDDEV_DEG

    def __post_init__(self) -> None:
        if self.sky_model not in SKY_MODELS:
            invalid("sky_model", f"must be one of {sorted(SKY_MODELS)}, got {self.sky_model!r}")
        low, high = NEUTRAL_POINT_RANGE_DEG
        if not low <= self.neutral_point_distance_deg <= high:
            invalid("neutral_point_distance_deg",
                    f"must be in [{low:g}, {high:g}], got {self.neutral_point_distance_deg}")
        if not (math.isfinite(self.neutral_point_distance_stddev_deg)
                and self.neutral_point_distance_stddev_deg > 0.0):
            invalid("neutral_point_distance_stddev_deg",
                    f"must be positive, got {self.neutral_point_distance_stddev_deg}")

    @classmethod
    def of_estimator(cls, fit_sky_model: str, neutral_point_distance_deg: float) -> FieldSky:
        """The sky of the estimator's `fit_sky_model` ('' is its single-scattering path)."""
        if fit_sky_model not in ("", *SKY_MODELS):
            invalid("fit_sky_model", f"must be '' or one of {sorted(SKY_MODELS)}, got {fit_sky_model!r}")
        return cls(fit_sky_model or "rayleigh", neutral_point_distance_deg)

    @property
    def names(self) -> tuple[str, ...]:
        """The sky's parameters fitted besides d's scale."""
        return (NEUTRAL_POINT_DISTANCE,) if self.sky_model == "berry" else ()

    def prior(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Mean, 1σ, lower and upper bound (rad) of :attr:`names`."""
        per_name = {NEUTRAL_POINT_DISTANCE: (self.neutral_point_distance_deg,
                                             self.neutral_point_distance_stddev_deg,
                                             *NEUTRAL_POINT_RANGE_DEG)}
        table = np.radians(np.array([per_name[name] for name in self.names], dtype=float).reshape(-1, 4))
        return table[:, 0], table[:, 1], table[:, 2], table[:, 3]

    def model(self, nuisance: FloatArray) -> SkyModel:
        """The sky with d_max 1 (the scale is fitted apart) at the values of :attr:`names`."""
        if self.sky_model == "berry":
            # the pattern is even in δ (its neutral points swap): |δ| keeps a central
            # difference at δ = 0 on the model
            return BerrySky(1.0, math.degrees(abs(float(nuisance[0]))))
        return RayleighSky(1.0)


@dataclass(frozen=True)
class HeldParameter:
    name: str
    reason: str
    absorbed: bool
    """Exactly degenerate: the fitted parameters reproduce its effect, so it stays at its prior
    by convention with no uncertainty of its own (the others are then effective values)."""


@dataclass(frozen=True)
class FitResult:
    """The fitted head: errors, the sky's d scale (and δ), the joint covariance over :attr:`names`
    (9 per sensor in :data:`calibration.KINDS` order, then ``dop_scale``, then the sky's
    :attr:`FieldSky.names`), what was held and why."""

    errors: cal.SensorErrors
    dop_scale: float
    sky_model: str
    """The sky the fit assumed ('' for a lab sweep: a reference polarizer)."""
    neutral_point_distance: float
    """Berry: the fitted δ (rad); NaN under any other sky."""
    names: tuple[str, ...]
    covariance: FloatArray
    held: tuple[HeldParameter, ...]
    fixed: tuple[str, ...]
    """Parameters the prior fixed (σ = 0)."""
    cycles: int
    cycles_used: int
    samples_used: int
    samples_rejected: int
    samples_unusable: int
    rms_before_v: float
    rms_after_v: float
    chi2_per_dof: float
    condition: float
    """Condition number of the fitted parameters' information, scaled by the prior."""

    @property
    def vector(self) -> FloatArray:
        sky = [self.neutral_point_distance] if NEUTRAL_POINT_DISTANCE in self.names else []
        return np.array([*self.errors.as_matrix().ravel(), self.dop_scale, *sky])

    @property
    def stddev(self) -> FloatArray:
        return np.sqrt(np.diag(self.covariance))

    def stddev_of(self, name: str) -> float:
        """1σ of one parameter of :attr:`names`."""
        j = self.names.index(name)
        return float(np.sqrt(self.covariance[j, j]))

    @property
    def head_covariance(self) -> FloatArray:
        """The joint covariance of the head's parameters alone (9n × 9n): what a calibration
        file carries; the sky's nuisances belong to the day, not to the head."""
        p = self.errors.size * len(cal.KINDS)
        return self.covariance[:p, :p]

    def correlations(self, threshold: float = 0.9) -> list[tuple[str, str, float]]:
        """Pairs of parameters whose correlation magnitude is at least `threshold`."""
        sd = self.stddev
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = self.covariance / np.outer(sd, sd)
        i, j = np.nonzero(np.triu(np.abs(np.nan_to_num(corr)) >= threshold, k=1))
        return [(self.names[a], self.names[b], float(corr[a, b])) for a, b in zip(i, j)]


def parameter_names(geometry: HeadGeometry, sky: FieldSky | None = None) -> tuple[str, ...]:
    """The fit's parameters: the head's, d's scale and, under `sky`, the sky's nuisances."""
    return (*(f"{kind}[{sid}]" for sid in geometry.sensor_ids for kind in cal.KINDS), DOP_SCALE,
            *(sky.names if sky is not None else ()))


def format_value(name: str, value: float) -> str:
    """A parameter's value in its unit (degrees for angles)."""
    scale, unit = _UNITS.get(name.split("[")[0], (math.degrees(1.0), "°"))
    return f"{value * scale:.4g}{unit}"


def sun_at(time: FloatArray, site: Site) -> FloatArray:
    """Sun direction (K, 3) in ENU at POSIX stamps, from ephemeris knots 1 s apart."""
    position = np.asarray(time, dtype=float) / _KNOT_S
    left = np.floor(position)
    knots, where = np.unique(np.concatenate([left, left + 1.0]), return_inverse=True)
    table = sun_direction_enu(knots * _KNOT_S, site.latitude_deg, site.longitude_deg, site.altitude_m)
    k = len(left)
    fraction = (position - left)[:, None]
    sun = (1.0 - fraction) * table[where[:k]] + fraction * table[where[k:]]
    return np.asarray(sun / np.linalg.norm(sun, axis=-1, keepdims=True))


class Light(Protocol):
    """What a sensor sees: φ in its frame and the shape of d (K, n), for the head's errors and
    the sky's nuisances (the values of :attr:`FieldSky.names`; none for a lab stage)."""

    def __call__(self, errors: cal.SensorErrors, nuisance: FloatArray = ...
                 ) -> tuple[FloatArray, FloatArray]: ...


class SkyLight:
    """The sky at a site: the model of `sky` from the ephemeris' sun, through the mounts.

    The fit's derivatives of the sky (by δ among them) are differences of this light; an
    analytic derivative of the sky model would enter here, as a Jacobian of what it returns.
    """

    def __init__(self, geometry: HeadGeometry, sun: FloatArray, rotation: FloatArray,
                 sky: FieldSky | None = None) -> None:
        self.geometry = geometry
        self.sun = sun
        self.rotation = np.asarray(rotation, dtype=float)
        self.sky = sky or FieldSky()
        self._cache: dict[tuple[float, ...], tuple[FloatArray, FloatArray]] = {}

    def __call__(self, errors: cal.SensorErrors, nuisance: FloatArray = _NONE
                 ) -> tuple[FloatArray, FloatArray]:
        """Sensor by sensor: a step in one sensor's mount (most of the Jacobian's evaluations)
        recomputes that sensor's sky only; a step in the sky's nuisance every sensor's."""
        frames = cal.sensor_frames(self.geometry, errors)
        sky = self.sky.model(nuisance)
        columns = []
        for i in range(self.geometry.size):
            key = (i, float(errors.mount_azimuth[i]), float(errors.mount_elevation[i]),
                   *map(float, nuisance))
            if key not in self._cache:
                if len(self._cache) > 8 * self.geometry.size:
                    self._cache.clear()
                self._cache[key] = cal.sensor_polarization(sky, self.sun, self.rotation, frames[i:i + 1])
            columns.append(self._cache[key])
        return (np.concatenate([c[0] for c in columns], axis=1),
                np.concatenate([c[1] for c in columns], axis=1))


class StageLight:
    """A reference polarizer on a rotary stage over each sensor, d the polarizer's own.

    The fixture holds the sensor's housing with the stage's zero on its x axis, so the stage
    angle is φ in the housing: the housing's roll on the head (:func:`calibration.forward`
    subtracts it) does not enter, and the polarizer angles come out absolute.
    """

    def __init__(self, angle: FloatArray, n: int) -> None:
        self.phi = np.repeat(np.asarray(angle, dtype=float)[:, None], n, axis=1)
        self.shape = np.ones_like(self.phi)

    def __call__(self, errors: cal.SensorErrors, nuisance: FloatArray = _NONE
                 ) -> tuple[FloatArray, FloatArray]:
        return self.phi + errors.roll, self.shape


class _Model:
    """Predicted voltages of the usable samples for a full parameter vector."""

    def __init__(self, geometry: HeadGeometry, light: Light, u1: FloatArray, u2: FloatArray,
                 usable: BoolArray, voltage_stddev: FloatArray) -> None:
        self.geometry = geometry
        self.light = light
        self.mask = np.asarray(usable, dtype=bool)
        self.measured = np.concatenate([np.asarray(u1)[self.mask], np.asarray(u2)[self.mask]])
        sigma = np.broadcast_to(voltage_stddev, (geometry.size,))
        column = np.nonzero(self.mask)[1]
        self.sensor_of_row = np.concatenate([column, column])
        self.sigma = sigma[self.sensor_of_row]

    def voltages(self, x: FloatArray) -> FloatArray:
        """U1 then U2 of the usable samples; x: the head's parameters, d's scale, the sky's."""
        n = self.geometry.size
        p = n * len(cal.KINDS)
        errors = cal.SensorErrors.from_matrix(x[:p].reshape(n, len(cal.KINDS)))
        phi, shape = self.light(errors, x[p + 1:])
        with np.errstate(divide="ignore", invalid="ignore"):
            u1, u2 = cal.forward(phi, x[p] * shape, self.geometry, errors)
        return np.concatenate([u1[self.mask], u2[self.mask]])

    def residuals(self, x: FloatArray) -> FloatArray:
        """Standardized residuals (measured − model) / σ_U of every usable sample."""
        return np.asarray((self.measured - self.voltages(x)) / self.sigma)


def _sparsity(geometry: HeadGeometry, model: _Model, rows: BoolArray, nuisance: int = 0) -> coo_matrix:
    """Which residual rows each parameter touches: its sensor's channels; dop_scale and the
    sky's `nuisance` parameters all, each of those also its prior's row after the samples'."""
    channel_kinds = {0: {"gain_u1", "offset_u1", "polarizer_offset"},
                     1: {"gain_u2", "offset_u2", "unit_angle"}}
    both = {"mount_azimuth", "mount_elevation", "roll"}
    sensor = model.sensor_of_row[rows]
    half = len(model.sensor_of_row) // 2
    channel = (np.nonzero(rows)[0] >= half).astype(int)
    r, c = [], []
    for i in range(geometry.size):
        for j, kind in enumerate(cal.KINDS):
            hit = (sensor == i) & np.isin(channel, [ch for ch, ks in channel_kinds.items()
                                                    if kind in both or kind in ks])
            idx = np.nonzero(hit)[0]
            r.append(idx)
            c.append(np.full(idx.size, i * len(cal.KINDS) + j))
    p = geometry.size * len(cal.KINDS)
    for k in range(1 + nuisance):
        r.append(np.arange(sensor.size))
        c.append(np.full(sensor.size, p + k))
    r.append(sensor.size + np.arange(nuisance))
    c.append(p + 1 + np.arange(nuisance))
    rr, cc = np.concatenate(r), np.concatenate(c)
    return coo_matrix((np.ones(rr.size), (rr, cc)), shape=(sensor.size + nuisance, p + 1 + nuisance))


def _jacobian(fun: Callable[[FloatArray], FloatArray], x: FloatArray, step: FloatArray) -> FloatArray:
    """Central differences, column by column (for identifiability and covariance, not the
    iterations): error ~step², far below what the decisions need."""
    columns = []
    for j in range(x.size):
        h = np.zeros_like(x)
        h[j] = step[j]
        columns.append((fun(x + h) - fun(x - h)) / (2.0 * step[j]))
    return np.column_stack(columns)


def _hold_undetermined(jac: FloatArray, scale: FloatArray, free: BoolArray, names: tuple[str, ...],
                       x: FloatArray) -> tuple[BoolArray, list[HeldParameter], float]:
    """Greedily hold the parameters of directions the data determine less well than the prior.

    In the prior-scaled information A = (J S)ᵀ(J S), the directions with singular value below
    :data:`IDENTIFIABLE_SINGULAR_VALUE` are weak. Of the parameters with a share of them, the
    first in :data:`HOLD_ORDER` whose own information given all the others (the Schur
    complement) is weak too is held; its reason names the parameters that reproduce its effect.
    Returns the new free mask, the parameters held here and the condition number of the
    information of what stays free.
    """
    free = free.copy()
    held: list[HeldParameter] = []
    priority = {kind: rank for rank, kind in enumerate(HOLD_ORDER)}
    holdable = np.array([name.split("[")[0] in priority for name in names])
    for unseen in np.nonzero(free & holdable & ~np.any(jac != 0.0, axis=0))[0]:
        name = names[unseen]
        held.append(HeldParameter(name, f"is out of these data's reach; held at its prior "
                                        f"{format_value(name, x[unseen])} ± "
                                        f"{format_value(name, scale[unseen])}", False))
        free[unseen] = False
    while True:
        idx = np.nonzero(free)[0]
        js = jac[:, idx] * scale[idx]
        info = js.T @ js
        eigval, eigvec = np.linalg.eigh(info)
        s = np.sqrt(np.clip(eigval, 0.0, None))
        # a direction of the sky's nuisances alone has their prior's information (1, scaled):
        # it is not the head's to hold
        weak = (s < IDENTIFIABLE_SINGULAR_VALUE) & (
            np.linalg.norm(eigvec[holdable[idx]], axis=0) >= _DIRECTION_SHARE)
        if not weak.any():
            return free, held, float(s[-1] / s[0])
        share = np.where(holdable[idx], np.linalg.norm(eigvec[:, weak], axis=1), 0.0)
        candidates = []
        for c in (int(i) for i in np.nonzero(share >= _DIRECTION_SHARE * share.max())[0]):
            rest = np.delete(np.arange(idx.size), c)
            fit = np.linalg.lstsq(info[np.ix_(rest, rest)], info[rest, c], rcond=None)[0]
            own = float(np.sqrt(max(info[c, c] - info[rest, c] @ fit, 0.0)))
            candidates.append((own >= IDENTIFIABLE_SINGULAR_VALUE, priority[names[idx[c]].split("[")[0]],
                               -share[c], c, own, rest, fit))
        # prefer a parameter that is weak on its own; among them the first in HOLD_ORDER
        _, _, _, k, alone, others, coef = min(candidates, key=lambda c: (c[0], c[1], c[2]))
        j = int(idx[k])
        contribution = np.abs(coef) * np.sqrt(np.diag(info)[others])
        order = np.argsort(-contribution)
        alike = [names[idx[others[m]]] for m in order[:4] if contribution[m] >= 0.2 * contribution.max()]
        like = ", ".join(alike)
        exact = alone < EXACTLY_DEGENERATE * np.sqrt(info[k, k])
        if exact:
            reason = (f"moves the voltages exactly like {like}, which absorb it; it stays at "
                      f"{format_value(names[j], x[j])} by convention")
        else:
            data_sd = scale[j] / max(alone, 1e-300)
            reason = (f"moves the voltages too nearly like {like} (these data would know it to "
                      f"±{format_value(names[j], data_sd)}, the prior does to "
                      f"±{format_value(names[j], scale[j])}); held at its prior "
                      f"{format_value(names[j], x[j])}")
        held.append(HeldParameter(names[j], reason, bool(exact)))
        free[j] = False


def fit_field(geometry: HeadGeometry, data: FieldData, site: Site, voltage_stddev: float | FloatArray,
              prior: Prior | None = None, progress: Callable[[str], None] | None = None,
              sky: FieldSky | None = None) -> FitResult:
    """Fit the head's errors to a field recording under `sky` (default Rayleigh's; see the
    module docstring)."""
    say = progress or (lambda _text: None)
    sky = sky or FieldSky()
    say(f"sun from the ephemeris at {len(data.time)} stamps")
    light = SkyLight(geometry, sun_at(data.time, site), data.rotation, sky)
    return _fit(geometry, light, data.u1, data.u2, data.usable, voltage_stddev, prior, say, sky)


def fit_lab(geometry: HeadGeometry, stage_angle: FloatArray, u1: FloatArray, u2: FloatArray,
            usable: BoolArray, voltage_stddev: float | FloatArray, prior: Prior | None = None,
            progress: Callable[[str], None] | None = None) -> FitResult:
    """Fit gains, offsets and polarizer angles to a sweep of a reference polarizer (stage angle
    (K,) rad over each sensor); the mounts and rolls are out of its reach and stay at their
    prior, and ``dop_scale`` is the polarizer's d."""
    if np.shape(stage_angle) != (np.shape(u1)[0],):
        raise ValueError(f"stage_angle: expected {np.shape(u1)[0]} values, got {np.shape(stage_angle)}")
    light = StageLight(stage_angle, geometry.size)
    return _fit(geometry, light, u1, u2, usable, voltage_stddev, prior, progress or (lambda _text: None),
                None, dop_upper=0.9999)


def _fit(geometry: HeadGeometry, light: Light, u1: FloatArray, u2: FloatArray, usable: BoolArray,
         voltage_stddev: float | FloatArray, prior: Prior | None, say: Callable[[str], None],
         sky: FieldSky | None, dop_upper: float = 0.99) -> FitResult:
    """Identifiability, robust fit, outliers, plain fit and covariance for any light source
    (`sky`: the sky's nuisances and their prior; None for a lab stage)."""
    n = geometry.size
    if np.ndim(u1) != 2 or np.shape(u1)[1] != n:
        raise ValueError(f"voltages: {np.shape(u1)[-1]} sensors, the head has {n}")
    if np.shape(u2) != np.shape(u1) or np.shape(usable) != np.shape(u1):
        raise ValueError(f"voltages: U1 {np.shape(u1)}, U2 {np.shape(u2)} and usable "
                         f"{np.shape(usable)} differ")
    prior = prior or Prior.default(n)
    if np.shape(prior.stddev) != (n, len(cal.KINDS)) or np.any(np.asarray(prior.stddev) < 0.0):
        raise ValueError(f"prior: stddev must be >= 0 of shape {(n, len(cal.KINDS))}")
    names = parameter_names(geometry, sky)
    sky_mean, sky_sd, sky_low, sky_high = (sky or FieldSky()).prior()
    usable = np.asarray(usable, dtype=bool) & np.isfinite(u1) & np.isfinite(u2)
    if usable.sum() < len(names):
        raise ValueError(f"voltages: {int(usable.sum())} usable samples for {len(names)} parameters")
    model = _Model(geometry, light, u1, u2, usable, np.asarray(voltage_stddev, dtype=float))

    # d's scale from the ideal inversion: d measured / the light's shape of d
    ideal = cal.inverse(u1, u2, geometry, cal.SensorErrors.zeros(n))
    _, shape = light(prior.errors, sky_mean)
    ratio = (ideal.degree / shape)[usable & (ideal.reason == sm.REASON_NONE) & (shape > 0.2)]
    dop0 = float(np.clip(np.median(ratio), 0.05, dop_upper)) if ratio.size else 0.5
    p = n * len(cal.KINDS)  # the head's parameters; then d's scale, then the sky's
    prior_x = np.concatenate([prior.errors.as_matrix().ravel(), [dop0], sky_mean])
    x = prior_x.copy()
    scale = np.concatenate([np.asarray(prior.stddev, dtype=float).ravel(), [_DOP_PRIOR_STDDEV], sky_sd])
    fixed = scale == 0.0
    step = np.where(fixed, 1e-6, scale * 1e-4)
    lower_all = np.concatenate([np.full(p, -np.inf), [0.01], sky_low])
    upper_all = np.concatenate([np.full(p, np.inf), [dop_upper], sky_high])
    rows = np.ones(model.measured.size, dtype=bool)

    def res(x_full: FloatArray) -> FloatArray:
        """The samples' residuals, then the sky's nuisances' against their prior."""
        return np.concatenate([model.residuals(x_full)[rows], (x_full[p + 1:] - sky_mean) / sky_sd])

    # Berry's sky is even in δ: near δ = 0 the voltages change as δ², and Gauss-Newton in δ
    # crawls where they pull δ there against its prior (a Rayleigh-like sky); the solver steps
    # in δ² instead. Not for a prior at δ = 0: nothing to pull against, and in δ² the prior's
    # residual, a square root, would be singular at its mean.
    even = (np.arange(x.size) > p) & (prior_x > 0.0)
    solver_scale = np.where(even, (2.0 * np.abs(prior_x) + scale) * scale, scale)

    def solver(values: FloatArray, idx: NDArray[np.intp]) -> FloatArray:
        """The fit's parameters → the solver's (the sky's nuisances squared, signed)."""
        return np.where(even[idx], values * np.abs(values), values)

    def unsolver(values: FloatArray, idx: NDArray[np.intp]) -> FloatArray:
        return np.where(even[idx], np.sign(values) * np.sqrt(np.abs(values)), values)

    say("identifiability at the prior")
    jac = _jacobian(res, x, step)
    free, held, condition = _hold_undetermined(jac, scale, ~fixed, names, x)
    loss = "soft_l1"
    for stage in range(4):
        idx = np.nonzero(free)[0]
        sparsity = _sparsity(geometry, model, rows, sky_mean.size).tocsc()[:, idx]
        lower, upper = lower_all[idx], upper_all[idx]

        def res_free(q: FloatArray, idx: NDArray[np.intp] = idx) -> FloatArray:
            full = x.copy()
            full[idx] = unsolver(q, idx)
            return res(full)

        say(f"fit {stage + 1} ({loss}): {idx.size} parameters, {int(rows.sum())} residuals")
        # the robust pass only has to find the outliers; the plain one converges fully
        tol = 1e-5 if loss == "soft_l1" else 1e-8
        solution = least_squares(res_free, solver(x[idx], idx), jac_sparsity=sparsity, loss=loss,
                                 f_scale=3.0, x_scale=solver_scale[idx],
                                 bounds=(solver(lower, idx), solver(upper, idx)), method="trf",
                                 xtol=tol, ftol=tol, max_nfev=100)
        say(f"  {solution.nfev} evaluations, {solution.message}")
        x[idx] = unsolver(solution.x, idx)
        if loss == "soft_l1":
            r = model.residuals(x).reshape(2, -1)
            spread = 1.4826 * np.median(np.abs(r))
            limit = float(np.sqrt(chi2.ppf(1.0 - OUTLIER_PROBABILITY, 2)))
            keep = np.hypot(r[0], r[1]) <= limit * max(spread, 1e-12)
            rows = np.concatenate([keep, keep])
            loss = "linear"
            continue
        jac = _jacobian(res, x, step)
        free_next, more, condition = _hold_undetermined(jac, scale, free, names, x)
        if not more:
            break
        # a parameter the fit moved into an undetermined direction goes back to its prior
        for h in more:
            j = names.index(h.name)
            x[j] = prior_x[j]
        held += more
        free = free_next

    idx = np.nonzero(free)[0]
    jf = jac[:, idx]
    dof = max(int(rows.sum()) + sky_mean.size - idx.size, 1)
    chi2_dof = float(np.sum(res(x) ** 2) / dof)
    info_inv = np.linalg.inv(jf.T @ jf)
    covariance = np.zeros((x.size, x.size))
    covariance[np.ix_(idx, idx)] = chi2_dof * info_inv
    # what the data cannot see at all is absorbed; the prior's uncertainty of what they see
    # too faintly is carried into the fitted parameters (a consider covariance)
    hidx = np.array([names.index(h.name) for h in held if not h.absorbed], dtype=int)
    if hidx.size:
        # consider covariance: the fit compensates a held parameter's error through G
        gain = info_inv @ jf.T @ jac[:, hidx]
        sigma_h = np.diag(scale[hidx] ** 2)
        covariance[np.ix_(idx, idx)] += gain @ sigma_h @ gain.T
        covariance[np.ix_(idx, hidx)] = -gain @ sigma_h
        covariance[np.ix_(hidx, idx)] = covariance[np.ix_(idx, hidx)].T
        covariance[np.ix_(hidx, hidx)] = sigma_h
    keep = rows[: rows.size // 2]
    cycles_used = int(np.count_nonzero(np.bincount(np.nonzero(usable)[0][keep], minlength=len(u1))))
    after = (model.residuals(x) * model.sigma)[rows]
    before = (model.residuals(prior_x) * model.sigma)[rows]
    say("done")
    return FitResult(
        errors=cal.SensorErrors.from_matrix(x[:p].reshape(n, len(cal.KINDS))), dop_scale=float(x[p]),
        sky_model=sky.sky_model if sky is not None else "",
        neutral_point_distance=float(x[p + 1]) if NEUTRAL_POINT_DISTANCE in names else math.nan,
        names=names, covariance=covariance, held=tuple(held),
        fixed=tuple(names[j] for j in np.nonzero(fixed)[0]), cycles=len(u1),
        cycles_used=cycles_used, samples_used=int(keep.sum()), samples_rejected=int((~keep).sum()),
        samples_unusable=int((~usable).sum()),
        rms_before_v=float(np.sqrt(np.mean(before**2))),
        rms_after_v=float(np.sqrt(np.mean(after**2))), chi2_per_dof=chi2_dof, condition=condition)


def summary(result: FitResult, correlation_threshold: float = 0.95) -> list[str]:
    """A short before/after report: residuals, samples, what was held and why, the parameters
    with their 1σ, and the strongest correlations."""
    lines = [
        f"residual RMS: {result.rms_before_v * 1e3:.3f} mV before (ideal head), "
        f"{result.rms_after_v * 1e3:.3f} mV after; χ²/dof {result.chi2_per_dof:.3f}",
        f"cycles: {result.cycles} ({result.cycles_used} used); sensor samples: "
        f"{result.samples_used} used, {result.samples_rejected} rejected as outliers, "
        f"{result.samples_unusable} unusable (status, NaN)",
        f"condition of the fit (prior-scaled): {result.condition:.3g}; "
        + (f"sky {result.sky_model}, " if result.sky_model else "")
        + f"d scale {result.dop_scale:.4f} ± {result.stddev_of(DOP_SCALE):.4f}"
        + (f", neutral points {math.degrees(result.neutral_point_distance):.3f}° ± "
           f"{math.degrees(result.stddev_of(NEUTRAL_POINT_DISTANCE)):.3f}° from the sun and antisun"
           if NEUTRAL_POINT_DISTANCE in result.names else ""),
    ]
    if result.fixed:
        lines.append(f"fixed by the prior: {', '.join(result.fixed)}")
    lines += [f"held: {h.name}: {h.reason}" for h in result.held]
    held = {h.name for h in result.held} | set(result.fixed)
    per_sensor = len(cal.KINDS)
    lines.append("sensor  " + "  ".join(f"{kind:>22}" for kind in cal.KINDS))
    vector, sd = result.vector, result.stddev
    for start in range(0, result.errors.size * per_sensor, per_sensor):
        name = result.names[start]
        cells = []
        for j in range(per_sensor):
            k = start + j
            mark = "*" if result.names[k] in held else " "
            cells.append(f"{format_value(result.names[k], vector[k])} ± "
                         f"{format_value(result.names[k], sd[k])}{mark}".rjust(22))
        lines.append(f"{name[name.index('[') + 1:-1]:>6}  " + "  ".join(cells))
    lines.append("(* held or fixed; absorbed parameters are 0 ± 0 by convention)")
    strong = sorted(result.correlations(correlation_threshold), key=lambda c: -abs(c[2]))
    if strong:
        shown = ", ".join(f"{a}~{b} {r:+.3f}" for a, b, r in strong[:8])
        more = f" (and {len(strong) - 8} more)" if len(strong) > 8 else ""
        lines.append(f"correlations beyond ±{correlation_threshold}: {shown}{more}")
    return lines
