"""Uncertainty that changes in time: a payload that the arm picks up and releases."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..core._misc import check_range
from ._dynamics import AbstractModel


def _ramp(x):
    # C2 quintic from 0 (x <= 0) to 1 (x >= 1): the vector field stays smooth enough
    # for a fixed-step Runge-Kutta method across a ramp of many steps.
    u = jnp.clip(x, 0.0, 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


class TimedPayload(eqx.Module):
    """The plant ``plant`` (without the payload) holding ``mass`` [kg] at its tip from
    ``t_on`` to ``t_off`` [s] (``None``: never released), picked up and released over
    ``ramp`` [s] each: the payload's fraction rises from 0 at ``t_on`` to 1 at
    ``t_on + ramp``, and falls from 1 at ``t_off`` to 0 at ``t_off + ramp``.  ``com``
    and ``inertia`` as for :meth:`arfbl_jax.SerialArm.with_payload` (chains only; the
    RR arm's payload is a point mass at its tip).  :func:`arfbl_jax.simulate` takes it
    as a plant; :meth:`at` is the plant at one time."""

    plant: AbstractModel
    mass: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    t_on: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    t_off: Float[Array, ""] | None = eqx.field(default=None, converter=lambda x: x if x is None else jnp.asarray(x))
    ramp: Float[Array, ""] = eqx.field(default=0.05, converter=jnp.asarray)
    com: Float[Array, " 3"] | None = None
    inertia: Float[Array, "3 3"] | None = None

    def __check_init__(self):
        check_range("mass", self.mass, lambda v: v >= 0, ">= 0")
        check_range("t_on", self.t_on, lambda v: v >= 0, ">= 0")
        check_range("ramp", self.ramp, lambda v: v > 0, "> 0")

    @property
    def n_joints(self) -> int:
        return self.plant.n_joints

    def fraction(self, t) -> Float[Array, ""]:
        """How much of the payload the arm holds at ``t``, in [0, 1]."""
        s = _ramp((t - self.t_on) / self.ramp)
        if self.t_off is not None:
            s = s - _ramp((t - self.t_off) / self.ramp)
        return s

    def skeleton(self, q):
        return self.plant.skeleton(q)

    def held_mass(self, t) -> Float[Array, ""]:
        return self.fraction(t) * self.mass

    def at(self, t) -> AbstractModel:
        s = self.fraction(t)
        kw = {} if self.com is None else {"com": self.com}
        if self.inertia is not None:
            kw["inertia"] = s * self.inertia
        return self.plant.with_payload(s * self.mass, **kw)
