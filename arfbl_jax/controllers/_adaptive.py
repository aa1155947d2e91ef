"""Slotine and Li's adaptive computed torque (Slotine & Li, "On the adaptive control of
robot manipulators", IJRR 1987) for any :class:`arfbl_jax.AbstractRigidBody`, with
its regressor from automatic differentiation.

The dynamics are linear in the parameters ``theta``:
``M(q) a + C(q, qdot) v + g(q) + f(qdot) = Y(q, qdot, v, a) theta``, with ``C`` the
Christoffel-symbol matrix (``Mdot - 2 C`` skew-symmetric), which the stability proof
needs.  The velocity terms of the inverse dynamics are ``c(q, x)_i = sum_jk Gamma_ijk
x_j x_k`` with the Christoffel symbols ``Gamma_ijk``, symmetric in ``j, k``, and
``(C(q, qdot) v)_i = sum_jk Gamma_ijk qdot_k v_j`` is their polar form, so

    M a + C(q, qdot) v = 1/4 (R(q, qdot + v, 2 a) - R(q, qdot - v, -2 a))

with ``R(q, x, a) = M(q) a + c(q, x) + g(q)`` the rigid-body inverse dynamics (RNEA for
a chain): three passes of it, no derivatives, for any arm.  ``Y`` is the Jacobian of
that torque with respect to ``theta``; the controller never forms it: ``Y theta_hat``
is the torque at ``theta_hat`` and ``Y^T r`` one reverse-mode pullback.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..core._misc import check_range
from ..plants._dynamics import AbstractRigidBody
from ._controllers import AbstractController, Gains, lyapunov_diagnostics
from ._registry import Param, register_controller


def christoffel_torque(model: AbstractRigidBody, theta, q, qdot, v, a) -> Float[Array, " joint"]:
    """``M(q) a + C(q, qdot) v + g(q) + f(qdot)`` for the parameters ``theta``, with the
    Christoffel ``C``; linear in ``theta``.  With ``v = qdot`` it is the inverse
    dynamics."""
    R = lambda x, acc: model.rigid_from(theta, q, x, acc)
    zero = jnp.zeros_like(q)
    return 0.25 * (R(qdot + v, 2 * a) - R(qdot - v, -2 * a)) + R(zero, zero) + model.friction_from(theta, qdot)


def coriolis_matrix(model: AbstractRigidBody, q, qdot) -> Float[Array, "joint joint"]:
    """The Christoffel-symbol Coriolis matrix ``C(q, qdot)`` of ``model``."""
    theta = model.parameters()
    zero = jnp.zeros_like(q)
    return jax.jacfwd(lambda v: christoffel_torque(model, theta, q, qdot, v, zero))(zero)  # affine in v


def regressor(model: AbstractRigidBody, q, qdot, v, a) -> Float[Array, "joint param"]:
    """``Y(q, qdot, v, a)``: ``Y theta = M(q) a + C(q, qdot) v + g(q) + f(qdot)``."""
    theta = model.parameters()
    return jax.jacfwd(lambda th: christoffel_torque(model, th, q, qdot, v, a))(jnp.zeros_like(theta))


def matched_gains(model: AbstractRigidBody, gains: Gains, q) -> tuple[Array, Array]:
    """``(Lambda, K_D)`` that give Slotine-Li with an exact model the PD loop's poles:
    ``lambda`` and ``kappa`` are the roots of ``x^2 - kd x + kp`` (the nearest real pair
    ``kd / 2`` when they are complex), ``Lambda = lambda``, ``K_D = kappa diag(M(q))``.
    With the paper's ``kd = 2 sqrt(kp)`` both are ``sqrt(kp)``."""
    half = gains.kd / 2
    root = jnp.sqrt(jnp.maximum(half**2 - gains.kp, 0.0))
    return half - root, (half + root) * jnp.diag(model.M(q))


class SlotineLi(AbstractController):
    """Slotine and Li's adaptive computed torque, in this project's sign convention
    ``e = q^d - q``:

        qdot_r = qdot^d + Lambda e,   qdd_r = qdd^d + Lambda edot,   r = edot + Lambda e
        tau = Y(q, qdot, qdot_r, qdd_r) theta_hat + K_D r,   theta_hat_dot = Gamma Y^T r

    (``r = -s`` of the usual ``s = qdot - qdot_r``).  With ``V = 1/2 s^T M s + 1/2
    theta_tilde^T Gamma^{-1} theta_tilde``, ``V_dot = -s^T K_D s`` when the plant is in
    the model's class: ``s -> 0``, so ``e -> 0``; ``theta_hat`` need not converge.  The
    controller's state is ``theta_hat``, starting at ``model.parameters()``.  ``Gamma =
    diag(adaptation)`` (a number for all).  With ``adaptation = 0`` it is the
    passivity-based computed torque of the model.  ``gains`` is the Lyapunov weight with
    which ``z`` and ``V_dot`` are observed, as for the other controllers; it does not act.
    """

    model: AbstractRigidBody
    gains: Gains
    lam: Float[Array, " joint"] = eqx.field(converter=jnp.asarray)
    k_d: Float[Array, " joint"] = eqx.field(converter=jnp.asarray)
    adaptation: Float[Array, "*param"] = eqx.field(default=1.0, converter=jnp.asarray)

    def __check_init__(self):
        if not isinstance(self.model, AbstractRigidBody):
            raise ValueError(
                f"SlotineLi needs a model linear in its parameters (RRArm, SerialArm), got {type(self.model).__name__}"
            )
        check_range("lam", self.lam, lambda v: v > 0, "> 0")
        check_range("k_d", self.k_d, lambda v: v > 0, "> 0")
        check_range("adaptation", self.adaptation, lambda v: v >= 0, ">= 0")

    @classmethod
    def matched(cls, model: AbstractRigidBody, gains: Gains, q, adaptation=1.0) -> "SlotineLi":
        """With the gains of :func:`matched_gains` at the configuration ``q``."""
        return cls(model, gains, *matched_gains(model, gains, q), adaptation)

    def init_state(self, n_joints):
        return self.model.parameters()

    def torque(self, theta_hat, s) -> tuple[Array, Array]:
        """``(tau, theta_hat_dot)``."""
        q, qdot = s.q, s.qdot
        r = s.edot + self.lam * s.e
        qdot_r, qdd_r = qdot + r, s.qdd_des + self.lam * s.edot  # qdot^d = qdot + edot
        tau, pullback = jax.vjp(lambda th: christoffel_torque(self.model, th, q, qdot, qdot_r, qdd_r), theta_hat)
        return tau + self.k_d * r, self.adaptation * pullback(r)[0]

    def diagnostics(self, theta_hat, s, tau, response):
        # rho = 0: no robust term; z and V_dot as the other controllers observe them.
        lyap = lyapunov_diagnostics(self.gains, s, response)
        return {"rho": jnp.zeros_like(lyap["z_norm"]), **lyap}


register_controller(
    "slotine_li",
    lambda model, gains, p, home: SlotineLi.matched(model, gains, home, adaptation=p["adaptation"]),
    {"adaptation": Param(1.0, 0.0, math.inf, "Slotine-Li: Gamma = adaptation I, the parameter adaptation gain")},
    needs=("home",),
    model="rigid_body",
    doc="Slotine and Li's adaptive computed torque (gains matched to the PD loop's at home)",
)
