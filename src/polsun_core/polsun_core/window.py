"""The estimator's multi-epoch window on a moving head: older epochs carried into the current
head frame, and the uncertainty of that rotation in their weights and in the covariance.

`Window` keeps the used measurements of the last K − 1 cycles, each with the head's attitude
at its stamp (`attitude.Attitude`, e.g. from `AttitudeBuffer.at`; a plain quaternion is an
attitude without error, `attitude.exact_attitude`). At the current cycle each older epoch's
rows go into the current head frame by the relative rotation R(now)ᵀ R(then)
(`attitude.between`), whose error ε (head frame at now, ε ~ N(0, Σ_rel)) is what the two
lookups do not share: their interpolation or extrapolation terms and the source's drift
between them. The absolute error both share, the yaw of an IMU without magnetometer, cancels.

The rotation's error moves each older φ. With an older sensor's rows a, b and view z = a × b
in the current head frame and the unit sun s = p a + q b + c z, φ = atan2(q, p); the true rows
are exp([ε]×) a and exp([ε]×) b, so dp = ε·(a × s), dq = ε·(b × s), and with z × s = p b − q a

    dφ/dε = ((p b − q a) × s) / ρ² = ((z × s) × s) / ρ² = (c s − z) / ρ²,   ρ² = p² + q² = 1 − c²

(|dφ/dε| = 1/ρ; a rotation about the sun moves no φ; even in s, so the sign does not matter).
`rotation_weights` adds J Σ_rel Jᵀ to each older φ's variance at a solution s: a fast or jerky
drive, or an IMU sampled far from the stamps, counts old epochs less.

Those weights treat each φ's share of the rotation error as its own, but one epoch's sensors
share their ε, and the epochs share now's lookup error and the drift over the time they both
span (`attitude.RelativeErrors`). The cycle's covariance takes them as they are: on the tangent
basis (e1, e2 = s × e1) a rotation ε of an older frame moves its φ as the sun moving by s × ε,
whose coordinates are G ε, G = (−e2, e1)ᵀ, so J_i = H_i G with H_i = dφ_i/d(tangent) and the
weighted estimate's error is F⁻¹ Σ_i w_i H_iᵀ (n_i + H_i G ε_k(i)). Its covariance is

    F⁻¹ (F − Σ_i w_i² e_i H_iᵀH_i + Σ_kl F_k G Cov(ε_k, ε_l) Gᵀ F_l) F⁻¹,

e_i = J_i Σ_rel Jᵀ_i the variance the weight w_i took in, F_k the older epoch k's share of F
(`Window.fisher`); the sums over epoch pairs take O(K) by the structure of Cov(ε_k, ε_l).
"""
from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import NamedTuple

from polsun_core import fast_cycle as fc
from polsun_core.attitude import Attitude, RelativeErrors, between, relative_errors
from polsun_core.float_rotations import Cov
from polsun_core.kernels import Epoch, Fisher, Measured, Solution

Vec = fc.Vec
Rows = tuple[Vec, Vec, Vec]
"""A sensor's a = x_A, b = y_A and view z = a × b in the head frame."""

_TINY = 1e-300
_ZERO: Fisher = (0.0, 0.0, 0.0)


class _Held(NamedTuple):
    """An older cycle's used measurements, rows in the head frame at its own stamp."""

    attitude: Attitude
    a: list[Vec]
    b: list[Vec]
    z: list[Vec]
    phi: list[float]
    weight: list[float]


class Carried(NamedTuple):
    """The window's older epochs at the current cycle, newest first."""

    epochs: list[Epoch]
    """Rows in the current head frame, the measurements' own weights."""
    covariances: list[Cov]
    """Σ_rel of each epoch's rotation into the current head frame (row-major 9, rad²)."""
    errors: RelativeErrors
    """The same rotations' errors jointly."""
    uncertain: bool
    """Some rotation has an error (else `rotation_weights` would change nothing)."""


class Window:
    """The last `size` cycles' used measurements and attitudes (size 0: no window)."""

    def __init__(self, rows: Sequence[Rows], size: int) -> None:
        self._rows = list(rows)
        self._held: deque[_Held] = deque(maxlen=size)

    def __len__(self) -> int:
        return len(self._held)

    def clear(self) -> None:
        self._held.clear()

    @property
    def measurements(self) -> int:
        """Measurements held."""
        return sum(len(e.phi) for e in self._held)

    def push(self, attitude: Attitude, measured: Measured) -> None:
        """This cycle's used measurements (weight > 0) with the head's attitude at its stamp."""
        if self._held.maxlen == 0:
            return
        keep = [i for i, wi in enumerate(measured.weight) if wi > 0.0]
        rows = self._rows
        self._held.appendleft(_Held(attitude, [rows[i][0] for i in keep], [rows[i][1] for i in keep],
                                    [rows[i][2] for i in keep], [measured.phi[i] for i in keep],
                                    [measured.weight[i] for i in keep]))

    def carried(self, now: Attitude) -> Carried:
        """The older epochs in the head frame at `now`, with their rotations' errors."""
        epochs, covariances = [], []
        rotate = fc.rotate
        for held in self._held:
            relative = between(now, held.attitude)
            r = relative.rotation()
            epochs.append(Epoch([rotate(r, v) for v in held.a], [rotate(r, v) for v in held.b],
                                [rotate(r, v) for v in held.z], held.phi, held.weight))
            covariances.append(relative.covariance)
        return Carried(epochs, covariances, relative_errors(now, [h.attitude for h in self._held]),
                       any(any(c) for c in covariances))

    def fisher(self, solution: Solution, measured: Measured, carried: Carried, weighted: Sequence[Epoch]
               ) -> Fisher:
        """The solution's F with the rotations' errors as they are (module docstring): the
        inverse of F_s⁻¹ + F⁻¹ (Σ_kl F_k G Cov(ε_k, ε_l) Gᵀ F_l − Σ_i w_i² e_i H_iᵀH_i) F⁻¹, F and
        F_k from the older epochs as solved (`weighted`) at the solution, F_s the solution's own
        (the same, or while the model error is on, its model-error F). A singular F_s stays."""
        s, (e1, e2), f_s = solution.direction, solution.basis, solution.fisher
        if not _positive(f_s):
            return f_s
        rejected = set(solution.rejected)
        rows = self._rows
        total = _information([(*rows[i][0], *rows[i][1], *rows[i][2], measured.phi[i], w)
                              for i, w in enumerate(measured.weight) if w > 0.0 and i not in rejected], s)
        shares: list[Fisher] = []
        taken = _ZERO
        first = len(measured.weight)
        for solved, plain in zip(weighted, carried.epochs):
            used = [i for i in range(len(solved.phi)) if first + i not in rejected]
            first += len(solved.phi)
            w = [solved.weight[i] for i in used]
            shares.append(_information(_packed(solved, used, w), s))
            total = _plus(total, shares[-1])
            # w² e = w − w² / w_plain: the share of the weight the rotation's variance took in
            took = [wi - wi * wi / plain.weight[i] for wi, i in zip(w, used)]
            if any(took):
                taken = _plus(taken, _information(_packed(solved, used, took), s))
        errors = carried.errors
        older = q = drifting = _ZERO
        for share, motion, span in zip(shares, errors.own, errors.span):
            older = _plus(older, share)
            q = _plus(q, _outer(share, _projected(motion, e1, e2)))
            drifting = _plus(drifting, _scaled(span, share))
        q = _plus(q, _outer(older, _projected(errors.common, e1, e2)))
        q = _plus(q, _outer(drifting, _projected(errors.drift_rate, e1, e2)))
        # The random walk's increment over [span_(m-1), span_m] is in every epoch at least span_m
        # back: it adds (span_m − span_(m-1)) T_m², T_m the sum of those epochs' F_k.
        walk = _projected(errors.random_walk, e1, e2)
        tail, before = older, 0.0
        for m in sorted(range(len(shares)), key=lambda j: abs(errors.span[j])):
            span = abs(errors.span[m])
            q = _plus(q, _scaled(span - before, _outer(tail, walk)))
            tail, before = _plus(tail, _scaled(-1.0, shares[m])), span
        if not _positive(total):
            return f_s
        covariance = _plus(_inverse(f_s), _outer(_inverse(total), _plus(q, _scaled(-1.0, taken))))
        return _inverse(covariance) if _positive(covariance) else f_s


def _packed(epoch: Epoch, used: Sequence[int], weight: Sequence[float]) -> list[fc.Measurement]:
    return fc.pack([epoch.a[i] for i in used], [epoch.b[i] for i in used], [epoch.z[i] for i in used],
                   [epoch.phi[i] for i in used], weight)


def _information(meas: Sequence[fc.Measurement], s: Vec) -> Fisher:
    """Σ w H Hᵀ of the measurements at s, on the tangent basis of s."""
    return fc.linearize(meas, s)[0] if meas else (0.0, 0.0, 0.0)


def _projected(c: Cov, e1: Vec, e2: Vec) -> Fisher:
    """G C Gᵀ, G = (−e2, e1)ᵀ: a rotation error's covariance as the sun's on the tangent plane."""
    def form(u: Vec, v: Vec) -> float:
        return (u[0] * (c[0] * v[0] + c[1] * v[1] + c[2] * v[2])
                + u[1] * (c[3] * v[0] + c[4] * v[1] + c[5] * v[2])
                + u[2] * (c[6] * v[0] + c[7] * v[1] + c[8] * v[2]))
    return form(e2, e2), -form(e2, e1), form(e1, e1)


def _outer(x: Fisher, p: Fisher) -> Fisher:
    """X P X of symmetric 2×2 matrices (a, b, c) = [[a, b], [b, c]]."""
    a, b, c = x
    p0, p1, p2 = p
    u0, u1 = a * p0 + b * p1, a * p1 + b * p2
    v0, v1 = b * p0 + c * p1, b * p1 + c * p2
    return u0 * a + u1 * b, u0 * b + u1 * c, v0 * b + v1 * c


def _plus(x: Fisher, y: Fisher) -> Fisher:
    return x[0] + y[0], x[1] + y[1], x[2] + y[2]


def _scaled(f: float, x: Fisher) -> Fisher:
    return f * x[0], f * x[1], f * x[2]


def _positive(x: Fisher) -> bool:
    """Positive definite (NaN: not)."""
    return x[0] > 0.0 and x[0] * x[2] - x[1] * x[1] > 0.0


def _inverse(x: Fisher) -> Fisher:
    a, b, c = x
    det = a * c - b * b
    return c / det, -b / det, a / det


def phi_rotation_jacobian(z: Vec, s: Vec) -> Vec:
    """dφ/dε of a sensor with view z under a rotation exp([ε]×) of its frame, sun s (unit):
    (c s − z) / ρ², c = z·s, ρ² = 1 − c² (module docstring)."""
    c = z[0] * s[0] + z[1] * s[1] + z[2] * s[2]
    rho2 = 1.0 - c * c
    if rho2 < _TINY:  # a sensor looking at the sun has no φ: its weight goes to 0
        rho2 = _TINY
    return ((c * s[0] - z[0]) / rho2, (c * s[1] - z[1]) / rho2, (c * s[2] - z[2]) / rho2)


def rotation_weights(carried: Carried, s: Vec) -> list[Epoch]:
    """The older epochs with each weight 1 / (1/w + J Σ_rel Jᵀ), J = dφ/dε at the sun s."""
    out = []
    for epoch, c in zip(carried.epochs, carried.covariances):
        if not any(c):
            out.append(epoch)
            continue
        c00, c01, c02, c10, c11, c12, c20, c21, c22 = c
        weights = []
        for z, w in zip(epoch.z, epoch.weight):
            j0, j1, j2 = phi_rotation_jacobian(z, s)
            extra = (j0 * (c00 * j0 + c01 * j1 + c02 * j2) + j1 * (c10 * j0 + c11 * j1 + c12 * j2)
                     + j2 * (c20 * j0 + c21 * j1 + c22 * j2))
            weights.append(1.0 / (1.0 / w + extra))
        out.append(Epoch(epoch.a, epoch.b, epoch.z, epoch.phi, weights))
    return out
