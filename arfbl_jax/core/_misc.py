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


def pairwise_sum(x: Float[Array, "... n"]) -> Float[Array, "..."]:
    """``x``'s sum over its last axis as pairwise additions of halves (no reduction: XLA's
    CPU backend hands a reduction to a single-threaded YNNPACK kernel, which then holds
    everything that feeds it, a GP's kernel evaluations included)."""
    while x.shape[-1] > 1:
        h = x.shape[-1] // 2
        half = x[..., :h] + x[..., h : 2 * h]
        x = jnp.concatenate([half, x[..., 2 * h :]], -1) if x.shape[-1] % 2 else half
    return x[..., 0]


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


# pi/2 in parts of few bits, whose products with the quadrant number n are exact
# (|n| < 2^20 in float64, |n| < 2^11 in float32: angles up to 1.6e6 and 3,200 rad),
# so that the reduced angle x - n pi/2 keeps its relative accuracy next to zeros.
_PIO2_PARTS = {
    np.dtype("float64"): (1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624871116645580e-21),
    np.dtype("float32"): (1.5703125, 4.837512969970703e-4, 7.549533620476723e-08, 2.5633440682570896e-12),
}
# fdlibm's minimax polynomials of sin and cos on [-pi/4, pi/4] (error below 2^-58).
_SIN = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
        2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)  # fmt: skip
_COS = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
        -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)  # fmt: skip


def _horner(z, coefficients):
    total = coefficients[-1]
    for c in coefficients[-2::-1]:
        total = c + z * total
    return total


@jax.custom_jvp
def sincos(x: Float[Array, "*shape"]) -> tuple[Array, Array]:
    """``(sin x, cos x)`` within two ulps, from elementwise arithmetic alone.

    XLA's CPU ``sin`` and ``cos`` do not vectorise: each costs as much as the rest of
    an RR arm's closed-loop evaluation, and this a fraction of one (docs/benchmarks.md).
    A quadrant reduction by :data:`_PIO2_PARTS` (exact for angles up
    to 1.6e6 rad in float64, 3,200 rad in float32), the polynomials of fdlibm's
    kernels, and the quadrant's signs.
    """
    n = jnp.round(x * (2 / np.pi))
    r = x
    for part in _PIO2_PARTS[np.dtype(x.dtype)]:
        r = r - n * part
    z = r * r
    s = r + z * r * _horner(z, _SIN)
    c = 1 - 0.5 * z + z * z * _horner(z, _COS)
    quadrant = n - 4 * jnp.floor(n / 4)
    odd = (quadrant == 1) | (quadrant == 3)
    sin, cos = jnp.where(odd, c, s), jnp.where(odd, s, c)
    return jnp.where(quadrant >= 2, -sin, sin), jnp.where((quadrant == 1) | (quadrant == 2), -cos, cos)


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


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


def materialised(*arrays: Float[Array, "..."]) -> list[Array]:
    """The ``arrays`` (of one dtype), unchanged, behind one ``optimization_barrier``.

    XLA's CPU fusion recomputes an elementwise producer inside every fusion that
    consumes it: the barrier makes XLA compute it once, where it has many consumers
    (a tangent program; a later RK stage's state on a serial chain).  One array,
    because barriers on separate arrays do not have that effect: the arrays as rows,
    each raveled and padded to the longest, which under vmap fuse into a loop over
    whole rows.  (A concatenation of the raveled arrays along the batch's inner axis
    picks its source element by element, which is slower.)
    """
    m = max(a.size for a in arrays)
    rows = jax.lax.optimization_barrier(jnp.stack([jnp.pad(jnp.ravel(a), (0, m - a.size)) for a in arrays]))
    return [row[: a.size].reshape(a.shape) for row, a in zip(rows, arrays)]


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
