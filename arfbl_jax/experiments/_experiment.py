"""The typed experiment: one frozen object describes one run completely, and builds
everything :func:`arfbl_jax.simulate` needs from it.

Sweeps (:class:`arfbl_jax.SweepSpec`) and tuning (:class:`arfbl_jax.TuneSpec`) hold an
``Experiment`` as their base and vary its :class:`Params`; they build controllers with
the same :meth:`Experiment.make_controller` and run them with the same
:meth:`Experiment.simulate`.
"""

import dataclasses
import functools
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Literal

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from ..controllers._adaptive import SlotineLi  # noqa: F401  (registers slotine_li)
from ..controllers._bounds import BoundsGrid, RobustBounds, joint_box, robust_bounds
from ..controllers._controllers import AbstractController, Gains, Switching, rfbl_rho_limit
from ..controllers._registry import (
    EXPERIMENT_PARAMS,
    Option,
    Param,
    controller_entry,
    load_plugins,
    registered_controllers,
    spec_folder,
)
from ..controllers._residual import ResidualPolicy, WithResidual, load_policy
from ..core._misc import known_zero
from ..core._programs import persistent_jit
from ..core._references import AbstractReference, MinJerkReference, SampledReference, SinusoidReference
from ..plants import robots
from ..plants._dynamics import FACTOR_NAMES, AbstractModel, RRArm
from ..plants._gp import MIN_SAMPLES, GPData, GPFit, GPModel, fit_gp, identification_data
from ..plants._payload import TimedPayload
from ..sim._loop import Loop
from ..sim._simulate import GP_IN_FLOAT32, RK4, Integrator, Solution, simulate
from ._schema import (
    NONNEGATIVE,
    POSITIVE,
    SEED,
    ConfigError,
    Section,
    at_least,
    convert,
    from_dict,
    half_open,
    read_toml,
    setting,
    to_toml,
)

SOLVERS = {"rk4": RK4, "tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5, "dopri8": diffrax.Dopri8, "heun": diffrax.Heun}


def check_controller(key: str, name: str) -> None:
    """``ConfigError`` naming ``key`` unless ``name`` is a registered controller."""
    if name not in registered_controllers():
        raise ConfigError(f"{key}: unknown controller {name!r}; registered: {', '.join(registered_controllers())}")


@dataclass(frozen=True)
class RunSettings(Section):
    name = "run"
    plugins: tuple[str, ...] = setting(
        (),
        "modules that register controllers (arfbl_jax.register_controller), imported before the settings "
        "are checked: from the spec file's folder, else sys.path",
    )
    controller: str = setting(
        "arfbl", "controller of `arfbl-jax simulate`: a registered name (`arfbl-jax controllers`)"
    )
    t1: float = setting(10.0, "horizon T [s]", **POSITIVE)
    e0: float | tuple[float, ...] = setting(0.0, "initial error q(0) - q^d(0) [rad]: a number, or one per joint")
    rho0: float = setting(0.0, "ARFBL's rho(0) [rad/s^2]", **NONNEGATIVE)
    divergence_threshold: float = setting(
        math.pi,
        "a run with max ||e|| above it [rad] has status diverged (`inf`: never)",
        **POSITIVE,
        infinite=True,
    )

    def __post_init__(self):
        super().__post_init__()
        try:
            load_plugins(self.plugins)
        except ImportError as err:
            raise ConfigError(str(err)) from None
        check_controller("run.controller", self.controller)


def _sinusoid(exp: "Experiment") -> SinusoidReference:
    r, home = exp.reference, exp.reference_home
    if r.omega is not None:
        return SinusoidReference(jnp.asarray(r.omega, dtype=float), jnp.asarray(exp.amplitude, dtype=float), home)
    return SinusoidReference.random(jax.random.key(r.seed), n_joints=exp.n_joints, **exp.reference_distribution)


def _draw_sinusoid(exp: "Experiment", key, amplitude, base: SinusoidReference, random: bool) -> SinusoidReference:
    omega = base.omega
    if random:
        omega = SinusoidReference.random(key, n_joints=exp.n_joints, **exp.reference_distribution).omega
    return SinusoidReference(omega, amplitude, base.home)


def _min_jerk(exp: "Experiment") -> MinJerkReference:
    r, home = exp.reference, jnp.asarray(exp.home, dtype=float)
    via = jnp.stack([home, home + jnp.asarray(exp.amplitude, dtype=float)]) if r.via is None else r.via
    durations = jnp.ones(len(via) - 1) if r.durations is None else r.durations
    return MinJerkReference(jnp.asarray(via, dtype=float), jnp.asarray(durations, dtype=float))


def _draw_min_jerk(exp: "Experiment", key, amplitude, base: MinJerkReference, random: bool) -> MinJerkReference:
    # The first via point stays (the arm starts at rest there); the others are drawn around home.
    if not random:
        return base
    n_points, n = base.via.shape
    home = jnp.asarray(exp.home, dtype=float)
    offsets = jax.random.uniform(key, (n_points - 1, n), minval=-1.0, maxval=1.0) * amplitude
    return MinJerkReference(jnp.concatenate([base.via[:1], home + offsets]), base.durations)


def _given_model(exp: "Experiment", arm: RRArm) -> RRArm:
    m = exp.model
    return dataclasses.replace(arm, **{k: getattr(m, k) for k in FACTOR_NAMES if getattr(m, k) is not None})


# Each model kind: the controller's model of the arm as it is known.
_MODELS = {
    "exact": lambda exp, arm: arm,
    "nominal": lambda exp, arm: arm.nominal(exp.model.mass_factor, exp.model.length_factor),
    "scaled": lambda exp, arm: arm.scaled(**{k: getattr(exp.model, f"{k}_factor") for k in FACTOR_NAMES}),
    "given": _given_model,
    "random": lambda exp, arm: arm.random_perturbation(jax.random.key(exp.model.seed), exp.model.delta),
    "gp": lambda exp, arm: exp.make_gp()[0],
}


def _samples(exp: "Experiment") -> SampledReference:
    return SampledReference.from_csv(exp.reference.file)


# Each reference kind: (its reference, a sweep draw's); the samples are every draw's.
_REFERENCES = {
    "sinusoid": (_sinusoid, _draw_sinusoid),
    "min_jerk": (_min_jerk, _draw_min_jerk),
    "samples": (_samples, lambda exp, key, amplitude, base, random: base),
}


def _arm_field(name, doc):
    return setting(getattr(RRArm, name), doc, **POSITIVE)


ROBOTS = ("rr", *(r for r in robots.ROBOTS if r != "rr"), "urdf")
CHAIN_ONLY = ("payload_com", "payload_inertia")


@dataclass(frozen=True)
class PlantSettings(Section):
    """The true arm: the paper's RR arm (Table I, closed form; m1 ... I2) or a serial
    chain (a shipped robot or a URDF), with what its model does not know: a payload
    at the tip and joint friction."""

    name = "plant"
    robot: Literal[ROBOTS] = setting(
        "rr",
        "`rr`: the paper's RR arm in closed form (m1 ... I2); `panda`, `iiwa14`: the shipped chains "
        "(arfbl_jax.robots); `urdf`: the chain of the file `urdf`",
    )
    urdf: str | None = setting(None, '`robot = "urdf"`: the URDF file')
    tip_link: str | None = setting(None, "`urdf`: the chain's last link (not given: the URDF's one leaf)")
    payload_mass: float = setting(
        0.0, "a payload at the tip, unknown to the model (`rr`: a point mass at the tip of link 2) [kg]", **NONNEGATIVE
    )
    payload_t_on: float | None = setting(
        None, "the payload is picked up at this time [s] (over payload_ramp); not given: held throughout", **NONNEGATIVE
    )
    payload_t_off: float | None = setting(
        None, "and released at this time [s] (over payload_ramp); not given: never released", **NONNEGATIVE
    )
    payload_ramp: float = setting(0.05, "duration of the pick-up and of the release (a C2 ramp) [s]", **POSITIVE)
    payload_com: tuple[float, ...] = setting((0.0, 0.0, 0.0), "its centre of mass in the tip frame [m]")
    payload_inertia: tuple[float, ...] = setting(
        (0.0, 0.0, 0.0), "its principal moments about its centre of mass, along the tip axes [kg m^2]", **NONNEGATIVE
    )
    viscous: float | tuple[float, ...] = setting(
        0.0,
        "viscous joint friction unknown to the model (chains: added to the URDF's) [N m s/rad]; one or one per joint",
        **NONNEGATIVE,
    )
    coulomb: float | tuple[float, ...] = setting(
        0.0,
        "Coulomb friction unknown to the model (smoothed, tanh(qdot / 0.01)) [N m]; one or one per joint",
        **NONNEGATIVE,
    )
    m1: float = _arm_field("m1", "mass of link 1 [kg]")
    m2: float = _arm_field("m2", "mass of link 2 [kg]")
    l1: float = _arm_field("l1", "length of link 1 [m]")
    l2: float = _arm_field("l2", "length of link 2 [m]")
    lc1: float = _arm_field("lc1", "joint 1 to the centre of mass of link 1 [m]")
    lc2: float = _arm_field("lc2", "joint 2 to the centre of mass of link 2 [m]")
    I1: float = _arm_field("I1", "inertia of link 1 about its centre of mass [kg m^2]")
    I2: float = _arm_field("I2", "inertia of link 2 about its centre of mass [kg m^2]")
    gravity: float = setting(9.8, "gravity [m/s^2], along -y (`rr`) or the base's -z (chains)", **NONNEGATIVE)

    def __post_init__(self):
        super().__post_init__()
        if (self.robot == "urdf") != (self.urdf is not None):
            raise ConfigError("plant.urdf: give a URDF file exactly when plant.robot = 'urdf'")
        if self.tip_link is not None and self.robot != "urdf":
            raise ConfigError("plant.tip_link: used only with plant.robot = 'urdf'")
        for key, size in (("payload_com", 3), ("payload_inertia", 3)):
            if len(getattr(self, key)) != size:
                raise ConfigError(f"plant.{key}: expected {size} values, got {list(getattr(self, key))}")
        if self.payload_t_off is not None and self.payload_t_on is None:
            raise ConfigError("plant.payload_t_off: a release needs a pick-up time (plant.payload_t_on)")
        if self.payload_t_on is not None:
            if not self.payload_mass > 0:
                raise ConfigError("plant.payload_t_on: needs a payload (plant.payload_mass > 0)")
            if self.payload_t_off is not None and not self.payload_t_off >= self.payload_t_on + self.payload_ramp:
                raise ConfigError(
                    f"plant.payload_t_off: must be >= payload_t_on + payload_ramp = "
                    f"{self.payload_t_on + self.payload_ramp}, got {self.payload_t_off}"
                )
        defaults = PlantSettings.__dataclass_fields__
        if self.robot == "rr":
            chain = [k for k in CHAIN_ONLY if getattr(self, k) != defaults[k].default]
            if chain:
                raise ConfigError(
                    f"plant.{chain[0]}: needs a serial-chain robot (panda, iiwa14, urdf; the RR arm as a "
                    "chain is robots.urdf_path('rr'))"
                )
        else:
            rr = [k for k in FACTOR_NAMES if getattr(self, k) != defaults[k].default]
            if rr:
                raise ConfigError(f"plant.{rr[0]}: a parameter of the RR arm; plant.robot is {self.robot!r}")


def _factor_field(name):
    return setting(1.0, f"`scaled`: the plant's {name} times this", **POSITIVE)


def _given_field(name, unit):
    return setting(None, f"`given`: the model's {name} [{unit}]; not given: the plant's", **POSITIVE)


@dataclass(frozen=True)
class ModelSettings(Section):
    name = "model"
    kind: Literal[tuple(_MODELS)] = setting(
        "nominal",
        "the controller's model: the plant itself; `nominal` (masses and inertias x mass_factor, "
        "lengths x length_factor); `scaled` (each parameter x its factor); `given` (the parameters "
        "m1 ... I2 below, in the plant's units; one not given is the plant's); `random` (each parameter "
        "x U[1 - delta, 1 + delta], key `seed`); `gp` (a GP, `[gp]`)",
    )
    mass_factor: float = setting(1.1, "`nominal`: masses and inertias x this", **POSITIVE)
    length_factor: float = setting(0.95, "`nominal`: lengths and centre-of-mass distances x this", **POSITIVE)
    seed: int = setting(0, "`random`: the perturbation's key", **SEED)
    delta: float = setting(0.2, "`random`: half-width of the factors", **half_open(0, 1))
    m1_factor: float = _factor_field("m1")
    m2_factor: float = _factor_field("m2")
    l1_factor: float = _factor_field("l1")
    l2_factor: float = _factor_field("l2")
    lc1_factor: float = _factor_field("lc1")
    lc2_factor: float = _factor_field("lc2")
    I1_factor: float = _factor_field("I1")
    I2_factor: float = _factor_field("I2")
    m1: float | None = _given_field("m1", "kg")
    m2: float | None = _given_field("m2", "kg")
    l1: float | None = _given_field("l1", "m")
    l2: float | None = _given_field("l2", "m")
    lc1: float | None = _given_field("lc1", "m")
    lc2: float | None = _given_field("lc2", "m")
    I1: float | None = _given_field("I1", "kg m^2")
    I2: float | None = _given_field("I2", "kg m^2")

    def __post_init__(self):
        super().__post_init__()
        given = [k for k in FACTOR_NAMES if getattr(self, k) is not None]
        if given and self.kind != "given":
            raise ConfigError(f"model.{given[0]}: a parameter value is used only with model.kind = 'given'")


@dataclass(frozen=True)
class GPSettings(Section):
    """The GP model (`model.kind = "gp"`): data, then a fit with restarts."""

    name = "gp"
    model_file: str | None = setting(
        None,
        "`.npz` of a fitted GP (arrays X, lengthscale, variance, alpha; `simulate --save-gp` writes "
        "one), used as it is: no data, no fit, the weights alpha exactly as given",
    )
    data_seed: int = setting(0, "key of the generated identification trajectory", **SEED)
    data_file: str | None = setting(
        None,
        "`.npz` (arrays X, y) or `.csv` (q1..qN, qd1..qdN, qdd1..qddN, tau1..tauN; one header line) instead",
    )
    n_samples: int = setting(50, "samples of the identification trajectory", **at_least(MIN_SAMPLES))
    rate: float = setting(1.0, "sampling rate of the identification trajectory [Hz]", **POSITIVE)
    noise_std: float = setting(0.0, "std of Gaussian noise on the measured torques [N m]", **NONNEGATIVE)
    fit_seed: int = setting(0, "key of the restarts' initial hyperparameters", **SEED)
    n_restarts: int = setting(
        8, "L-BFGS runs, from the data's scales then random hyperparameters; the best is kept", **at_least(1)
    )
    max_iters: int = setting(300, "L-BFGS iterations per restart at most", **at_least(1))
    gtol: float = setting(1e-5, "a restart stops when ||d NMLL / d log(hyperparameters)|| is below this", **POSITIVE)

    def __post_init__(self):
        super().__post_init__()
        if self.model_file is not None and self.data_file is not None:
            raise ConfigError("gp.model_file: a fitted model needs no data; give model_file or data_file, not both")


@dataclass(frozen=True)
class ReferenceSettings(Section):
    """The reference: the sinusoids of eq. 19, `q^d_i = home_i + A sum_k sin(omega_ik t)`
    (`sinusoid`), a minimum-jerk move through via points (`min_jerk`), or the C2
    interpolant of samples in a CSV file (`samples`)."""

    name = "reference"
    kind: Literal[tuple(_REFERENCES)] = setting(
        "sinusoid",
        "`sinusoid` (eq. 19; a sweep draws omega per draw), `min_jerk` (via, durations; a sweep draws the via "
        "points after the first as home + U[-amplitude, amplitude]), `samples` (file; the same for every draw)",
    )
    via: tuple[tuple[float, ...], ...] | None = setting(
        None, "`min_jerk`: the via points [rad], one list of joint angles each; not given: home, then home + amplitude"
    )
    durations: tuple[float, ...] | None = setting(
        None, "`min_jerk`: the time of each move between via points [s]; not given: 1 s each", **POSITIVE
    )
    file: str | None = setting(None, "`samples`: CSV file with one header line and the columns t, q_1 .. q_N")
    seed: int = setting(0, "key of the random frequencies", **SEED)
    omega: tuple[tuple[float, ...], ...] | None = setting(
        None, "the frequencies instead, one list per joint [rad/s]", **POSITIVE
    )
    amplitude: float | tuple[float, ...] | None = setting(
        None, "A [rad], one or one per joint; not given: 0.25 (`rr`), 0.1 (chains)", **NONNEGATIVE
    )
    home: tuple[float, ...] | None = setting(
        None,
        "the pose the sinusoids are added to [rad]; not given: 0 (`rr`), the robot's home pose "
        "(arfbl_jax.robots.HOME), or the middle of each URDF joint's range",
    )
    # A reference of more terms is noise, and each term is evaluated at every stage.
    n_terms: int = setting(3, "K, sinusoids per joint", check=lambda v: 1 <= v <= 1000, allowed="in [1, 1000]")
    omega_min: float = setting(math.pi, "frequencies [rad/s] drawn from U[omega_min, omega_max]", **POSITIVE)
    omega_max: float = setting(3 * math.pi, "see omega_min", **POSITIVE)


@dataclass(frozen=True)
class GainsSettings(Section):
    name = "gains"
    kp: float | tuple[float, ...] = setting(
        100.0, "K_P = diag(kp) [1/s^2]: one for all joints, or one per joint", **POSITIVE
    )
    kd: float | tuple[float, ...] | None = setting(
        None, "K_D = diag(kd) [1/s]; not given: 2 sqrt(kp) (critical damping)", **POSITIVE
    )
    p: float = setting(1000.0, "Lyapunov weight: Q solves H^T Q + Q H = -p I", **POSITIVE)


@dataclass(frozen=True)
class ControllerSettings:
    """`[controller]`: the values of the registered controllers' parameters and options
    (`arfbl-jax controllers` lists them). A key is refused unless a registered
    controller declares it; a value is checked against the range of each controller
    that uses it (`run.controller`, a sweep's controllers). A key not given takes each
    controller's own default."""

    name: ClassVar[str] = "controller"
    given: tuple[tuple[str, float | str], ...] = ()

    def __post_init__(self):
        declared = _declarations()
        values = []
        for key, value in self.given:
            if key not in declared:
                raise ConfigError(f"unknown key controller.{key}; allowed: {', '.join(declared)}")
            where, decl = f"controller.{key}", declared[key][0][1]
            value = convert(where, value, str if getattr(decl, "choices", ()) else float)
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"{where}: must be finite, got {value!r}")
            if not any(d.admits(value) for _, d in declared[key]):
                owner, d = declared[key][0]
                raise ConfigError(f"{where}: must be {d.allowed()} ({owner}), got {value!r}")
            # A value that is every declaring controller's default is no setting at all.
            if any(value != d.default for _, d in declared[key]):
                values.append((key, value))
        object.__setattr__(self, "given", tuple(sorted(values)))

    @classmethod
    def from_table(cls, raw: dict, where: str) -> "ControllerSettings":
        if not isinstance(raw, dict):
            raise ConfigError(f"[{where}] must be a table")
        try:
            return cls(tuple(raw.items()))
        except ConfigError as err:
            raise ConfigError(_prefixed(str(err), where)) from None

    def check_for(self, kind: str, where: str = "controller") -> None:
        """``ConfigError`` naming the key unless every given value is in the range the
        controller ``kind`` declares for it."""
        entry = controller_entry(kind)
        for key, value in self.given:
            d = {**entry.params, **entry.options}.get(key)
            if d is not None and not d.admits(value):
                raise ConfigError(f"{where}.{key}: must be {d.allowed()} for {kind}, got {value!r}")

    def replaced(self, **values) -> "ControllerSettings":
        return ControllerSettings(tuple({**dict(self.given), **values}.items()))

    def to_table(self) -> dict:
        return dict(self.given)

    def value(self, kind: str, key: str):
        """``key``'s value for the controller ``kind``: as given, else its default."""
        given = dict(self.given)
        if key in given:
            return given[key]
        entry = controller_entry(kind)
        return {**entry.params, **entry.options}[key].default

    @staticmethod
    def markdown(where: str) -> list[str]:
        lines = [f"### `[{where}]`", "", " ".join(ControllerSettings.__doc__.split()), ""]
        lines += ["| key | controller | kind | default | allowed | meaning |", "|---|---|---|---|---|---|"]
        for key, decls in _declarations().items():
            for owner, d in decls:
                kind = "option" if isinstance(d, Option) else "parameter"
                doc = d.doc.replace("|", "\\|")
                lines.append(f"| `{key}` | `{owner}` | {kind} | `{d.default!r}` | {d.allowed()} | {doc} |")
        return [*lines, ""]


def _declarations() -> dict[str, list[tuple[str, Param | Option]]]:
    """Each name a registered controller declares -> ``(controller, declaration)``s."""
    out = {}
    for name, entry in registered_controllers().items():
        for key, decl in {**entry.params, **entry.options}.items():
            out.setdefault(key, []).append((name, decl))
    return out


@dataclass(frozen=True)
class SwitchingSettings(Section):
    name = "switching"
    law: Literal["hard", "smooth"] = setting("hard", "the paper's discontinuous law, or its smoothed version")
    temperature: float = setting(0.1, "smoothing width relative to the compared quantity's scale", **POSITIVE)
    vdot_scale: float = setting(1.0, "scale of V_dot for its switch's width", **POSITIVE)
    kernel: Literal["sigmoid", "smoothstep"] = setting("sigmoid", "shape of the smoothed indicators")
    sliding: Literal["equivalent", "switched", "pointwise"] = setting(
        "switched",
        "ARFBL's hard law at a fixed step: rho planned over each step with its switching times "
        "(`switched`), following its sliding surfaces at every stage (`equivalent`), or the "
        "indicators evaluated at every stage (`pointwise`)",
    )
    relaxation: float | None = setting(
        None,
        "`equivalent` (and `switched` under an adaptive integrator): rho's time constant toward a "
        "surface [s]; not given: integrator.dt / 2",
        **POSITIVE,
    )


@dataclass(frozen=True)
class LoopSettings(Section):
    """How the controller meets the plant (`arfbl_jax.Loop`): continuously (the paper's
    setting, the default), or sampled with a zero-order hold as a real robot's is."""

    name = "loop"
    control_dt: float | None = setting(
        None,
        "controller period [s]: a multiple of integrator.dt that divides, or is a multiple of, "
        "integrator.sample_dt; not given: a continuous-time controller, evaluated at every integrator stage",
        **POSITIVE,
    )
    delay: int = setting(0, "the torque is applied this many periods after it is computed", **NONNEGATIVE)
    q_noise: float | tuple[float, ...] = setting(
        0.0, "std of Gaussian noise on measured joint positions [rad]; one or one per joint", **NONNEGATIVE
    )
    qdot_noise: float | tuple[float, ...] = setting(
        0.0, '`velocity = "measured"`: std of noise on measured velocities [rad/s]', **NONNEGATIVE
    )
    encoder_counts: int | None = setting(
        None, "positions quantised to this many counts per revolution; not given: not quantised", **at_least(1)
    )
    velocity: Literal["measured", "filtered"] = setting(
        "measured", "measured velocities, or the backward difference of positions through a low-pass filter"
    )
    cutoff: float = setting(100.0, '`velocity = "filtered"`: the first-order filter\'s cut-off [Hz]', **POSITIVE)
    torque_limit: float | tuple[float, ...] | None = setting(
        None, "motor torque limits [N m], one or one per joint; not given: unlimited", **POSITIVE
    )
    seed: int = setting(0, "key of a single run's measurement noise (a sweep uses each trajectory's)", **SEED)

    def __post_init__(self):
        super().__post_init__()
        if self.control_dt is None:
            for key in ("delay", "q_noise", "qdot_noise", "encoder_counts", "velocity"):
                if getattr(self, key) != LoopSettings.__dataclass_fields__[key].default:
                    raise ConfigError(f"loop.{key}: needs a sampled-data loop (give loop.control_dt)")
        if self.velocity == "filtered" and self.qdot_noise != 0.0:
            raise ConfigError("loop.qdot_noise: the filtered velocity is estimated from positions, not measured")


@dataclass(frozen=True)
class IntegratorSettings(Section):
    name = "integrator"
    dt: float = setting(1e-3, "step [s] (the initial step when adaptive)", **POSITIVE)
    sample_dt: float = setting(1e-3, "sample step of the metrics [s], a multiple of dt", **POSITIVE)
    save_dt: float = setting(1e-2, "time-series output step [s], a multiple of sample_dt", **POSITIVE)
    adaptive: bool = setting(False, "adaptive steps (PID control) instead of fixed ones")
    solver: Literal["rk4", "tsit5", "dopri5", "dopri8", "heun"] = setting("rk4", "Runge-Kutta method")
    rtol: float = setting(1e-8, "adaptive: relative tolerance", **POSITIVE)
    atol: float = setting(1e-10, "adaptive: absolute tolerance", **POSITIVE)
    max_steps: int = setting(1_000_000, "adaptive: step limit (beyond it: status solver failure)", **POSITIVE)
    precision: Literal["float64", "float32"] = setting(
        "float64", "arithmetic of the closed loop; float32 for throughput (claims are decided in float64)"
    )
    gradient_window: float | None = setting(
        None,
        "derivatives through the state cut every this many seconds (truncated backpropagation; a multiple "
        "of save_dt, fixed step); no effect on any value",
        **POSITIVE,
    )


@dataclass(frozen=True)
class BoundsSettings(Section):
    """RFBL's a-priori bounds: the resolution of their search (`arfbl_jax.BoundsGrid`)."""

    name = "bounds"
    q: int = setting(181, "grid points per angle for alpha and M_max", **at_least(2))
    q_coarse: int = setting(73, "grid points per angle for Phi", **at_least(2))
    qdot: int = setting(21, "grid points per velocity for Phi", **at_least(2))
    refine_steps: int = setting(200, "steps of the local search from each grid maximum", **at_least(2))
    samples: int = setting(4096, "more than 2 joints: random points of the state box (no grid)", **at_least(1))
    starts: int = setting(4, "more than 2 joints: the best points refined by compass search", **at_least(1))
    estimate_margin: float = setting(
        0.1, "more than 2 joints: the refined maxima times 1 + this (they are estimates)", **NONNEGATIVE
    )


@dataclass(frozen=True)
class ResidualSettings(Section):
    """A learned residual on top of `run.controller` (`arfbl_jax.WithResidual`): its
    correction of the outer-loop acceleration, through the model's inertia."""

    name = "residual"
    policy: str | None = setting(
        None, "`.eqx` of a trained policy (`arfbl-jax train`, `arfbl_jax.save_policy`); not given: none"
    )


@functools.lru_cache(maxsize=8)
def _policy(path: str, modified_ns: int) -> ResidualPolicy:
    return load_policy(path)


def _as_float(x):
    return None if x is None else jnp.asarray(x, dtype=float)


def _as_known_float(x):
    # A NumPy value unless it is traced: inside a jitted tuner a setting of 0 stays
    # known, which selects the program without the term it sizes.
    return x if isinstance(x, jax.Array) else np.asarray(x, dtype=float)


class Params(eqx.Module):
    """The values a sweep or a tuner varies between trajectories: traced arrays, so
    changing them never recompiles.  The experiment's own (gains, initial error, the
    draws' reference amplitude and model perturbation, noise, friction, payload) are
    fields; the controllers' registered parameters are in ``controller`` and read as
    attributes too (``params.k_rho``).  ``kd = None`` means ``2 sqrt(kp)``."""

    kp: Float[Array, "*joint"] = eqx.field(converter=_as_float)
    kd: Float[Array, "*joint"] | None = eqx.field(converter=_as_float)
    p: Float[Array, ""] = eqx.field(converter=_as_float)
    temperature: Float[Array, ""] = eqx.field(converter=_as_float)
    e0: Float[Array, "*joint"] = eqx.field(converter=_as_float)
    amplitude: Float[Array, "*joint"] = eqx.field(converter=_as_float)
    delta: Float[Array, ""] = eqx.field(converter=_as_float)
    q_noise: Float[Array, "*joint"] = eqx.field(converter=_as_float)
    viscous: Float[Array, "*joint"] = eqx.field(converter=_as_float)
    coulomb: Float[Array, "*joint"] = eqx.field(converter=_as_float)
    payload_mass: Float[Array, ""] = eqx.field(converter=_as_float)
    t_on: Float[Array, ""] | None = eqx.field(converter=_as_float)
    t_off: Float[Array, ""] | None = eqx.field(converter=_as_float)
    controller: dict[str, Float[Array, ""]] = eqx.field(
        converter=lambda d: {k: _as_known_float(v) for k, v in d.items()}
    )

    def __getattr__(self, name):
        controller = self.__dict__.get("controller") or {}
        if name in controller:
            return controller[name]
        raise AttributeError(f"Params has no field or controller parameter {name!r}")


assert tuple(f.name for f in dataclasses.fields(Params))[:-1] == EXPERIMENT_PARAMS
PLANT_PARAMS = ("viscous", "coulomb", "payload_mass", "t_on", "t_off")  # the true arm's, in make_plant's order
# The setting each experiment parameter defaults to: an axis value passes that setting's check.
_EXPERIMENT_SETTINGS = {
    "kp": ("gains", "kp"),
    "kd": ("gains", "kd"),
    "p": ("gains", "p"),
    "temperature": ("switching", "temperature"),
    "e0": ("run", "e0"),
    "amplitude": ("reference", "amplitude"),
    "delta": ("model", "delta"),
    "q_noise": ("loop", "q_noise"),
    "viscous": ("plant", "viscous"),
    "coulomb": ("plant", "coulomb"),
    "payload_mass": ("plant", "payload_mass"),
    "t_on": ("plant", "payload_t_on"),
    "t_off": ("plant", "payload_t_off"),
}


def controller_params() -> tuple[str, ...]:
    """The names of the registered controllers' parameters (each once)."""
    return tuple(dict.fromkeys(k for e in registered_controllers().values() for k in e.params))


def param_names() -> tuple[str, ...]:
    """Every :class:`Params` name: the experiment's, then the controllers'."""
    return (*EXPERIMENT_PARAMS, *controller_params())


def param_setting(name: str) -> tuple[str, str]:
    """``(section, key)`` of the setting the parameter ``name`` defaults to."""
    return _EXPERIMENT_SETTINGS.get(name, ("controller", name))


def _memory() -> float:
    """This machine's memory [bytes] (64 GiB where the system does not say)."""
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 64.0 * 2**30


@dataclass(frozen=True)
class Experiment(Section):
    """One run: plant, model, reference, gains, controller, switching law, integrator
    and RFBL's bounds search.  Read from TOML with :meth:`load` / :meth:`from_dict`;
    every value is checked at construction."""

    name = "experiment"
    run: RunSettings = field(default_factory=RunSettings)
    plant: PlantSettings = field(default_factory=PlantSettings)
    model: ModelSettings = field(default_factory=ModelSettings)
    gp: GPSettings = field(default_factory=GPSettings)
    reference: ReferenceSettings = field(default_factory=ReferenceSettings)
    gains: GainsSettings = field(default_factory=GainsSettings)
    controller: ControllerSettings = field(default_factory=ControllerSettings)
    switching: SwitchingSettings = field(default_factory=SwitchingSettings)
    integrator: IntegratorSettings = field(default_factory=IntegratorSettings)
    loop: LoopSettings = field(default_factory=LoopSettings)
    bounds: BoundsSettings = field(default_factory=BoundsSettings)
    residual: ResidualSettings = field(default_factory=ResidualSettings)

    def __post_init__(self):
        super().__post_init__()
        ref, run, integ = self.reference, self.run, self.integrator
        try:
            n = self.n_joints
        except (ValueError, OSError) as err:
            raise ConfigError(f"plant.urdf: {err}") from None
        if ref.omega_max < ref.omega_min:
            raise ConfigError("reference.omega_max: must be >= reference.omega_min")
        if (ref.kind == "samples") != (ref.file is not None):
            raise ConfigError("reference.file: give a samples file exactly when reference.kind = 'samples'")
        if ref.kind != "min_jerk" and (ref.via, ref.durations) != (None, None):
            raise ConfigError("reference.via: via points and durations are read only with reference.kind = 'min_jerk'")
        if ref.via is not None and (len(ref.via) < 2 or any(len(v) != n for v in ref.via)):
            raise ConfigError(
                f"reference.via: at least 2 points of {n} joint angles each, got {[list(v) for v in ref.via]}"
            )
        if ref.durations is not None and len(ref.durations) != len(ref.via or (0, 0)) - 1:
            raise ConfigError(f"reference.durations: one per move between via points, got {list(ref.durations)}")
        if ref.kind == "samples":
            try:
                samples = SampledReference.from_csv(ref.file)
            except ValueError as err:
                raise ConfigError(f"reference.file: {err}") from None
            if samples.coefficients.shape[-1] != n:
                raise ConfigError(
                    f"reference.file: samples of {samples.coefficients.shape[-1]} joints for an arm of {n}"
                )
        if ref.omega is not None and (len(ref.omega) != n or len({len(w) for w in ref.omega}) != 1 or not ref.omega[0]):
            raise ConfigError(
                f"reference.omega: expected {n} lists of one length (one per joint), got {[list(w) for w in ref.omega]}"
            )
        per_joint = [("run", "e0"), ("reference", "amplitude"), ("reference", "home"), ("gains", "kp"), ("gains", "kd")]
        per_joint += [("plant", "viscous"), ("plant", "coulomb")]
        per_joint += [("loop", "q_noise"), ("loop", "qdot_noise"), ("loop", "torque_limit")]
        for section, key in per_joint:
            value = getattr(getattr(self, section), key)
            if isinstance(value, tuple) and len(value) != n:
                raise ConfigError(
                    f"{section}.{key}: expected a number or {n} values (one per joint), got {list(value)}"
                )
        if self.model.kind in ("scaled", "given") and self.plant.robot != "rr":
            raise ConfigError(
                f"model.kind: {self.model.kind!r} needs plant.robot = 'rr' (chains: exact, nominal, random, gp)"
            )
        self._check_reference_limits()
        if integ.adaptive and integ.solver == "rk4":
            raise ConfigError(
                "integrator.solver: rk4 has no error estimate; use tsit5, dopri5 or dopri8 with adaptive = true"
            )
        try:
            self.make_integrator()
        except ValueError as err:
            raise ConfigError(f"integrator: {err}") from None
        if self.model.kind == "gp" and integ.precision == "float32":
            raise ConfigError(f"integrator.precision = float32: {GP_IN_FLOAT32}")
        check_model("run.controller", run.controller, self.model.kind == "gp")
        self.controller.check_for(run.controller)
        if self.loop.control_dt is not None:
            cdt = self.loop.control_dt
            if integ.adaptive:
                raise ConfigError(
                    "loop.control_dt: a sampled-data loop needs fixed steps (integrator.adaptive = false)"
                )
            whole = lambda a, b: abs(a / b - round(a / b)) <= 1e-9 * a / b and round(a / b) >= 1
            if not whole(cdt, integ.dt) or not (whole(integ.sample_dt, cdt) or whole(cdt, integ.sample_dt)):
                raise ConfigError(
                    f"loop.control_dt = {cdt} must be a whole multiple of integrator.dt = {integ.dt}, and divide "
                    f"or be a whole multiple of integrator.sample_dt = {integ.sample_dt}"
                )
        # Loop counters are 32-bit, and a run's saved series are allocated at once.
        steps = run.t1 / integ.dt
        if not steps < 2**31:
            raise ConfigError(
                f"run.t1 / integrator.dt = {steps:.3g} steps; at most 2^31 - 1 (a shorter t1 or a larger dt)"
            )
        policy = self.residual_policy()
        if policy is not None and policy.mlp.out_size != n:
            raise ConfigError(
                f"residual.policy: {self.residual.policy} is a policy of {policy.mlp.out_size} joints, for an arm of {n}"
            )
        saved = self.run_bytes(series=True)
        if saved > _memory() / 2:
            raise ConfigError(
                f"run.t1 = {run.t1}: the saved series of one run take {saved / 2**30:.3g} GiB, more than half of "
                f"this machine's {_memory() / 2**30:.3g} GiB; a larger integrator.save_dt or a shorter t1"
            )
        r = run.t1 / integ.save_dt
        if abs(r - round(r)) > 1e-9 * r:
            raise ConfigError(f"run.t1 = {run.t1} must be a whole multiple of integrator.save_dt = {integ.save_dt}")

    @classmethod
    def from_dict(cls, raw: dict) -> "Experiment":
        return from_dict(cls, raw)

    @classmethod
    def load(cls, path: str | Path) -> "Experiment":
        """Read a run configuration (TOML); its plugins are looked for in its folder first."""
        with spec_folder(Path(path).resolve().parent):
            return cls.from_dict(read_toml(path))

    def to_toml(self) -> str:
        return to_toml(self)

    def replace(self, **sections: dict) -> "Experiment":
        """This experiment with some keys of some sections replaced:
        ``exp.replace(run={"t1": 2.0}, switching={"law": "hard"})``."""
        new = {k: _replaced(getattr(self, k), v) for k, v in sections.items()}
        return dataclasses.replace(self, **new)

    def run_bytes(self, series: bool) -> float:
        """An estimate of the memory [bytes] one run of this experiment takes in a
        batch: the loop's buffers (about what XLA's memory analysis reports for the RR
        arm and the Panda) and, with ``series``, its saved series."""
        n = self.n_joints
        saved = (self.run.t1 / self.integrator.save_dt + 1) * (5 * n + 8) if series else 0.0
        return 8.0 * (150 + 40 * n**2 + saved)

    def check_param(self, name: str, value, where: str) -> None:
        """Raise ``ConfigError`` (naming ``where``) unless ``value`` is a valid value of
        the :class:`Params` field ``name``: the check of the setting it stands for."""
        section, key = param_setting(name)
        try:
            _replaced(getattr(self, section), {key: value})
        except ConfigError as err:
            raise ConfigError(f"{where}: {str(err).split(': ', 1)[1]}") from None

    # -- what the settings build -------------------------------------------------

    @property
    def n_joints(self) -> int:
        return 2 if self.plant.robot == "rr" else self.make_arm().n_joints

    def make_arm(self) -> AbstractModel:
        """The arm as its model knows it: without the payload and friction of ``[plant]``."""
        p = self.plant
        if p.robot == "rr":
            return RRArm(**{k: getattr(p, k) for k in (*FACTOR_NAMES, "gravity")})
        return robots.chain(p.robot, p.urdf, p.tip_link, p.gravity)

    def make_plant(self, params: Params | None = None) -> AbstractModel | TimedPayload:
        """The true arm: :meth:`make_arm` with the friction and the payload (of
        ``params``, default ``[plant]``'s); a :class:`TimedPayload` when the payload is
        picked up at ``payload_t_on``."""
        p = self.plant
        if params is None:  # the settings' numbers: known at trace time (no friction terms for 0)
            viscous, coulomb, mass, t_on, t_off = (getattr(p, param_setting(k)[1]) for k in PLANT_PARAMS)
        else:
            viscous, coulomb, mass, t_on, t_off = (getattr(params, k) for k in PLANT_PARAMS)
        arm = self.make_arm().with_friction(viscous, coulomb)
        payload = {}  # the RR arm's payload is a point mass at its tip; a chain's has a shape
        if p.robot != "rr":
            payload = {
                "com": jnp.asarray(p.payload_com, dtype=float),
                "inertia": jnp.diag(jnp.asarray(p.payload_inertia, dtype=float)),
            }
        if t_on is not None:
            return TimedPayload(arm, mass, t_on, t_off, p.payload_ramp, **payload)
        if not known_zero(mass):
            arm = arm.with_payload(mass, **payload)
        return arm

    def identified_plant(self) -> AbstractModel:
        """The arm a GP's identification data come from: :meth:`make_plant` before it
        picks a timed payload up (a robot identified before its task)."""
        plant = self.make_plant()
        return plant.plant if self.plant.payload_t_on is not None else plant

    def make_model(self, arm: AbstractModel) -> AbstractModel:
        """The controller's model of ``arm`` (``[model]``): pass :meth:`make_arm`, the
        arm as it is known.  ``gp`` fits one to data of the true arm,
        :meth:`make_plant` (as a robot's own measurements would be)."""
        return _MODELS[self.model.kind](self, arm)

    def make_gp(self) -> tuple[GPModel, GPData | None, GPFit | None]:
        """``[gp]``: the model of ``model_file`` (data and fit ``None``), or one fitted
        with restarts from ``fit_seed`` to the data of ``data_file`` or generated from
        ``data_seed`` (:meth:`identification_data`) of :meth:`identified_plant`."""
        plant = self.identified_plant()
        g, n = self.gp, self.n_joints
        if g.model_file is not None:
            try:
                model = GPModel.load(g.model_file)
            except ValueError as err:
                raise ConfigError(f"gp.model_file: {err}") from None
            if model.n_joints != n:
                raise ConfigError(f"gp.model_file: a GP of {model.n_joints} joints for an arm of {n}")
            return model, None, None
        if g.data_file is not None:
            try:
                data = GPData.load(g.data_file)
            except ValueError as err:
                raise ConfigError(f"gp.data_file: {err}") from None
            if data.y.shape[1] != n:
                raise ConfigError(f"gp.data_file: data of {data.y.shape[1]} joints for an arm of {n}")
        else:
            data = self.identification_data(jax.random.key(g.data_seed), plant, g.n_samples, self.amplitude)
        fit = _fit_gp(data, jax.random.key(g.fit_seed), g.n_restarts, g.max_iters, g.gtol)
        return GPModel.from_fit(data, fit), data, fit

    def identification_data(self, key, plant: AbstractModel, n_samples: int, amplitude) -> GPData:
        """``n_samples`` samples, at ``gp.rate`` with ``gp.noise_std``, of one
        reference-type trajectory of ``plant`` (:attr:`reference_distribution`, with
        amplitude ``amplitude``)."""
        g = self.gp
        kw = {**self.reference_distribution, "amplitude": amplitude}
        return identification_data(key, plant, n_samples=n_samples, rate=g.rate, noise_std=g.noise_std, **kw)

    @property
    def reference_distribution(self) -> dict:
        """The keywords of ``SinusoidReference.random`` that draw this experiment's
        references (all but the joint count)."""
        r = self.reference
        return dict(
            n_terms=r.n_terms,
            amplitude=jnp.asarray(self.amplitude, dtype=float),
            omega_min=r.omega_min,
            omega_max=r.omega_max,
            home=self.reference_home,
        )

    @property
    def amplitude(self) -> float | tuple[float, ...]:
        """``reference.amplitude``, or its default for the robot."""
        a = self.reference.amplitude
        return a if a is not None else (0.25 if self.plant.robot == "rr" else 0.1)

    @property
    def home(self) -> tuple[float, ...]:
        """``reference.home``, or its default for the robot."""
        if self.reference.home is not None:
            return self.reference.home
        if self.plant.robot in robots.HOME:
            return robots.HOME[self.plant.robot]
        lo, hi = (np.asarray(getattr(self.make_arm(), k)) for k in ("lower", "upper"))
        finite = np.isfinite(lo) & np.isfinite(hi)
        return tuple(np.where(finite, (np.where(finite, lo, 0.0) + np.where(finite, hi, 0.0)) / 2, 0.0).tolist())

    def _check_reference_limits(self):
        r = self.reference
        if self.plant.robot == "rr" or r.kind != "sinusoid":
            return
        lo, hi = joint_box(self.make_arm(), self.n_joints)
        reach = r.n_terms * np.broadcast_to(np.asarray(self.amplitude, dtype=float), lo.shape)
        home = np.broadcast_to(np.asarray(self.home, dtype=float), lo.shape)
        names = self.make_arm().joint_names
        for i in range(len(lo)):
            if home[i] - reach[i] < lo[i] or home[i] + reach[i] > hi[i]:
                raise ConfigError(
                    f"reference.amplitude: joint {names[i]!r} would leave its limits [{lo[i]:.4g}, {hi[i]:.4g}]: "
                    f"home {home[i]:.4g} +- n_terms x amplitude = {reach[i]:.4g}"
                )

    def make_reference(self) -> AbstractReference:
        """``[reference]``'s reference of this run."""
        return _REFERENCES[self.reference.kind][0](self)

    def draw_reference(self, key, amplitude, base: AbstractReference, random: bool) -> AbstractReference:
        """A sweep's reference of one draw: ``base`` (:meth:`make_reference`'s) with the
        amplitude ``amplitude`` (traced), drawn anew from ``key`` if ``random``."""
        return _REFERENCES[self.reference.kind][1](self, key, amplitude, base, random)

    @property
    def reference_home(self) -> jax.Array | None:
        """The home pose the reference adds its sinusoids to (``None`` for ``rr``: 0)."""
        return jnp.asarray(self.home, dtype=float) if self.plant.robot != "rr" else None

    def make_integrator(self) -> Integrator:
        i = self.integrator
        return Integrator(
            dt=i.dt,
            sample_dt=i.sample_dt,
            save_dt=i.save_dt,
            adaptive=i.adaptive,
            solver=SOLVERS[i.solver](),
            rtol=i.rtol,
            atol=i.atol,
            max_steps=i.max_steps,
            precision=i.precision,
            gradient_window=i.gradient_window,
        )

    def make_params(self, kind: str | None = None, **overrides) -> Params:
        """The settings' values of :class:`Params` for the controller ``kind`` (default
        ``run.controller``: the parameters it does not declare take their first
        declaration's default), with ``overrides``."""
        kind = kind or self.run.controller
        declared = controller_entry(kind).params
        values = {name: getattr(getattr(self, sec), key) for name, (sec, key) in _EXPERIMENT_SETTINGS.items()}
        values.update(amplitude=self.amplitude, delta=self.model.delta)
        owners = {k: n for n, e in reversed(registered_controllers().items()) for k in e.params}
        controller = {k: self.controller.value(kind if k in declared else owners[k], k) for k in controller_params()}
        for k in list(overrides):
            if k in controller:
                controller[k] = overrides.pop(k)
        return Params(**{**values, **overrides}, controller=controller)

    def make_bounds(self, plant, model: AbstractModel, reference: SinusoidReference) -> RobustBounds:
        """RFBL's bounds (the context ``bounds``) for this experiment's horizon, velocity
        box (RFBL's ``velocity_factor``) and search grid; for a :class:`TimedPayload`,
        the larger of each bound with and without the payload."""
        grid = BoundsGrid(**dataclasses.asdict(self.bounds))  # the same fields
        bounds = functools.partial(
            robust_bounds,
            model=model,
            reference=reference,
            t1=self.run.t1,
            velocity_factor=self.controller.value("rfbl", "velocity_factor"),
            grid=grid,
        )
        if self.plant.payload_t_on is not None:
            held = plant.at(plant.t_on + plant.ramp)
            return jax.tree.map(jnp.maximum, bounds(plant.plant), bounds(held))
        return bounds(plant)

    def make_controller(
        self,
        model: AbstractModel,
        params: Params | None = None,
        *,
        kind: str | None = None,
        bounds: RobustBounds | None = None,
    ) -> AbstractController:
        """The registered controller ``kind`` (default ``run.controller``) with ``model``
        and the values of ``params`` (default: the settings'); a controller that needs
        ``bounds`` (RFBL) is given them (:meth:`make_bounds`)."""
        kind = kind or self.run.controller
        entry = controller_entry(kind)
        p = self.make_params(kind) if params is None else params
        if "bounds" in entry.needs and bounds is None:
            raise ValueError(f"make_controller: {kind!r} needs its bounds (make_bounds)")
        values = {k: getattr(p, k) for k in entry.params}
        values.update({k: self.controller.value(kind, k) for k in entry.options})
        # Each need made only for a controller that takes it.
        context = dict(
            switching=lambda: self.make_switching(p),
            sliding=lambda: self.switching.sliding,
            relaxation=lambda: self.switching.relaxation or self.integrator.dt / 2,
            rho0=lambda: self.run.rho0,
            home=lambda: jnp.zeros(self.n_joints) if self.reference_home is None else self.reference_home,
            bounds=lambda: bounds,
        )
        ctrl = entry.build(model, self.make_gains(p), values, **{k: context[k]() for k in entry.needs})
        if not isinstance(ctrl, AbstractController):
            raise ValueError(
                f"controller {kind!r}: its factory returned {type(ctrl).__name__}, not an arfbl_jax.AbstractController"
            )
        return ctrl if self.residual.policy is None else WithResidual(ctrl, self.residual_policy(), model)

    def residual_policy(self) -> ResidualPolicy | None:
        """The policy of ``[residual]`` (read once per file version), or ``None``."""
        path = self.residual.policy
        if path is None:
            return None
        try:
            return _policy(str(Path(path).resolve()), os.stat(path).st_mtime_ns)
        except (OSError, ValueError) as err:
            raise ConfigError(f"residual.policy: {err}") from None

    def simulate(
        self,
        plant: AbstractModel,
        controller: AbstractController,
        reference: SinusoidReference,
        params: Params | None = None,
        *,
        key: PRNGKeyArray | None = None,
        throw: bool = True,
    ) -> Solution:
        """:func:`arfbl_jax.simulate` with this experiment's ``e0`` (from ``params``),
        horizon, integrator, loop and divergence threshold; the loop's noise from
        ``key`` (default: ``loop.seed``'s).  Compiled once per horizon and integrator:
        runs that differ in a value (a gain, ``e0``, the noise) share the program."""
        p = self.make_params() if params is None else params
        return _simulate(
            plant,
            controller,
            reference,
            e0=jnp.asarray(p.e0, dtype=float),
            t1=self.run.t1,
            integrator=self.make_integrator(),
            divergence_threshold=jnp.asarray(self.run.divergence_threshold, dtype=float),
            loop=self.make_loop(p),
            key=jax.random.key(self.loop.seed) if key is None else key,
            throw=throw,
        )

    def make_loop(self, params: Params | None = None) -> Loop:
        """``[loop]``, with the noise level of ``params``; its saturation smoothed as
        the switching law is."""
        p = self.make_params() if params is None else params
        lp = self.loop
        limit = None if lp.torque_limit is None else jnp.asarray(lp.torque_limit, dtype=float)
        return Loop(
            control_dt=lp.control_dt,
            delay=lp.delay,
            q_noise=p.q_noise,
            qdot_noise=jnp.asarray(lp.qdot_noise, dtype=float),
            encoder_counts=lp.encoder_counts,
            velocity=lp.velocity,
            cutoff=lp.cutoff,
            torque_limit=limit,
            switching=self.make_switching(p),
        )

    def make_gains(self, params: Params) -> Gains:
        """The PD gains and Lyapunov weight of ``params`` (``kd = None``: ``2 sqrt(kp)``)."""
        kd = 2 * jnp.sqrt(params.kp) if params.kd is None else params.kd
        n = self.n_joints
        return Gains(jnp.broadcast_to(params.kp, (n,)), jnp.broadcast_to(kd, (n,)), params.p)

    def rfbl_rho_limit(self, params: Params | None = None) -> Float[Array, ""] | None:
        """:func:`rfbl_rho_limit` at this experiment's step for the gains and ``eps`` of
        ``params`` (default: the settings'); ``None`` unless the closed loop runs on a
        fixed RK4 step (adaptive steps, other methods and sampled loops have other limits)."""
        i = self.integrator
        if i.adaptive or i.solver != "rk4" or self.loop.control_dt is not None:
            return None
        p = self.make_params("rfbl") if params is None else params
        return rfbl_rho_limit(self.make_gains(p), p.eps, i.dt)

    def make_switching(self, params: Params) -> Switching:
        """``[switching]`` with the temperature of ``params``."""
        s = self.switching
        return Switching(s.law, params.temperature, s.vdot_scale, s.kernel)

    def build_controller(self, plant: AbstractModel, model: AbstractModel, reference) -> AbstractController:
        """``run.controller`` with ``model``, and its bounds for ``plant`` and ``reference``
        if it needs them."""
        needs = controller_entry(self.run.controller).needs
        bounds = self.make_bounds(plant, model, reference) if "bounds" in needs else None
        return self.make_controller(model, bounds=bounds)

    def build(self) -> tuple[AbstractModel, AbstractController, SinusoidReference]:
        """The plant, controller (``run.controller``) and reference of this run."""
        plant = self.make_plant()
        reference = self.make_reference()
        return plant, self.build_controller(plant, self.make_model(self.make_arm()), reference), reference


def check_model(key: str, kind: str, gp: bool, settings: "ControllerSettings | None" = None, where="", axes=()) -> None:
    """``ConfigError`` naming ``key`` if the controller ``kind`` cannot use the model
    (``gp``: a GP model; else an analytic one), or naming ``where.name`` if a parameter
    that needs a GP model (:class:`Param` ``needs_gp``) is above 0 in ``settings`` or
    is one of the sweep ``axes`` without one.  (A single run's base model may be a
    sweep's base, whose draws bring GP models: its factory refuses such a parameter.)"""
    entry = controller_entry(kind)
    if entry.model == "gp" and not gp:
        raise ConfigError(f"{key} = {kind}: needs a GP model with its posterior variance (model.kind = gp)")
    if entry.model == "rigid_body" and gp:
        raise ConfigError(f"{key} = {kind}: needs a model linear in its parameters, not a GP model")
    for name, p in entry.params.items():
        if p.needs_gp and not gp and settings is not None and (name in axes or settings.value(kind, name) > 0):
            raise ConfigError(f"{where}.{name}: {kind}'s {name} above 0 needs a GP model (model.kind = gp)")


def _prefixed(message: str, where: str) -> str:
    """A section's error message with the section's place in the file (``base.controller``)."""
    return f"{where}{message[len('controller') :]}" if message.startswith("controller.") else message


def _replaced(section, values: dict):
    """A settings section with some keys replaced (and checked again)."""
    return section.replaced(**values) if hasattr(section, "replaced") else dataclasses.replace(section, **values)


# Compiled once per horizon and integrator: e0, the threshold and the loop's noise are traced.
_simulate = persistent_jit(simulate)


@persistent_jit
def _fit_gp(data, key, n_restarts, max_iters, gtol):
    return fit_gp(data, key=key, n_restarts=n_restarts, max_iters=max_iters, gtol=gtol)
