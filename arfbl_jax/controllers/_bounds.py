"""The a-priori uncertainty bounds that RFBL needs (eqs. 8-10, ass. 4), computed by
dense grids refined by local search (two joints) or estimated by sampling refined by
local search (more joints, where no grid is dense enough)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..core._misc import concrete, safe_norm, solve
from ..core._programs import persistent_jit
from ..core._references import AbstractReference
from ..plants._dynamics import AbstractModel, RRArm


class RobustBounds(eqx.Module):
    """The a-priori bounds of eqs. 8-10 and assumption (ass. 4) used by RFBL."""

    alpha: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    M_max: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    Phi: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    Q_M: Float[Array, ""] = eqx.field(converter=jnp.asarray)

    def __check_init__(self):
        a = concrete(self.alpha)
        if a is not None and not a < 1:
            raise ValueError(
                f"RFBL needs alpha = max_q ||I - M^-1 M_hat|| < 1 (eq. 8), got "
                f"alpha = {float(a):.4g}: the model is too far from the plant for "
                "robust feedback linearisation from known bounds"
            )


class BoundsGrid(eqx.Module):
    """Resolution of the search for the bounds.  Two joints: ``q`` points per angle for
    ``alpha`` and ``M_max``; ``q_coarse`` per angle and ``qdot`` per velocity for ``Phi``.
    More joints: ``samples`` uniform points of the state box, the best ``starts`` of
    them refined, and the result times ``1 + estimate_margin`` (a local search can
    miss the global maximum: these are estimates, not bounds).  Each maximum is refined
    by ``refine_steps`` steps of projected sign-gradient ascent.  Static: a sweep and a
    single run with the same grid give the same bounds."""

    q: int = eqx.field(default=181, static=True)
    q_coarse: int = eqx.field(default=73, static=True)
    qdot: int = eqx.field(default=21, static=True)
    refine_steps: int = eqx.field(default=200, static=True)
    samples: int = eqx.field(default=4096, static=True)
    starts: int = eqx.field(default=4, static=True)
    estimate_margin: float = eqx.field(default=0.1, static=True)

    def __check_init__(self):
        for name in ("q", "q_coarse", "qdot", "refine_steps"):
            if getattr(self, name) < 2:
                raise ValueError(f"BoundsGrid.{name} must be >= 2, got {getattr(self, name)}")
        if not 1 <= self.starts <= self.samples:
            raise ValueError(f"BoundsGrid.starts must be in [1, samples = {self.samples}], got {self.starts}")
        if not self.estimate_margin >= 0:
            raise ValueError(f"BoundsGrid.estimate_margin must be >= 0, got {self.estimate_margin}")


def _spectral_norm(A):
    """``||A||_2``.  For 2x2, in closed form: ``(|(a + d, c - b)| + |(a - d, b + c)|) / 2``
    (a sum of non-negative terms, no cancellation), with no call to LAPACK's SVD: a
    batched LAPACK kernel deadlocks with several CPU devices in one process, and the
    RR arm's RFBL bounds are searched inside every sweep chunk."""
    if A.shape == (2, 2):
        (a, b), (c, d) = A[0], A[1]
        return 0.5 * (safe_norm(jnp.stack([a + d, c - b])) + safe_norm(jnp.stack([a - d, b + c])))
    return jnp.linalg.norm(A, ord=2)


# Jitted, so that the search's call sites (grid, compass, refinement) share one trace of
# the dynamics, a chain's most of all.
@eqx.filter_jit
def _inv_norms(plant: AbstractModel, model: AbstractModel, q):
    M, M_hat = plant.M(q), model.M(q)
    eye = jnp.eye(M.shape[0])
    M_inv = jax.vmap(lambda col: solve(M, col), in_axes=1, out_axes=1)(eye)
    return _spectral_norm(eye - M_inv @ M_hat), _spectral_norm(M_inv)


@eqx.filter_jit
def _n_error(plant: AbstractModel, model: AbstractModel, x):
    """``||n_hat - n||`` at ``x = (q, qdot)``."""
    n = x.shape[0] // 2
    return jnp.linalg.norm(model.n(x[:n], x[n:]) - plant.n(x[:n], x[n:]))


def _refine(f, x0, lo, hi, steps, lr=1e-2):
    """Projected sign-gradient ascent on ``f`` from the best grid point (the grid
    brackets the maximum; this removes the grid's discretisation error)."""
    grad = jax.grad(f)

    def body(i, x):
        return jnp.clip(x + lr * (hi - lo) * jnp.sign(grad(x)) / (1 + i), lo, hi)

    x = jax.lax.fori_loop(0, steps, body, x0)
    return jnp.maximum(f(x), f(x0))


def _compass(evaluate, starts, values, boxes, steps):
    """The largest value each search finds by compass search: from every start, try
    ``x +- h e_i`` for every coordinate, move to the best if it improves, else halve
    ``h``.  Search ``j`` runs from the rows of ``starts[j]`` (their values
    ``values[j]``) in the box ``boxes[j] = (lo, hi)``; ``evaluate`` takes one array of
    points per search and returns their values.  One loop, with one call of
    ``evaluate`` per step, runs them all: each call site is another copy of the
    dynamics for XLA to compile.  Derivative-free, so that a 7-joint search compiles
    the forward dynamics alone (reverse mode through them compiles for minutes)."""

    def candidates(x, h, box):
        directions = jnp.concatenate([jnp.eye(x.shape[1]), -jnp.eye(x.shape[1])])
        return jnp.clip(x[:, None] + h[:, None] * directions, *box)  # (starts, 2d, d)

    def body(_, carry):
        cands = [candidates(x, h, box) for (x, _, h), box in zip(carry, boxes, strict=True)]
        found = evaluate([c.reshape(-1, c.shape[-1]) for c in cands])
        out = []
        for (x, fx, h), c, v in zip(carry, cands, found, strict=True):
            v = v.reshape(c.shape[:2])
            best, at = v.max(1), c[jnp.arange(len(c)), jnp.argmax(v, 1)]
            better = (best > fx)[:, None]
            out.append((jnp.where(better, at, x), jnp.maximum(best, fx), jnp.where(better, h, h / 2)))
        return out

    init = [
        (x, v, jnp.broadcast_to(0.1 * (hi - lo), x.shape)) for x, v, (lo, hi) in zip(starts, values, boxes, strict=True)
    ]
    return [fx.max() for _, fx, _ in jax.lax.fori_loop(0, steps, body, init)]


def _refine_in_time(f, ts, qdd_des, t1, iterations=8):
    """``sqrt(max_t f)``: the 1 ms grid's best point, then Newton's method on ``f'``
    within the grid's neighbours, which bracket the maximum of the smooth ``f``."""
    t0 = ts[jnp.argmax(jnp.sum(qdd_des**2, -1))]
    lo, hi = jnp.maximum(t0 - 1e-3, 0.0), jnp.minimum(t0 + 1e-3, t1)
    df = jax.grad(f)
    d2f = jax.grad(df)

    def newton(_, t):
        return jnp.clip(t - df(t) / jnp.where(d2f(t) < 0, d2f(t), -1.0), lo, hi)

    t = jax.lax.fori_loop(0, iterations, newton, t0)
    return jnp.sqrt(jnp.maximum(f(t), f(t0)))


def robust_bounds(
    plant: AbstractModel,
    model: AbstractModel,
    reference: AbstractReference,
    *,
    t1: float = 10.0,
    velocity_factor: float | Float[Array, ""] = 1.5,
    grid: BoundsGrid = BoundsGrid(),
) -> RobustBounds:
    """``alpha = max_q ||I - M^-1 M_hat||_2``, ``M_max = max_q ||M^-1||_2``,
    ``Phi = max ||n_hat - n||`` over ``q in [-pi, pi]^2`` and
    ``|qdot_i| <= velocity_factor * max_t |qdot^d_i(t)|``, and
    ``Q_M = max_t ||qddot^d(t)||`` over ``[0, t1]``; each is a grid maximum refined by a
    local search.

    Compiled once per model type, ``t1`` and ``grid``: the plant, model, reference and
    ``velocity_factor`` are traced (it vmaps over them).  For :class:`RRArm` plants and
    models ``M`` depends on ``q2`` alone and the search over ``q1`` is skipped.  Under
    ``jit`` an ``alpha >= 1`` gives bounds that RFBL reports as infeasible
    (:class:`arfbl_jax.Status`); called outside ``jit``, it raises ``ValueError``.
    """
    bounds = _search(plant, model, reference, t1, jnp.asarray(velocity_factor, dtype=float), grid)
    RobustBounds(bounds.alpha, bounds.M_max, bounds.Phi, bounds.Q_M)  # the check, when concrete
    return bounds


@persistent_jit
def _search(plant, model, reference, t1, velocity_factor, grid) -> RobustBounds:
    ts = jnp.linspace(0.0, t1, int(round(t1 / 1e-3)) + 1)
    _, qdot_des, qdd_des = jax.vmap(reference)(ts)
    Q_M = _refine_in_time(lambda t: jnp.linalg.norm(reference(t)[2]) ** 2, ts, qdd_des, t1)
    v_max = velocity_factor * jnp.max(jnp.abs(qdot_des), axis=0)

    n = qdot_des.shape[-1]
    if n != 2:
        return _estimate(plant, model, v_max, Q_M, grid)
    angles = jnp.linspace(-jnp.pi, jnp.pi, grid.q)
    lo_q, hi_q = -jnp.pi * jnp.ones(2), jnp.pi * jnp.ones(2)
    if isinstance(plant, RRArm) and isinstance(model, RRArm):
        qs = jnp.stack([jnp.zeros_like(angles), angles], -1)
    else:
        qs = jnp.stack(jnp.meshgrid(angles, angles, indexing="ij"), -1).reshape(-1, 2)
    alphas, m_invs = jax.vmap(lambda q: _inv_norms(plant, model, q))(qs)
    steps = grid.refine_steps
    alpha = _refine(lambda q: _inv_norms(plant, model, q)[0], qs[jnp.argmax(alphas)], lo_q, hi_q, steps)
    M_max = _refine(lambda q: _inv_norms(plant, model, q)[1], qs[jnp.argmax(m_invs)], lo_q, hi_q, steps)

    n_err = lambda x: _n_error(plant, model, x)
    unit = jnp.linspace(-1.0, 1.0, grid.qdot)
    angles = jnp.linspace(-jnp.pi, jnp.pi, grid.q_coarse)
    xs = jnp.stack(jnp.meshgrid(angles, angles, unit, unit, indexing="ij"), -1).reshape(-1, 4)
    xs = xs * jnp.concatenate([jnp.ones(2), v_max])
    errs = jax.vmap(n_err)(xs)
    lo_x = jnp.concatenate([lo_q, -v_max])
    hi_x = jnp.concatenate([hi_q, v_max])
    Phi = _refine(n_err, xs[jnp.argmax(errs)], lo_x, hi_x, steps)
    return RobustBounds(alpha=alpha, M_max=M_max, Phi=Phi, Q_M=Q_M)


def joint_box(plant: AbstractModel, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The joint-position box of the bounds' search: the plant's limits where it has
    them (:class:`arfbl_jax.SerialArm`), else ``[-pi, pi]``."""
    lower = np.asarray(getattr(plant, "lower", (-np.inf,) * n), dtype=float)
    upper = np.asarray(getattr(plant, "upper", (np.inf,) * n), dtype=float)
    return np.where(np.isfinite(lower), lower, -np.pi), np.where(np.isfinite(upper), upper, np.pi)


def _estimate(plant, model, v_max, Q_M, grid: BoundsGrid) -> RobustBounds:
    """The sampled, refined estimates for more than two joints."""
    n = v_max.shape[0]
    lo_q, hi_q = (jnp.asarray(b) for b in joint_box(plant, n))
    lo_x, hi_x = jnp.concatenate([lo_q, -v_max]), jnp.concatenate([hi_q, v_max])
    u = jax.random.uniform(jax.random.key(0), (grid.samples, 2 * n))
    xs = lo_x + (hi_x - lo_x) * u
    inv_norms = jax.vmap(lambda q: _inv_norms(plant, model, q))
    n_err = jax.vmap(lambda x: _n_error(plant, model, x))

    def evaluate(points):  # alpha's, M_max's and Phi's points; M once for the first two
        q_alpha, q_m, x = points
        alphas, m_invs = inv_norms(jnp.concatenate([q_alpha, q_m]))
        return alphas[: len(q_alpha)], m_invs[len(q_alpha) :], n_err(x)

    alphas, m_invs = inv_norms(xs[:, :n])
    sampled = ((xs[:, :n], alphas), (xs[:, :n], m_invs), (xs, n_err(xs)))
    best = [jax.lax.top_k(values, grid.starts) for _, values in sampled]
    starts = [points[i] for (points, _), (_, i) in zip(sampled, best, strict=True)]
    boxes = ((lo_q, hi_q), (lo_q, hi_q), (lo_x, hi_x))
    refined = _compass(evaluate, starts, [v for v, _ in best], boxes, grid.refine_steps)
    alpha, M_max, Phi = ((1 + grid.estimate_margin) * r for r in refined)
    return RobustBounds(alpha=alpha, M_max=M_max, Phi=Phi, Q_M=Q_M)
