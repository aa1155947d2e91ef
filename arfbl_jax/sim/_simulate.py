"""The closed loop (plant + controller + reference) and its simulation with diffrax."""

import enum
import math
from typing import Literal

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, PRNGKeyArray, PyTree

from ..controllers._controllers import AbstractController, Response, Signals, Slopes, StepPlan
from ..core._misc import dot, materialised, sum_terms
from ..core._programs import persistent_jit
from ..core._references import AbstractReference
from ..plants._dynamics import AbstractModel
from ..plants._payload import TimedPayload
from ._loop import Loop

# The GP's torque is a sum of representer weights whose magnitudes add up to 1e6-1e7
# times the torque itself (experiment 2's fit): float32's 6e-8 leaves errors of newton
# metres.
GP_IN_FLOAT32 = (
    "a GP model's posterior mean cancels weights 1e6-1e7 times the torque, which float32 cannot "
    "resolve (torque errors up to 2 N m on experiment 2's GP); use float64"
)


class Status(enum.IntEnum):
    """Outcome of one simulated trajectory (``Solution.status``; 0 is good)."""

    SUCCESS = 0
    NONFINITE = 1
    SOLVER_FAILURE = 2
    DIVERGED = 3
    INFEASIBLE = 4

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    Status.SUCCESS: "ok",
    Status.NONFINITE: "the state became non-finite",
    Status.SOLVER_FAILURE: "the adaptive solver failed (e.g. it hit max_steps)",
    Status.DIVERGED: "diverged: max ||e|| exceeded the divergence threshold",
    Status.INFEASIBLE: "RFBL is infeasible: alpha >= 1, eq. 11 gives no valid rho",
}


class RK4(diffrax.AbstractERK):
    """The classical 4th-order Runge--Kutta method, for constant steps only (it has
    no embedded error estimate)."""

    tableau = diffrax.ButcherTableau(
        c=np.array([0.5, 0.5, 1.0]),
        b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
        b_error=np.zeros(4),
        a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
    )
    interpolation_cls = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        return 4


class Observation(eqx.Module):
    """What is recorded of the closed loop at one instant (or, stacked, over time): the
    state, the reference, the errors, the applied torque and the controller's named
    :meth:`~arfbl_jax.AbstractController.diagnostics`, also read as attributes
    (``obs.rho``, ``obs.z_norm``, ``obs.V_dot`` for the paper's controllers)."""

    q: Float[Array, "*time joint"]
    q_des: Float[Array, "*time joint"]
    e: Float[Array, "*time joint"]
    edot: Float[Array, "*time joint"]
    tau: Float[Array, "*time joint"]
    diagnostics: dict[str, Float[Array, "*time"]]

    def __getattr__(self, name):
        diagnostics = self.__dict__.get("diagnostics") or {}
        if name in diagnostics:
            return diagnostics[name]
        raise AttributeError(f"{type(self).__name__} has no field or diagnostic {name!r}")


# (q, qdot, the controller's state: rho for ARFBL, theta_hat for SlotineLi, any pytree)
State = tuple[Array, Array, PyTree]


@jax.custom_jvp
def _tracking_errors(q_des, qdot_des, qdd_des, q, qdot):
    """``(e, edot, qdd_des)``."""
    return q_des - q, qdot_des - qdot, qdd_des


@_tracking_errors.defjvp
def _tracking_errors_jvp(primals, tangents):
    # The plain derivative, its values materialised (see _dynamics._materialised):
    # without that XLA recomputes the reference's sines and cosines inside the tangent
    # fusions that use them.
    q_des, qdot_des, qdd_des, q, qdot = primals
    dq_des, dqdot_des, dqdd_des, dq, dqdot = tangents
    return tuple(materialised(q_des - q, qdot_des - qdot, qdd_des)), (dq_des - dq, dqdot_des - dqdot, dqdd_des)


def _signals(t, q, qdot, reference, phase=None) -> Signals:
    """What the controller sees at ``(t, q, qdot)``."""
    q_des, qdot_des, qdd_des = reference(t, phase)
    e, edot, qdd_des = _tracking_errors(q_des, qdot_des, qdd_des, q, qdot)
    return Signals(t, q, qdot, q_des, qdot_des, qdd_des, e, edot)


# Jitted: the loop's stages, the last sample and the observation's structure call it
# with the same shapes and share one trace of it (and of its batching under vmap): a
# chain's program traces in a third of the time, to the same numbers.
@eqx.filter_jit
def _evaluate(t, q, qdot, state, plant, controller, reference, loop, phase=None):
    """The plant's acceleration, what is observed at ``(t, q, qdot, state)``, the
    controller's diagnostics (the internal ones too) and the state's rate if the torque
    gave it (else None)."""
    s = _signals(t, q, qdot, reference, phase)
    tau, rate = controller.torque(state, s)
    tau = loop.saturate(tau)
    qdd = plant.at(t).forward_dynamics(q, qdot, tau)
    diagnostics = controller.diagnostics(state, s, tau, Response(qdd=qdd))
    return qdd, _observation(q, s, tau, diagnostics), diagnostics, rate


def _observation(q, s: Signals, tau, diagnostics) -> "Observation":
    recorded = {k: v for k, v in diagnostics.items() if not k.startswith("_")}
    return Observation(q, s.q_des, s.e, s.edot, tau, recorded)


def closed_loop(
    t,
    y: State,
    plant: AbstractModel,
    controller: AbstractController,
    reference: AbstractReference,
    loop: Loop | None = None,
    phase: PyTree | None = None,
) -> tuple[State, Observation]:
    """Vector field of the closed loop, and what is observed at ``(t, y)``;
    ``phase`` is ``reference.phase(t)`` if the caller has it.

    A controller whose :meth:`~arfbl_jax.AbstractController.torque` gives no state rate
    gets it from :meth:`~arfbl_jax.AbstractController.response_rate`, with the
    :class:`~arfbl_jax.Slopes` of its diagnostics if it
    :attr:`~arfbl_jax.AbstractController.uses_slopes` (one forward-mode pass through the
    few quantities that depend on the state).  A controller that leaves something to
    the integrator's step (ARFBL's ``relaxation``) is given as
    ``controller.for_step(dt)``, as :func:`simulate` does.
    """
    q, qdot, state = y
    t = jnp.asarray(t, dtype=float)
    args = (plant, controller, reference, Loop() if loop is None else loop, phase)
    if not controller.uses_slopes:
        qdd, obs, diagnostics, rate = _evaluate(t, q, qdot, state, *args)
        if rate is None:
            rate = controller.response_rate(state, diagnostics, None)
        return (qdot, qdd, rate), obs
    field = lambda t, q, qdot, x: _evaluate(t, q, qdot, x, *args)[:3]
    qdd, obs, diagnostics, slopes, _, _ = _linearised(field, t, q, qdot, state)
    return (qdot, qdd, controller.response_rate(state, diagnostics, slopes)), obs


def _linearised(field, t, q, qdot, state):
    """``field(t, q, qdot, state) = (qdd, obs, diagnostics)`` at the point, the
    :class:`~arfbl_jax.Slopes` of its diagnostics, its tangent along ``state = 1`` and
    the map ``v -> tangent along v``.

    The flow direction linearised once; the state direction by its own JVP, which sees
    symbolic zeros for t, q and qdot, so it costs a linear solve, not a second pass
    through the dynamics' tangents (its primal is XLA's to share); one linearisation
    in all four arguments, applied twice, is slower (docs/benchmarks.md)."""
    (qdd, obs, diagnostics), flow = jax.linearize(lambda *x: field(*x, state), t, q, qdot)
    _, _, f_diagnostics = flow(jnp.ones_like(t), qdot, qdd)
    along = lambda v: jax.jvp(lambda x: field(t, q, qdot, x), (state,), (v,))[1]
    along_ones = along(jax.tree.map(jnp.ones_like, state))
    return qdd, obs, diagnostics, Slopes(f_diagnostics, along_ones[2]), along_ones, along


def _metric(doc: str, unit: str, per_joint: bool = False):
    return eqx.field(metadata={"doc": doc, "unit": unit, "per_joint": per_joint})


class Metrics(eqx.Module):
    """Per-trajectory metrics on the sample grid (1 ms).  ``T/2`` and ``0.75 T`` are
    the first samples at or after those times; both ends of a window are included.
    The fields' metadata (``doc``, ``unit``) drive what is written and reported.
    Those of rho and ``||z||`` read the controller's diagnostics ``"rho"`` and
    ``"z_norm"``: NaN for a controller that records neither."""

    ss_rms: Float[Array, ""] = _metric("sqrt(mean ||e||^2) over t >= T/2 (steady-state RMS error)", "rad")
    max_e: Float[Array, ""] = _metric("max ||e|| over the run", "rad")
    ss_rms_joint: Float[Array, " joint"] = _metric("sqrt(mean e_i^2) over t >= T/2, per joint", "rad", True)
    peak_tau: Float[Array, " joint"] = _metric("max |tau_i| per joint", "N m", True)
    tv_per_s: Float[Array, ""] = _metric(
        "total variation of tau per second: sum_k sum_i |tau_i(t_k+1) - tau_i(t_k)| / T", "N m/s"
    )
    final_rho: Float[Array, ""] = _metric("rho(T)", "rad/s^2")
    mean_rho_ss: Float[Array, ""] = _metric("mean rho over t >= T/2", "rad/s^2")
    max_z_ss: Float[Array, ""] = _metric("max ||z|| over t >= T/2", "1")
    mean_e2: Float[Array, ""] = _metric("mean ||e||^2 over all samples (tracking cost)", "rad^2")
    mean_tau2: Float[Array, ""] = _metric("mean ||tau||^2 over all samples (control effort)", "N^2 m^2")
    rho_q3: Float[Array, ""] = _metric("rho at t = 0.75 T", "rad/s^2")
    max_z_q4: Float[Array, ""] = _metric("max ||z|| over t >= 0.75 T", "1")


def _diagnostic(obs: Observation, name: str):
    # The metrics of rho and ||z|| of a controller that records none are NaN.
    return obs.diagnostics.get(name, jnp.full(obs.tau.shape[:-1], jnp.nan, obs.tau.dtype))


class _Accumulator(eqx.Module):
    """Running sums and maxima from which :class:`Metrics` are finished."""

    sum_e2_ss: Array
    sum_e2_ss_joint: Array
    max_e2: Array
    peak_tau: Array
    tv: Array
    prev_tau: Array
    sum_rho_ss: Array
    max_z_ss: Array
    sum_e2: Array
    sum_tau2: Array
    rho_q3: Array
    max_z_q4: Array

    @classmethod
    def start(cls, tau0) -> "_Accumulator":
        zero = jnp.zeros_like(tau0[0])
        scalars = ("sum_e2_ss", "max_e2", "tv", "sum_rho_ss", "max_z_ss", "sum_e2", "sum_tau2", "rho_q3", "max_z_q4")
        per_joint = dict(sum_e2_ss_joint=jnp.zeros_like(tau0), peak_tau=jnp.zeros_like(tau0))
        return cls(prev_tau=tau0, **per_joint, **dict.fromkeys(scalars, zero))

    def update(self, obs: Observation, k, marks) -> "_Accumulator":
        """Take in sample ``k``; ``marks`` = the first samples with t >= T/2, 0.75 T."""
        e2, tau, ss, q4 = dot(obs.e, obs.e), obs.tau, k >= marks[0], k >= marks[1]
        rho, z_norm = (_diagnostic(obs, name) for name in ("rho", "z_norm"))
        return _Accumulator(
            sum_e2_ss=self.sum_e2_ss + jnp.where(ss, e2, 0.0),
            sum_e2_ss_joint=self.sum_e2_ss_joint + jnp.where(ss, obs.e * obs.e, 0.0),
            max_e2=jnp.maximum(self.max_e2, e2),
            peak_tau=jnp.maximum(self.peak_tau, jnp.abs(tau)),
            tv=self.tv + jnp.where(k > 0, sum_terms(jnp.abs(tau - self.prev_tau)), 0.0),
            prev_tau=tau,
            sum_rho_ss=self.sum_rho_ss + jnp.where(ss, rho, 0.0),
            max_z_ss=jnp.maximum(self.max_z_ss, jnp.where(ss, z_norm, 0.0)),
            sum_e2=self.sum_e2 + e2,
            sum_tau2=self.sum_tau2 + dot(tau, tau),
            rho_q3=jnp.where(k == marks[1], rho, self.rho_q3),
            max_z_q4=jnp.maximum(self.max_z_q4, jnp.where(q4, z_norm, 0.0)),
        )

    def finish(self, n_ss, n_all, t1, final_rho) -> Metrics:
        return Metrics(
            ss_rms=jnp.sqrt(self.sum_e2_ss / n_ss),
            ss_rms_joint=jnp.sqrt(self.sum_e2_ss_joint / n_ss),
            max_e=jnp.sqrt(self.max_e2),
            peak_tau=self.peak_tau,
            tv_per_s=self.tv / t1,
            final_rho=final_rho,
            mean_rho_ss=self.sum_rho_ss / n_ss,
            max_z_ss=self.max_z_ss,
            mean_e2=self.sum_e2 / n_all,
            mean_tau2=self.sum_tau2 / n_all,
            rho_q3=self.rho_q3,
            max_z_q4=self.max_z_q4,
        )


class Solution(eqx.Module):
    """A simulated run: time series on the save grid, metrics on the sample grid, and
    its :class:`Status` as an integer array (0 is good)."""

    ts: Float[Array, " time"]
    obs: Observation
    metrics: Metrics
    status: Int[Array, ""]


class Integrator(eqx.Module):
    """How the closed loop is integrated.

    Fixed step (default): the explicit Runge--Kutta tableau of ``solver`` (a diffrax
    ``AbstractERK``; default classical RK4) with step ``dt``.  Adaptive: ``adaptive=True`` uses ``solver`` (default
    ``Tsit5``) under a PID controller with ``rtol``/``atol``.  Metrics are taken on
    the grid ``sample_dt`` (1 ms); the time series on ``save_dt``.
    The hard switching law stalls adaptive solvers (it is a sliding mode): use a fixed
    step or the smoothed law with them.

    ``precision="float32"`` runs the whole closed loop (plant, controller, reference,
    metrics) in single precision for throughput; the :class:`Solution` still comes
    back in float64 (its values carry float32's accuracy).  Claims are decided in
    float64; docs/usage.md says where float32 agrees with it.

    ``gradient_window`` [s] (a multiple of ``save_dt``): derivatives through the state
    are cut every so often, truncated backpropagation through time.  A derivative then
    sees each parameter's effect within the window it acts in, not on later windows:
    biased, but of bounded variance on long horizons of a chattering loop.  The values
    are unchanged.
    """

    dt: float = eqx.field(default=1e-3, static=True)
    sample_dt: float = eqx.field(default=1e-3, static=True)
    save_dt: float = eqx.field(default=1e-2, static=True)
    adaptive: bool = eqx.field(default=False, static=True)
    solver: diffrax.AbstractSolver | None = eqx.field(default=None, static=True)
    rtol: float = eqx.field(default=1e-8, static=True)
    atol: float = eqx.field(default=1e-10, static=True)
    max_steps: int = eqx.field(default=1_000_000, static=True)
    precision: Literal["float64", "float32"] = eqx.field(default="float64", static=True)
    gradient_window: float | None = eqx.field(default=None, static=True)

    def __check_init__(self):
        if self.precision not in ("float64", "float32"):
            raise ValueError(f"precision must be 'float64' or 'float32', got {self.precision!r}")
        for name in ("dt", "sample_dt", "save_dt", "rtol", "atol"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        _ratio("sample_dt", self.sample_dt, "dt", self.dt)
        _ratio("save_dt", self.save_dt, "sample_dt", self.sample_dt)
        if self.gradient_window is not None:
            if self.adaptive:
                raise ValueError("gradient_window: needs a fixed step, not adaptive=True")
            _ratio("gradient_window", self.gradient_window, "save_dt", self.save_dt)
        if not self.adaptive and not isinstance(self.solver, diffrax.AbstractERK | None):
            raise ValueError(
                f"solver: a fixed step needs an explicit Runge-Kutta solver "
                f"(diffrax.AbstractERK), got {type(self.solver).__name__}"
            )


def _ratio(name_a, a, name_b, b) -> int:
    r = a / b
    if abs(r - round(r)) > 1e-9 * r or round(r) < 1:
        raise ValueError(f"{name_a} = {a} must be a whole multiple of {name_b} = {b}")
    return round(r)


def simulate(
    plant: AbstractModel | TimedPayload,
    controller: AbstractController,
    reference: AbstractReference,
    *,
    e0: Float[Array, "*joint"] | float = 0.0,
    t1: float = 10.0,
    integrator: Integrator | None = None,
    state0: PyTree | None = None,
    divergence_threshold: float | Float[Array, ""] = math.inf,
    loop: Loop | None = None,
    key: PRNGKeyArray | None = None,
    throw: bool = True,
) -> Solution:
    """Simulate the closed loop from ``q(0) = q^d(0) + e0``, ``qdot(0) = qdot^d(0)`` and
    the controller's state ``state0`` (default: its
    :meth:`~arfbl_jax.AbstractController.init_state`; ARFBL's is its ``rho0``,
    Slotine-Li's its model's parameters) over ``[0, t1]``.

    ``loop`` says how the controller meets the plant (:class:`arfbl_jax.Loop`: by
    default continuously); a sampled-data loop draws its measurement noise from
    ``key`` (default ``jax.random.key(0)``).  With a sampled-data loop the
    observations are the true state, the applied torque and the controller's own
    ``rho``, ``||z||`` and ``V_dot`` estimate at each sample.

    Pure and jittable; ``jax.vmap`` over plants, controllers, references or ``e0``
    batches it.  ``t1``, ``integrator`` and ``loop``'s periods fix array shapes and
    are static.  Called outside ``jax.jit``, ``vmap`` or ``grad``, it runs as one
    compiled program, compiled once per structure: a second call with new values
    (gains, a reference, ``e0`` as an array) does not compile again.

    **Returns** a :class:`Solution` whose ``status`` is a :class:`Status`: non-finite
    state, solver failure, ``max ||e|| > divergence_threshold`` (diverged; traced, so
    it may vary across a batch), or an infeasible controller (RFBL with ``alpha >= 1``).

    **Raises** with the status's message if ``throw`` (the default) and the status is
    not ``SUCCESS``; batches that must go on (sweeps, tuning) pass ``throw=False``
    and read the status.
    """
    # Defaults made here, not at import: a default argument's arrays would start JAX's
    # backend when the package is imported, before the command line can configure it.
    integrator = Integrator() if integrator is None else integrator
    loop = Loop() if loop is None else loop
    controller = controller.for_step(integrator.dt)
    # Outside a trace, one compiled program: run eagerly, every operation around the
    # loops would compile on its own and the loops' bodies be traced again at each call.
    # Inside a trace (jit, vmap, grad) the caller's program holds the loop as it is.
    traced = (plant, controller, reference, e0, state0, divergence_threshold, loop, key)
    eager = not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(traced))
    if eager:  # numbers as (weakly typed) arrays: a new e0 or threshold runs the same program
        e0, divergence_threshold = jnp.asarray(e0), jnp.asarray(divergence_threshold)
    args = (plant, controller, reference, e0, state0, divergence_threshold, loop)

    def run(*a):
        # JAX keys its batchings of a jitted function on the abstract mesh in effect: the
        # empty mesh inside the loops (recorded in their equations), none outside.  Entered
        # explicitly, vmap batches the closed loop's evaluation once, not again for the
        # last sample.
        with jax.sharding.use_abstract_mesh(jax.sharding.get_abstract_mesh()):
            return (_jitted_simulate if eager else _simulate)(*a, key, t1, integrator, throw)

    if integrator.precision == "float64":
        return run(*args)
    models = jax.tree.leaves(args, is_leaf=lambda x: isinstance(x, AbstractModel))
    if not all(getattr(x, "float32_safe", True) for x in models):
        raise ValueError(f"precision float32: {GP_IN_FLOAT32}")
    # Inputs cast to float32, and every constant made while tracing is float32 too.
    to32 = lambda x: jnp.asarray(x, jnp.float32) if eqx.is_inexact_array(x) else x
    with jax.enable_x64(False):
        sol = run(*jax.tree.map(to32, args))
    return jax.tree.map(lambda x: x.astype(float if jnp.issubdtype(x.dtype, jnp.floating) else int), sol)


BATCHABLE = ("plant", "controller", "reference", "e0", "key")


def simulate_batch(
    plant: AbstractModel | TimedPayload,
    controller: AbstractController,
    reference: AbstractReference,
    *,
    batched: tuple[str, ...] = ("reference",),
    throw: bool = False,
    **options,
) -> Solution:
    """:func:`simulate` over a batch, as one compiled program that is kept: a later
    call with arguments of the same structure (the same classes, static fields and
    array shapes; new gains, references, perturbations, ``e0``) runs it again without
    tracing or compiling anything.  With the compilation cache on
    (:func:`arfbl_jax.enable_compilation_cache`), a later process does not trace or
    compile it either, unless it holds a class of your own.

    ``batched`` names the arguments that carry a leading batch axis, any of
    ``"plant"``, ``"controller"``, ``"reference"``, ``"e0"`` and ``"key"`` (a batch
    of each made with ``jax.vmap``, for example ``jax.vmap(lambda k:
    aj.SinusoidReference.random(k, n_joints=2))(keys)``); the others are shared.
    ``options`` are :func:`simulate`'s keywords (``e0``, ``t1``, ``integrator``,
    ``loop``, ``key``, ...).

    **Returns** a :class:`Solution` with the batch axis first; a trajectory's
    ``status`` says whether it succeeded.  With ``throw`` (not the default: a batch
    goes on past a failed trajectory) it raises if any failed.
    """
    unknown = sorted(set(batched) - set(BATCHABLE))
    if unknown or not batched:
        raise ValueError(f"batched: names among {list(BATCHABLE)}, at least one; got {list(batched)}")
    values = (plant, controller, reference, jnp.asarray(options.pop("e0", 0.0), dtype=float), options.pop("key", None))
    axes = tuple(0 if name in batched else None for name in BATCHABLE)
    return _batch(values, options, axes=axes, throw=throw)


@persistent_jit
def _batch(values, options, *, axes, throw):
    one = lambda plant, controller, reference, e0, key: simulate(
        plant, controller, reference, e0=e0, key=key, throw=throw, **options
    )
    return jax.vmap(one, in_axes=axes)(*values)


def _simulate(plant, controller, reference, e0, state0, divergence_threshold, loop, key, t1, integrator, throw):
    n_samples = _ratio("t1", t1, "sample_dt", integrator.sample_dt)
    per_save = _ratio("save_dt", integrator.save_dt, "sample_dt", integrator.sample_dt)
    _ratio("t1", t1, "save_dt", integrator.save_dt)
    k_ss = math.ceil(n_samples / 2 - 1e-9)  # samples with t >= T/2
    n_ss = n_samples - k_ss + 1
    marks = (k_ss, math.ceil(0.75 * n_samples - 1e-9))

    q_des0, qdot_des0, _ = reference(jnp.asarray(0.0))
    state0 = controller.init_state(q_des0.shape[-1]) if state0 is None else state0
    y0 = (q_des0 + e0, qdot_des0, jax.tree.map(lambda x: jnp.asarray(x, dtype=float), state0))
    args = (plant, controller, reference, loop)

    def observe(t, y):
        # The observation alone: without the linearisation of the surfaces' terms.  With
        # the phase given, as the loop's stages give it: the loop's trace serves.
        t = jnp.asarray(t, dtype=float)
        return _evaluate(t, y[0], y[1], y[2], *args, reference.phase(t))[1]

    if loop.sampled:
        if integrator.adaptive:
            raise ValueError("a sampled-data loop (control_dt) integrates the plant with fixed steps: adaptive = False")
        key = jax.random.key(0) if key is None else key
        obs, acc, y1, status = _sampled(y0, args, key, n_samples, per_save, marks, integrator)
    elif integrator.adaptive:
        term = diffrax.ODETerm(lambda t, y, a: closed_loop(t, y, *a)[0])
        obs, acc, y1, status = _adaptive(term, observe, y0, args, n_samples, marks, integrator)
    else:
        obs, acc, y1, status = _fixed(observe, y0, args, n_samples, per_save, marks, integrator)
    ts = jnp.arange(n_samples // per_save + 1, dtype=float) * integrator.save_dt
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(y1)]))
    metrics = acc.finish(n_ss, n_samples + 1, t1, _diagnostic(obs, "rho")[-1])
    # A failed solver's state is often non-finite too: the failure is the better name.
    status = jnp.where((status == Status.SUCCESS) & ~finite, Status.NONFINITE, status)
    diverged = (status == Status.SUCCESS) & ~(metrics.max_e <= divergence_threshold)
    status = jnp.where(diverged, Status.DIVERGED, status)
    status = jnp.where(controller.feasible(), status, Status.INFEASIBLE)
    if throw:
        messages = [Status(k).message for k in range(len(Status))]
        status = eqx.branched_error_if(status, status != Status.SUCCESS, status, messages)
    return Solution(ts, obs, metrics, status)


_jitted_simulate = eqx.filter_jit(_simulate)


def _materialised_tree(tree):
    # A tree's leaves behind one barrier (core._misc.materialised): where its values
    # are read by many fusions, XLA's CPU fusion would recompute them in each.
    leaves, treedef = jax.tree.flatten(tree)
    return jax.tree.unflatten(treedef, materialised(*leaves)) if leaves else tree


def _erk_step(tableau, field, t, y, dt, extras=None, f0=None, memo=None):
    """One step of the explicit Runge--Kutta method of a diffrax ``ButcherTableau``.
    ``field(t, y, *extra)`` gives the rate and what is observed there, ``(k, aux)``;
    the step returns the new state and the ``aux`` of its first stage, at ``(t, y)``.
    Where each stage uses only the one before (classical RK4, Heun, Euler) the stages
    are a loop, so that ``field`` is traced once; other tableaus are unrolled.  Given
    ``f0 = field(t, y)`` the loop starts at the second stage, else at the first.
    ``extras``, if given, holds one more argument of ``field`` for each stage the loop
    evaluates (stacked on a leading axis).  Given ``memo``, a value handed from each
    stage to the next, ``field(t, y, *extra, memo)`` gives ``(k, aux, memo)`` and the
    step returns the last stage's ``memo`` too."""
    extra = lambda i: () if extras is None else (jax.tree.map(lambda x: x[i], extras),)
    with_memo = memo is not None
    call = field if with_memo else lambda *a: (*field(*a[:-1]), None)

    def combine(weights, ks):
        return jax.tree.map(lambda y0, *k: y0 + dt * sum(w * kk for w, kk in zip(weights, k) if w != 0), y, *ks)

    a = [row[-1] if all(x == 0 for x in row[:-1]) else None for row in tableau.a_lower]
    if None not in a:
        # In the state's precision (float32 mode runs no float64 operation).
        dtype = jnp.result_type(*jax.tree.leaves(y))
        first = f0 is None  # the first stage is the loop's too; it reads k = 0: y + 0 dt 0 is y
        c, a = (jnp.asarray(np.append(0.0, x) if first else x, dtype) for x in (tableau.c, a))
        b = jnp.asarray(tableau.b_sol if first else tableau.b_sol[1:], dtype)

        def stage(carry, i):
            k, total, m = carry
            # Materialised: a later stage's state, y + dt sum_j a_ij k_j (its coefficient
            # picked by the stage index), is read by about 30 fusions on the Panda.
            y_i = _materialised_tree(jax.tree.map(lambda y0, kk: y0 + a[i] * dt * kk, y, k))
            k, out, m = call(t + c[i] * dt, y_i, *extra(i), m)
            return (k, jax.tree.map(lambda s, kk: s + b[i] * kk, total, k), m), out

        if first:
            zeros = jax.tree.map(jnp.zeros_like, y)
            (_, total, memo), out = jax.lax.scan(stage, (zeros, zeros, memo), jnp.arange(len(b)))
            aux = jax.tree.map(lambda x: x[0], out)
        else:
            total = jax.tree.map(lambda k: tableau.b_sol[0] * k, f0[0])
            body = lambda i, carry: stage(carry, i)[0]
            _, total, memo = jax.lax.fori_loop(0, len(b), body, (f0[0], total, memo))
            aux = f0[1]
        y1 = jax.tree.map(lambda y0, s: y0 + dt * s, y, total)
    else:
        later = 0 if f0 is not None else 1  # the index in extras of the second stage
        (k0, aux, memo) = call(t, y, *extra(0), memo) if f0 is None else (*f0, memo)
        ks = [k0]
        for i, (c, a_row) in enumerate(zip(tableau.c, tableau.a_lower)):
            k, _, memo = call(t + c * dt, _materialised_tree(combine(a_row, ks)), *extra(i + later), memo)
            ks.append(k)
        y1 = combine(tableau.b_sol, ks)
    return (y1, aux, memo) if with_memo else (y1, aux)


def _planned_step(tableau, t, y, dt, args, phase, rotations):
    """One fixed step of a controller that plans its state over the step
    (:attr:`~arfbl_jax.AbstractController.plans_steps`): the closed loop linearised at
    the step's start gives the plan; the later stages evaluate the plant at the planned
    states; the velocity and position are then corrected, to first order in the
    state, for what the stages' quadrature misses of the planned state (its kinks).
    A controller that :attr:`~arfbl_jax.AbstractController.uses_slopes` may set its
    plan aside (:class:`~arfbl_jax.StepPlan`'s ``planned``): its stages are all
    linearised, as :func:`closed_loop`'s, and follow its response rate where the plan
    does not hold; the first stage makes the plan and hands it on."""
    plant, controller, reference, loop = args
    q, qdot, state = y
    t = jnp.asarray(t, dtype=float)
    dtype = jnp.result_type(*jax.tree.leaves(y))
    offsets = jnp.asarray(tableau.c, dtype) * dt
    field = lambda t, q, qdot, x, r: _evaluate(t, q, qdot, x, plant, controller, reference, loop, phase(r))[:3]
    zeros = jax.tree.map(jnp.zeros_like, state)
    pick = lambda plan, planned, free: jax.tree.map(lambda u, v: jnp.where(plan.planned, u, v), planned, free)
    r0 = jax.tree.map(lambda x: x[0], rotations)
    if controller.uses_slopes:

        def stage_field(t, y, extra, plan):
            r, i = extra  # i: the stage; at the first, ``plan`` holds nothing (planned False)
            x = pick(plan, jax.tree.map(lambda s: s[jnp.maximum(i - 1, 0)], plan.stages), y[2])
            qdd, obs, diagnostics, slopes, (qdd_ones, _, _), _ = _linearised(lambda *a: field(*a, r), t, y[0], y[1], x)
            # Materialised: the plan reads the linearisation's diagnostics in many fusions.
            made = lambda: controller.plan_step(state, *_materialised_tree((diagnostics, slopes)), dt, offsets)
            plan = jax.lax.cond(i == 0, made, lambda: plan)
            rate = pick(plan, zeros, controller.response_rate(x, diagnostics, slopes))
            return (y[1], qdd, rate), (obs, qdd_ones), plan

        n = len(tableau.c) + 1
        stacked = jax.tree.map(lambda x: jnp.zeros((n - 1, *x.shape), x.dtype), state)
        none = StepPlan(stacked, zeros, zeros, zeros, jnp.asarray(False))
        stages = (rotations, jnp.arange(n))
        (q1, qdot1, free), (obs, qdd_ones), plan = _erk_step(tableau, stage_field, t, y, dt, stages, memo=none)
        along = lambda v: jax.jvp(lambda x: field(t, q, qdot, x, r0), (state,), (v,))[1]
    else:  # the plan always holds: the later stages need no linearisation
        qdd, obs, diagnostics, slopes, (qdd_ones, _, _), along = _linearised(
            lambda *a: field(*a, r0), t, q, qdot, state
        )
        plan = controller.plan_step(state, diagnostics, slopes, dt, offsets)
        if plan.planned is not True:
            raise ValueError(f"{type(controller).__name__}: a plan set aside (planned) needs uses_slopes")

        def stage_field(t, y, extra):
            r, x = extra
            qdd, obs, _ = field(t, y[0], y[1], x, r)
            return (y[1], qdd, zeros), obs

        later = (jax.tree.map(lambda x: x[1:], rotations), plan.stages)
        (q1, qdot1, free), obs = _erk_step(tableau, stage_field, t, y, dt, later, f0=((qdot, qdd, zeros), obs))
    # What the stages' quadrature makes of the planned state's deviation: b^T D dt for
    # the velocity, (b^T A) D dt^2 for the position (D: the stages' deviations).
    b = np.asarray(tableau.b_sol)
    a = np.zeros((len(b), len(b)))
    for i, row in enumerate(tableau.a_lower):
        a[i + 1, : len(row)] = row
    weights = lambda w: jax.tree.map(
        lambda x0, x: jnp.tensordot(jnp.asarray(w[1:], dtype), x - x0, 1), state, plan.stages
    )
    missed = lambda exact, w, scale: pick(plan, jax.tree.map(lambda e, r: e - scale * r, exact, weights(w)), zeros)
    dv, dq = missed(plan.integral, b, dt), missed(plan.moment, b @ a, dt * dt)
    leaves = jax.tree.leaves(state)
    if len(leaves) == 1 and leaves[0].shape == ():  # one scalar (ARFBL's rho): the response scales
        dv, dq = (qdd_ones * jax.tree.leaves(x)[0] for x in (dv, dq))
    else:
        dv, dq = (along(x)[0] for x in (dv, dq))
    return (q1 + dq, qdot1 + dv, pick(plan, plan.end, free)), obs


def _zeros(shapes):
    return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)


def _fixed(observe, y0, args, n_samples, per_save, marks, integ):
    tableau = (integ.solver or RK4()).tableau
    substeps = _ratio("sample_dt", integ.sample_dt, "dt", integ.dt)
    reference = args[2]
    # The closed loop is compiled twice (once in the loop, once for the last sample),
    # not 10 times (RK stages, the first too, in a loop, fixed steps in a loop, one
    # sample per block body): it compiles and runs faster than unrolled stages
    # (docs/benchmarks.md).
    # A reference's phase (the sinusoid's sines and cosines, most of an evaluation's
    # cost) is computed once per save block and shifted from there (a rotation, a
    # complex product per stage, within 1e-15 of the sines over a block).
    offsets = jnp.asarray(np.append(np.append(0.0, tableau.c), 1.0) * integ.dt, jnp.result_type(float))
    rotations = reference.phase(offsets)
    stage_rotations, step_rotation = jax.tree.map(lambda x: x[:-1], rotations), jax.tree.map(lambda x: x[-1], rotations)
    # What is observed, as zeros: the loops' carries need its structure (traced, not run).
    no_obs = _zeros(jax.eval_shape(observe, 0.0, y0))

    def step(t, y, p):
        # Each stage rotates the step's phasor by its own offset, inside its own
        # evaluation: all stages' phasors formed at once would be two more fusions
        # over (B, stage, K, joint) per step, and slower.  The observation at (t, y)
        # is the first stage's: one evaluation serves both.
        if args[1].plans_steps:
            y, obs = _planned_step(tableau, t, y, integ.dt, args, lambda r: reference.shift(p, r), stage_rotations)
        else:
            stage_field = lambda t, y, r=None: closed_loop(t, y, *args, phase=reference.shift(p, r))
            y, obs = _erk_step(tableau, stage_field, t, y, integ.dt, stage_rotations)
        # Materialised together: two fusions, one for each of the sines and cosines,
        # would each read the step's phasor and rotation again.
        return y, _materialised_tree(reference.shift(p, step_rotation)), obs

    def sample(carry):
        k, y, p, acc = carry
        t = k.astype(float) * integ.sample_dt
        if substeps == 1:  # no loop of one step: its body would be compiled all the same
            y, p, obs = step(t, y, p)
        else:
            # A loop: compile time and memory do not grow with sample_dt / dt.
            def substep(j, c):
                y, p, first = c
                y, p, obs = step(t + j.astype(float) * integ.dt, y, p)
                return y, p, jax.tree.map(lambda o, f: jnp.where(j == 0, o, f), obs, first)

            y, p, obs = jax.lax.fori_loop(0, substeps, substep, (y, p, no_obs))
        return (k + 1, y, p, acc.update(obs, k, marks)), obs

    # Checkpointed: reverse-mode AD keeps one carry per save block and recomputes the
    # block (memory O(n_save), not O(n_steps)); no effect on the forward pass.
    @jax.checkpoint
    def block(carry, _):
        k, y, acc = carry
        y = _truncated(integ, k, y)
        carry = (k, y, reference.phase(k.astype(float) * integ.sample_dt), acc)

        def body(c, j):
            carry, first = c
            carry, obs = sample(carry)
            return (carry, jax.tree.map(lambda f, o: jnp.where(j == 0, o, f), first, obs)), None

        (carry, obs), _ = jax.lax.scan(body, (carry, no_obs), jnp.arange(per_save))
        k, y, _, acc = carry
        return (k, y, acc), obs

    # The first sample's total variation reads no previous torque: zeros serve.
    acc0 = _Accumulator.start(no_obs.tau)
    (k, y1, acc), saved = jax.lax.scan(block, (jnp.asarray(0), y0, acc0), length=n_samples // per_save)
    last = observe(k.astype(float) * integ.sample_dt, y1)
    acc = acc.update(last, k, marks)
    return _stack_last(saved, last), acc, y1, jnp.asarray(Status.SUCCESS)


class _Memory(eqx.Module):
    """What a sampled-data controller keeps between periods."""

    q_prev: Array  # the last measured q
    v_prev: Array  # the last velocity estimate
    held: Array  # torques computed but not yet applied (delay, oldest first)
    applied: Array  # the torque being applied
    diagnostics: dict  # this period's diagnostics (observed between periods; the next period's previous)


@eqx.filter_jit
def _plant_acceleration(plant, t, q, qdot, tau):
    # Jitted, as _evaluate is: the sampled loop's stages share one trace of the plant.
    return plant.at(t).forward_dynamics(q, qdot, tau)


def _sampled(y0, args, key, n_samples, per_save, marks, integ):
    """The sampled-data loop (:class:`arfbl_jax.Loop`): the controller once per period
    from measurements, its torque held while the plant takes fixed steps.

    The loop advances in ticks of ``min(control_dt, sample_dt)``.  A period longer than
    a sample spans several ticks: the reference and the true state are observed at
    every tick, but only a period's first tick measures and updates the controller."""
    plant, controller, reference, loop = args
    tableau = (integ.solver or RK4()).tableau
    cdt = loop.control_dt
    tick = min(cdt, integ.sample_dt)
    per_sample = _ratio("sample_dt", integ.sample_dt, "the tick", tick)
    per_period = _ratio("control_dt", cdt, "the tick", tick)
    substeps = _ratio("the tick", tick, "dt", integ.dt)

    def measure(k, y, mem):
        """Tick ``k``'s measured signals, torque, its rate and the diagnostics."""
        q, qdot, state = y
        period = k if per_period == 1 else k // per_period
        q_m, v_measured = loop.measure(jax.random.fold_in(key, period), q, qdot)
        v = loop.velocity_estimate(q_m, mem.q_prev, mem.v_prev, v_measured)
        s = _signals(k.astype(float) * tick, q_m, v, reference)
        tau, rate = controller.torque(state, s)
        tau = loop.saturate(tau)
        response = Response(previous=mem.diagnostics, first=k == 0, period=cdt)
        return s, v, tau, rate, controller.diagnostics(state, s, tau, response)

    def control(k, y, mem):
        """Tick ``k``: what is observed, the torque applied until the next tick, the next
        controller state and memory."""
        q, qdot, state = y
        first = True if per_period == 1 else k % per_period == 0
        s, v, tau, rate, diagnostics = measure(k, y, mem)
        q_m = s.q
        if rate is None:
            rate = controller.response_rate(state, diagnostics, None)
        state_next = jax.tree.map(lambda x, r: x + cdt * r, state, rate)
        held = jnp.concatenate([mem.held, tau[None]])
        new = _Memory(q_m, v, held[1:], held[0], diagnostics)
        if per_period > 1:
            new = jax.tree.map(lambda a, b: jnp.where(first, a, b), new, mem)
            state_next = jax.tree.map(lambda a, b: jnp.where(first, a, b), state_next, state)
        q_des, qdot_des = s.q_des, s.qdot_des
        # The true state's errors; the diagnostics (held between periods) are the controller's.
        obs = _observation(q, s._replace(e=q_des - q, edot=qdot_des - qdot), new.applied, new.diagnostics)
        return obs, new.applied, state_next, new

    def advance(k, y, mem):
        obs, tau, state_next, mem = control(k, y, mem)
        field = lambda t, x: ((x[1], _plant_acceleration(plant, t, x[0], x[1], tau)), None)
        t0 = k.astype(float) * tick

        def step(j, x):
            # The first stage outside the loop: the plant's few operations would not pay
            # for one more iteration.
            tj = t0 + j * integ.dt
            return _erk_step(tableau, field, tj, x, integ.dt, f0=field(tj, x))[0]

        # A loop even for a few steps: unrolled, the RR plant's 4 steps run slower.  The
        # first step in it too, so that the program holds one copy of the step.
        x = (y[0], y[1])
        if substeps == 1:
            x = step(0.0, x)
        else:
            x = jax.lax.fori_loop(0, substeps, lambda j, x: step(j.astype(float), x), x)
        return (x[0], x[1], state_next), mem, obs

    # The first tick of a sample and the first sample of a block stay outside their
    # loops: inside, a select at every iteration would keep their observations, and
    # the loop would run slower for what it saves in compile time.
    def sample(carry):
        i, k, y, mem, acc = carry
        y, mem, obs = advance(k, y, mem)
        if per_sample > 1:
            y, mem = jax.lax.fori_loop(1, per_sample, lambda j, c: advance(k + j, *c)[:2], (y, mem))
        return (i + 1, k + per_sample, y, mem, acc.update(obs, i, marks)), obs

    @jax.checkpoint
    def block(carry, _):
        i, k, y, mem, acc = carry
        carry = (i, k, *_truncated(integ, i, (y, mem)), acc)
        carry, obs = sample(carry)
        carry, _ = jax.lax.scan(lambda c, _: (sample(c)[0], None), carry, length=per_save - 1)
        return carry, obs

    # The filter starts in steady state on the initial velocity; a delayed torque
    # starts as the first one computed; the diagnostics start at 0.
    q0, qdot0, state0 = y0
    q_m0 = loop.measure(jax.random.fold_in(key, 0), q0, qdot0)[0]
    n = q0.shape[-1]
    memory = lambda diagnostics: _Memory(
        q_m0 - cdt * qdot0, qdot0, jnp.zeros((loop.delay, n)), jnp.zeros(n), diagnostics
    )
    shapes = jax.eval_shape(lambda: measure(jnp.asarray(0), y0, memory(None))[-1])
    mem0 = memory(_zeros(shapes))
    if loop.delay:
        tau0 = control(jnp.asarray(0), y0, mem0)[3].held[-1]
        mem0 = eqx.tree_at(lambda m: m.held, mem0, jnp.broadcast_to(tau0, (loop.delay, n)))
    acc0 = _Accumulator.start(jnp.zeros_like(q0))
    carry0 = (jnp.asarray(0), jnp.asarray(0), y0, mem0, acc0)
    (i, k, y1, mem, acc), saved = jax.lax.scan(block, carry0, length=n_samples // per_save)
    last = control(k, y1, mem)[0]
    acc = acc.update(last, i, marks)
    return _stack_last(saved, last), acc, y1, jnp.asarray(Status.SUCCESS)


def _truncated(integ, k, tree):
    """``tree`` with its derivatives cut if sample ``k`` starts a gradient window (never
    the first: nothing to cut); its values bit for bit."""
    if integ.gradient_window is None:
        return tree
    cut = (k > 0) & (k % _ratio("gradient_window", integ.gradient_window, "sample_dt", integ.sample_dt) == 0)
    cut_leaf = lambda x: jnp.where(cut, jax.lax.stop_gradient(x), x) if eqx.is_inexact_array(x) else x
    return jax.tree.map(cut_leaf, tree)


def _stack_last(saved, last):
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), saved, last)


def _adaptive(term, observe, y0, args, n_samples, marks, integ):
    ts = jnp.arange(n_samples + 1, dtype=float) * integ.sample_dt
    sol = diffrax.diffeqsolve(
        term,
        integ.solver or diffrax.Tsit5(),
        0.0,
        ts[-1],
        integ.dt,
        y0,
        args,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=integ.rtol, atol=integ.atol, dtmin=None),
        max_steps=integ.max_steps,
        throw=False,
    )
    obs = jax.vmap(observe)(ts, sol.ys)

    def accumulate(acc, k_obs):
        k, o = k_obs
        return acc.update(o, k, marks), None

    acc, _ = jax.lax.scan(accumulate, _Accumulator.start(obs.tau[0]), (jnp.arange(n_samples + 1), obs))
    per_save = _ratio("save_dt", integ.save_dt, "sample_dt", integ.sample_dt)
    saved = jax.tree.map(lambda x: x[::per_save], obs)
    y1 = jax.tree.map(lambda x: x[-1], sol.ys)
    status = jnp.where(sol.result == diffrax.RESULTS.successful, Status.SUCCESS, Status.SOLVER_FAILURE)
    return saved, acc, y1, status
