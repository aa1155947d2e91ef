"""Rigid-body dynamics of the RR planar arm, and the model interface.

A *model* is anything that gives the inverse-dynamics components ``M(q)`` and
``n(q, qdot) = C(q, qdot) qdot + g(q)`` (paper eq. 1).  The simulated plant and the
controller's belief are both models: the analytic :class:`RRArm` here, or the
Gaussian-process model of :mod:`arfbl_jax.plants._gp`.
"""

import abc
import dataclasses
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from ..core._misc import joint_friction, known_zero, materialised, matvec, sincos


@jax.custom_jvp
def _trig(q: Float[Array, " 2"]) -> Float[Array, " 4"]:
    """``(cos q1, cos q2, sin q2, cos(q1 + q2))``: the trigonometry of the RR arm."""
    # Materialised, each angle's sincos apart: XLA's CPU fusion otherwise splits a
    # sincos into several loops over the batch whose pieces every reader of the
    # trigonometry combines again.
    s2, c2 = sincos(q[1])
    c1, c12 = sincos(q[0])[1], sincos(q[0] + q[1])[1]
    return jnp.stack(materialised(c1, c2, s2, c12))


@_trig.defjvp
def _trig_jvp(primals, tangents):
    # The plain derivative, its sines and cosines materialised, for the forward-mode
    # tuning gradient (equal to rounding; docs/benchmarks.md).
    (q,), (dq,) = primals, tangents
    angles = jnp.stack([q[0], q[1], q[0] + q[1]])
    cos, sin = materialised(*sincos(angles)[::-1])
    return (
        jnp.stack([cos[0], cos[1], sin[1], cos[2]]),
        jnp.stack([-sin[0] * dq[0], -sin[1] * dq[1], cos[1] * dq[1], -sin[2] * (dq[0] + dq[1])]),
    )


class AbstractModel(eqx.Module):
    """Inverse-dynamics model ``tau = M(q) qdd + n(q, qdot)`` (paper eq. 1).

    Abstract: every method is implemented by the final model classes (:class:`RRArm`,
    :class:`arfbl_jax.GPModel`), each in the form that is fastest for it.
    ``float32_safe``: whether the model's arithmetic survives
    ``Integrator(precision="float32")``.
    """

    float32_safe: ClassVar[bool] = True

    @property
    @abc.abstractmethod
    def n_joints(self) -> int:
        """The number of joints N (static)."""

    @abc.abstractmethod
    def M(self, q: Float[Array, " joint"]) -> Float[Array, "joint joint"]:
        """Inertia matrix."""

    @abc.abstractmethod
    def n(self, q: Float[Array, " joint"], qdot: Float[Array, " joint"]) -> Float[Array, " joint"]:
        """Coriolis, centrifugal and gravity torques ``C(q, qdot) qdot + g(q)``."""

    @abc.abstractmethod
    def g(self, q: Float[Array, " joint"]) -> Float[Array, " joint"]:
        """Gravity torques ``n(q, 0)``."""

    @abc.abstractmethod
    def inverse_dynamics(self, q, qdot, qdd) -> Float[Array, " joint"]:
        """``tau = M(q) qdd + n(q, qdot)`` from the model's components (for a learned
        model this differs from its raw torque prediction)."""

    @abc.abstractmethod
    def forward_dynamics(self, q, qdot, tau) -> Float[Array, " joint"]:
        """``qdd = M(q)^{-1} (tau - n(q, qdot))``."""

    def at(self, t) -> "AbstractModel":
        """The plant at time ``t``: a model that does not change in time is itself
        (:class:`arfbl_jax.TimedPayload` is the one that does)."""
        return self

    def skeleton(self, q: Float[Array, " joint"]) -> Float[Array, "point 3"]:
        """The points a drawing of the arm joins, in the base frame [m]: the base, each
        joint's axis and the tip (what :func:`arfbl_jax.animate` draws).  A model
        without kinematics (a GP model) has none."""
        raise NotImplementedError(f"{type(self).__name__} has no kinematics to draw: it implements no skeleton(q)")

    def held_mass(self, t) -> Float[Array, ""]:
        """The payload [kg] the arm holds at time ``t``, unknown to the model (0: none;
        :class:`arfbl_jax.TimedPayload` picks one up)."""
        return jnp.zeros(())


class AbstractRigidBody(AbstractModel):
    """A rigid-body model whose dynamics are linear in a vector of dynamic parameters
    ``theta`` (inertial parameters, then joint friction): what Slotine and Li's adaptive
    controller estimates (:class:`arfbl_jax.SlotineLi`).  The model's own parameters are
    :meth:`parameters`; the other two methods evaluate the dynamics' parts for any
    ``theta``, physically consistent or not (an estimate need not be), and are linear in
    it."""

    @abc.abstractmethod
    def parameters(self) -> Float[Array, " param"]:
        """This model's ``theta``."""

    @abc.abstractmethod
    def rigid_from(self, theta: Float[Array, " param"], q, qdot, qdd) -> Float[Array, " joint"]:
        """``M(q) qdd + C(q, qdot) qdot + g(q)`` for ``theta``, without friction."""

    @abc.abstractmethod
    def friction_from(self, theta: Float[Array, " param"], qdot) -> Float[Array, " joint"]:
        """The joint friction torques for ``theta``."""


FACTOR_NAMES = ("m1", "m2", "l1", "l2", "lc1", "lc2", "I1", "I2")
# The RR arm's dynamics are linear in 5 combinations of its 8 parameters (``a1``..``b2``
# of RRArm.parameters) and in the friction coefficients.
RR_PARAMETERS = ("a1", "a2", "a3", "b1", "b2", "viscous1", "viscous2", "coulomb1", "coulomb2")


class RRArm(AbstractRigidBody):
    """RR planar arm in the vertical plane (paper Table I; docs/conventions.md).

    ``q1`` is measured from the horizontal, ``q2`` relative to link 1, gravity acts
    along ``-y``; ``I_i`` is about the centre of mass.  Every parameter is an array
    leaf, so one code path vmaps over perturbed arms and differentiates with respect
    to parameters.  ``viscous`` and ``coulomb`` (per joint; ``None``: none) add joint
    friction to ``n``, ``viscous * qdot + coulomb * tanh(qdot / coulomb_velocity)``.
    """

    m1: Float[Array, ""] = eqx.field(default=7.8, converter=jnp.asarray)
    m2: Float[Array, ""] = eqx.field(default=4.5, converter=jnp.asarray)
    l1: Float[Array, ""] = eqx.field(default=0.3, converter=jnp.asarray)
    l2: Float[Array, ""] = eqx.field(default=0.15, converter=jnp.asarray)
    lc1: Float[Array, ""] = eqx.field(default=0.1554, converter=jnp.asarray)
    lc2: Float[Array, ""] = eqx.field(default=0.0341, converter=jnp.asarray)
    I1: Float[Array, ""] = eqx.field(default=0.176, converter=jnp.asarray)
    I2: Float[Array, ""] = eqx.field(default=0.0411, converter=jnp.asarray)
    gravity: Float[Array, ""] = eqx.field(default=9.8, converter=jnp.asarray)
    viscous: Float[Array, " joint"] | None = None
    coulomb: Float[Array, " joint"] | None = None
    coulomb_velocity: Float[Array, ""] = eqx.field(default=1e-2, converter=jnp.asarray)

    @property
    def n_joints(self) -> int:
        return 2

    def skeleton(self, q) -> Float[Array, "3 3"]:
        """Base, elbow and tip in the arm's vertical plane (``x`` horizontal, ``y`` up, ``z = 0``)."""
        elbow = self.l1 * jnp.stack([jnp.cos(q[0]), jnp.sin(q[0]), 0.0 * q[0]])
        tip = elbow + self.l2 * jnp.stack([jnp.cos(q[0] + q[1]), jnp.sin(q[0] + q[1]), 0.0 * q[0]])
        return jnp.stack([jnp.zeros(3), elbow, tip])

    def with_payload(self, mass, com=None, inertia=None) -> "RRArm":
        """This arm holding a point mass ``mass`` [kg] at the tip of link 2 (``l2`` from
        joint 2): link 2's mass, centre of mass and inertia about it combined (parallel
        axes).  ``com`` and ``inertia`` are for chains; differentiable in ``mass``."""
        if com is not None or inertia is not None:
            raise ValueError("RRArm.with_payload: a point mass at the tip; com and inertia are for chains")
        m = self.m2 + mass
        lc = (self.m2 * self.lc2 + mass * self.l2) / m
        inertia_2 = self.I2 + self.m2 * (lc - self.lc2) ** 2 + mass * (self.l2 - lc) ** 2
        return eqx.tree_at(lambda a: (a.m2, a.lc2, a.I2), self, (m, lc, inertia_2))

    def with_friction(self, viscous, coulomb) -> "RRArm":
        """This arm with joint friction ``viscous`` and ``coulomb`` (one or one per joint)
        added; a friction known to be zero while tracing adds no terms to the program."""
        if known_zero(viscous) and known_zero(coulomb):
            return self

        def add(old, x):
            x = jnp.broadcast_to(jnp.asarray(x, dtype=float), (2,))
            return x if old is None else old + x

        return dataclasses.replace(self, viscous=add(self.viscous, viscous), coulomb=add(self.coulomb, coulomb))

    def nominal(self, mass_factor=1.1, length_factor=0.95) -> "RRArm":
        """:func:`nominal_model`: masses and inertias times ``mass_factor``, lengths and
        centre-of-mass distances times ``length_factor``."""
        return nominal_model(self, mass_factor=mass_factor, length_factor=length_factor)

    def random_perturbation(self, key: PRNGKeyArray, delta=0.2) -> "RRArm":
        """:func:`random_perturbation` of this arm."""
        return random_perturbation(key, self, delta)

    def _terms(self, q, qdot):
        # Scalar closed forms (M11, M12, M22, n1, n2): the hot path builds no 2x2
        # arrays, which under vmap would be materialised and transposed by XLA.
        c1, c2, s2, c12 = _trig(q)
        a = self.m2 * self.l1 * self.lc2
        m22 = self.I2 + self.m2 * self.lc2**2
        m12 = m22 + a * c2
        m11 = self.I1 + self.m1 * self.lc1**2 + m22 + self.m2 * self.l1**2 + 2 * a * c2
        h = -a * s2
        g1, g2 = self._gravity(c1, c12)
        n1 = h * (2 * qdot[0] + qdot[1]) * qdot[1] + g1
        n2 = -h * qdot[0] ** 2 + g2
        if self.viscous is not None or self.coulomb is not None:
            zero = jnp.zeros(2)
            v, c = (zero if x is None else x for x in (self.viscous, self.coulomb))
            f = joint_friction(v, c, self.coulomb_velocity, qdot)
            n1, n2 = n1 + f[0], n2 + f[1]
        return m11, m12, m22, n1, n2

    def _gravity(self, c1, c12):
        g2 = self.m2 * self.lc2 * self.gravity * c12
        g1 = (self.m1 * self.lc1 + self.m2 * self.l1) * self.gravity * c1 + g2
        return g1, g2

    def M(self, q):
        m11, m12, m22, _, _ = self._terms(q, jnp.zeros_like(q))
        m22 = jnp.broadcast_to(m22, m12.shape)
        return jnp.stack([jnp.stack([m11, m12]), jnp.stack([m12, m22])])

    def C(self, q, qdot) -> Float[Array, "joint joint"]:
        """Coriolis matrix with ``Mdot - 2C`` skew-symmetric."""
        h = -self.m2 * self.l1 * self.lc2 * jnp.sin(q[1])
        return jnp.stack(
            [
                jnp.stack([h * qdot[1], h * (qdot[0] + qdot[1])]),
                jnp.stack([-h * qdot[0], jnp.zeros_like(h)]),
            ]
        )

    def g(self, q):
        c1, _, _, c12 = _trig(q)
        return jnp.stack(self._gravity(c1, c12))

    def n(self, q, qdot):
        return jnp.stack(self._terms(q, qdot)[3:])

    def inverse_dynamics(self, q, qdot, qdd):
        m11, m12, m22, n1, n2 = self._terms(q, qdot)
        return jnp.stack([m11 * qdd[0] + m12 * qdd[1] + n1, m12 * qdd[0] + m22 * qdd[1] + n2])

    def forward_dynamics(self, q, qdot, tau):
        m11, m12, m22, n1, n2 = self._terms(q, qdot)
        b1, b2 = tau[0] - n1, tau[1] - n2
        det = m11 * m22 - m12**2
        return jnp.stack([m22 * b1 - m12 * b2, m11 * b2 - m12 * b1]) / det

    def kinetic_energy(self, q, qdot) -> Float[Array, ""]:
        return 0.5 * qdot @ matvec(self.M(q), qdot)

    def parameters(self) -> Float[Array, " 9"]:
        """``theta`` of :data:`RR_PARAMETERS`: ``a1 = I1 + m1 lc1^2 + m2 l1^2 + a3``,
        ``a2 = m2 l1 lc2``, ``a3 = I2 + m2 lc2^2``, ``b1 = m1 lc1 + m2 l1``,
        ``b2 = m2 lc2``, then the viscous and Coulomb coefficients of both joints."""
        a3 = self.I2 + self.m2 * self.lc2**2
        zero = jnp.zeros(2)
        friction = [zero if x is None else jnp.broadcast_to(x, (2,)) for x in (self.viscous, self.coulomb)]
        inertial = jnp.stack(
            [
                self.I1 + self.m1 * self.lc1**2 + self.m2 * self.l1**2 + a3,
                self.m2 * self.l1 * self.lc2,
                a3,
                self.m1 * self.lc1 + self.m2 * self.l1,
                self.m2 * self.lc2,
            ]
        )
        return jnp.concatenate([inertial, *friction])

    def rigid_from(self, theta, q, qdot, qdd):
        c1, c2, s2, c12 = _trig(q)
        m11, m12, m22 = theta[0] + 2 * theta[1] * c2, theta[2] + theta[1] * c2, theta[2]
        h = -theta[1] * s2
        g2 = theta[4] * self.gravity * c12
        g1 = theta[3] * self.gravity * c1 + g2
        return jnp.stack(
            [
                m11 * qdd[0] + m12 * qdd[1] + h * (2 * qdot[0] + qdot[1]) * qdot[1] + g1,
                m12 * qdd[0] + m22 * qdd[1] - h * qdot[0] ** 2 + g2,
            ]
        )

    def friction_from(self, theta, qdot):
        return joint_friction(theta[5:7], theta[7:9], self.coulomb_velocity, qdot)

    def potential_energy(self, q) -> Float[Array, ""]:
        y1 = self.lc1 * jnp.sin(q[0])
        y2 = self.l1 * jnp.sin(q[0]) + self.lc2 * jnp.sin(q[0] + q[1])
        return self.gravity * (self.m1 * y1 + self.m2 * y2)

    def scaled(self, **factors: Float[Array, ""]) -> "RRArm":
        """This arm with parameters multiplied by factors, e.g. ``scaled(m1=1.1)``."""
        unknown = set(factors) - set(FACTOR_NAMES)
        if unknown:
            raise ValueError(
                f"unknown parameter factor(s) {sorted(unknown)}; "
                f"allowed: {list(FACTOR_NAMES)} (gravity is never perturbed)"
            )
        values = {k: getattr(self, k) * jnp.asarray(v) for k, v in factors.items()}
        return eqx.tree_at(lambda a: [getattr(a, k) for k in values], self, list(values.values()))


def nominal_model(arm: RRArm, *, mass_factor: float = 1.1, length_factor: float = 0.95) -> RRArm:
    """The default perturbed nominal model of experiment 1 (docs/conventions.md): masses and
    inertias times 1.1, lengths and centre-of-mass distances times 0.95."""
    m, ell = mass_factor, length_factor
    return arm.scaled(m1=m, m2=m, I1=m, I2=m, l1=ell, l2=ell, lc1=ell, lc2=ell)


def random_perturbation(key: PRNGKeyArray, arm: RRArm, delta=0.2) -> RRArm:
    """``arm`` with each of its 8 parameters (masses, inertias, lengths, centre-of-mass
    distances) multiplied by an independent ``U[1 - delta, 1 + delta]`` factor."""
    factors = jax.random.uniform(key, (len(FACTOR_NAMES),), minval=1.0 - delta, maxval=1.0 + delta)
    return arm.scaled(**dict(zip(FACTOR_NAMES, factors)))
