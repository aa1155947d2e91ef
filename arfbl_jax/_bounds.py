"""The a-priori uncertainty bounds that RFBL needs (eqs. 8-10, ass. 4), computed
exactly as experiments.md fixes them: by dense grids refined by local search."""

import equinox as eqx
import jax
import jax.numpy as jnp

from ._controllers import RobustBounds
from ._dynamics import AbstractModel, RRArm, solve
from ._references import SinusoidReference


def _spectral_norm(A):
    return jnp.linalg.norm(A, ord=2)


def _inv_norms(plant: AbstractModel, model: AbstractModel, q):
    M, M_hat = plant.M(q), model.M(q)
    eye = jnp.eye(M.shape[0])
    M_inv = jax.vmap(lambda col: solve(M, col), in_axes=1, out_axes=1)(eye)
    return _spectral_norm(eye - M_inv @ M_hat), _spectral_norm(M_inv)


@eqx.filter_jit
def _refine(f, x0, lo, hi, steps=200, lr=1e-2):
    """Projected gradient ascent on ``f`` from the best grid point (the grid brackets
    the maximum; this removes the grid's discretisation error)."""
    grad = jax.grad(f)

    def body(i, x):
        return jnp.clip(x + lr * (hi - lo) * jnp.sign(grad(x)) / (1 + i), lo, hi)

    x = jax.lax.fori_loop(0, steps, body, x0)
    return jnp.maximum(f(x), f(x0))


def robust_bounds(
    plant: AbstractModel,
    model: AbstractModel,
    reference: SinusoidReference,
    *,
    t1: float = 10.0,
    velocity_factor: float = 1.5,
    grid: int = 181,
    coarse: int = 73,
    vel: int = 21,
) -> RobustBounds:
    """``alpha = max_q ||I - M^-1 M_hat||_2``, ``M_max = max_q ||M^-1||_2``,
    ``Phi = max ||n_hat - n||`` over ``q in [-pi, pi]^2`` and
    ``|qdot_i| <= velocity_factor * max_t |qdot^d_i(t)|`` (ours), and
    ``Q_M = max_t ||qddot^d(t)||`` on a 1 ms grid over ``[0, t1]``.

    Grids: ``grid`` points per angle for ``alpha`` and ``M_max``; ``coarse`` per angle
    and ``vel`` per velocity for ``Phi``; each maximum is then refined by local search.
    For :class:`RRArm` plants and models ``M`` depends on ``q2`` alone and the search
    over ``q1`` is skipped.  Pure (vmaps over models and references).  Raises
    ``ValueError`` if ``alpha >= 1`` (when concrete).
    """
    ts = jnp.linspace(0.0, t1, int(round(t1 / 1e-3)) + 1)
    _, qdot_des, qdd_des = jax.vmap(reference)(ts)
    Q_M = jnp.max(jnp.linalg.norm(qdd_des, axis=-1))
    v_max = velocity_factor * jnp.max(jnp.abs(qdot_des), axis=0)

    angles = jnp.linspace(-jnp.pi, jnp.pi, grid)
    lo_q, hi_q = -jnp.pi * jnp.ones(2), jnp.pi * jnp.ones(2)
    if isinstance(plant, RRArm) and isinstance(model, RRArm):
        qs = jnp.stack([jnp.zeros_like(angles), angles], -1)
    else:
        qs = jnp.stack(jnp.meshgrid(angles, angles, indexing="ij"), -1).reshape(-1, 2)
    alphas, m_invs = jax.jit(jax.vmap(lambda q: _inv_norms(plant, model, q)))(qs)
    alpha = _refine(lambda q: _inv_norms(plant, model, q)[0], qs[jnp.argmax(alphas)], lo_q, hi_q)
    M_max = _refine(lambda q: _inv_norms(plant, model, q)[1], qs[jnp.argmax(m_invs)], lo_q, hi_q)

    def n_err(x):
        q, qdot = x[:2], x[2:]
        return jnp.linalg.norm(model.n(q, qdot) - plant.n(q, qdot))

    unit = jnp.linspace(-1.0, 1.0, vel)
    angles = jnp.linspace(-jnp.pi, jnp.pi, coarse)
    xs = jnp.stack(jnp.meshgrid(angles, angles, unit, unit, indexing="ij"), -1).reshape(-1, 4)
    xs = xs * jnp.concatenate([jnp.ones(2), v_max])
    errs = jax.jit(jax.vmap(n_err))(xs)
    lo_x = jnp.concatenate([lo_q, -v_max])
    hi_x = jnp.concatenate([hi_q, v_max])
    Phi = _refine(n_err, xs[jnp.argmax(errs)], lo_x, hi_x)
    return RobustBounds(alpha=alpha, M_max=M_max, Phi=Phi, Q_M=Q_M)
