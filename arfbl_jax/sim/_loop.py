"""How the controller meets the plant: continuously (the paper's setting), or as a real
robot's controller does, sampled with a zero-order hold, from noisy and quantised
measurements, with estimated velocities, a delay and saturated motors."""

import math
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from ..controllers._controllers import Switching
from ..core._misc import check_range, known_zero, nonzero


def _level(x):
    # A noise level known to be 0 is None, part of the program's structure: its program
    # draws nothing (the draws cost about 40 % of a noise-free 1 kHz loop).  Known
    # means given as a number, not traced (a sweep's axis is always drawn).
    return None if x is None or known_zero(x) else jnp.asarray(x)


class Loop(eqx.Module):
    """The control loop.

    - ``control_dt = None`` (default): the controller is a continuous-time law,
      evaluated at every Runge--Kutta stage.  Only ``torque_limit`` applies.
    - ``control_dt`` [s]: a sampled-data controller.  At ``t_k = k control_dt`` it
      measures ``q_m = Q(q + q_noise N(0, 1))`` (``Q`` rounds to ``encoder_counts``
      per revolution), estimates the velocity, computes the torque, saturates it and
      holds it (zero-order hold) for one period, ``delay`` periods later.  The plant
      is integrated with the fixed step ``dt`` under the held torque.  The adaptive
      state is updated in discrete time, by forward Euler of its law with the sampled
      signals: ``rho_{k+1} = rho_k + control_dt rho_dot(V_dot_k, ||z_k||)``, where
      ``V_dot_k = (V_k - V_{k-1}) / control_dt`` is the backward difference of the
      measured ``V = xi^T Q xi`` (the controller cannot see the plant's
      acceleration); ARFBL's hard law is then its pointwise indicator.

    Velocity: ``"measured"`` is ``qdot + qdot_noise N(0, 1)``; ``"filtered"`` is the
    backward difference of ``q_m`` through a first-order low-pass filter of cut-off
    ``cutoff`` [Hz], discretised exactly (``v_k = v_{k-1} + a (dq_m / control_dt -
    v_{k-1})``, ``a = 1 - exp(-2 pi cutoff control_dt)``), started in steady state on
    the initial velocity.  Noise is drawn from the ``key`` given to
    :func:`arfbl_jax.simulate`, per period, so a run is defined by its key.

    ``torque_limit`` (one or per joint [N m]; ``None``: unlimited) saturates the
    applied torque: a clip under the hard law, under the smoothed law the clip with
    softplus corners of width ``switching.temperature * torque_limit`` (within the
    limits).
    """

    control_dt: float | None = eqx.field(default=None, static=True)
    delay: int = eqx.field(default=0, static=True)
    q_noise: Float[Array, "*joint"] | None = eqx.field(default=None, converter=_level)
    qdot_noise: Float[Array, "*joint"] | None = eqx.field(default=None, converter=_level)
    encoder_counts: int | None = eqx.field(default=None, static=True)
    velocity: Literal["measured", "filtered"] = eqx.field(default="measured", static=True)
    cutoff: Float[Array, ""] = eqx.field(default=100.0, converter=jnp.asarray)
    torque_limit: Float[Array, "*joint"] | None = eqx.field(
        default=None, converter=lambda x: x if x is None else jnp.asarray(x)
    )
    switching: Switching = eqx.field(default_factory=Switching)

    def __check_init__(self):
        if self.control_dt is not None and not self.control_dt > 0:
            raise ValueError(f"control_dt must be > 0, got {self.control_dt}")
        if not (isinstance(self.delay, int) and self.delay >= 0):
            raise ValueError(f"delay must be a whole number of periods >= 0, got {self.delay}")
        for name in ("q_noise", "qdot_noise"):
            if getattr(self, name) is not None:
                check_range(name, getattr(self, name), lambda v: v >= 0, ">= 0")
        check_range("cutoff", self.cutoff, lambda v: v > 0, "> 0")
        if self.encoder_counts is not None and not self.encoder_counts >= 1:
            raise ValueError(f"encoder_counts must be >= 1, got {self.encoder_counts}")
        if self.velocity not in ("measured", "filtered"):
            raise ValueError(f"velocity must be 'measured' or 'filtered', got {self.velocity!r}")
        if self.torque_limit is not None:
            check_range("torque_limit", self.torque_limit, lambda v: v > 0, "> 0")
        if self.control_dt is None:
            sampled_only = {
                "delay": self.delay != 0,
                "q_noise": self.q_noise is not None and nonzero(self.q_noise),
                "qdot_noise": self.qdot_noise is not None and nonzero(self.qdot_noise),
                "encoder_counts": self.encoder_counts is not None,
                "velocity": self.velocity != "measured",
            }
            used = [k for k, v in sampled_only.items() if v]
            if used:
                raise ValueError(f"{used[0]} needs a sampled-data loop (control_dt); the continuous loop has none")
        if self.velocity == "filtered" and self.qdot_noise is not None and nonzero(self.qdot_noise):
            raise ValueError("qdot_noise: the filtered velocity is estimated from q, not measured")

    @property
    def sampled(self) -> bool:
        return self.control_dt is not None

    def saturate(self, tau: Float[Array, " joint"]) -> Float[Array, " joint"]:
        """The applied torque: ``tau`` within ``+- torque_limit``."""
        if self.torque_limit is None:
            return tau
        limit = self.torque_limit
        if self.switching.law == "hard":
            return jnp.clip(tau, -limit, limit)
        w = self.switching.temperature * limit
        upper = limit - w * jax.nn.softplus((limit - tau) / w)  # min(tau, limit), smoothed
        smooth = w * jax.nn.softplus((upper + limit) / w) - limit  # max(., -limit), smoothed
        # The second corner lifts the first by up to w exp(-2 limit / w): clipped off.
        return jnp.clip(smooth, -limit, limit)

    def measure(self, key: PRNGKeyArray, q, qdot) -> tuple[Array, Array]:
        """Measured ``q`` and, for ``velocity = "measured"``, ``qdot``."""
        q_m, v_m = q, qdot
        if self.q_noise is not None:
            q_m = q + self.q_noise * jax.random.normal(jax.random.fold_in(key, 0), q.shape)
        if self.qdot_noise is not None:
            v_m = qdot + self.qdot_noise * jax.random.normal(jax.random.fold_in(key, 1), qdot.shape)
        if self.encoder_counts is not None:
            step = 2 * math.pi / self.encoder_counts
            q_m = jnp.round(q_m / step) * step
        return q_m, v_m

    def velocity_estimate(self, q_m, q_prev, v_prev, v_measured):
        """This period's velocity: measured, or filtered from the backward difference."""
        if self.velocity == "measured":
            return v_measured
        a = 1.0 - jnp.exp(-2 * math.pi * self.cutoff * self.control_dt)
        return v_prev + a * ((q_m - q_prev) / self.control_dt - v_prev)
