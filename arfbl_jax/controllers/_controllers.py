"""Feedback-linearisation controllers: FBL (eq. 7), RFBL (eqs. 11, 12, 14), sliding mode
with a fixed gain and ARFBL (eqs. 14, 12 with the update law of eq. 15 or eq. 18, or a
law that lets rho decrease), with hard or smoothed switching.
"""

import abc
import math
from typing import Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, PyTree

from ..core._misc import check_range, dot, known_zero, materialised, matvec, safe_norm, solve
from ..plants._dynamics import AbstractModel
from ._bounds import RobustBounds
from ._registry import Option, Param, register_controller


class Switching(eqx.Module):
    """How the switches of the control law are evaluated.

    ``law="hard"`` is the paper's discontinuous law.  ``law="smooth"`` replaces each
    switch by a smooth, event-free version of width ``temperature`` times the scale
    of the quantity compared: indicators ``[x >= 0]`` become ``sigmoid(x / width)``
    (``kernel="sigmoid"``) or the C^1 ``smoothstep`` ramp over ``|x| <= width / 2``,
    exactly 0 and 1 beyond it (``kernel="smoothstep"``: no growth of rho leaks in from
    deep inside the boundary layer, which the sigmoid's tails allow); ``max(a, b)``
    becomes ``b + width softplus((a - b) / width)``.  The widths are
    ``temperature * eps`` for ``||z||`` and ``temperature * vdot_scale`` for ``V_dot``.
    As ``temperature -> 0`` the smoothed law converges to the hard one.
    """

    law: Literal["hard", "smooth"] = eqx.field(default="hard", static=True)
    temperature: Float[Array, ""] = eqx.field(default=0.1, converter=jnp.asarray)
    vdot_scale: Float[Array, ""] = eqx.field(default=1.0, converter=jnp.asarray)
    kernel: Literal["sigmoid", "smoothstep"] = eqx.field(default="sigmoid", static=True)

    def __check_init__(self):
        if self.law not in ("hard", "smooth"):
            raise ValueError(f"switching law must be 'hard' or 'smooth', got {self.law!r}")
        if self.kernel not in ("sigmoid", "smoothstep"):
            raise ValueError(f"switching kernel must be 'sigmoid' or 'smoothstep', got {self.kernel!r}")
        check_range("temperature", self.temperature, lambda v: v > 0, "> 0")
        check_range("vdot_scale", self.vdot_scale, lambda v: v > 0, "> 0")

    def indicator(self, x, scale) -> Float[Array, ""]:
        """``[x >= 0]``, or its sigmoid smoothing of width ``temperature * scale``."""
        if self.law == "hard":
            return jnp.where(x >= 0, 1.0, 0.0)
        if self.kernel == "smoothstep":  # C^1, exactly 0 / 1 beyond half a width
            u = jnp.clip(x / (self.temperature * scale) + 0.5, 0.0, 1.0)
            return u * u * (3.0 - 2.0 * u)
        return jax.nn.sigmoid(x / (self.temperature * scale))

    def maximum(self, a, b, scale) -> Float[Array, ""]:
        """``max(a, b)``, or its softplus smoothing (always ``>= b``)."""
        if self.law == "hard":
            return jnp.maximum(a, b)
        width = self.temperature * scale
        return b + width * jax.nn.softplus((a - b) / width)


def _lyapunov_Q(kp, kd, p):
    """Solution of ``H^T Q + Q H = -p I``.  With diagonal gains it decouples into one
    2x2 equation per joint, ``[[0, 1], [-kp, -kd]]``, solved in closed form:
    ``Q_ee = p (1 + kp) / (2 kd) + p kd / (2 kp)``, ``Q_ev = p / (2 kp)``,
    ``Q_vv = p (1 + kp) / (2 kp kd)``.  (No LAPACK call: in a batch over gains on
    several CPU devices, XLA's batched LU kernels deadlock its thread pool.)"""
    ee = jnp.diag(p * (1 + kp) / (2 * kd) + p * kd / (2 * kp))
    ev = jnp.diag(p / (2 * kp))
    vv = jnp.diag(p * (1 + kp) / (2 * kp * kd))
    return jnp.block([[ee, ev], [ev, vv]])


class Gains(eqx.Module):
    """Diagonal PD gains ``K_P = diag(kp)``, ``K_D = diag(kd)`` and the Lyapunov weight
    ``P = p I``; ``Q`` (:meth:`Q`) is solved once, when the gains are made: the closed
    loop reads it at every evaluation."""

    kp: Float[Array, " joint"]
    kd: Float[Array, " joint"]
    p: Float[Array, ""]
    _Q: Float[Array, "2*joint 2*joint"]

    def __init__(self, kp, kd, p=1000.0):
        self.kp, self.kd, self.p = jnp.asarray(kp), jnp.asarray(kd), jnp.asarray(p)
        if self.kp.ndim != 1 or self.kd.shape != self.kp.shape:
            raise ValueError(f"kp and kd must be vectors of one length, got {self.kp.shape} and {self.kd.shape}")
        self._Q = _lyapunov_Q(self.kp, self.kd, self.p)

    def __check_init__(self):
        check_range("kp", self.kp, lambda v: v > 0, "> 0")
        check_range("kd", self.kd, lambda v: v > 0, "> 0")
        check_range("p", self.p, lambda v: v > 0, "> 0")

    @classmethod
    def default(cls, n_joints: int = 2, kp=100.0, kd=None, p=1000.0) -> "Gains":
        """The paper's gains: ``kp = 100``, ``kd = 2 sqrt(kp)``; ``p = 1000`` (ours)."""
        kp = jnp.full((n_joints,), kp, dtype=float)
        kd = 2 * jnp.sqrt(kp) if kd is None else jnp.full((n_joints,), kd, dtype=float)
        return cls(kp, kd, p)

    @property
    def n_joints(self) -> int:
        return self.kp.shape[0]

    def H(self) -> Float[Array, "2*joint 2*joint"]:
        n = self.n_joints
        return jnp.block([[jnp.zeros((n, n)), jnp.eye(n)], [-jnp.diag(self.kp), -jnp.diag(self.kd)]])

    def Q(self) -> Float[Array, "2*joint 2*joint"]:
        """Solution of ``H^T Q + Q H = -p I``."""
        return self._Q

    def K_norm(self) -> Float[Array, ""]:
        """Spectral norm of ``K = [K_P K_D]`` (eq. 11)."""
        return jnp.max(jnp.sqrt(self.kp**2 + self.kd**2))


class Signals(NamedTuple):
    """What a controller sees at one instant: the time, the (measured) state, the
    reference and the tracking errors ``e = q^d - q``, ``edot = qdot^d - qdot``."""

    t: Float[Array, ""]
    q: Float[Array, " joint"]
    qdot: Float[Array, " joint"]
    q_des: Float[Array, " joint"]
    qdot_des: Float[Array, " joint"]
    qdd_des: Float[Array, " joint"]
    e: Float[Array, " joint"]
    edot: Float[Array, " joint"]

    def xi_norm(self) -> Float[Array, ""]:
        """``||xi||``, ``xi = [e; edot]``."""
        return jnp.sqrt(dot(self.e, self.e) + dot(self.edot, self.edot))


class Response(NamedTuple):
    """What the loop knows of the plant's reply to the applied torque, for a law whose
    state's rate needs it (:meth:`AbstractController.response_rate`).

    A continuous-time loop knows the plant's acceleration ``qdd`` (the paper's
    ``V_dot = 2 xi^T Q xidot`` uses it).  A sampled-data loop does not: it gives the
    controller's diagnostics of the previous period (``previous``: zeros in the first
    period, where ``first`` is true; ``None`` while the loop learns their structure)
    and the period ``period`` [s]."""

    qdd: Float[Array, " joint"] | None = None
    previous: dict | None = None
    first: Bool[Array, ""] | None = None
    period: float | None = None


class Slopes(NamedTuple):
    """How the controller's diagnostics respond, at a fixed step's evaluation: ``flow``,
    their time derivative along the closed loop's flow at a fixed controller state;
    ``state``, their derivative along the state direction of ones (each leaf ``+1``).
    Each is a dict with the diagnostics' keys."""

    flow: dict
    state: dict


class StepPlan(NamedTuple):
    """A controller's state over one fixed step, planned by the controller
    (:meth:`AbstractController.plan_step`) from the closed loop at the step's start.
    Each is a pytree with the state's structure: ``stages``, the state at the times the
    integrator's later stages evaluate (stacked on a leading axis); ``end``, at the
    step's end; ``integral`` and ``moment``, ``int_0^dt (x(t + s) - x(t)) ds`` and
    ``int_0^dt (dt - s) (x(t + s) - x(t)) ds`` (the loop corrects the step's velocity
    and position by what its stages' quadrature misses of them); ``planned``, whether the
    plan holds.  A controller that :attr:`~AbstractController.uses_slopes` may give a
    boolean scalar: where it is false the step is integrated as without a plan, its
    stages following :meth:`AbstractController.response_rate` with their
    :class:`Slopes` (all stages are then linearised), and the plan's other fields are
    unused.  Any other leaves it ``True`` (the default): its later stages skip the
    linearisation."""

    stages: PyTree
    end: PyTree
    integral: PyTree
    moment: PyTree
    planned: Bool[Array, ""] | bool = True


class AbstractController(eqx.Module):
    """A trajectory-tracking controller: what :func:`arfbl_jax.simulate`, sweeps,
    tuning and the report run.  A controller of one's own subclasses it (an
    ``equinox.Module``: its array fields are traced, so new values never recompile).

    Two methods are required:

    - :meth:`init_state`: the controller's own state at ``t = 0``, any pytree (``()``
      for none, rho for ARFBL, ``theta_hat`` for Slotine-Li);
    - :meth:`torque`: the commanded torque and the state's rate.

    The others have defaults and are overridden only by laws that need them:
    :meth:`diagnostics` (named scalars the :class:`arfbl_jax.Solution` records; the
    metrics of rho and ``||z||`` read ``"rho"`` and ``"z_norm"``), :meth:`response_rate`
    and :attr:`uses_slopes` (a state whose rate needs the plant's response, as
    ARFBL's adaptation does) and :meth:`feasible`.
    """

    def for_step(self, dt: float) -> "AbstractController":
        """This controller for an integrator step ``dt`` [s] (:func:`arfbl_jax.simulate`
        calls it): what it leaves to the step filled in.  The default is itself."""
        return self

    @abc.abstractmethod
    def init_state(self, n_joints: int) -> PyTree:
        """The controller's state at ``t = 0``."""

    @abc.abstractmethod
    def torque(self, state: PyTree, s: Signals) -> tuple[Float[Array, " joint"], PyTree | None]:
        """``(tau, state_rate)``: the commanded torque (the loop saturates it) and the
        state's time derivative, with the state's structure; ``None`` when the rate needs
        the plant's response (then :meth:`response_rate` gives it)."""

    def diagnostics(self, state: PyTree, s: Signals, tau, response: Response) -> dict[str, Float[Array, ""]]:
        """Named scalars recorded by the :class:`arfbl_jax.Solution` (``obs.<name>``),
        given the applied torque ``tau`` and what the loop knows of the plant's
        :class:`Response`; none by default.  A name that starts with ``_`` is internal:
        :meth:`response_rate` and the :class:`Slopes` see it, the solution does not."""
        return {}

    def response_rate(self, state: PyTree, diagnostics: dict, slopes: Slopes | None) -> PyTree:
        """The state's rate when :meth:`torque` gave ``None``: from this evaluation's
        :meth:`diagnostics` and, if :attr:`uses_slopes`, their :class:`Slopes` (in a
        continuous loop with a fixed step; else ``None``)."""
        raise NotImplementedError(f"{type(self).__name__}.torque gave no state rate, and response_rate is not defined")

    @property
    def uses_slopes(self) -> bool:
        """Whether :meth:`response_rate` needs the :class:`Slopes` of the diagnostics."""
        return False

    @property
    def plans_steps(self) -> bool:
        """Whether, at a fixed step, the controller plans its state over each step
        (:meth:`plan_step`) instead of the integrator's stages following
        :meth:`response_rate`."""
        return False

    def plan_step(self, state: PyTree, diagnostics: dict, slopes: Slopes, dt, offsets) -> StepPlan:
        """The state over the step ``[t, t + dt]`` from ``t``'s :meth:`diagnostics` and
        their :class:`Slopes`; ``offsets`` [s]: the later stages' times after ``t``.
        Called where :attr:`plans_steps` is true."""
        raise NotImplementedError(f"{type(self).__name__} plans no steps")

    def feasible(self) -> Bool[Array, ""]:
        """Whether the law is defined (RFBL's eq. 11 needs ``alpha < 1``); a run of an
        infeasible controller has status ``INFEASIBLE``."""
        return jnp.asarray(True)


def _blocks(Q):
    n = Q.shape[0] // 2
    return Q[:n, :n], Q[:n, n:], Q[n:, :n], Q[n:, n:]


def sliding_variable(gains: Gains, s: Signals) -> tuple[Float[Array, " joint"], Float[Array, ""]]:
    """``(z, ||z||)``, ``z = D^T Q xi``: the robust term's direction (eq. 12)."""
    _, _, Q21, Q22 = _blocks(gains.Q())
    # xi = [e; edot] is kept in its two halves: no concatenation in the hot path.
    z = matvec(Q21, s.e) + matvec(Q22, s.edot)
    return z, safe_norm(z)


def lyapunov_diagnostics(gains: Gains, s: Signals, response: Response) -> dict[str, Float[Array, ""]]:
    """``||z||`` and ``V_dot`` of ``V = xi^T Q xi``.  With the plant's acceleration
    (a continuous loop) ``V_dot = 2 xi^T Q xidot`` (docs/conventions.md), and the
    internal ``_z_rate = d||z||/dt``; in a sampled loop ``V_dot`` is the backward
    difference of the measured ``V`` over a period (the internal ``_V``: the next
    period's difference needs it)."""
    Q11, Q12, Q21, Q22 = _blocks(gains.Q())
    e, edot = s.e, s.edot
    z, z_norm = sliding_variable(gains, s)
    if response.qdd is None:
        V = dot(e, matvec(Q11, e) + 2 * matvec(Q12, edot)) + dot(edot, matvec(Q22, edot))
        V_prev = V if response.previous is None else response.previous["_V"]
        V_dot = jnp.where(response.first, 0.0, (V - V_prev) / response.period)
        return {"z_norm": z_norm, "V_dot": V_dot, "_V": V}
    r = s.qdd_des - response.qdd  # xidot = [edot; r]
    V_dot = 2 * (dot(e, matvec(Q11, edot) + matvec(Q12, r)) + dot(edot, matvec(Q21, edot) + matvec(Q22, r)))
    z_rate = dot(z, matvec(Q21, edot) + matvec(Q22, r)) / jnp.where(z_norm > 0, z_norm, 1.0)
    return {"z_norm": z_norm, "V_dot": V_dot, "_z_rate": z_rate}


class Surfaces(NamedTuple):
    """How the closed loop at ``(t, x)`` responds to the robust term's size rho: the
    terms that locate the hard law's sliding surfaces (all affine in rho)."""

    vdot_slope: Float[Array, ""]  # dV_dot / d rho
    z_rate: Float[Array, ""]  # d||z||/dt
    z_rate_slope: Float[Array, ""]  # d(d||z||/dt) / d rho
    vdot_rate: Float[Array, ""]  # dV_dot/dt along the flow at fixed rho
    z_rate_rate: Float[Array, ""]  # d(d||z||/dt)/dt along the flow at fixed rho


class AbstractRobustFBL(AbstractController):
    """``tau = M_hat(q) (qdd^d + K_P e + K_D edot + w) + n_hat(q, qdot)`` (eq. 14), the
    family of the paper's controllers: feedback linearisation with the model's
    ``M_hat``, ``n_hat`` and a robust term ``w`` of size ``rho``.

    Final subclasses say how large the robust term is (:meth:`rho`), how it is shaped
    (:meth:`w`) and what the state is; the state's rate is 0 unless they override
    :meth:`response_rate` (ARFBL).  They record ``rho``, ``||z||`` and ``V_dot``.
    """

    model: eqx.AbstractVar[AbstractModel]
    gains: eqx.AbstractVar[Gains]

    @abc.abstractmethod
    def rho(self, state, s: Signals) -> Float[Array, ""]:
        """The size of the robust term used now."""

    @abc.abstractmethod
    def w(self, rho, z, z_norm) -> Float[Array, " joint"]:
        """The robust term added to the auxiliary control (eq. 13)."""

    @abc.abstractmethod
    def adapts(self) -> bool:
        """Whether the state (rho) changes: its rate is then :meth:`response_rate`'s."""

    def torque(self, state, s):
        z, z_norm = sliding_variable(self.gains, s)
        w = self.w(self.rho(state, s), z, z_norm)
        u = s.qdd_des + self.gains.kp * s.e + self.gains.kd * s.edot + w
        tau = self.model.inverse_dynamics(s.q, s.qdot, u)
        return tau, (None if self.adapts() else jnp.zeros_like(state))

    def diagnostics(self, state, s, tau, response):
        return {"rho": self.rho(state, s), **lyapunov_diagnostics(self.gains, s, response)}


class FBL(AbstractRobustFBL):
    """Plain feedback linearisation with the model's ``M_hat``, ``n_hat`` (eq. 7)."""

    model: AbstractModel
    gains: Gains

    def init_state(self, n_joints):
        return jnp.zeros(())

    def rho(self, state, s):
        return jnp.zeros_like(state)

    def w(self, rho, z, z_norm):
        return jnp.zeros_like(z)

    def adapts(self):
        return False


def _boundary_layer(switching: Switching, eps, rho, z, z_norm):
    # Eq. 12: rho z / ||z|| outside the layer, rho z / eps inside; both are
    # rho z / max(||z||, eps), which has one smooth version.
    return rho * z / switching.maximum(z_norm, eps, eps)


# Classical RK4 is stable on a real eigenvalue lambda < 0 while |lambda| dt <= 2.785.
RK4_STABILITY = 2.785


def rfbl_rho_limit(gains: Gains, eps, dt) -> Float[Array, ""]:
    """The largest ``rho`` whose boundary layer a fixed RK4 step ``dt`` integrates
    stably: inside the layer RFBL's robust term is the feedback ``(rho / eps) z``, with
    ``z = Q_ev e + Q_vv edot``, a fast mode of rate about ``kd + (rho / eps) Q_vv``, so
    ``rho < eps (2.785 / dt - kd) / Q_vv`` (the smallest over the joints).  Above it the
    step throws the state out of the layer each step: the run chatters on
    ``||z|| = eps`` and its metrics depend on the step, not on the law."""
    q_vv = jnp.diag(gains.Q())[gains.kp.shape[0] :]
    return jnp.min(eps * (RK4_STABILITY / dt - gains.kd) / q_vv)


class RFBL(AbstractRobustFBL):
    """Robust feedback linearisation from known bounds: eq. 14 with ``w`` of eq. 12 and
    ``rho`` of eq. 11 evaluated online with the current ``||xi||``, times
    ``1 + margin``."""

    model: AbstractModel
    gains: Gains
    bounds: RobustBounds
    eps: Float[Array, ""] = eqx.field(default=0.5, converter=jnp.asarray)
    margin: Float[Array, ""] = eqx.field(default=1e-3, converter=jnp.asarray)
    switching: Switching = eqx.field(default_factory=Switching)

    def __check_init__(self):
        check_range("eps", self.eps, lambda v: v > 0, "> 0")
        check_range("margin", self.margin, lambda v: v >= 0, ">= 0")

    def init_state(self, n_joints):
        return jnp.zeros(())

    def rho(self, state, s):
        b, xi_norm = self.bounds, s.xi_norm()
        return (
            (1 + self.margin)
            * (b.alpha * b.Q_M + b.alpha * self.gains.K_norm() * xi_norm + b.M_max * b.Phi)
            / (1 - b.alpha)
        )

    def w(self, rho, z, z_norm):
        return _boundary_layer(self.switching, self.eps, rho, z, z_norm)

    def adapts(self):
        return False

    def feasible(self):
        return self.bounds.alpha < 1


class SlidingMode(AbstractRobustFBL):
    """Classical sliding-mode control with a boundary layer and a fixed gain: eq. 14 with
    ``w`` of eq. 12 and a constant ``rho = k``.  The sliding variable is ``z = D^T Q xi``,
    and ``k`` must exceed ``||eta||`` on the trajectory, as RFBL's rho does, but it is
    chosen by hand, not derived from bounds (a baseline: ARFBL adapts it instead)."""

    model: AbstractModel
    gains: Gains
    k: Float[Array, ""] = eqx.field(default=50.0, converter=jnp.asarray)
    eps: Float[Array, ""] = eqx.field(default=0.5, converter=jnp.asarray)
    switching: Switching = eqx.field(default_factory=Switching)

    def __check_init__(self):
        check_range("k", self.k, lambda v: v > 0, "> 0")
        check_range("eps", self.eps, lambda v: v > 0, "> 0")

    def init_state(self, n_joints):
        return jnp.zeros(())

    def rho(self, state, s):
        return self.k + jnp.zeros_like(state)

    def w(self, rho, z, z_norm):
        return _boundary_layer(self.switching, self.eps, rho, z, z_norm)

    def adapts(self):
        return False


def _check_variance_model(model, owner: str) -> None:
    if getattr(model, "cholesky", None) is None:  # a GPModel with its posterior covariance
        raise ValueError(
            f"{owner}: beta (the GP-variance term) needs a GP model with its posterior covariance "
            f"(GPModel.from_fit, or a model file saved with its fit), got {type(model).__name__}"
        )


def variance_bound(model: AbstractModel, gains: Gains, signals: Signals) -> Float[Array, ""]:
    """``||M_hat(q)^{-1}||_F ||sigma(q, qdot, u_0)||``: the size of the acceleration error
    ``eta`` that one posterior standard deviation of the torques explains, at the state
    and the auxiliary control ``u_0 = qdd^d + K_P e + K_D edot`` without the robust term
    (with it, the bound would depend on itself).  ``||M_hat^{-1}||_F`` is an upper bound on
    the spectral norm, smooth in ``q``."""
    u0 = signals.qdd_des + gains.kp * signals.e + gains.kd * signals.edot
    std = model.posterior_std(signals.q, signals.qdot, u0)
    M_inv = solve(model.M(signals.q), jnp.eye(model.n_joints))
    return jnp.sqrt(jnp.sum(M_inv**2)) * jnp.sqrt(dot(std, std))


class GPRFBL(AbstractRobustFBL):
    """Robust feedback linearisation with a GP model, the robust term sized by the GP's
    posterior standard deviation (after Giacomuzzo et al., arXiv 2507.11170): eq. 14 with
    ``w`` of eq. 12 and ``rho = beta`` :func:`variance_bound`.  ``beta`` plays the role of
    the confidence multiplier of a GP error bound (``|Delta tau_i| <= beta sigma_i`` with
    high probability); no adaptation: rho is large where the data are sparse and small
    near them, whatever the tracking error does."""

    model: AbstractModel  # an arfbl_jax.GPModel
    gains: Gains
    beta: Float[Array, ""] = eqx.field(default=2.0, converter=jnp.asarray)
    eps: Float[Array, ""] = eqx.field(default=0.5, converter=jnp.asarray)
    switching: Switching = eqx.field(default_factory=Switching)

    def __check_init__(self):
        _check_variance_model(self.model, "GPRFBL")
        check_range("beta", self.beta, lambda v: v > 0, "> 0")
        check_range("eps", self.eps, lambda v: v > 0, "> 0")

    def init_state(self, n_joints):
        return jnp.zeros(())

    def rho(self, state, s):
        return self.beta * variance_bound(self.model, self.gains, s) + jnp.zeros_like(state)

    def w(self, rho, z, z_norm):
        return _boundary_layer(self.switching, self.eps, rho, z, z_norm)

    def adapts(self):
        return False


_NEVER = 1e30  # [s]: a time that no step reaches (float32 holds it)
# Fewer steps: the plan's own bounces amplify rounding; many more: isolated
# excursions follow the equivalent rate, which misses them (docs/conventions.md).
_BOUNCE_STEPS = 25.0
# Beyond about 1.5 the plan pumps rho up where the 1 ms loop chatters on the face.
_STIFF_LIMIT = 1.0


def _first_root(y0, v0, a):
    """The first ``s > 0`` with ``y0 + v0 s + a s^2 / 2 = 0``; :data:`_NEVER` if none."""
    disc = v0 * v0 - 2 * a * y0
    real = disc >= 0
    root = jnp.sqrt(jnp.where(real, disc, 0.0))
    half = -(v0 + jnp.where(v0 >= 0, root, -root)) / 2  # the two roots are half / (a/2) and y0 / half
    safe = lambda x: jnp.where(x == 0, 1.0, x)
    r1 = jnp.where((a != 0) & (half != 0), 2 * half / safe(a), _NEVER)
    r2 = jnp.where(half != 0, y0 / safe(half), _NEVER)
    first = jnp.minimum(jnp.where(r1 > 0, r1, _NEVER), jnp.where(r2 > 0, r2, _NEVER))
    return jnp.where(real, first, _NEVER)


class _Excursions(NamedTuple):
    """The motion of ``y`` with ``y(0) = y0``, ``y'(0) = v0`` and ``y'' = outer``
    above 0, ``inner`` below (``y = ||z||^2 - eps^2`` in the hard law: rho enters its
    acceleration, so the face is crossed, not slid on).  After the first crossing, at
    ``t1``, it is periodic: excursions of ``up = 2 |v| / |outer|`` above and ``down =
    2 |v| / inner`` below, with ``v`` the crossing's speed (:data:`_NEVER` where
    there is no return)."""

    above: Bool[Array, ""]
    t1: Float[Array, ""]
    up: Float[Array, ""]
    down: Float[Array, ""]

    @classmethod
    def of(cls, y0, v0, inner, outer) -> "_Excursions":
        above = (y0 > 0) | ((y0 == 0) & (v0 > 0))
        a = jnp.where(above, outer, inner)
        t1 = _first_root(y0, v0, a)
        speed = jnp.maximum(jnp.abs(v0 + a * jnp.where(t1 < _NEVER, t1, 0.0)), 1e-30)
        up = jnp.where(outer < 0, 2 * speed / jnp.where(outer < 0, -outer, 1.0), _NEVER)
        down = jnp.where(inner > 0, 2 * speed / jnp.where(inner > 0, inner, 1.0), _NEVER)
        # Materialised: XLA's CPU fusion would recompute them (a square root, divisions)
        # for each of the times a plan asks for.
        return cls(above, *materialised(t1, up, down))

    def time_above(self, span):
        """The time in ``[0, span]`` spent above 0: the first full cycle after the
        first crossing exactly, later ones at their mean fraction."""
        above, t1, up, down = self
        rest = jnp.maximum(span - t1, 0.0)
        cycle = up + down
        first = jnp.minimum(rest, cycle)
        exact = jnp.where(above, jnp.clip(first - down, 0.0, up), jnp.minimum(first, up))
        # Later cycles at their mean fraction: their phase would hang on the bounces'
        # amplitude, which a step cannot hold to rounding (the plan would amplify it).
        mean = jnp.maximum(rest - cycle, 0.0) * (up / cycle)
        return jnp.where(above, jnp.minimum(span, t1), 0.0) + exact + mean

    def bounces_within(self, span) -> Bool[Array, ""]:
        """Whether ``y`` bounces on 0 (``inner > 0 > outer``) in cycles shorter than ``span``."""
        return self.up + self.down < span


class ARFBL(AbstractRobustFBL):
    """Adaptive robust feedback linearisation: eq. 14 with ``w`` of eq. 12 and

        rho_dot = k_rho  if  V_dot >= -eps1  and  ||z|| >= eps,  else 0

    which is eq. 18, and eq. 15 when ``eps1 = 0``.

    With the hard law this right-hand side is discontinuous, and its (Filippov)
    solution slides: rho grows no faster than ``k_rho`` and no more than it must to
    keep the state out of the growth region ``{||z|| > eps, V_dot > -eps1}``, on the
    face ``V_dot = -eps1``; rho enters ``d||z||/dt``, not ``||z||``, so the face
    ``||z|| = eps`` is crossed, in single excursions or in bounces of which rho's rate
    averages to the equivalent one.  ``sliding`` says how a fixed step treats this:

    - ``"switched"`` (default): rho is planned over each step (:meth:`plan_step`) from the
      closed loop linearised at the step's start, as the exact solution of a local
      model (``V_dot`` and ``||z||^2 - eps^2`` with rates affine in time and in rho's
      rate), so that the times within the step at which the state enters and leaves
      the growth region (and how long it spends outside the layer over any bounces)
      are solved for.  The later stages evaluate the plant at the planned rho, and the
      step's velocity and position are corrected for the planned rho's kinks, which the
      stages' quadrature does not see.  A decreasing law's decay is planned from its
      rate at the step's start.  Where the state bounces on the face ``||z|| = eps``
      in cycles shorter than ``bounce_steps`` steps (default 25; the cycle from the
      speed at which the state crosses the face), the step follows the equivalent
      treatment's rate instead: the plan cannot hold such bounces' phase to rounding
      (it would bounce in cycles of a few steps where the exact solution's are far
      shorter than a step, and two programs that round differently, a batch and a
      single run, would part by up to 1 % of rho), while their average is the
      equivalent rate.  An isolated excursion, whose
      cycle includes its return from deep inside the layer, is planned.  So is a step
      only while it is no longer than ``stiff_limit`` (default 1) times the boundary
      layer's time constant: the robust term feeds ``z`` back at the rate ``rho g /
      max(||z||, eps)``, with ``g = -d(d||z||/dt)/d rho`` from the linearisation;
      beyond it the local model, affine in time over the step, does not hold (the
      fixed step chatters on the face and the plan would pump rho up), and the step
      follows the equivalent rate.  Against an exact switched solution it is within
      2e-4 rad and 1 % of rho(T) at 1 ms on every case tested (docs/conventions.md).
      Under an adaptive integrator this is ``"equivalent"``.
    - ``"equivalent"``: each face has a residual, affine in rho
      (:class:`Surfaces`): ``r_V = V_dot + eps1`` and ``r_z = d||z||/dt + (||z|| - eps)
      / (4 relaxation)`` (a reaching law onto ``||z|| = eps``, critically damped with
      rho's relaxation).  With slope ``s = dr/d rho < 0``, the rate
      ``-(dr/dt + r / relaxation) / s`` (``dr/dt`` along the flow at fixed rho)
      drives the residual to 0 as ``exp(-t / relaxation)``; ``rho_dot = clip(min(rate_V,
      rate_z), 0, k_rho)``, with ``rate_V = 0`` below the face ``V_dot = -eps1`` and
      ``rate_z = 0`` inside the layer, as in eq. 15.  (Anticipating the V face from
      below lets a fast-oscillating ``dV_dot/dt``, clipped at 0, pump rho up where the
      1 ms loop is stiff.)  Below a face this is
      ``k_rho``, above it 0, and on it the sliding rate, so rho follows the Filippov
      solution without the stage quanta of the pointwise law.  A face whose slope is
      not negative falls back to its indicator.  ``relaxation`` [s] (default
      ``None``: half the integrator's step, set by :func:`arfbl_jax.simulate`) is best
      at half the step: the treatment then converges to the sliding solution as the
      step shrinks.  It costs one linearisation of
      the closed loop per evaluation, about twice the pointwise law's time, and
      lands softly on the face ``||z|| = eps``, where the exact solution crosses it:
      it misses sub-step excursions out of the layer (docs/conventions.md), which the
      switched treatment plans, at 0.9x its rate on the RR arm (1.0x on the Panda)
      and a first call about 1.4 times as long.
    - ``"pointwise"``: the indicators evaluated at every stage, as a naive
      implementation (and a sampled-data controller) does; at a 1 ms step rho then grows
      in quanta of ``k_rho dt / 6`` and overshoots the sliding solution.

    The smoothed law (``switching.law = "smooth"``) ignores ``sliding``.

    With ``decrease`` rho can fall (docs/theory.md gives each law's argument): the
    growth above, minus

    - ``sigma (rho - rho_min)``, always (leakage, or sigma-modification);
    - ``k_dec (rho - rho_min)`` while ``||z|| < gamma eps`` and ``V_dot < -eps1``: deep
      inside the boundary layer and with V falling.  Between ``gamma eps`` and ``eps``
      rho is frozen, a hysteresis band that the state must cross between decay and
      growth.

    Either rate may be 0 (both are, by default); with both 0 the law is the paper's,
    bit for bit under the hard law.  ``decrease`` is static, the rates traced: the laws
    share one compiled program, and the paper's law (``decrease = False``) has none of
    their terms.

    ``beta`` (default ``None``: none) adds the GP-variance term of :class:`GPRFBL` to the
    adapted rho: ``rho = rho_state + beta`` :func:`variance_bound`, so that adaptation
    covers what the variance misses (a GP model only).
    """

    model: AbstractModel
    gains: Gains
    k_rho: Float[Array, ""] = eqx.field(default=1000.0, converter=jnp.asarray)
    eps: Float[Array, ""] = eqx.field(default=0.5, converter=jnp.asarray)
    eps1: Float[Array, ""] = eqx.field(default=0.0, converter=jnp.asarray)
    switching: Switching = eqx.field(default_factory=Switching)
    sliding: Literal["equivalent", "switched", "pointwise"] = eqx.field(default="switched", static=True)
    relaxation: Float[Array, ""] | None = eqx.field(
        default=None, converter=lambda x: x if x is None else jnp.asarray(x)
    )
    decrease: bool = eqx.field(default=False, static=True)
    sigma: Float[Array, ""] = eqx.field(default=0.0, converter=jnp.asarray)
    k_dec: Float[Array, ""] = eqx.field(default=0.0, converter=jnp.asarray)
    gamma: Float[Array, ""] = eqx.field(default=0.5, converter=jnp.asarray)
    rho_min: Float[Array, ""] = eqx.field(default=0.0, converter=jnp.asarray)
    rho0: Float[Array, ""] = eqx.field(default=0.0, converter=jnp.asarray)
    beta: Float[Array, ""] | None = eqx.field(default=None, converter=lambda x: x if x is None else jnp.asarray(x))
    bounce_steps: Float[Array, ""] = eqx.field(default=_BOUNCE_STEPS, converter=jnp.asarray)
    stiff_limit: Float[Array, ""] = eqx.field(default=_STIFF_LIMIT, converter=jnp.asarray)

    def __check_init__(self):
        if self.beta is not None:
            _check_variance_model(self.model, "ARFBL")
            check_range("beta", self.beta, lambda v: v >= 0, ">= 0")
        check_range("k_rho", self.k_rho, lambda v: v > 0, "> 0")
        check_range("eps", self.eps, lambda v: v > 0, "> 0")
        check_range("eps1", self.eps1, lambda v: v >= 0, ">= 0")
        if self.relaxation is not None:
            check_range("relaxation", self.relaxation, lambda v: v > 0, "> 0")
        if self.sliding not in ("equivalent", "switched", "pointwise"):
            raise ValueError(f"sliding must be 'equivalent', 'switched' or 'pointwise', got {self.sliding!r}")
        if not isinstance(self.decrease, bool):
            raise ValueError(f"decrease must be True or False, got {self.decrease!r}")
        check_range("sigma", self.sigma, lambda v: v >= 0, ">= 0")
        check_range("k_dec", self.k_dec, lambda v: v >= 0, ">= 0")
        check_range("gamma", self.gamma, lambda v: (v > 0) & (v <= 1), "in (0, 1]")
        check_range("rho_min", self.rho_min, lambda v: v >= 0, ">= 0")
        check_range("rho0", self.rho0, lambda v: v >= 0, ">= 0")
        check_range("bounce_steps", self.bounce_steps, lambda v: v >= 0, ">= 0")
        check_range("stiff_limit", self.stiff_limit, lambda v: v >= 0, ">= 0")

    def init_state(self, n_joints):
        return self.rho0

    def for_step(self, dt):
        if self.relaxation is not None:
            return self
        return eqx.tree_at(lambda c: c.relaxation, self, jnp.asarray(dt / 2), is_leaf=lambda x: x is None)

    def rho(self, state, s):
        if self.beta is None:
            return state
        return state + self.beta * variance_bound(self.model, self.gains, s)

    def w(self, rho, z, z_norm):
        return _boundary_layer(self.switching, self.eps, rho, z, z_norm)

    def adapts(self):
        return True

    @property
    def uses_slopes(self) -> bool:
        return self.switching.law == "hard" and self.sliding != "pointwise"

    @property
    def plans_steps(self) -> bool:
        return self.switching.law == "hard" and self.sliding == "switched"

    def response_rate(self, state, diagnostics, slopes):
        d = diagnostics
        surfaces = None if slopes is None else _surfaces(d, slopes)
        return self.rho_dot(state, d["V_dot"], d["z_norm"], surfaces)

    def plan_step(self, state, diagnostics, slopes, dt, offsets):
        d, f = diagnostics, _surfaces(diagnostics, slopes)
        k = self.k_rho
        # The V face alone: rho grows at k_rho until V_dot reaches -eps1, then slides
        # on it at the rate that holds it there (none if the flow leaves it);
        # from below, rho waits for the flow to reach the face.
        residual = d["V_dot"] + self.eps1
        falls = f.vdot_slope < 0
        slide = jnp.where(
            falls, f.vdot_rate / jnp.where(falls, -f.vdot_slope, 1.0), jnp.where(f.vdot_rate >= 0, k, 0.0)
        )
        slide = jnp.clip(slide, 0.0, k)
        closing = f.vdot_rate + f.vdot_slope * k
        reach = jnp.where(closing < 0, residual / jnp.where(closing < 0, -closing, 1.0), _NEVER)
        enter = jnp.where(f.vdot_rate > 0, -residual / jnp.where(f.vdot_rate > 0, f.vdot_rate, 1.0), _NEVER)

        def grown(time):  # rho's growth after ``time`` of growing (outside the layer)
            above = k * jnp.minimum(time, reach) + slide * jnp.maximum(time - reach, 0.0)
            return jnp.where(residual >= 0, above, slide * jnp.maximum(time - enter, 0.0))

        # The z face, as ||z||^2 - eps^2 (smooth where z = 0, unlike ||z||): its second
        # derivative grows by 2 ||z|| z_rate_slope per unit rate of rho while rho grows
        # outside the layer, at its mean rate over the time outside that growth at k_rho
        # would give (k_rho if the layer is re-entered before the V face is reached).
        z_norm, z_rate = d["z_norm"], f.z_rate
        gap, gap_rate = (z_norm - self.eps) * (z_norm + self.eps), 2 * z_norm * z_rate
        inner = 2 * (z_rate * z_rate + z_norm * f.z_rate_rate)
        per_rate = 2 * z_norm * f.z_rate_slope
        pushed = inner + per_rate * k  # outside, growing at k_rho
        pushed_out = _Excursions.of(gap, gap_rate, inner, pushed)
        out = pushed_out.time_above(dt)
        mean = jnp.where(out > 0, grown(out) / jnp.where(out > 0, out, 1.0), k)
        outer = inner + per_rate * mean
        # At the stages, the step's end, and the midpoints of four quarters (for the
        # integrals: a kink costs O((dt / 4)^2)), in one vector of times.
        mid = (jnp.arange(4, dtype=offsets.dtype) + 0.5) * dt / 4
        times = jnp.concatenate([offsets, jnp.full(1, dt, offsets.dtype), mid])
        delta = grown(_Excursions.of(gap, gap_rate, inner, outer).time_above(times))
        if self.decrease:  # the decay, at its rate at the step's start
            decay = self._decay_coefficient(d["V_dot"], d["z_norm"])
            delta = delta + (state - self.rho_min) * jnp.expm1(-decay * times)
        n = offsets.shape[0]
        stages, end, quarters = state + delta[:n], state + delta[n], delta[n + 1 :]
        integral, moment = jnp.sum(quarters) * dt / 4, jnp.sum((dt - mid) * quarters) * dt / 4
        layer_rate = -d["rho"] * f.z_rate_slope / jnp.maximum(z_norm, self.eps)
        planned = ~pushed_out.bounces_within(self.bounce_steps * dt) & (layer_rate * dt <= self.stiff_limit)
        return StepPlan(stages, end, integral, moment, planned)

    def rho_dot(self, rho_state, V_dot, z_norm, surfaces: Surfaces | None = None) -> Float[Array, ""]:
        """The adaptive law's rate; ``surfaces`` given: the equivalent-control treatment
        of the hard law's faces, else the pointwise law (and a sampled controller's)."""
        return self._growth(V_dot, z_norm, surfaces) - self._decay(rho_state, V_dot, z_norm)

    def _decay(self, rho_state, V_dot, z_norm):
        if not self.decrease:
            return 0.0
        return self._decay_coefficient(V_dot, z_norm) * (rho_state - self.rho_min)

    def _decay_coefficient(self, V_dot, z_norm):
        s = self.switching
        inside = s.indicator(self.gamma * self.eps - z_norm, self.eps)
        falling = s.indicator(-V_dot - self.eps1, s.vdot_scale)
        return self.sigma + self.k_dec * inside * falling

    def _growth(self, V_dot, z_norm, surfaces):
        s = self.switching
        outside = s.indicator(z_norm - self.eps, self.eps)
        below = s.indicator(V_dot + self.eps1, s.vdot_scale)
        if surfaces is None:  # the pointwise law (and a sampled-data controller's)
            return self.k_rho * below * outside
        tau = self.relaxation
        if tau is None:
            raise ValueError("ARFBL.relaxation: not set; simulate sets it to half the integrator's step, or give it")

        def rate_to(residual, rate, slope, fallback):
            descends = slope < 0
            safe = jnp.where(descends, slope, -1.0)
            return jnp.where(descends, -(rate + residual / tau) / safe, self.k_rho * fallback)

        rate_v = rate_to(V_dot + self.eps1, surfaces.vdot_rate, surfaces.vdot_slope, below)
        rate_v = jnp.where(below > 0, rate_v, 0.0)
        reach = surfaces.z_rate + (z_norm - self.eps) / (4 * tau)
        reach_rate = surfaces.z_rate_rate + surfaces.z_rate / (4 * tau)
        rate_z = jnp.where(outside > 0, rate_to(reach, reach_rate, surfaces.z_rate_slope, outside), 0.0)
        return jnp.clip(jnp.minimum(rate_v, rate_z), 0.0, self.k_rho)


def _surfaces(d, slopes: Slopes) -> Surfaces:
    f, r = slopes.flow, slopes.state
    return Surfaces(r["V_dot"], d["_z_rate"], r["_z_rate"], f["V_dot"], f["_z_rate"])


# The package's controllers, registered as a user's are (arfbl_jax.register_controller).
_INF = math.inf
_EPS = Param(0.5, 0.0, _INF, "boundary-layer width of w (eq. 12)", low_open=True, box=(1e-3, 10.0))
_SWITCHED = ("switching",)

register_controller(
    "fbl",
    lambda model, gains, p: FBL(model, gains),
    doc="plain feedback linearisation with the model (eq. 7)",
)
register_controller(
    "rfbl",
    lambda model, gains, p, switching, bounds: RFBL(
        model, gains, bounds, eps=p["eps"], margin=p["margin"], switching=switching
    ),
    {"eps": _EPS},
    options={
        "margin": Option(1e-3, "RFBL: rho of eq. 11 times (1 + margin)", low=0.0),
        "velocity_factor": Option(1.5, "RFBL: Phi's box |qdot_i| <= this x max_t |qdot^d_i|", low=0.0, low_open=True),
    },
    needs=(*_SWITCHED, "bounds"),
    doc="robust feedback linearisation from a-priori bounds (eqs. 11, 12, 14)",
)
register_controller(
    "smc",
    lambda model, gains, p, switching: SlidingMode(model, gains, k=p["k_smc"], eps=p["eps"], switching=switching),
    {
        "k_smc": Param(50.0, 0.0, _INF, "sliding mode: its fixed gain, the rho of eq. 12 [rad/s^2]", low_open=True),
        "eps": _EPS,
    },
    needs=_SWITCHED,
    doc="sliding mode with a boundary layer and a fixed gain",
)
register_controller(
    "gprfbl",
    lambda model, gains, p, switching: GPRFBL(model, gains, beta=p["beta"], eps=p["eps"], switching=switching),
    {
        "beta": Param(
            2.0, 0.0, _INF, "the GP-variance term's multiplier: rho = beta ||M_hat^-1||_F ||sigma||", low_open=True
        ),
        "eps": _EPS,
    },
    needs=_SWITCHED,
    model="gp",
    doc="robust feedback linearisation sized by a GP's posterior standard deviation",
)


def _arfbl(model, gains, p, switching, sliding, relaxation, rho0):
    law = p["decrease"]
    return ARFBL(
        model,
        gains,
        k_rho=p["k_rho"],
        eps=p["eps"],
        eps1=p["eps1"],
        switching=switching,
        sliding=sliding,
        relaxation=relaxation,
        decrease=law != "none",
        # A strong-typed 0 for the unused rate: a weak-typed one would compile anew.
        sigma=p["sigma"] if law == "leakage" else jnp.zeros(()),
        k_dec=p["k_dec"] if law == "layer" else jnp.zeros(()),
        gamma=p["gamma"],
        rho_min=p["rho_min"],
        rho0=rho0,
        bounce_steps=p["bounce_steps"],
        stiff_limit=p["stiff_limit"],
        beta=None if known_zero(p["beta"]) else p["beta"],
    )


register_controller(
    "arfbl",
    _arfbl,
    {
        "k_rho": Param(
            1000.0, 0.0, _INF, "ARFBL: growth rate of rho (eqs. 15, 18) [rad/s^3]", low_open=True, box=(1.0, 1e6)
        ),
        "eps": _EPS,
        "eps1": Param(0.0, 0.0, _INF, "ARFBL: eq. 18's margin on V_dot (0 is eq. 15)", box=(1e-4, 10.0)),
        "sigma": Param(0.0, 0.0, _INF, "ARFBL, `leakage`: rho's leakage rate [1/s]", box=(1e-3, 1e3)),
        "k_dec": Param(
            0.0, 0.0, _INF, "ARFBL, `layer`: rho's decay rate inside the inner layer [1/s]", box=(1e-3, 1e3)
        ),
        "beta": Param(
            0.0,
            0.0,
            _INF,
            "ARFBL: the GP-variance term added to the adapted rho (0: none; a GP model)",
            static_zero=True,
            needs_gp=True,
        ),
    },
    options={
        "decrease": Option(
            "none",
            "ARFBL: how rho may fall (docs/theory.md): `none` (the paper's), `leakage` (-sigma (rho - rho_min), "
            "always), `layer` (-k_dec (rho - rho_min) while ||z|| < gamma eps and V_dot < -eps1)",
            choices=("none", "leakage", "layer"),
        ),
        "gamma": Option(
            0.5, "ARFBL, `layer`: the inner layer ||z|| < gamma eps (hysteresis)", low=0.0, high=1.0, low_open=True
        ),
        "rho_min": Option(0.0, "ARFBL, `leakage` and `layer`: the value rho decays toward", low=0.0),
        "bounce_steps": Option(
            _BOUNCE_STEPS,
            "ARFBL, `switched`: bounces on ||z|| = eps in cycles shorter than this many steps follow the "
            "equivalent treatment's rate (their average) instead of the plan",
            low=0.0,
        ),
        "stiff_limit": Option(
            _STIFF_LIMIT,
            "ARFBL, `switched`: steps longer than this many time constants of the boundary layer's "
            "feedback (rho g / max(||z||, eps)) follow the equivalent treatment's rate instead of the plan",
            low=0.0,
        ),
    },
    needs=(*_SWITCHED, "sliding", "relaxation", "rho0"),
    doc="adaptive robust feedback linearisation (eqs. 14, 12 with eq. 15 or 18)",
)
