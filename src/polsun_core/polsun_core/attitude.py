"""The head's attitude at the instant of observation, from an IMU's samples, with its error.

Samples are what sensor_msgs/Imu carries: a stamp (int ns, the IMU's clock), the orientation
IMU → world as a quaternion (x, y, z, w), its `orientation_covariance` and optionally the
angular velocity (rad/s, IMU body frame) with its covariance. `AttitudeBuffer` keeps the
recent ones in stamp order and gives the head → world attitude at any head stamp, or a reason
(`AttitudeStatus`); `attitude_arrays.AttitudeTrack` gives the same numbers for many stamps at
once (offline). Conventions, one sign each:

- **Time offset**: `time_offset` = head clock − IMU clock at the same instant (s). The attitude
  for head stamp t is the IMU's at t − time_offset; an IMU stamping 20 ms early: +0.020.
- **Mounting**: `mounting` is the head frame's orientation in the IMU frame (x_imu = R x_head,
  what tf2 gives for target = IMU frame, source = head frame), so
  R_head→world = R_imu→world · R_head→imu, and ω_head = R_head→imuᵀ ω_imu.
- **Input covariance**: `orientation_covariance` is the covariance of (roll, pitch, yaw) of
  R = Rz(yaw) Ry(pitch) Rx(roll), the angles about the fixed x, y, z axes, as robot_localization
  reads it (and as polsun's compass publishes it); -1 in its first element: no orientation, all
  zeros: unknown (`unknown_orientation_stddev`). The same rules for the angular velocity's.
- **Output covariance**: world frame. The true attitude is exp([δ]×) R with δ ~ N(0, Σ), δ in
  the IMU's world (ENU up to the IMU's yaw error): δ_z is the yaw error, which a mounting does
  not change and which does not reach roll and pitch. Σ = E Σ_rpy Eᵀ with
  E = [R e_x, Rz(yaw) e_y, e_z] (the Euler rates' axes), evaluated at the IMU's attitude.

Between samples k and k+1 (h apart, the stamp a after k and b before k+1) the attitude is the
slerp R_k exp(a/h · θ), θ = log(R_kᵀ R_k+1), corrected when both samples report a rate by the
second-order term −½ ab ω̇, ω̇ = (ω_k+1 − ω_k)/h (body frame): exact for a constant angular
acceleration, where plain slerp is off by ½ ab |ω̇| (≈ 0.1° at 50 Hz on a 5 Hz, 2° vibration).
The error model (independent per axis unless said; the coning term ½∫φ×ω is left out, ≤ 1e-5
rad at these rates):

- the samples' own Σ, interpolated linearly: an AHRS's errors change slowly (its filter's time
  constant is seconds), so neighbouring samples share theirs;
- with rates: the correction's noise (ab/2)² (Σω_k + Σω_k+1)/h², and what a constant ω̇ leaves
  out, a b (b − a)/12 |j| + a b (a b + (b − a) h)/24 |s| (the exact errors for a constant jerk j
  and snap s; j, s from the changes of ω̇ and j from the brackets before; |·|²/3 per axis);
- without rates: slerp's own error ab/2 · |ω̇|, ω̇ from the last two brackets' mean rates.

Past the newest sample n (by τ ≤ max_extrapolation, once the caller stops waiting) the
attitude is R_n exp(ω τ): ω the sample's rate, error τ² (Σω + D) + (τ²/2 |ω̇|)²/3; or without
one the last bracket's mean rate θ/h, centred h/2 earlier, error D τ² + (τ(τ + h)/2 |ω̇|)²/3.
A relative rotation R(t_now)ᵀ R(t_then) (`between`) keeps the errors that differ between the
two instants: both lookups' motion terms and the IMU's own drift between them, W |Δt| + D Δt²;
the common absolute error (the yaw of an IMU without magnetometer, a slow tilt bias) cancels.
W and D are diagonal in the world frame: random_walk² and drift_rate² in yaw (z), their tilt_
counterparts in roll and pitch (x, y). Each `Attitude` carries its source's W and D, so that two
lookups relate without the buffer; several relative rotations into one instant share errors
(`relative_errors`), which the estimator's window takes into its covariance.

The lookup is plain Python floats (a few µs, like fast_cycle); the array path is tested against it.
"""
from __future__ import annotations

import math
from bisect import bisect_right
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from math import atan2, hypot, isfinite, sqrt
from typing import NamedTuple

import numpy as np

from polsun_core.fast_cycle import matrix_from_quaternion, rotate_transposed
from polsun_core.float_rotations import (
    Cov,
    Matrix,
    Quat,
    Vec,
    blend,
    diagonal,
    euler_axes,
    plus,
    quaternion_from_rotation_vector,
    quaternion_multiply,
    rotation_vector_from_quaternion,
    sandwich,
    scaled,
    transposed,
)
from polsun_core.head import Status
from polsun_core.heading import Tilt
from polsun_core.validation import invalid

NS = 1e-9
_ZERO3: Vec = (0.0, 0.0, 0.0)
_ZERO9: Cov = (0.0,) * 9
_IDENTITY: Quat = (0.0, 0.0, 0.0, 1.0)


class AttitudeStatus(Status):
    """Why a lookup gives no attitude (OK: the array path's code for one that does)."""

    OK = 0
    WAIT = 1
    """No sample after the stamp has arrived yet: the one bracketing it may still come."""
    BEFORE_FIRST = 2
    """Before the first sample since the source (re)started."""
    EXPIRED = 3
    """Older than the oldest sample still held (`capacity`)."""
    GAP = 4
    """The samples around the stamp are more than `max_gap` apart (the IMU stopped a while)."""
    STALE = 5
    """Past the newest sample by more than `max_extrapolation`."""
    NO_RATE = 6
    """Past the newest sample with no angular velocity: none reported, no bracket before it."""
    EMPTY = 7
    """No sample yet."""


# The lookup's common answers as module constants: an enum attribute costs 0.16 µs a read.
_WAIT = AttitudeStatus.WAIT
_GAP = AttitudeStatus.GAP


class SampleStatus(Status):
    """What `AttitudeBuffer.add` did with a sample."""

    ACCEPTED = 0
    RESTARTED = 1
    """Its stamp went backwards (the source restarted): the buffer was reset, then it was kept."""
    DUPLICATE = 2
    """The newest sample's stamp again: ignored."""
    NO_ORIENTATION = 3
    """orientation_covariance[0] == -1 (sensor_msgs/Imu): the message has no orientation."""
    INVALID = 4
    """A zero or non-finite quaternion, or a non-finite or negative covariance, or rate."""


@dataclass(frozen=True)
class AttitudeConfig:
    """How an IMU's samples give the head's attitude (radians, seconds); validated on construction."""

    capacity: int = 1024
    """Samples held (the oldest are dropped): 10 s at 100 Hz."""
    max_gap: float = 0.1
    """Two samples further apart bracket nothing (GAP)."""
    max_extrapolation: float = 0.05
    """Farthest past the newest sample a lookup extrapolates (else STALE)."""
    time_offset: float = 0.0
    """Head clock − IMU clock at the same instant (see the module docstring)."""
    mounting: tuple[float, float, float, float] = _IDENTITY
    """The head frame's orientation in the IMU frame, (x, y, z, w): x_imu = R x_head."""
    unknown_orientation_stddev: tuple[float, float, float] = (math.radians(1.0), math.radians(1.0),
                                                              math.pi)
    """1σ of roll, pitch and yaw of a sample whose covariance is all zeros (unknown)."""
    unknown_rate_stddev: float = math.radians(0.1)
    """1σ per axis of a reported angular velocity whose covariance is all zeros (rad/s)."""
    drift_rate: float = math.radians(0.05)
    """1σ of the rate at which the IMU's yaw error drifts (the gyro bias its filter leaves),
    rad/s: in extrapolations and relative rotations."""
    random_walk: float = math.radians(0.05)
    """The IMU's yaw error's random walk (its angle random walk and its filter's corrections),
    rad/√s: in relative rotations."""
    tilt_drift_rate: float | None = None
    """`drift_rate` of the roll and pitch error (about the world's x and y); None: drift_rate.
    An AHRS's gravity reference holds its tilt, so its gyro bias drifts the yaw alone (0)."""
    tilt_random_walk: float | None = None
    """`random_walk` of the roll and pitch error; None: random_walk. A tilt error correlated
    over τ with 1σ σ wanders by about σ √(2/τ) per √s over times short against τ."""

    def __post_init__(self) -> None:
        if isinstance(self.capacity, bool) or not isinstance(self.capacity, int) or self.capacity < 2:
            invalid("capacity", f"must be an integer >= 2, got {self.capacity!r}")
        if not (isfinite(self.max_gap) and self.max_gap > 0.0):
            invalid("max_gap", f"must be positive seconds, got {self.max_gap}")
        if not (isfinite(self.max_extrapolation) and self.max_extrapolation >= 0.0):
            invalid("max_extrapolation", f"must be >= 0 s, got {self.max_extrapolation}")
        if not isfinite(self.time_offset):
            invalid("time_offset", f"must be finite seconds, got {self.time_offset}")
        q = np.asarray(self.mounting, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or not np.linalg.norm(q) > 0.0:
            invalid("mounting", f"must be a finite non-zero quaternion (x, y, z, w), got {self.mounting}")
        sd = np.asarray(self.unknown_orientation_stddev, dtype=float)
        if sd.shape != (3,) or not np.all(np.isfinite(sd) & (sd >= 0.0)):
            invalid("unknown_orientation_stddev",
                    f"must be 3 rad >= 0 (roll, pitch, yaw), got {self.unknown_orientation_stddev}")
        for name in ("unknown_rate_stddev", "drift_rate", "random_walk", "tilt_drift_rate",
                     "tilt_random_walk"):
            value = getattr(self, name)
            if value is None and name.startswith("tilt_"):
                continue
            if not (isfinite(value) and value >= 0.0):
                invalid(name, f"must be finite and >= 0, got {value}")

    def per_axis(self, tilt: float | None, yaw: float) -> Cov:
        """diag(t², t², yaw²) in the world frame, t = tilt (None: yaw)."""
        t = yaw if tilt is None else tilt
        return (t * t, 0.0, 0.0, 0.0, t * t, 0.0, 0.0, 0.0, yaw * yaw)


class Attitude(NamedTuple):
    """The head's attitude at one head stamp."""

    stamp: int
    """Head clock, ns."""
    quaternion: Quat
    """Head → world, (x, y, z, w)."""
    angular_velocity: Vec
    """Head frame, rad/s."""
    covariance: Cov
    """World-frame rotation error (module docstring), rad², row-major 9."""
    motion_covariance: Cov
    """The share of `covariance` from the motion between samples (interpolation or
    extrapolation), which two lookups at different instants do not share."""
    extrapolation: float
    """Seconds past the newest sample (0 between two samples)."""
    random_walk_covariance: Cov = _ZERO9
    """The source's error's random walk per second, world frame (rad²/s: `random_walk`² and
    `tilt_random_walk`² on the diagonal)."""
    drift_rate_covariance: Cov = _ZERO9
    """Its drift rate's (rad²/s²): how its error moves away from this lookup's, so that
    `between` relates two lookups without the buffer."""

    def rotation(self) -> Matrix:
        """Head → world matrix, rows."""
        return matrix_from_quaternion(self.quaternion)

    def tilt(self) -> Tilt:
        """Roll and pitch of R = Rz Ry Rx with their 2×2 covariance, for the sun compass.

        Only δ's horizontal part reaches them: (droll, dpitch) = J (δx, δy),
        J = [[cos y / cos p, sin y / cos p], [−sin y, cos y]] (the inverse of E's first rows).
        """
        x, y, z, w = self.quaternion
        r20, r21, r22 = 2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)
        r00, r10 = 1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + z * w)
        cp, horizontal = hypot(r21, r22), hypot(r00, r10)  # cos pitch, and cos pitch again
        cy, sy = (r00 / horizontal, r10 / horizontal) if horizontal > 0.0 else (1.0, 0.0)
        roll, pitch = atan2(r21, r22), atan2(-r20, cp)
        c = self.covariance
        j00, j01 = (cy / cp, sy / cp) if cp > 0.0 else (math.inf, math.inf)
        t00 = j00 * c[0] + j01 * c[3]
        t01 = j00 * c[1] + j01 * c[4]
        t10 = -sy * c[0] + cy * c[3]
        t11 = -sy * c[1] + cy * c[4]
        rr, rp, pp = t00 * j00 + t01 * j01, t00 * -sy + t01 * cy, t10 * -sy + t11 * cy
        return Tilt(np.array(roll), np.array(pitch), np.array(((rr, rp), (rp, pp))))


def exact_attitude(quaternion: Sequence[float], stamp: int = 0) -> Attitude:
    """An attitude known without error (head → world (x, y, z, w), normalised): what a plain
    quaternion means to the estimator; a zero or non-finite one is an `orientation` ValueError."""
    matrix_from_quaternion(quaternion)  # its validation and message
    x, y, z, w = (float(c) for c in quaternion)
    norm = sqrt(x * x + y * y + z * z + w * w)
    return Attitude(stamp, (x / norm, y / norm, z / norm, w / norm), _ZERO3, _ZERO9, _ZERO9, 0.0)


class Relative(NamedTuple):
    """The head's rotation from one instant to another, R(t_now)ᵀ R(t_then)."""

    quaternion: Quat
    """Head frame at t_then → head frame at t_now (x, y, z, w)."""
    covariance: Cov
    """Its error in the head frame at t_now: the truth is exp([ε]×) R, ε ~ N(0, covariance)."""

    def rotation(self) -> Matrix:
        return matrix_from_quaternion(self.quaternion)


class _Sample(NamedTuple):
    q: Quat
    """Head → world."""
    rate: Vec | None
    """Head frame."""
    covariance: Cov
    """World frame."""
    rate_covariance: Cov | None
    """The rate's, world frame."""


class _Bracket(NamedTuple):
    """From the sample before to the one it is stored with."""

    h: float
    gap: bool
    theta: Vec
    """log(R_k^T R_k+1), head frame at k."""
    mean_rate: Vec
    correction: Vec
    """−½ ω̇ (zero unless rated): the slerp's second-order term per (a b)."""
    rate_noise: Cov
    """(Σω_k + Σω_k+1) / h², world (zero unless rated)."""
    rated: bool
    """Both samples report a rate."""
    accel: Vec | None
    """ω̇ from the rates (rated) or the last two mean rates; None without a bracket before."""
    jerk: Vec | None
    """The change of ω̇ from the bracket before (both rated), else None."""
    jerk_sq: float
    snap_sq: float
    """|s|² of the change of the jerk from the bracket before (both with one), else 0."""


class Held(NamedTuple):
    """A buffer's samples (n) as arrays; row j's bracket runs from sample j − 1 to j (row 0 and
    has_bracket False: none). A missing rate is NaN, a missing ω̇ zero (its square adds nothing)."""

    stamp: np.ndarray
    quaternion: np.ndarray
    rate: np.ndarray
    covariance: np.ndarray
    rate_covariance: np.ndarray
    has_bracket: np.ndarray
    h: np.ndarray
    gap: np.ndarray
    theta: np.ndarray
    mean_rate: np.ndarray
    correction: np.ndarray
    rate_noise: np.ndarray
    rated: np.ndarray
    accel: np.ndarray
    jerk_sq: np.ndarray
    snap_sq: np.ndarray
    trimmed: bool


def _finite(values: Sequence[float]) -> bool:
    """No NaN or inf among them (a sum carries both; only magnitudes near 1e308 could overflow)."""
    return isfinite(sum(values))


def _diagonal_ok(c: Sequence[float]) -> bool:
    return c[0] >= 0.0 and c[4] >= 0.0 and c[8] >= 0.0


# ------------------------------------------------------------------ the live buffer
class AttitudeBuffer:
    """The recent samples of one IMU, in stamp order, and the attitude at any head stamp.

    `add` takes each sample as it arrives; a stamp going backwards resets the buffer (counted
    in `restarts`), and every sample is counted by its `SampleStatus` label in `counts`.
    `at(stamp)` interpolates between the samples around the stamp or tells the caller to WAIT
    for the one after it; with `extrapolate=True` (the caller has waited long enough) it
    extrapolates past the newest instead. A result depends only on the samples around the
    stamp (and the bracket before them), never on when the lookup was made.
    """

    def __init__(self, config: AttitudeConfig | None = None) -> None:
        self.config = config = config or AttitudeConfig()
        self.offset_ns = round(config.time_offset / NS)
        """`time_offset` in ns: a head stamp t looks up the IMU's t − offset_ns."""
        self.max_extrapolation_ns = round(config.max_extrapolation / NS)
        self._max_gap_ns = round(config.max_gap / NS)
        mx, my, mz, mw = (float(c) for c in config.mounting)
        norm = sqrt(mx * mx + my * my + mz * mz + mw * mw)
        self._mounting: Quat = (mx / norm, my / norm, mz / norm, mw / norm)
        self._mounting_matrix = matrix_from_quaternion(self._mounting)
        sr, sp, sy = config.unknown_orientation_stddev
        self._unknown_covariance: Cov = (sr * sr, 0.0, 0.0, 0.0, sp * sp, 0.0, 0.0, 0.0, sy * sy)
        v = config.unknown_rate_stddev ** 2
        self._unknown_rate_covariance: Cov = (v, 0.0, 0.0, 0.0, v, 0.0, 0.0, 0.0, v)
        self.drift = config.per_axis(config.tilt_drift_rate, config.drift_rate)
        """`Attitude.drift_rate_covariance` of every lookup."""
        self.walk = config.per_axis(config.tilt_random_walk, config.random_walk)
        self.restarts = 0
        self.counts: Counter[str] = Counter()
        self._stamps: list[int] = []
        self._samples: list[_Sample] = []
        self._brackets: list[_Bracket | None] = []
        self._trimmed = False

    def __len__(self) -> int:
        return len(self._stamps)

    def clear(self) -> None:
        """Forget every sample (as a restart does)."""
        self._stamps.clear()
        self._samples.clear()
        self._brackets.clear()
        self._trimmed = False

    @property
    def newest(self) -> int | None:
        """The newest sample's stamp (IMU clock, ns), None without any."""
        return self._stamps[-1] if self._stamps else None

    def snapshot(self) -> Held:
        """The held samples and brackets as arrays, for `attitude_arrays.AttitudeTrack`."""
        samples, brackets = self._samples, self._brackets
        n = len(samples)
        empty = _Bracket(math.nan, False, _ZERO3, _ZERO3, _ZERO3, _ZERO9, False, None, None, 0.0, 0.0)
        rows = [b if b is not None else empty for b in brackets]
        nan3 = (math.nan,) * 3

        def matrices(values: list[Cov]) -> np.ndarray:
            return np.array(values, dtype=float).reshape(n, 3, 3)

        return Held(
            stamp=np.array(self._stamps, dtype=np.int64).reshape(n),
            quaternion=np.array([s.q for s in samples], dtype=float).reshape(n, 4),
            rate=np.array([nan3 if s.rate is None else s.rate for s in samples]).reshape(n, 3),
            covariance=matrices([s.covariance for s in samples]),
            rate_covariance=matrices([_ZERO9 if s.rate_covariance is None else s.rate_covariance
                                      for s in samples]),
            has_bracket=np.array([b is not None for b in brackets], dtype=bool).reshape(n),
            h=np.array([b.h for b in rows], dtype=float).reshape(n),
            gap=np.array([b.gap for b in rows], dtype=bool).reshape(n),
            theta=np.array([b.theta for b in rows], dtype=float).reshape(n, 3),
            mean_rate=np.array([b.mean_rate for b in rows], dtype=float).reshape(n, 3),
            correction=np.array([b.correction for b in rows], dtype=float).reshape(n, 3),
            rate_noise=matrices([b.rate_noise for b in rows]),
            rated=np.array([b.rated for b in rows], dtype=bool).reshape(n),
            accel=np.array([_ZERO3 if b.accel is None else b.accel for b in rows], dtype=float).reshape(n, 3),
            jerk_sq=np.array([b.jerk_sq for b in rows], dtype=float).reshape(n),
            snap_sq=np.array([b.snap_sq for b in rows], dtype=float).reshape(n),
            trimmed=self._trimmed)

    # -- input --------------------------------------------------------------------------------
    def add(self, stamp: int, orientation: Sequence[float], orientation_covariance: Sequence[float],
            angular_velocity: Sequence[float] | None = None,
            angular_velocity_covariance: Sequence[float] | None = None) -> SampleStatus:
        """One sample as sensor_msgs/Imu carries it: stamp (ns, IMU clock), orientation IMU →
        world (x, y, z, w), its 9 covariance values (REP-145 meaning, module docstring), the
        body angular velocity (rad/s) and its covariance (None, or [-1, ...]: not reported)."""
        status = self._add(stamp, orientation, orientation_covariance, angular_velocity,
                           angular_velocity_covariance)
        self.counts[status.label] += 1
        return status

    def _add(self, stamp: int, orientation: Sequence[float], orientation_covariance: Sequence[float],
             angular_velocity: Sequence[float] | None,
             angular_velocity_covariance: Sequence[float] | None) -> SampleStatus:
        oc = tuple(map(float, orientation_covariance))
        if len(oc) != 9:
            invalid("orientation_covariance", f"expected 9 values, got {len(oc)}")
        if oc[0] == -1.0:
            return SampleStatus.NO_ORIENTATION
        x, y, z, w = map(float, orientation)
        norm = sqrt(x * x + y * y + z * z + w * w)
        if not (isfinite(norm) and norm > 0.0 and _finite(oc) and _diagonal_ok(oc)):
            return SampleStatus.INVALID
        q_imu = (x / norm, y / norm, z / norm, w / norm)
        rate: Vec | None = None
        rate_cov: Cov | None = None
        if angular_velocity is not None and not (
                angular_velocity_covariance is not None and angular_velocity_covariance[0] == -1.0):
            rx, ry, rz = map(float, angular_velocity)
            rc = (self._unknown_rate_covariance if angular_velocity_covariance is None
                  else tuple(map(float, angular_velocity_covariance)))
            if len(rc) != 9:
                invalid("angular_velocity_covariance", f"expected 9 values, got {len(rc)}")
            if not (_finite((rx, ry, rz)) and _finite(rc) and _diagonal_ok(rc)):
                return SampleStatus.INVALID
            if not any(rc):
                rc = self._unknown_rate_covariance
            rate = rotate_transposed(self._mounting_matrix, (rx, ry, rz))
            rate_cov = sandwich(matrix_from_quaternion(q_imu), rc)
        if not any(oc):
            oc = self._unknown_covariance

        status = SampleStatus.ACCEPTED
        stamps = self._stamps
        if stamps and stamp <= stamps[-1]:
            if stamp == stamps[-1]:
                return SampleStatus.DUPLICATE
            self.restarts += 1
            self.clear()
            status = SampleStatus.RESTARTED
        sample = _Sample(quaternion_multiply(q_imu, self._mounting), rate, sandwich(euler_axes(q_imu), oc),
                         rate_cov)
        self._brackets.append(self._bracket(stamp, sample) if stamps else None)
        stamps.append(int(stamp))
        self._samples.append(sample)
        if len(stamps) > self.config.capacity:
            del stamps[0], self._samples[0], self._brackets[0]
            self._trimmed = True
        return status

    def _bracket(self, stamp: int, new: _Sample) -> _Bracket:
        """The bracket from the newest sample to `new` (stamped `stamp`)."""
        last = self._samples[-1]
        previous = self._brackets[-1]
        if previous is not None and previous.gap:
            previous = None
        h_ns = stamp - self._stamps[-1]
        h = h_ns * NS
        x0, y0, z0, w0 = last.q
        theta = rotation_vector_from_quaternion(quaternion_multiply((-x0, -y0, -z0, w0), new.q))
        mean = (theta[0] / h, theta[1] / h, theta[2] / h)
        accel: Vec | None = None
        jerk: Vec | None = None
        jerk_sq = snap_sq = 0.0
        r0, r1, n0, n1 = last.rate, new.rate, last.rate_covariance, new.rate_covariance
        rated = r0 is not None and r1 is not None
        if r0 is not None and r1 is not None and n0 is not None and n1 is not None:
            accel = ((r1[0] - r0[0]) / h, (r1[1] - r0[1]) / h, (r1[2] - r0[2]) / h)
            correction = (-0.5 * accel[0], -0.5 * accel[1], -0.5 * accel[2])
            inv_h2 = 1.0 / (h * h)
            noise = tuple([(c0 + c1) * inv_h2 for c0, c1 in zip(n0, n1)])
            if previous is not None and previous.rated and previous.accel is not None:
                span = 0.5 * (h + previous.h)
                p = previous.accel
                jerk = ((accel[0] - p[0]) / span, (accel[1] - p[1]) / span, (accel[2] - p[2]) / span)
                jerk_sq = jerk[0] * jerk[0] + jerk[1] * jerk[1] + jerk[2] * jerk[2]
                if previous.jerk is not None:
                    p = previous.jerk
                    snap_sq = (((jerk[0] - p[0]) / span) ** 2 + ((jerk[1] - p[1]) / span) ** 2
                               + ((jerk[2] - p[2]) / span) ** 2)
        else:
            correction, noise = _ZERO3, _ZERO9
            if previous is not None:
                span = 0.5 * (h + previous.h)
                p = previous.mean_rate
                accel = ((mean[0] - p[0]) / span, (mean[1] - p[1]) / span, (mean[2] - p[2]) / span)
        return _Bracket(h, h_ns > self._max_gap_ns, theta, mean, correction, noise, rated, accel,
                        jerk, jerk_sq, snap_sq)

    # -- lookups ------------------------------------------------------------------------------
    def at(self, stamp: int, extrapolate: bool = False) -> Attitude | AttitudeStatus:
        """The head's attitude at head stamp `stamp` (ns), or why there is none.

        Between two samples: interpolated. Past the newest: WAIT, or with `extrapolate`
        extrapolated up to max_extrapolation (STALE beyond); on the newest, at once (the
        extrapolation by 0 s, which a later sample would not change: a source that stamps its
        samples with the head's cycles needs no wait).
        """
        t = stamp - self.offset_ns
        stamps = self._stamps
        i = bisect_right(stamps, t)
        if i and i == len(stamps) and stamps[-1] == t:
            found = self._extrapolate(stamp, 0)
            if found is AttitudeStatus.NO_RATE:  # no rate is needed to go nowhere
                q, _, covariance, _ = self._samples[-1]
                return Attitude(stamp, q, _ZERO3, covariance, _ZERO9, 0.0, self.walk, self.drift)
            return found
        if i == len(stamps):
            if not extrapolate:
                return _WAIT
            if not stamps:
                return AttitudeStatus.EMPTY
            return self._extrapolate(stamp, t - stamps[-1])
        if i == 0:
            return AttitudeStatus.EXPIRED if self._trimmed else AttitudeStatus.BEFORE_FIRST
        bracket = self._brackets[i]
        assert bracket is not None  # every sample after the first has one
        h, gap, th, mean_rate, c, rate_noise, rated, d, _, jerk_sq, snap_sq = bracket  # one unpack
        if gap:
            return _GAP
        t0, t1 = stamps[i - 1], stamps[i]
        q0, r0, c0, _ = self._samples[i - 1]
        _, r1, c1, _ = self._samples[i]
        alpha = (t - t0) / (t1 - t0)
        a, b = (t - t0) * NS, (t1 - t) * NS
        ab = a * b
        step = quaternion_from_rotation_vector(alpha * th[0] + ab * c[0], alpha * th[1] + ab * c[1],
                                               alpha * th[2] + ab * c[2])
        q = quaternion_multiply(q0, step)
        beta = 1.0 - alpha
        half = 0.5 * ab
        if rated:
            assert r0 is not None and r1 is not None
            rate = (beta * r0[0] + alpha * r1[0], beta * r0[1] + alpha * r1[1], beta * r0[2] + alpha * r1[2])
            cubic = ab * (b - a) / 12.0
            quartic = ab * (ab + (b - a) * h) / 24.0
            left = (cubic * cubic * jerk_sq + quartic * quartic * snap_sq) / 3.0
            motion = scaled(half * half, rate_noise, left)
        else:
            rate = mean_rate
            accel_sq = 0.0 if d is None else d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            motion = diagonal(half * half * accel_sq / 3.0)
        return Attitude(stamp, q, rate, blend(beta, c0, alpha, c1, motion), motion, 0.0, self.walk,
                        self.drift)

    def _extrapolate(self, stamp: int, ahead_ns: int) -> Attitude | AttitudeStatus:
        """Past the newest sample by ahead_ns >= 0."""
        if ahead_ns > self.max_extrapolation_ns:
            return AttitudeStatus.STALE
        sample = self._samples[-1]
        bracket = self._brackets[-1]
        if bracket is not None and bracket.gap:
            bracket = None
        tau = ahead_ns * NS
        d = None if bracket is None else bracket.accel
        accel_sq = 0.0 if d is None else d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        if sample.rate is not None and sample.rate_covariance is not None:
            rate = sample.rate
            tau2 = tau * tau
            curvature = 0.5 * tau2
            motion = plus(scaled(tau2, sample.rate_covariance, curvature * curvature * accel_sq / 3.0),
                          scaled(tau2, self.drift, 0.0))
        elif bracket is not None:
            rate = bracket.mean_rate
            curvature = 0.5 * tau * (tau + bracket.h)
            motion = scaled(tau * tau, self.drift, curvature * curvature * accel_sq / 3.0)
        else:
            return AttitudeStatus.NO_RATE
        q = quaternion_multiply(sample.q,
                                quaternion_from_rotation_vector(rate[0] * tau, rate[1] * tau, rate[2] * tau))
        return Attitude(stamp, q, rate, plus(sample.covariance, motion), motion, tau, self.walk,
                        self.drift)

    def tilt_at(self, stamp: int, extrapolate: bool = False) -> Tilt | AttitudeStatus:
        """Roll, pitch and their covariance at the stamp (`Attitude.tilt`), or why there is none."""
        found = self.at(stamp, extrapolate)
        return found if isinstance(found, AttitudeStatus) else found.tilt()

    def relative(self, now: int, then: int, extrapolate: bool = False) -> Relative | AttitudeStatus:
        """R(now)ᵀ R(then) of two head stamps, or why there is none (the first lookup's reason)."""
        at_now = self.at(now, extrapolate)
        if isinstance(at_now, AttitudeStatus):
            return at_now
        at_then = self.at(then, extrapolate)
        if isinstance(at_then, AttitudeStatus):
            return at_then
        return between(at_now, at_then)


def between(now: Attitude, then: Attitude) -> Relative:
    """R(now)ᵀ R(then) of two lookups of one source, with the error they do not share.

    ε = R_nowᵀ (δ_then − δ_now): the two motion terms and the source's drift between them,
    random_walk² |Δt| + drift_rate² Δt² (now's, per world axis), rotated into the head frame at now.
    """
    x, y, z, w = now.quaternion
    q = quaternion_multiply((-x, -y, -z, w), then.quaternion)
    dt = abs(now.stamp - then.stamp) * NS
    drift = plus(scaled(dt, now.random_walk_covariance, 0.0), scaled(dt * dt, now.drift_rate_covariance, 0.0))
    return Relative(q, sandwich(transposed(now.rotation()),
                                plus(plus(now.motion_covariance, then.motion_covariance), drift)))


class RelativeErrors(NamedTuple):
    """The errors ε_k of the relative rotations `between(now, then_k)` of lookups before now,
    jointly (all head frame at now): Cov(ε_k, ε_l) = common + [k = l] own_k + min(span_k, span_l)
    random_walk + span_k span_l drift_rate. Now's motion term is in all of them, and the drift
    over the time two of them both span in both (a random walk and a constant rate); for k = l
    it is `between`'s covariance."""

    common: Cov
    own: list[Cov]
    span: list[float]
    """now − then_k, s."""
    random_walk: Cov
    drift_rate: Cov


def relative_errors(now: Attitude, thens: Sequence[Attitude]) -> RelativeErrors:
    """The joint errors of `between(now, then)` for each of `thens` (all before now)."""
    into_now = transposed(now.rotation())
    return RelativeErrors(sandwich(into_now, now.motion_covariance),
                          [sandwich(into_now, then.motion_covariance) for then in thens],
                          [(now.stamp - then.stamp) * NS for then in thens],
                          sandwich(into_now, now.random_walk_covariance),
                          sandwich(into_now, now.drift_rate_covariance))
