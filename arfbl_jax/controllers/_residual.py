"""A learned residual on top of any controller: a small MLP that corrects the outer
loop's acceleration, trained through the batched closed loop."""

import json
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray, PyTree

from ..core._files import atomic_write
from ..plants._dynamics import AbstractModel
from ._controllers import AbstractController, Response, Signals, Slopes, StepPlan


class ResidualPolicy(eqx.Module):
    """``delta_u = out_scale * MLP(features)`` [rad/s^2]: the features are ``sin q``,
    ``cos q``, and ``qdot``, ``e``, ``edot``, ``qdd^d`` divided by their ``scales``
    (typical sizes, so that every input is of order 1).  The last layer starts at zero,
    so a new policy is the base controller exactly; training moves it from there."""

    mlp: eqx.nn.MLP
    # Fixed, not trained: an optimiser updates the arrays of the policy, the MLP's alone.
    scales: tuple[float, float, float, float] = eqx.field(static=True)
    out_scale: float = eqx.field(static=True)

    def __init__(
        self,
        key: PRNGKeyArray,
        n_joints: int,
        *,
        width: int = 64,
        depth: int = 2,
        scales=(3.0, 0.05, 0.5, 30.0),
        out_scale: float = 10.0,
    ):
        """``scales``: of ``qdot`` [rad/s], ``e`` [rad], ``edot`` [rad/s] and ``qdd^d``
        [rad/s^2]; ``out_scale`` [rad/s^2]: the correction an output of 1 means."""
        mlp = eqx.nn.MLP(6 * n_joints, n_joints, width, depth, activation=jax.nn.tanh, key=key, dtype=float)
        last = mlp.layers[-1]
        last = eqx.tree_at(lambda l: (l.weight, l.bias), last, (jnp.zeros_like(last.weight), jnp.zeros_like(last.bias)))
        self.mlp = eqx.tree_at(lambda m: m.layers[-1], mlp, last)
        self.scales = tuple(float(k) for k in scales)
        self.out_scale = float(out_scale)

    def features(self, s: Signals) -> Float[Array, " feature"]:
        k = self.scales
        return jnp.concatenate([jnp.sin(s.q), jnp.cos(s.q), s.qdot / k[0], s.e / k[1], s.edot / k[2], s.qdd_des / k[3]])

    def __call__(self, s: Signals) -> Float[Array, " joint"]:
        return self.out_scale * self.mlp(self.features(s))

    @property
    def n_parameters(self) -> int:
        """The number of trainable values (the MLP's weights and biases: the policy's
        arrays)."""
        return sum(x.size for x in jax.tree.leaves(eqx.filter(self, eqx.is_array)))


class WithResidual(AbstractController):
    """``base`` with a learned correction: ``tau = tau_base + M_hat(q) delta_u``, where
    ``delta_u = policy(signals)`` corrects the outer-loop acceleration (``u`` of eq. 14
    for the feedback-linearising laws) through ``model``'s inertia; with ``model =
    None`` the policy's output is a torque [N m] added to ``tau_base``.

    The base controller's state, adaptation, diagnostics and feasibility are its own:
    ARFBL's rho keeps adapting on top of the residual (its ``V_dot`` sees the applied
    torque, the residual's part included)."""

    base: AbstractController
    policy: ResidualPolicy
    model: AbstractModel | None = None

    def for_step(self, dt: float) -> "WithResidual":
        return eqx.tree_at(lambda c: c.base, self, self.base.for_step(dt))

    def init_state(self, n_joints: int) -> PyTree:
        return self.base.init_state(n_joints)

    def torque(self, state, s: Signals):
        tau, rate = self.base.torque(state, s)
        du = self.policy(s)
        correction = du if self.model is None else self.model.M(s.q) @ du
        return tau + correction, rate

    def diagnostics(self, state, s: Signals, tau, response: Response) -> dict:
        return self.base.diagnostics(state, s, tau, response)

    def response_rate(self, state, diagnostics: dict, slopes: Slopes | None) -> PyTree:
        return self.base.response_rate(state, diagnostics, slopes)

    @property
    def uses_slopes(self) -> bool:
        return self.base.uses_slopes

    @property
    def plans_steps(self) -> bool:
        return self.base.plans_steps

    def plan_step(self, state, diagnostics: dict, slopes: Slopes, dt, offsets) -> StepPlan:
        return self.base.plan_step(state, diagnostics, slopes, dt, offsets)

    def feasible(self):
        return self.base.feasible()


class SurrogateGradient(AbstractController):
    """``base``'s torques and state with ``surrogate``'s derivatives: ``tau =
    tau_s + stop_gradient(tau_base - tau_s)`` (``tau_base`` to rounding), the base's
    state rate without derivatives.  A straight-through estimator for training through
    a law whose own derivatives are useless: ARFBL's robust term chatters at a fixed
    step, and the closed loop's tangents grow without bound along it (docs/learning.md);
    a smooth ``surrogate`` on the same model and gains (FBL: the robust term's
    derivative taken as zero) gives a gradient of bounded size.  ``surrogate`` must be
    stateless (its ``init_state`` is used at every evaluation)."""

    base: AbstractController
    surrogate: AbstractController

    def for_step(self, dt: float) -> "SurrogateGradient":
        return SurrogateGradient(self.base.for_step(dt), self.surrogate.for_step(dt))

    def init_state(self, n_joints: int) -> PyTree:
        return self.base.init_state(n_joints)

    def torque(self, state, s: Signals):
        tau, rate = self.base.torque(state, s)
        tau_s, _ = self.surrogate.torque(self.surrogate.init_state(s.q.shape[-1]), s)
        return tau_s + jax.lax.stop_gradient(tau - tau_s), jax.lax.stop_gradient(rate)

    def diagnostics(self, state, s: Signals, tau, response: Response) -> dict:
        return self.base.diagnostics(state, s, tau, response)

    def response_rate(self, state, diagnostics: dict, slopes: Slopes | None) -> PyTree:
        return jax.lax.stop_gradient(self.base.response_rate(state, diagnostics, slopes))

    @property
    def uses_slopes(self) -> bool:
        return self.base.uses_slopes

    @property
    def plans_steps(self) -> bool:
        return self.base.plans_steps

    def plan_step(self, state, diagnostics: dict, slopes: Slopes, dt, offsets) -> StepPlan:
        return jax.lax.stop_gradient(self.base.plan_step(state, diagnostics, slopes, dt, offsets))

    def feasible(self):
        return self.base.feasible()


def save_policy(path, policy: ResidualPolicy) -> Path:
    """Write ``policy`` to ``path`` (``.eqx``): a JSON line with its shape and scales,
    then its weights (``equinox.tree_serialise_leaves``); written atomically."""
    header = {
        "n_joints": int(policy.mlp.out_size),
        "width": int(policy.mlp.width_size),
        "depth": int(policy.mlp.depth),
        "scales": list(policy.scales),
        "out_scale": policy.out_scale,
    }

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write((json.dumps(header) + "\n").encode())
            eqx.tree_serialise_leaves(f, policy)

    return atomic_write(path, write)


def load_policy(path) -> ResidualPolicy:
    """A policy written by :func:`save_policy`; a file that is not one is a
    ``ValueError`` naming it."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            header = json.loads(f.readline())
            like = ResidualPolicy(
                jax.random.key(0),
                header["n_joints"],
                width=header["width"],
                depth=header["depth"],
                scales=header["scales"],
                out_scale=header["out_scale"],
            )
            return eqx.tree_deserialise_leaves(f, like)
    except OSError as err:
        raise ValueError(f"{path}: cannot read the policy ({err.strerror or err})") from None
    except (ValueError, KeyError, TypeError, RuntimeError) as err:
        raise ValueError(f"{path}: not a policy written by save_policy ({type(err).__name__}: {err})") from None
