"""Reference trajectories: random sums of sinusoids (paper eq. 19)."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray


class SinusoidReference(eqx.Module):
    """``q^d_i(t) = A sum_k sin(omega_ik t)`` with exact first and second derivatives.

    A run is reproducible from ``omega`` (shape ``(joint, K)``) and ``amplitude`` alone.
    """

    omega: Float[Array, "joint K"] = eqx.field(converter=jnp.asarray)
    amplitude: Float[Array, ""] = eqx.field(default=0.25, converter=jnp.asarray)

    def __check_init__(self):
        if self.omega.ndim != 2:
            raise ValueError(f"omega must have shape (joint, K), got shape {self.omega.shape}")

    @classmethod
    def random(
        cls,
        key: PRNGKeyArray,
        *,
        n_joints: int = 2,
        n_terms: int = 3,
        amplitude: float = 0.25,
        omega_min: float = math.pi,
        omega_max: float = 3 * math.pi,
    ) -> "SinusoidReference":
        """Frequencies drawn independently from ``U[omega_min, omega_max]`` rad/s."""
        omega = jax.random.uniform(key, (n_joints, n_terms), minval=omega_min, maxval=omega_max)
        return cls(omega, amplitude)

    def __call__(self, t: Float[Array, ""]) -> tuple[Array, Array, Array]:
        """``(q^d, qdot^d, qddot^d)`` at time ``t``."""
        phase = self.omega * t
        s, c = jnp.sin(phase), jnp.cos(phase)
        a = self.amplitude
        return (
            a * jnp.sum(s, -1),
            a * jnp.sum(self.omega * c, -1),
            -a * jnp.sum(self.omega**2 * s, -1),
        )
