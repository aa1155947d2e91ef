"""Small numeric helpers shared by the dynamics, controllers and closed loop."""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float


def sum_terms(terms):
    """``t_0 + t_1 + ...`` as a chain of additions (no reduction: see :func:`matvec`)."""
    terms = iter(terms)
    total = next(terms)
    for t in terms:
        total = total + t
    return total


def matvec(A: Float[Array, "n n"], x: Float[Array, " n"]) -> Float[Array, " n"]:
    # Unrolled products and sums, neither a dot nor a reduction: under vmap a batch of
    # tiny dots lowers to a slow batched matmul on CPU, and each reduction ends an XLA
    # fusion; elementwise arithmetic fuses into one loop over the batch.
    return sum_terms(A[:, j] * x[j] for j in range(x.shape[0]))


def dot(x: Float[Array, " n"], y: Float[Array, " n"]) -> Float[Array, ""]:
    """``x . y`` unrolled (see :func:`matvec`)."""
    return sum_terms(x[j] * y[j] for j in range(x.shape[0]))


def solve(A: Float[Array, "n n"], b: Float[Array, " n"]) -> Float[Array, " n"]:
    """``A^{-1} b``; closed form (Cramer's rule) for the 2x2 case that matters here."""
    if A.shape == (2, 2):
        det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
        return jnp.stack([A[1, 1] * b[0] - A[0, 1] * b[1], A[0, 0] * b[1] - A[1, 0] * b[0]]) / det
    return jnp.linalg.solve(A, b)


def joint_friction(viscous, coulomb, coulomb_velocity, qdot) -> Float[Array, " joint"]:
    """Viscous and smoothed Coulomb friction torques,
    ``viscous * qdot + coulomb * tanh(qdot / coulomb_velocity)``."""
    return viscous * qdot + coulomb * jnp.tanh(qdot / coulomb_velocity)


def safe_norm(x: Float[Array, " n"]) -> Float[Array, ""]:
    # sqrt has an infinite derivative at 0 (z = 0 at t = 0 when e0 = 0): the
    # double-where keeps gradients finite there.
    sq = dot(x, x)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def materialised(*arrays: Float[Array, " _"]) -> list[Array]:
    """The 1-d ``arrays``, unchanged, behind one ``optimization_barrier``.

    XLA's CPU fusion recomputes an elementwise producer inside every fusion that
    consumes it, and a tangent program has several times more consumers than the
    value: the barrier makes XLA compute them once.  One concatenated array, because
    barriers on separate arrays do not have that effect.  Used in JVP rules only; in
    a primal it slows the value (about 10 %).
    """
    flat = jax.lax.optimization_barrier(jnp.concatenate(arrays))
    return jnp.split(flat, np.cumsum([a.shape[0] for a in arrays])[:-1])


def concrete(x) -> np.ndarray | None:
    """The value of ``x`` if it is known now (not a tracer), else None."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def check_range(name: str, value, ok, allowed: str) -> None:
    """Raise ``ValueError`` naming ``name`` if a concrete ``value`` fails ``ok``.

    Traced values (inside jit or vmap) cannot be checked here and pass through.
    """
    v = concrete(value)
    if v is not None and not (np.all(np.isfinite(v)) and np.all(ok(v))):
        raise ValueError(f"{name} must be {allowed}, got {v.tolist()}")


def known_zero(x) -> bool:
    v = concrete(x)
    return v is not None and not np.any(v != 0)


def nonzero(x) -> bool:
    """Known to be non-zero (a traced value is checked where it was set)."""
    v = concrete(x)
    return v is not None and bool(np.any(v != 0))
