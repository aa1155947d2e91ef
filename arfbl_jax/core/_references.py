"""Reference trajectories: the interface, random sums of sinusoids (paper eq. 19),
minimum-jerk moves through via points, and C2 interpolants of samples."""

import abc
import math
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray, PyTree

from ._misc import check_range, materialised, sincos, sum_terms

# (sin(omega t), cos(omega t)), each of shape (K, joint): omega transposed.  Under vmap
# the batch is the outer dimension, and XLA's CPU loops over an array whose inner
# dimension is 3 (K) run slower per element than over one of 2 (the joints).
Phasor = tuple[Array, Array]


@jax.custom_jvp
def _given_phasor(t, omega, s, c):
    """``(s, c)``, known to be ``(sin(omega t), cos(omega t))``: differentiated in ``t``
    as those functions.  Their dependence on ``omega`` is in how ``s`` and ``c`` were
    computed, so it reaches them through their own tangents."""
    return s, c


@_given_phasor.defjvp
def _given_phasor_jvp(primals, tangents):
    t, omega, s, c = primals
    dt, _, ds, dc = tangents
    s, c = _given_phasor(t, omega, s, c)  # so that higher derivatives in t are exact too
    return (s, c), (ds + omega * c * dt, dc - omega * s * dt)


def rotate(p: Phasor, r: Phasor) -> Phasor:
    """The phasor of ``omega (t + h)`` from those of ``omega t`` and ``omega h``."""
    (s, c), (rs, rc) = p, r
    return s * rc + c * rs, c * rc - s * rs


class AbstractReference(eqx.Module):
    """A desired trajectory: :meth:`__call__` gives ``(q^d, qdot^d, qddot^d)`` at ``t``.

    A reference whose values are costly to evaluate may carry a *phase*, what its value
    at ``t`` is computed from, and advance it cheaply by a known shift: the fixed-step
    loop then computes :meth:`phase` once per saved sample and :meth:`shift` per stage
    (the sinusoid's sines and cosines, rotated).  By default there is none."""

    @abc.abstractmethod
    def __call__(self, t: Float[Array, ""], phase: PyTree | None = None) -> tuple[Array, Array, Array]:
        """``(q^d, qdot^d, qddot^d)`` at ``t``; ``phase``, if given, is
        ``self.phase(t)``."""

    def phase(self, t: Float[Array, "*t"]) -> PyTree | None:
        """The phase at times ``t`` (any shape), or ``None`` for none."""
        return None

    def shift(self, phase: PyTree | None, by: PyTree | None) -> PyTree | None:
        """The phase at ``t + h`` from the phase at ``t`` and ``by = self.phase(h)``."""
        return None

    def record(self) -> dict[str, tuple[Array, tuple[str, ...]]]:
        """What a sweep stores of a drawn reference: name -> (array, its dimensions)."""
        return {}


class SinusoidReference(AbstractReference):
    """``q^d_i(t) = home_i + A_i sum_k sin(omega_ik t)`` with exact first and second
    derivatives.

    A run is reproducible from ``omega`` (shape ``(joint, K)``), ``amplitude`` (one for
    all joints, or one per joint) and ``home`` (``None``: 0) alone.  The reference stays
    within ``home_i +- K A_i``.
    """

    omega: Float[Array, "joint K"] = eqx.field(converter=jnp.asarray)
    amplitude: Float[Array, "*joint"] = eqx.field(default=0.25, converter=jnp.asarray)
    home: Float[Array, "*joint"] | None = eqx.field(
        default=None, converter=lambda x: x if x is None else jnp.asarray(x)
    )

    def __check_init__(self):
        if self.omega.ndim != 2:
            raise ValueError(f"omega must have shape (joint, K), got shape {self.omega.shape}")
        for name in ("amplitude", "home"):
            if getattr(self, name) is None:
                continue
            shape = getattr(self, name).shape
            if shape not in ((), self.omega.shape[:1]):
                raise ValueError(f"{name} must be a number or one per joint ({self.omega.shape[0]}), got shape {shape}")

    @classmethod
    def random(
        cls,
        key: PRNGKeyArray,
        *,
        n_joints: int = 2,
        n_terms: int = 3,
        amplitude=0.25,
        omega_min: float = math.pi,
        omega_max: float = 3 * math.pi,
        home=None,
    ) -> "SinusoidReference":
        """Frequencies drawn independently from ``U[omega_min, omega_max]`` rad/s."""
        omega = jax.random.uniform(key, (n_joints, n_terms), minval=omega_min, maxval=omega_max)
        return cls(omega, amplitude, home)

    def phase(self, t):
        return self.phasor(t)

    def shift(self, phase, by):
        return rotate(phase, by)

    def record(self):
        return {"omega": (self.omega, ("joint", "term"))}

    def phasor(self, t: Float[Array, "*t"]) -> Phasor:
        """``(sin(omega^T t), cos(omega^T t))``, each of shape ``(*t, K, joint)``."""
        # Evaluated over omega's entries raveled and padded to a power of two, then
        # transposed: under vmap (the batch the outer dimension) XLA's CPU loop over
        # omega transposed, or over its inner dimension of 3, is a strided read.
        x = self.omega * jnp.asarray(t)[..., None, None]
        n = self.omega.size
        flat = x.reshape(*x.shape[:-2], n)
        flat = jnp.pad(flat, [(0, 0)] * (flat.ndim - 1) + [(0, (1 << (n - 1).bit_length()) - n)])
        s, c = materialised(*sincos(flat))
        unpad = lambda a: jnp.swapaxes(a[..., :n].reshape(x.shape), -1, -2)
        return unpad(s), unpad(c)

    def __call__(self, t: Float[Array, ""], phase: Phasor | None = None) -> tuple[Array, Array, Array]:
        """``(q^d, qdot^d, qddot^d)`` at time ``t``; ``phase``, if given, is
        ``self.phasor(t)`` as the caller already has it (the fixed-step loop advances
        it by rotations, :func:`rotate`, instead of evaluating sines)."""
        omega = self.omega.T
        s, c = self.phasor(t) if phase is None else _given_phasor(t, omega, *phase)
        a = self.amplitude
        # Sums over the harmonics (the leading axis) as additions, not reductions: XLA's
        # CPU backend hands a batch of small reductions to a library call that runs on
        # one thread, outside the loop's fusions.
        q = a * sum_terms(s)
        out = (
            q if self.home is None else self.home + q,
            a * sum_terms(omega * c),
            -a * sum_terms(omega**2 * s),
        )
        # Materialised: XLA would otherwise recompute them inside each fusion that
        # reads them (the tracking errors, the controller's terms, the metrics).
        return tuple(materialised(*out))


def _quintic(u):
    """The minimum-jerk profile ``10 u^3 - 15 u^4 + 6 u^5`` and its first two
    derivatives in ``u``."""
    return (
        u**3 * (10.0 + u * (-15.0 + 6.0 * u)),
        30.0 * u**2 * (1.0 + u * (-2.0 + u)),
        60.0 * u * (1.0 + u * (-3.0 + 2.0 * u)),
    )


class MinJerkReference(AbstractReference):
    """A minimum-jerk (quintic) move through via points: from ``via[k]`` to
    ``via[k + 1]`` in ``durations[k]`` [s], at rest at every via point (zero velocity and
    acceleration: C2), then held at the last one.  ``via`` has shape ``(points, joint)``."""

    via: Float[Array, "point joint"] = eqx.field(converter=jnp.asarray)
    durations: Float[Array, " segment"] = eqx.field(converter=jnp.asarray)

    def __check_init__(self):
        if self.via.ndim != 2 or self.via.shape[0] < 2:
            raise ValueError(f"via must have shape (points >= 2, joint), got {self.via.shape}")
        if self.durations.shape != (self.via.shape[0] - 1,):
            raise ValueError(f"durations: one per segment ({self.via.shape[0] - 1}), got shape {self.durations.shape}")
        check_range("durations", self.durations, lambda v: v > 0, "> 0")

    def __call__(self, t, phase=None):
        ends = jnp.cumsum(self.durations)
        k = jnp.clip(jnp.searchsorted(ends, t, side="right"), 0, self.durations.shape[0] - 1)
        start = ends[k] - self.durations[k]
        d = self.durations[k]
        u = jnp.clip((t - start) / d, 0.0, 1.0)
        s, ds, dds = _quintic(u)
        inside = (t - start >= 0) & (t - start <= d)
        delta = self.via[k + 1] - self.via[k]
        return (
            self.via[k] + s * delta,
            jnp.where(inside, ds / d, 0.0) * delta,
            jnp.where(inside, dds / d**2, 0.0) * delta,
        )

    def record(self):
        return {"via": (self.via, ("via", "joint"))}


class SampledReference(AbstractReference):
    """A C2 interpolant of samples ``(t_k, q_k)``: the cubic spline with zero velocity at
    both ends (scipy's ``CubicSpline(bc_type="clamped")``), held at the end values
    outside ``[t_0, t_n]``.  Build it with :meth:`from_samples` or :meth:`from_csv`."""

    knots: Float[Array, " knot"] = eqx.field(converter=jnp.asarray)
    coefficients: Float[Array, "4 segment joint"] = eqx.field(converter=jnp.asarray)

    @classmethod
    def from_samples(cls, t, q) -> "SampledReference":
        """From times ``t`` (strictly increasing, at least 2) and positions ``q`` of shape
        ``(len(t), joint)``; ``ValueError`` naming what is wrong."""
        from scipy.interpolate import CubicSpline

        t, q = np.asarray(t, dtype=float), np.asarray(q, dtype=float)
        if t.ndim != 1 or t.size < 2 or q.ndim != 2 or q.shape[0] != t.size:
            raise ValueError(f"samples: need t of shape (n >= 2,) and q of shape (n, joint), got {t.shape}, {q.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
            raise ValueError("samples: every time and position must be finite")
        if not np.all(np.diff(t) > 0):
            raise ValueError("samples: the times must be strictly increasing")
        return cls(t, CubicSpline(t, q, bc_type="clamped").c)

    @classmethod
    def from_csv(cls, path: str | Path) -> "SampledReference":
        """From a CSV file with one header line and the columns ``t, q_1 .. q_N``."""
        try:
            data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        except (OSError, ValueError) as err:
            raise ValueError(f"{path}: cannot read samples t, q_1 .. q_N ({err})") from None
        if data.shape[1] < 2:
            raise ValueError(f"{path}: need the columns t, q_1 .. q_N, got {data.shape[1]} column(s)")
        try:
            return cls.from_samples(data[:, 0], data[:, 1:])
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None

    def __call__(self, t, phase=None):
        x, c = self.knots, self.coefficients
        k = jnp.clip(jnp.searchsorted(x, t, side="right") - 1, 0, x.shape[0] - 2)
        inside = (t >= x[0]) & (t <= x[-1])
        h = jnp.clip(t, x[0], x[-1]) - x[k]
        a, b, cc, d = c[0, k], c[1, k], c[2, k], c[3, k]
        q = d + h * (cc + h * (b + h * a))
        qd = cc + h * (2 * b + 3 * a * h)
        qdd = 2 * b + 6 * a * h
        return q, jnp.where(inside, qd, 0.0), jnp.where(inside, qdd, 0.0)
