"""Sun-direction solvers from E-vectors / polarization angles, chosen by name.

- `seed_lsq`: seed eqs. 13-15 (fix z_s = 1, else y_s = 1, else x_s = 1; linear least squares).
- `eigen`: weighted total least squares, the unit s minimising sum w_i (u_i . s)^2.
- `ml`: maximum likelihood over the axial phi residuals, Gauss-Newton on the tangent plane of
  the sphere, started from `eigen`.
All solvers broadcast over leading batch axes (..., n) and return unit vectors (..., 3) whose
sign is arbitrary (E-vectors fix the sun only up to +-); w = 0 excludes a measurement.  The rows
a, b may be (..., n, 3) or (n, 3) shared by the whole batch (much faster for many cycles).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from polsun_core.information import fisher_information, inverse_2x2, model_residuals, residuals
from polsun_core.sky import BerryViews, RayleighSky, SkyModel, Zenith, berry_views

SEED_RCOND = 1e-10
"""Reciprocal condition of the seed's 2x2 normal matrix below which the next component is fixed."""

ML_MAX_ITERATIONS = 30
ML_STEP_TOLERANCE = 1e-5
"""Gauss-Newton stops when the tangent step is below this (rad). What is left is smaller than
that step (6e-4°), a five-hundredth of a good sensor's 1σ; the accuracy table of
bench/estimator_accuracy.py is the same to the last digit with 1e-7 and with 1e-10 (its
--step-tolerance), which cost 0.9 and 2.1 more linearisations per cycle (3.1 → 4.1 and 5.3 at
6 sensors, bench/estimator_throughput.py --step-tolerance) for nothing.
Noise-free data converge exactly either way (the eigen start is already the solution)."""


def e_vectors(a: np.ndarray, b: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Eq. 12 from sensor rows: u = -sin(phi) a + cos(phi) b; shape (..., n, 3)."""
    phi = np.asarray(phi)[..., None]
    return -np.sin(phi) * a + np.cos(phi) * b


def seed_lsq(u: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Seed eqs. 13-15; only the used/unused pattern of `weight` matters (the seed is unweighted).

    NaN where every choice of the fixed component leaves a singular normal matrix.
    """
    used = (np.asarray(weight) > 0.0).astype(float)
    result = np.full((*u.shape[:-2], 3), np.nan)
    pending = np.ones(u.shape[:-2], dtype=bool)
    for fixed, free in ((2, (0, 1)), (1, (0, 2)), (0, (1, 2))):
        amat = u[..., free] * used[..., None]
        rhs = -u[..., fixed] * used
        normal = np.swapaxes(amat, -1, -2) @ amat
        tr = normal[..., 0, 0] + normal[..., 1, 1]
        det = normal[..., 0, 0] * normal[..., 1, 1] - normal[..., 0, 1] ** 2
        ok = pending & (det > SEED_RCOND * tr * tr)
        sol = np.einsum("...ij,...j->...i", inverse_2x2(normal),
                        np.einsum("...ni,...n->...i", amat, rhs))
        s = np.empty_like(result)
        s[..., fixed] = 1.0
        s[..., free[0]] = sol[..., 0]
        s[..., free[1]] = sol[..., 1]
        result = np.where(ok[..., None], s, result)
        pending &= ~ok
    return result / np.linalg.norm(result, axis=-1, keepdims=True)


def eigen(u: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Eigenvector of the smallest eigenvalue of sum_i w_i u_i u_i^T."""
    uw = u * np.asarray(weight)[..., None]
    return smallest_eigenvector(np.swapaxes(uw, -1, -2) @ u)


def smallest_eigenvector(m: np.ndarray) -> np.ndarray:
    """Unit eigenvector of the smallest eigenvalue of symmetric 3x3 matrices (..., 3, 3).

    Closed form instead of np.linalg.eigh (several times slower on many small matrices): the
    trigonometric eigenvalue (Smith 1961) is only the shift sigma of inverse iteration with the
    adjugate of M - sigma I (= det * inverse, no division; its columns are cross products of its
    rows).  The largest column is one inverse-iteration step, one more product with the adjugate
    squares the error ratio (lambda_min - sigma) / (lambda_mid - sigma).  That stays accurate
    where the closed-form eigenvalue is only good to sqrt(eps) (two equal large eigenvalues, a
    ring head with the sun at its zenith); like any method, the vector is ill-conditioned when
    lambda_min ~ lambda_mid.  M = c I gives (1, 0, 0).  fast_cycle.eigen is the same on floats.
    """
    s00, s11, s22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    s01, s02, s12 = m[..., 0, 1], m[..., 0, 2], m[..., 1, 2]
    mean = (s00 + s11 + s22) / 3.0
    k00, k11, k22 = s00 - mean, s11 - mean, s22 - mean
    p = (k00 * k00 + k11 * k11 + k22 * k22 + 2.0 * (s01 * s01 + s02 * s02 + s12 * s12)) / 6.0
    det_k = k00 * (k11 * k22 - s12 * s12) - s01 * (s01 * k22 - s12 * s02) + s02 * (s01 * s12 - k11 * s02)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.clip(0.5 * det_k / (p * np.sqrt(p)), -1.0, 1.0)
        shift = mean + 2.0 * np.sqrt(p) * np.cos(np.arccos(ratio) / 3.0 + 2.0 * np.pi / 3.0)
        d0, d1, d2 = s00 - shift, s11 - shift, s22 - shift
        # adj[..., :, k] = column k of adj(M - shift I).
        adj = np.stack((np.stack((d1 * d2 - s12 * s12, s12 * s02 - s01 * d2, s01 * s12 - d1 * s02), -1),
                        np.stack((s12 * s02 - s01 * d2, d0 * d2 - s02 * s02, s02 * s01 - d0 * s12), -1),
                        np.stack((s01 * s12 - d1 * s02, s02 * s01 - d0 * s12, d0 * d1 - s01 * s01), -1)), -1)
        best = np.argmax(np.einsum("...ik,...ik->...k", adj, adj), axis=-1)
        v = np.take_along_axis(adj, best[..., None, None], axis=-1)[..., 0]
        v = v / np.sqrt(np.einsum("...i,...i->...", v, v))[..., None]
        v = np.einsum("...ik,...k->...i", adj, v)
        v = v / np.sqrt(np.einsum("...i,...i->...", v, v))[..., None]
    return np.where((p > 0.0)[..., None], v, np.array([1.0, 0.0, 0.0]))


def ml(a: np.ndarray, b: np.ndarray, phi: np.ndarray, weight: np.ndarray,
       start: np.ndarray) -> np.ndarray:
    """Gauss-Newton on the sphere for min sum_i w_i wrap(phi_i - phi_i(s))^2 from `start`.

    Cycles of a batch stop individually once their step is below ML_STEP_TOLERANCE, so a batch
    gives the same iterates as solving each cycle alone; only the cycles still moving are
    linearized again.
    """
    s, shape, a, b, phi, weight = _flat(start, a, b, phi, weight)
    shared = np.ndim(a) == 2  # (n, 3) rows common to all cycles stay unindexed

    def linearize(sub: slice | np.ndarray, s_sub: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sa, sb = (a, b) if shared else (a[sub], b[sub])
        return residuals(phi[sub], sa, sb, s_sub)

    return gauss_newton(s, weight, linearize).reshape(shape)


def ml_model(model: SkyModel, a: np.ndarray, b: np.ndarray, phi: np.ndarray, weight: np.ndarray,
             start: np.ndarray, zenith: Zenith = (0.0, 0.0, 1.0), views: BerryViews | None = None,
             delta: np.ndarray | None = None, at_start: Linearized | None = None) -> np.ndarray:
    """`ml` with the residuals of a sky model (polsun_core.sky) whose local vertical in the
    head frame is `zenith` ((3,) or (..., 3)).

    Gauss-Newton on the tangent plane with the same per-cycle stop, damped (`gauss_newton`),
    with the model's analytic Jacobian (information.model_residuals; Rayleigh's is `ml`'s).
    `views` (sky.berry_views of the rows and `zenith`, flattened over the cycles) saves
    recomputing them call after call; `delta` (rad, one per cycle) replaces the Berry model's
    neutral-point distance; `at_start`: the residuals, Jacobian and basis at `start`, where the
    caller has them (its weights were computed there).
    """
    s, shape, a, b, phi, weight = _flat(start, a, b, phi, weight)
    if at_start is not None:
        n = phi.shape[-1]
        at_start = (at_start[0].reshape(-1, n), at_start[1].reshape(-1, n, 2), at_start[2].reshape(-1, 3, 2))
    shared = np.ndim(a) == 2
    if isinstance(model, RayleighSky):
        def rayleigh(sub: slice | np.ndarray, s_sub: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            sa, sb = (a, b) if shared else (a[sub], b[sub])
            return residuals(phi[sub], sa, sb, s_sub)
        return gauss_newton(s, weight, rayleigh, damped=True, at_start=at_start).reshape(shape)
    zen = np.asarray(zenith, dtype=float)
    if views is None:
        views = berry_views(a, b, zen if zen.ndim == 1 else
                            np.broadcast_to(zen, (*shape[:-1], 3)).reshape(-1, 3))
    angle = None if delta is None else np.broadcast_to(delta, shape[:-1]).reshape(-1)

    def linearize(sub: slice | np.ndarray, s_sub: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sa, sb = (a, b) if shared else (a[sub], b[sub])
        out = model_residuals(model, phi[sub], sa, sb, s_sub, views=views.cycles(sub),
                              delta=None if angle is None else angle[sub])
        return out.residual, out.jacobian, out.basis

    return gauss_newton(s, weight, linearize, damped=True, at_start=at_start).reshape(shape)


def _flat(start: np.ndarray, a: np.ndarray, b: np.ndarray, phi: np.ndarray, weight: np.ndarray
          ) -> tuple[np.ndarray, tuple[int, ...], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cycles flattened to one axis: s (N, 3), the start's shape, rows (shared (n, 3) kept),
    phi and weight (N, n)."""
    s = np.array(start, dtype=float)
    shape = s.shape
    n = np.shape(phi)[-1]
    phi = np.broadcast_to(phi, (*shape[:-1], n)).reshape(-1, n)
    weight = np.broadcast_to(weight, (*shape[:-1], n)).reshape(-1, n)
    if np.ndim(a) != 2:
        a = np.broadcast_to(a, (*shape[:-1], n, 3)).reshape(-1, n, 3)
        b = np.broadcast_to(b, (*shape[:-1], n, 3)).reshape(-1, n, 3)
    return s.reshape(-1, 3), shape, a, b, phi, weight


TRUST_GROW = 0.75
"""Damped Gauss-Newton (`gauss_newton`) doubles its trust radius after a step that met it and
lowered the cost by more than this fraction of what the linearised model expected ..."""

TRUST_SHRINK = 0.25
"""... and halves it to the step after one that lowered the cost by less than this fraction."""

ACCELERATE_RATIO = 0.5
"""Damped Gauss-Newton extrapolates a step that is more than this fraction of the one before
it along the same line ..."""

ACCELERATE_COSINE2 = 0.9**2
"""... and within acos(0.9) of its direction (squared cosine) ..."""

ACCELERATE_MAX = 20.0
"""... by at most this factor."""


Linearized = tuple[np.ndarray, np.ndarray, np.ndarray]
"""Residuals r (N, n), Jacobian J (N, n, 2) on the tangent plane and its basis B (N, 3, 2)."""


def gauss_newton(s: np.ndarray, weight: np.ndarray,
                  linearize: Callable[[slice | np.ndarray, np.ndarray], Linearized],
                  damped: bool = False, at_start: Linearized | None = None) -> np.ndarray:
    """The iterations of `ml` and `ml_model` on cycles s (N, 3) with weights (N, n):
    linearize(cycles, their s) -> r, J, B (`at_start`: that of every cycle at s, given).

    `damped` (ml_model), for where the model is far from linear over a step: near a singular
    point (a sensor close to the sun or a neutral point, with few sensors to hold the sun) φ
    turns by π/2 within a hundredth of a radian, and undamped Gauss-Newton cycles through
    steps of tenths of one until ML_MAX_ITERATIONS, stopping anywhere on its cycle; with a
    large residual on a curved model it converges only linearly (each step 0.9 of the last),
    and stops short. So:

    - a trust region: a step that raises the cost Σ w r² is not taken; the trust radius
      becomes half that step and the step of the point it came from, cut to the radius, is
      tried instead. A step that lowers the cost by more than TRUST_GROW of the fall the
      linearised model expects (2 gᵀp − pᵀ F p) and went at least half the radius doubles
      the radius, one that lowers it by less than TRUST_SHRINK sets it to half that step.
      Once the step to try is below ML_STEP_TOLERANCE the point it comes from is the
      solution, and so is the last point tried after ML_MAX_ITERATIONS;
    - a step r times the last along its line (ACCELERATE_COSINE2), ACCELERATE_RATIO < |r| < 1,
      is the start of a geometric series, whose sum is the step / (1 − r): it is taken so
      (ACCELERATE_MAX times the step at most), the trust region guarding it. r near 1 is a
      slow crawl down a curved valley, r near −1 a zigzag across it.

    The radius starts infinite and Gauss-Newton's quadratic convergence makes each step a
    small fraction of the last, so wherever it converges well the solution is undamped
    Gauss-Newton's, to its stop (its last steps, too small to matter, may be extended).
    """
    count = s.shape[0]
    active = np.arange(count)
    best, radius = np.full(count, np.inf), np.full(count, np.inf)
    taken, expected = np.zeros(count), np.zeros(count)
    anchor, anchor_basis, direction = s.copy(), np.zeros((count, 3, 2)), np.zeros((count, 2))
    anchor_f, anchor_g = np.zeros((count, 2, 2)), np.zeros((count, 2))
    last = np.full((count, 3), np.nan)
    for _ in range(ML_MAX_ITERATIONS):
        every = active.size == count  # no copies while every cycle is still moving
        sub: slice | np.ndarray = slice(None) if every else active
        r, jac, basis = linearize(sub, s[sub]) if at_start is None else at_start
        at_start = None
        w = weight[sub]
        f = fisher_information(jac, w)
        grad = np.einsum("...ni,...n->...i", jac, w * r)
        step = np.einsum("...ij,...j->...i", inverse_2x2(f), grad)
        step = np.where(np.isfinite(step), step, 0.0)
        if not damped:
            moved = s[sub] + np.einsum("...ij,...j->...i", basis, step)
            s[sub] = moved / np.linalg.norm(moved, axis=-1, keepdims=True)
            active = active[np.linalg.norm(step, axis=-1) > ML_STEP_TOLERANCE]
            if active.size == 0:
                break
            continue
        cost = np.sum(w * r * r, axis=-1)
        before_cost = best[sub]
        worse = cost > before_cost
        kept = ~worse
        rad, went, hoped = radius[sub], taken[sub], expected[sub]
        gain = before_cost - cost
        first = ~np.isfinite(before_cost)
        grow = kept & ~first & (gain > TRUST_GROW * hoped) & (went >= 0.5 * rad)
        shrink = worse | (kept & ~first & ~(gain > TRUST_GROW * hoped) & (gain < TRUST_SHRINK * hoped))
        radius[sub] = np.where(shrink, 0.5 * went, np.where(grow, 2.0 * rad, rad))
        best[sub] = np.where(kept, cost, before_cost)
        anchor[sub] = np.where(kept[:, None], s[sub], anchor[sub])
        anchor_basis[sub] = np.where(kept[:, None, None], basis, anchor_basis[sub])
        anchor_f[sub] = np.where(kept[:, None, None], f, anchor_f[sub])
        anchor_g[sub] = np.where(kept[:, None], grad, anchor_g[sub])
        # the geometric series' extension of a kept point's step
        q = np.einsum("...ij,...j->...i", basis, step)
        previous = last[sub]
        with np.errstate(invalid="ignore", divide="ignore"):
            along = np.sum(q * previous, axis=-1)
            span = np.sum(previous * previous, axis=-1)
            ratio = along / span
            series = (np.abs(along) > ACCELERATE_RATIO * span) & (np.abs(ratio) < 1.0) & (
                along * along > ACCELERATE_COSINE2 * span * np.sum(q * q, axis=-1))
            extend = np.where(series, np.minimum(1.0 / (1.0 - ratio), ACCELERATE_MAX), 1.0)
        last[sub] = np.where(kept[:, None], q, previous)
        direction[sub] = np.where(kept[:, None], step * extend[:, None], direction[sub])
        d = direction[sub]
        length = np.linalg.norm(d, axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(length > radius[sub], radius[sub] / length, 1.0)
        step = d * scale[:, None]
        expected[sub] = 2.0 * np.sum(anchor_g[sub] * step, axis=-1) - np.einsum(
            "...i,...ij,...j->...", step, anchor_f[sub], step)
        origin = anchor[sub]
        moved = origin + np.einsum("...ij,...j->...i", anchor_basis[sub], step)
        moved /= np.linalg.norm(moved, axis=-1, keepdims=True)
        taken[sub] = np.linalg.norm(step, axis=-1)
        small = ~(taken[sub] > ML_STEP_TOLERANCE)
        s[sub] = np.where((small & worse)[:, None], origin, moved)
        active = active[~small]
        if active.size == 0:
            break
    else:
        if damped:  # out of steps: the last one was not tried, the point it was taken from was
            s[active] = anchor[active]
    return s


def solve(name: str, a: np.ndarray, b: np.ndarray, phi: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Run solver `name` on measurements (rows a, b; angles phi; weights 1/sigma^2, 0 = unused)."""
    solver = SOLVERS.get(name)
    if solver is None:
        raise ValueError(f"solver: unknown solver {name!r}, expected one of {sorted(SOLVERS)}")
    return solver(a, b, phi, weight)


SOLVERS: dict[str, Callable[..., np.ndarray]] = {
    "seed_lsq": lambda a, b, phi, w: seed_lsq(e_vectors(a, b, phi), w),
    "eigen": lambda a, b, phi, w: eigen(e_vectors(a, b, phi), w),
    "ml": lambda a, b, phi, w: ml(a, b, phi, w, eigen(e_vectors(a, b, phi), w)),
}
