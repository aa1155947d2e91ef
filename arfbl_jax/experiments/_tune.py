"""Tuning of a controller's parameters (any subset of the registered parameters of
``base.run.controller``, such as ARFBL's ``k_rho``, ``eps``, ``eps1``, ``sigma``,
``k_dec``, and of ``kp`` and ``kd`` per joint and ``p``) on any arm: by gradient
through the smoothed closed loop, or by a black-box tuner (CMA-ES, random search, TPE)
on the hard law; evaluated on held-out draws with the paper's hard law, against the
defaults and optionally the best point of a grid.

Training and test draws (reference and perturbed model) are a sweep's draws
(:class:`arfbl_jax.Sampler`): draw ``r`` of seed ``s`` is ``fold_in(key(s), r)``;
run ``i`` of a tuner trains on seed ``seed + 2 i``, every run is tested on ``seed + 1``.
"""

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from ..controllers._registry import controller_entry, spec_folder
from ..controllers._residual import ResidualPolicy, SurrogateGradient, WithResidual
from ..core._files import check_writable, new_figure, save_figure, write_text
from ..core._style import ONE_COLUMN, TWO_COLUMNS, styled
from ._experiment import PLANT_PARAMS, Experiment, check_controller, param_names, param_setting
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
)
from ._sweep import Axis, RandomAxis, Sampler, SweepSettings, SweepSpec, open_sweep, random_axes, run_sweep

if TYPE_CHECKING:
    from matplotlib.figure import Figure

# The gains' default search boxes; a controller parameter's is its registration's
# (arfbl_jax.Param.box, else its range).
GAINS_BOX = {"kp": (1.0, 1e4), "kd": (0.1, 1e3), "p": (1e-1, 1e6)}
PER_JOINT = ("kp", "kd")  # tuned one value per joint
Method = Literal["gradient", "cmaes", "random", "bayes"]
# Forward mode's cost grows with the number of coordinates, reverse mode's does not:
# forward was the faster one at every count measured, up to 16 (docs/benchmarks.md).
REVERSE_ABOVE = 16


class TuneError(ValueError):
    """The descent cannot go on (its gradient is unusable where it starts)."""


@dataclass(frozen=True)
class TuneSettings(Section):
    name = "tune"
    parameters: tuple[str, ...] = setting(
        ("k_rho", "eps"),
        "parameters to tune: kp, kd (one value per joint), p and the registered parameters of base.run.controller",
    )
    linear: tuple[str, ...] = setting((), "tuned parameters searched in linear space (the others: log space)")
    method: Method | tuple[Method, ...] = setting(
        "gradient", "tuner, or list of tuners, to run: gradient, cmaes, random, bayes"
    )
    repeats: int = setting(
        1, "runs of each tuner; run i trains on seed + 2 i and draws its random numbers from seed i", **at_least(1)
    )
    train_trajectories: int = setting(16, "training draws (seed)", **at_least(1))
    check_trajectories: int | None = setting(
        None,
        "draws of the training seed the starts' results are compared on with the hard law "
        "(the training draws, then fresh ones; default train_trajectories)",
        **at_least(1),
    )
    test_trajectories: int = setting(256, "held-out draws (seed + 1) of the evaluation", **at_least(2))
    seed: int = setting(0, "training seed", **SEED)
    objective: Literal["mean", "cvar"] = setting(
        "mean", "aggregate of the draws' costs: their mean, or their CVaR (mean of the worst cvar_alpha of them)"
    )
    cvar_alpha: float = setting(
        0.2, "the fraction of worst draws CVaR averages", check=lambda v: 0 < v <= 1, allowed="in (0, 1]"
    )
    effort_weight: float = setting(0.0, "cost weight of mean ||tau||^2", **NONNEGATIVE)
    tv_weight: float = setting(0.0, "cost weight of tau's total variation per second", **NONNEGATIVE)
    torque_weight: float = setting(
        0.0, "cost weight of sum_i relu(peak |tau_i| / torque_limit_i - 1)^2 (a constraint as a penalty)", **NONNEGATIVE
    )
    torque_limit: float | tuple[float, ...] | None = setting(
        None, "torque limits of torque_weight [N m], one or per joint", **POSITIVE
    )
    layer_weight: float = setting(
        0.0,
        "cost weight of relu(max ||z|| over t >= 0.75 T / eps - 1)^2: z in the boundary layer at the end",
        **NONNEGATIVE,
    )
    perturbation_delta: float = setting(
        0.2, "each draw's model: parameters x U[1 - delta, 1 + delta]", **half_open(0, 1)
    )
    # The gradient tuner.
    steps: int = setting(40, "gradient: adam steps per start (cosine schedule)", **at_least(1))
    learning_rate: float = setting(0.15, "gradient: adam's initial step in search coordinates", **POSITIVE)
    patience: int = setting(8, "gradient: stop a start after this many steps without a lower loss", **at_least(1))
    temperature: float = setting(0.1, "gradient: smoothing of the switches", **POSITIVE)
    mode: Literal["forward", "reverse", "auto"] = setting(
        "auto",
        f"gradient: forward (jacfwd, per-draw gradients) or reverse mode; auto: reverse above {REVERSE_ABOVE} "
        "coordinates",
    )
    max_log_gradient: float = setting(
        10.0, "gradient: a draw with |d log cost / d x| above it is screened out of that step", **POSITIVE
    )
    kernel: Literal["sigmoid", "smoothstep"] = setting("smoothstep", "gradient: smoothing kernel")
    vdot_scale: float = setting(30.0, "gradient: V_dot's smoothing scale", **POSITIVE)
    max_screened_fraction: float = setting(
        0.125,
        "gradient: more screened draws than this fraction: the step is undone (unless the loss is the lowest yet)",
        **half_open(0, 0.5),
    )
    # The black-box tuners.
    budget: int = setting(
        1024, "cmaes, random, bayes: trajectories each run may simulate (candidates x training draws)", **at_least(1)
    )
    population: int = setting(
        8, "cmaes, random, bayes: candidates simulated together (CMA-ES's population size)", **at_least(2)
    )
    cmaes_sigma: float = setting(0.2, "cmaes: initial step size, in units of the search box's width", **POSITIVE)

    @property
    def methods(self) -> tuple[str, ...]:
        return (self.method,) if isinstance(self.method, str) else self.method

    def gradient_mode(self, dimension: int) -> str:
        if self.mode != "auto":
            return self.mode
        return "reverse" if dimension > REVERSE_ABOVE else "forward"


@dataclass(frozen=True)
class LearnSettings(Section):
    name = "learn"
    steps: int = setting(200, "train: adam steps at most", **at_least(1))
    learning_rate: float = setting(1e-3, "train: adam's step", **POSITIVE)
    clip: float = setting(1.0, "train: the gradient is clipped to this global norm", **POSITIVE)
    check_every: int = setting(10, "train: steps between checks on the check draws", **at_least(1))
    patience: int = setting(5, "train: checks without a lower cost before training stops", **at_least(1))
    surrogate: str | None = setting(
        None,
        "train: a stateless registered controller (fbl) whose derivatives stand in for base.run.controller's "
        "in the training batches (straight through; the values stay the controller's)",
    )
    window: float | None = setting(
        None,
        "train: truncated backpropagation, the gradient through the state cut every this many seconds "
        "(integrator.gradient_window of the training batches; a multiple of base.integrator.save_dt)",
        **POSITIVE,
    )
    width: int = setting(64, "the policy's hidden layers' width", **at_least(1))
    depth: int = setting(2, "the policy's hidden layers", **at_least(1))
    out_scale: float = setting(10.0, "the correction an output of 1 means [rad/s^2]", **POSITIVE)
    es_population: int = setting(8, "es: antithetic pairs a generation", **at_least(1))
    es_sigma: float = setting(0.02, "es: the weights' perturbation", **POSITIVE)
    es_learning_rate: float = setting(1e-2, "es: adam's step on the estimated gradient", **POSITIVE)
    es_factor: float = setting(
        10.0, "es: trajectories it may simulate, as a multiple of the policy's training", **POSITIVE
    )


@dataclass(frozen=True)
class Space:
    """The search coordinates ``x`` of the tuned parameters: one per parameter, one per
    joint for ``kp`` and ``kd``.  A log-space parameter's coordinate is ``log(value)``;
    a linear one's is its value in tenths of its range, so that a step in either is of
    a similar relative size.  Hashable: a static argument of jitted functions."""

    names: tuple[str, ...]
    sizes: tuple[int, ...]
    log: tuple[bool, ...]  # per parameter
    lo: tuple[float, ...]  # per parameter, in its units
    hi: tuple[float, ...]

    @property
    def dimension(self) -> int:
        return sum(self.sizes)

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(n if s == 1 else f"{n}[{j}]" for n, s in zip(self.names, self.sizes) for j in range(s))

    def _scale(self, i):
        return 1.0 if self.log[i] else (self.hi[i] - self.lo[i]) / 10

    def _per_coordinate(self):
        scale = [self._scale(i) for i in range(len(self.names))]
        return np.repeat(self.log, self.sizes), np.repeat(scale, self.sizes)

    def values(self, x) -> dict:
        """The parameters' values at ``x`` (traceable)."""
        out, at = {}, 0
        for i, (name, size) in enumerate(zip(self.names, self.sizes)):
            seg = x[at : at + size]
            v = jnp.exp(seg) if self.log[i] else seg * self._scale(i)
            out[name] = v[0] if size == 1 else v
            at += size
        return out

    def native(self, x) -> np.ndarray:
        """Coordinates (last axis) as the parameters' values, one per coordinate."""
        log, scale = self._per_coordinate()
        return np.where(log, np.exp(np.where(log, x, 0.0)), np.asarray(x) * scale)

    def from_native(self, v) -> np.ndarray:
        """The inverse of :meth:`native`."""
        log, scale = self._per_coordinate()
        return np.where(log, np.log(np.where(log, v, 1.0)), np.asarray(v) / scale)

    def coordinates(self, values: dict) -> np.ndarray:
        """``x`` of a table of values (a number per parameter, or one per joint)."""
        flat = [np.broadcast_to(np.asarray(values[n], float), (s,)) for n, s in zip(self.names, self.sizes)]
        return self.from_native(np.concatenate(flat))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Each coordinate's lower and upper bound."""
        return self.from_native(np.repeat(self.lo, self.sizes)), self.from_native(np.repeat(self.hi, self.sizes))

    def native_box(self) -> list[tuple[str, float, float, bool]]:
        """Per coordinate: its label, bounds in the parameter's units, and whether log-scaled."""
        per = [(lo, hi, g) for lo, hi, g, s in zip(self.lo, self.hi, self.log, self.sizes) for _ in range(s)]
        return [(label, *c) for label, c in zip(self.labels, per)]

    def clip(self, x):
        lo, hi = self.bounds()
        return jnp.clip(x, lo, hi)

    def record(self, x) -> dict[str, float]:
        """``x`` as a flat table of values, one per label."""
        return dict(zip(self.labels, map(float, self.native(np.asarray(x)))))

    def as_settings(self, x) -> dict:
        """``x`` as settings' values: numbers, lists per joint."""
        return {n: np.asarray(v).tolist() for n, v in self.values(np.asarray(x)).items()}


@dataclass(frozen=True)
class TuneSpec:
    """A tuning: the `[tune]` settings, optional search bounds per parameter
    (`[tune.bounds]`), an optional grid over exactly the tuned parameters, and the base
    experiment (`[base.*]`).

    `tune.starts` lists further starting points of the gradient tuner as tables of some
    tuned parameters (`starts = [{k_rho = 4000.0}]`), the rest at the defaults."""

    tune: TuneSettings = field(default_factory=TuneSettings)
    starts: tuple[tuple[tuple[str, float | tuple[float, ...]], ...], ...] = ()
    bounds: tuple[tuple[str, tuple[float, float]], ...] = ()
    grid: tuple[Axis, ...] = ()
    random: tuple[RandomAxis, ...] = ()
    ood: tuple[tuple[str, tuple[tuple[str, float], ...]], ...] = ()
    learn: LearnSettings = field(default_factory=LearnSettings)
    base: Experiment = field(default_factory=Experiment)
    schema_notes = (
        """
`tune.bounds`: a table of `[lower, upper]` per tuned parameter (default: """
        + ", ".join(f"`{k}` in [{lo:g}, {hi:g}]" for k, (lo, hi) in GAINS_BOX.items())
        + """, a controller parameter's box as registered, e.g. ARFBL's `k_rho` in [1, 1e6],
`eps` in [0.001, 10]); lower > 0 in log space, >= 0 in linear space. The tuned
controller is `base.run.controller`.
`tune.starts`: a list of tables, each giving some of the tuned parameters inside their bounds
(a number, or one per joint for kp and kd).
`[grid]` (optional): one list of values per tuned parameter, no other axis; scalar
parameters only.
`[random]` (optional): random axes of every draw, training, check and held-out alike, as
a sweep's (`payload_mass = {uniform = [0.0, 2.0]}`).
`[ood.NAME]` (optional): out-of-distribution scenarios of the held-out evaluation, each a
table of fixed values of `arfbl_jax.Params` fields (`[ood.heavy] payload_mass = 3.0`):
the held-out draws again, those fields set (a random axis of the same name replaced)."""
    )

    def __post_init__(self):
        t = self.tune
        n = self.base.n_joints
        names = t.parameters
        kind = self.base.run.controller
        tunable = (*GAINS_BOX, *controller_entry(kind).params)
        if not names or len(set(names)) < len(names) or set(names) - set(tunable):
            raise ConfigError(
                f"tune.parameters: a non-empty list of distinct names from {', '.join(tunable)} "
                f"(those of base.run.controller = {kind!r}), got {list(names)}"
            )
        if set(t.linear) - set(names):
            raise ConfigError(f"tune.linear: names among tune.parameters {list(names)}, got {list(t.linear)}")
        if not t.methods:
            raise ConfigError("tune.method: name at least one tuner")
        if len(set(t.methods)) < len(t.methods):
            raise ConfigError(f"tune.method: distinct tuners, got {list(t.methods)}")
        if t.check_trajectories is None:
            object.__setattr__(self, "tune", dataclasses.replace(t, check_trajectories=t.train_trajectories))
        elif t.check_trajectories < t.train_trajectories:
            raise ConfigError(
                f"tune.check_trajectories: must be >= train_trajectories = {t.train_trajectories} "
                f"(the training draws come first), got {t.check_trajectories}"
            )
        if set(t.methods) - {"gradient"} and t.budget < t.population * t.train_trajectories:
            raise ConfigError(
                f"tune.budget: at least population x train_trajectories = {t.population * t.train_trajectories} "
                f"(one batch of candidates), got {t.budget}"
            )
        if t.layer_weight > 0 and "eps" not in controller_entry(kind).params:
            raise ConfigError(f"tune.layer_weight: needs a controller with a boundary layer eps; {kind!r} has none")
        if t.torque_weight > 0 and t.torque_limit is None:
            raise ConfigError("tune.torque_limit: needed with torque_weight > 0 (a number or one per joint)")
        if isinstance(t.torque_limit, tuple) and len(t.torque_limit) != n:
            raise ConfigError(f"tune.torque_limit: a number or {n} values, got {list(t.torque_limit)}")
        for name, (lo, hi) in self.bounds:
            if name not in names:
                raise ConfigError(f"tune.bounds.{name}: bounds for a tuned parameter among {list(names)}")
            if not (math.isfinite(hi) and (lo >= 0 if name in t.linear else lo > 0) and lo < hi):
                space = "linear: 0 <= lower" if name in t.linear else "log: 0 < lower"
                raise ConfigError(f"tune.bounds.{name}: [lower, upper] with {space} < upper, got {[lo, hi]}")
        space = self.space()
        for i, start in enumerate(self.starts):
            if not start or {k for k, _ in start} - set(names):
                raise ConfigError(
                    f"tune.starts[{i}]: a table of values for some of the tuned parameters "
                    f"{list(names)}, e.g. {{k_rho = 10000.0}}; got {dict(start)!r}"
                )
            for name, value in start:
                self._check_in_box(f"tune.starts[{i}].{name}", name, value, space)
        defaults = self.defaults()
        for name in names:
            where = ".".join(param_setting(name))
            self._check_in_box(f"tune.parameters: {name} starts at base.{where}", name, defaults[name], space, where)
        if self.learn.surrogate is not None:
            check_controller("learn.surrogate", self.learn.surrogate)
        self.windowed_base(self.learn.window)
        for a in self.random:
            if a.name in names:
                raise ConfigError(f"random.{a.name}: {a.name} is tuned (tune.parameters), not drawn")
        for scenario, values in self.ood:
            if not values:
                raise ConfigError(f"ood.{scenario}: a table of fixed values, e.g. {{payload_mass = 3.0}}")
            for k, v in values:
                if k in names:
                    raise ConfigError(f"ood.{scenario}.{k}: {k} is tuned (tune.parameters), not fixed")
                if k not in param_names():
                    raise ConfigError(
                        f"ood.{scenario}.{k}: not a parameter of a draw; allowed: {', '.join(param_names())}"
                    )
                self.base.check_param(k, v, f"ood.{scenario}.{k}")
            self.draws(0, overrides=values)
        if not self.grid:
            self.draws(0)  # the random axes pass the run's checks
        if self.grid:
            if {a.name for a in self.grid} != set(names) or len(self.grid) != len(names):
                raise ConfigError(f"[grid] must give values for exactly the tuned parameters {list(names)}")
            if set(names) & set(PER_JOINT):
                raise ConfigError("[grid]: kp and kd are tuned per joint; a grid covers scalar parameters only")
            self.draws(0, self.grid)  # the grid's values pass the run's checks

    def _check_in_box(self, key, name, value, space, setting_at=None):
        lo, hi = space.lo[space.names.index(name)], space.hi[space.names.index(name)]
        v = np.asarray(value, float)
        if name in PER_JOINT and v.ndim == 1 and len(v) != self.base.n_joints:
            raise ConfigError(f"{key}: a number or {self.base.n_joints} values (one per joint), got {v.tolist()}")
        if name not in PER_JOINT and v.ndim:
            raise ConfigError(f"{key}: a number, got {v.tolist()}")
        if not np.all((lo <= v) & (v <= hi)):
            fix = f", outside its box [{lo:g}, {hi:g}]; set base.{setting_at}" if setting_at else ""
            raise ConfigError(f"{key} = {v.tolist()}{fix or f': must be in [{lo:g}, {hi:g}]'}")

    def windowed_base(self, window: float | None) -> Experiment:
        """The base experiment whose runs cut their derivatives every ``window`` seconds
        (``[learn] window``; none: the base itself)."""
        if window is None:
            return self.base
        try:
            return self.base.replace(integrator={"gradient_window": window})
        except ConfigError as err:
            raise ConfigError(f"learn.window = {window}: {err}") from None

    @classmethod
    def from_dict(cls, raw: dict) -> "TuneSpec":
        if not isinstance(raw, dict):
            raise ConfigError("a tune spec must be a table")
        allowed = ("tune", "grid", "random", "ood", "learn", "base")
        for section in raw:
            if section not in allowed:
                raise ConfigError(f"unknown section [{section}]; allowed: {', '.join(allowed)}")
            if not isinstance(raw[section], dict):
                raise ConfigError(f"[{section}] must be a table")
        tune = dict(raw.get("tune", {}))
        starts = tune.pop("starts", [])
        if not isinstance(starts, list) or not all(isinstance(s, dict) for s in starts):
            raise ConfigError(f"tune.starts: a list of tables, e.g. [{{k_rho = 10000.0}}], got {starts!r}")
        starts = tuple(
            tuple((k, convert(f"tune.starts[{i}].{k}", v, float | tuple[float, ...])) for k, v in s.items())
            for i, s in enumerate(starts)
        )
        bounds = tune.pop("bounds", {})
        if not isinstance(bounds, dict):
            raise ConfigError(f"tune.bounds: a table of [lower, upper] per parameter, got {bounds!r}")
        bounds = tuple((k, convert(f"tune.bounds.{k}", v, tuple[float, ...])) for k, v in bounds.items())
        for k, v in bounds:
            if len(v) != 2:
                raise ConfigError(f"tune.bounds.{k}: [lower, upper], got {list(v)}")
        ood = []
        for scenario, values in raw.get("ood", {}).items():
            if not isinstance(values, dict):
                raise ConfigError(f"ood.{scenario}: a table of fixed values, e.g. {{payload_mass = 3.0}}")
            ood.append((scenario, tuple((k, convert(f"ood.{scenario}.{k}", v, float)) for k, v in values.items())))
        return cls(
            tune=from_dict(TuneSettings, tune, "tune"),
            starts=starts,
            bounds=bounds,
            grid=tuple(Axis(k, convert(f"grid.{k}", v, tuple[float, ...])) for k, v in raw.get("grid", {}).items()),
            random=random_axes(raw.get("random", {})),
            ood=tuple(ood),
            learn=from_dict(LearnSettings, raw.get("learn", {}), "learn"),
            base=from_dict(Experiment, raw.get("base", {}), "base"),
        )

    @classmethod
    def load(cls, path) -> "TuneSpec":
        """Read a tuning spec (TOML)."""
        with spec_folder(Path(path).resolve().parent):
            return cls.from_dict(read_toml(path))

    def space(self) -> Space:
        t, params = self.tune, controller_entry(self.base.run.controller).params
        box = {**GAINS_BOX, **{k: p.search_box for k, p in params.items()}, **dict(self.bounds)}
        names = t.parameters
        for n in names:
            lo, hi = box[n]
            if not (math.isfinite(lo) and math.isfinite(hi) and (lo >= 0 if n in t.linear else lo > 0)):
                raise ConfigError(
                    f"tune.bounds.{n}: {n}'s box [{lo:g}, {hi:g}] is not a finite one (positive in log space); "
                    "give tune.bounds"
                )
        return Space(
            names=names,
            sizes=tuple(self.base.n_joints if n in PER_JOINT else 1 for n in names),
            log=tuple(n not in t.linear for n in names),
            lo=tuple(float(box[n][0]) for n in names),
            hi=tuple(float(box[n][1]) for n in names),
        )

    def draws(self, seed: int, grid=(), law: str | None = None, trajectories: int = 1, overrides=()) -> SweepSpec:
        """The sweep of the tuned controller whose draws this tuning trains, checks and
        tests on; ``overrides`` (``(name, value)`` pairs, an ``[ood]`` scenario's) fix
        some of its parameters, in place of a random axis of the same name."""
        base = self.base if law is None else self.base.replace(switching={"law": law})
        sweep = SweepSettings(
            trajectories=trajectories,
            chunk_size=min(trajectories, 4096),
            seed=seed,
            controllers=(self.base.run.controller,),
            perturbation_delta=self.tune.perturbation_delta,
        )
        fixed = dict(overrides)
        random = tuple(a for a in self.random if a.name not in fixed)
        grid = (*grid, *(Axis(k, (v,)) for k, v in fixed.items()))
        return SweepSpec(sweep=sweep, grid=grid, random=random, base=base)

    def defaults(self) -> dict:
        """Where every tuner starts: the base experiment's values (kp and kd one per
        joint; a controller parameter set to 0, such as ``eps1``, at 1e-3 or its box's
        lower end: a start in log space)."""
        b, n = self.base, self.base.n_joints
        kp = np.broadcast_to(np.asarray(b.gains.kp, float), (n,))
        kd = 2 * np.sqrt(kp) if b.gains.kd is None else np.broadcast_to(np.asarray(b.gains.kd, float), (n,))
        values = dict(kp=kp, kd=kd, p=b.gains.p)
        for k, param in controller_entry(b.run.controller).params.items():
            v = b.controller.value(b.run.controller, k)
            values[k] = v if v != 0 else max(1e-3, param.search_box[0])
        return {k: values[k] for k in self.tune.parameters}


@dataclass(frozen=True)
class CostTerms:
    """What a trajectory's cost and the objective are made of: the part of ``[tune]``
    a compiled batch depends on (the tuners' settings never recompile it)."""

    effort_weight: float
    tv_weight: float
    torque_weight: float
    torque_limit: float | tuple[float, ...] | None
    layer_weight: float
    objective: str
    cvar_alpha: float

    @classmethod
    def of(cls, t: TuneSettings) -> "CostTerms":
        return cls(**{f.name: getattr(t, f.name) for f in dataclasses.fields(cls)})


def trajectory_cost(t: CostTerms | TuneSettings, mean_e2, mean_tau2, tv_per_s, peak_tau, max_z_q4, eps):
    """One trajectory's cost from its metrics (simulated, or read from a sweep store):
    tracking, effort and chattering terms and the constraints' penalties."""
    cost = mean_e2 + t.effort_weight * mean_tau2 + t.tv_weight * tv_per_s
    if t.torque_weight:
        over = jax.nn.relu(peak_tau / jnp.asarray(t.torque_limit) - 1)
        cost = cost + t.torque_weight * jnp.sum(over**2, axis=-1)
    if t.layer_weight:
        cost = cost + t.layer_weight * jax.nn.relu(max_z_q4 / eps - 1) ** 2
    return cost


def aggregate(t: CostTerms | TuneSettings, costs, axis=-1):
    """The objective of the draws' costs (along ``axis``): their mean, or their CVaR at
    ``cvar_alpha`` (the mean of the worst ``ceil(alpha n)``; NaN sorts last, so a
    non-finite draw makes it NaN)."""
    xp = jnp if isinstance(costs, jax.Array) else np
    if t.objective == "mean":
        return xp.mean(costs, axis=axis)
    k = _cvar_count(t, costs.shape[axis])
    return xp.mean(xp.take(xp.sort(costs, axis=axis), xp.arange(-k, 0), axis=axis), axis=axis)


def _cvar_count(t, n: int) -> int:
    """How many of ``n`` draws CVaR averages: ``ceil(alpha n)`` (alpha n = 2.0000001 is 2)."""
    return max(1, math.ceil(t.cvar_alpha * n - 1e-9))


def _draw_weights(t: TuneSettings, costs: np.ndarray) -> np.ndarray:
    """Each draw's weight in the objective's gradient (its subgradient for CVaR)."""
    if t.objective == "mean":
        return np.ones(len(costs))
    k = _cvar_count(t, len(costs))
    w = np.zeros(len(costs))
    w[np.argsort(np.nan_to_num(costs, nan=np.inf))[-k:]] = 1.0
    return w


class BatchCost(eqx.Module):
    """Each draw's cost (:func:`trajectory_cost`) of the tuned controller with given parameter values,
    on fixed draws, with the switching law ``law`` smoothed as ``[tune]`` says; each
    draw's status and tracking cost (``mean ||e||^2``)."""

    terms: CostTerms = eqx.field(static=True)
    experiment: Experiment = eqx.field(static=True)
    surrogate: str | None = eqx.field(static=True)  # a controller whose derivatives stand in for the tuned one's
    plant: eqx.Module | None  # the true arm when no draw changes it; else each draw's is made from its axes
    refs: eqx.Module
    models: eqx.Module
    keys: jax.Array  # each draw's measurement noise
    axes: dict[str, jax.Array]  # each draw's values of the random axes and the fixed ones (an [ood] scenario)

    @classmethod
    def make(cls, spec: TuneSpec, seed: int, n: int, law: str, overrides=()) -> "BatchCost":
        """The first ``n`` draws of ``seed``, the parameters ``overrides`` fixed."""
        return cls.of(spec, spec.draws(seed, overrides=overrides).sampler(), jnp.arange(n), law)

    @classmethod
    def of(cls, spec: TuneSpec, sampler: Sampler, index, law: str, surrogate: str | None = None) -> "BatchCost":
        """The draws ``index`` of ``sampler`` (one of ``spec.draws``); the controller's
        derivatives ``surrogate``'s if given (:class:`arfbl_jax.SurrogateGradient`)."""
        refs, models, keys, axes = _draws(sampler, spec.base.run.controller, index)
        t = spec.tune
        switching = {"law": law, "temperature": t.temperature, "vdot_scale": t.vdot_scale, "kernel": t.kernel}
        plant = None if set(axes) & set(PLANT_PARAMS) else spec.base.make_plant()
        exp = spec.base.replace(switching=switching)
        return cls(CostTerms.of(t), exp, surrogate, plant, refs, models, keys, axes)

    def __call__(self, values: dict, policy: ResidualPolicy | None = None):
        """Each draw's ``(cost, status, mean ||e||^2)`` with the parameter ``values``, and
        with the learned residual ``policy`` on top of the controller if given."""
        exp = self.experiment

        def one(ref, model, key, axes):
            params = exp.make_params(**axes, **values)
            ctrl = exp.make_controller(model, params)
            if self.surrogate is not None:
                ctrl = SurrogateGradient(ctrl, exp.make_controller(model, params, kind=self.surrogate))
            ctrl = ctrl if policy is None else WithResidual(ctrl, policy, model)
            plant = exp.make_plant(params) if self.plant is None else self.plant
            sol = exp.simulate(plant, ctrl, ref, params, key=key, throw=False)
            m = sol.metrics
            eps = params.controller.get("eps")  # the layer term's (checked there with layer_weight)
            cost = trajectory_cost(self.terms, m.mean_e2, m.mean_tau2, m.tv_per_s, m.peak_tau, m.max_z_q4, eps)
            return cost, sol.status, m.mean_e2

        return jax.vmap(one)(self.refs, self.models, self.keys, self.axes)


@eqx.filter_jit
def _draws(sampler: Sampler, kind: str, index):
    def one(i):
        params, ref, model = sampler.draw(i, kind)
        return ref, model, sampler.noise_key(i), {a: getattr(params, a) for a in sampler.spec.axis_names}

    return jax.vmap(one)(index)


@eqx.filter_jit
def _costs(cost: BatchCost, values: dict):
    return cost(values)


@eqx.filter_jit
def _population_costs(cost: BatchCost, space: Space, xs):
    """Each candidate's (row of ``xs``) costs on every draw: one batch."""
    return jax.vmap(lambda x: cost(space.values(x)))(xs)


@eqx.filter_jit
def _costs_and_gradients(cost: BatchCost, space: Space, x, mode: str):
    """(each draw's cost, gradients in the search coordinates): per draw in forward
    mode, where they come at no extra cost (one tangent per coordinate, batched by
    jacfwd, one shared primal), so a draw whose tangent blew up can be screened out;
    of the objective in reverse mode (one row)."""

    def costs(x):
        c = cost(space.values(x))[0]
        return c, c

    def objective(x):
        c = costs(x)[0]
        return aggregate(cost.terms, c), c

    if mode == "reverse":
        g, c = jax.grad(objective, has_aux=True)(x)
        return c, g[None]
    g, c = jax.jacfwd(costs, has_aux=True)(x)
    return c, g


def tune(spec: TuneSpec, *, seed: int | None = None, progress=True) -> dict:
    """Adam in the search coordinates on the smoothed batch objective, from the
    defaults and from each of ``starts`` (a start gives some parameters, the rest are
    the defaults), each stopped early on its training loss, on the draws of ``seed``
    (default ``tune.seed``).  Returns the loss log and the tuned parameters: a start's
    best point, and with several starts the one whose objective with the hard law is
    lowest on the first ``check_trajectories`` draws of the training seed (the
    training draws, then fresh ones: the descents have fitted the training draws;
    those runs are counted too).

    Safeguards: where the gains make the 1 ms discrete loop unstable in the boundary
    layer (the regime in which the hard law chatters), a draw's tangent grows
    exponentially and its gradient is meaningless (non-finite, or |d log cost / d x|
    above ``max_log_gradient``).  Up to ``max_screened_fraction`` of the draws may be
    such isolated accidents: they are left out of that step's gradient.  More of them
    means the cliff itself (leaving them out would bias the gradient towards it: the
    draws that chatter are the ones left out), so the step is undone and the step
    length halved, and doubled again (up to the schedule's) after each good step: the
    optimiser backs off the chattering cliff instead of being thrown by it, and keeps
    moving along it.  Unless the batch loss, which counts every draw, is the lowest
    yet: past the cliff it rises (the chattering draws' torque variation), so a point
    where it fell is no cliff, however many tangents blew up there.
    """
    t = spec.tune
    seed = t.seed if seed is None else seed
    space = spec.space()
    cost = BatchCost.make(spec, seed, t.train_trajectories, "smooth")
    mode = t.gradient_mode(space.dimension)
    grad_fn = lambda x: _costs_and_gradients(cost, space, jnp.asarray(x), mode)
    log, candidates = [], []
    for i, start in enumerate([(), *spec.starts]):
        x0 = jnp.asarray(space.coordinates({**spec.defaults(), **dict(start)}))
        run, x, value = _descend(t, space, grad_fn, x0, i, progress)
        log += run
        candidates.append({"start": i, "x": np.asarray(x), **space.record(x), "smooth_cost": value})
    n = t.train_trajectories * len(log)
    if len(candidates) > 1:
        # The smoothed loss is a surrogate (at large k_rho it departs from the hard law):
        # the starts' results are compared on the hard law, on more draws than the
        # descents fitted (docs/tuning.md).
        hard = BatchCost.make(spec, seed, t.check_trajectories, "hard")
        for c in candidates:
            c["hard_cost"] = float(aggregate(t, np.asarray(_costs(hard, space.values(jnp.asarray(c["x"])))[0])))
        n += t.check_trajectories * len(candidates)
    best = min(candidates, key=lambda c: np.nan_to_num(c.get("hard_cost", c["smooth_cost"]), nan=np.inf))
    return {
        "tuned": space.as_settings(best["x"]),
        "log": log,
        "starts": [{k: v for k, v in c.items() if k != "x"} for c in candidates],
        "train_cost": best.get("hard_cost", best["smooth_cost"]),
        "train_trajectories": n,
        "iterations": len(log),
        "mode": mode,
    }


def _descend(t, space: Space, grad_fn, x, start, progress):
    """One safeguarded adam run from ``x``: (its log, best x, best training loss)."""
    optim = optax.adam(optax.cosine_decay_schedule(t.learning_rate, t.steps, alpha=0.1))
    state = optim.init(x)
    log, best, best_x, stale, scale, prev = [], math.inf, x, 0, 1.0, None
    bar = tqdm(total=t.steps, desc=f"gradient start {start}", unit="step", disable=not progress, file=sys.stderr)
    for step in range(t.steps):
        costs, grads = map(np.asarray, grad_fn(x))
        value = float(aggregate(t, costs))
        per_draw = len(grads) == len(costs)  # forward mode; reverse mode gives the objective's
        with np.errstate(all="ignore"):
            log_grad = grads / (costs[:, None] if per_draw else value)
            sane = np.all(np.isfinite(log_grad), axis=1) & (np.abs(log_grad).max(axis=1) <= t.max_log_gradient)
        weights = (_draw_weights(t, costs) if per_draw else np.ones(1)) * sane
        # Too many screened draws means the cliff, unless the loss is the lowest yet.
        few = (~sane).sum() <= t.max_screened_fraction * len(sane)
        ok = bool(np.isfinite(value) and weights.sum() > 0 and (few or value < best))
        grad = (
            jnp.asarray((weights[:, None] * np.where(sane[:, None], grads, 0)).sum(0) / weights.sum()) if ok else None
        )
        log.append(
            {
                "start": start,
                "step": step,
                "loss": value,
                "accepted": int(ok),
                "screened": int((~sane).sum()),
                **space.record(x),
            }
        )
        if ok and value < best:
            best, best_x, stale = value, x, 0
        else:
            stale += 1
        bar.set_postfix_str(
            f"loss {value:.6g} best {best:.6g}"
            + ("" if ok else " (rejected)")
            + (f" ({(~sane).sum()} draws screened)" if ok and not sane.all() else ""),
            refresh=False,
        )
        bar.update()
        if stale >= t.patience:
            break
        if not ok:
            if prev is None:
                size = np.abs(np.nan_to_num(log_grad, nan=np.inf)).max(axis=1)
                raise TuneError(
                    f"tune: the gradient at start {start} is unusable (loss {value:.3g}; |d log cost / d x| of "
                    f"{(~sane).sum()} of {len(sane)} {'draws' if per_draw else 'objectives'} above "
                    f"max_log_gradient = {t.max_log_gradient:g}, from {size.min():.3g} to {size.max():.3g}); "
                    "start from other gains or a larger temperature"
                )
            # Back to the last good point; the same adam step, half as long.
            (x, state, grad), scale = prev, scale / 2
        else:
            scale = min(1.0, 2 * scale)  # a trust region: it grows back after a good step
        prev = (x, state, grad)
        updates, state = optim.update(grad, state, x)
        x = space.clip(x + scale * updates)
    bar.close()
    return log, best_x, best


def black_box(spec: TuneSpec, method: str, *, seed: int | None = None, run: int = 0, progress=True) -> dict:
    """A black-box tuner (``"cmaes"``, ``"random"`` or ``"bayes"``) on the hard law's
    batch objective on the training draws of ``seed`` (default ``tune.seed``), within
    ``tune.budget`` trajectories, its random numbers from seed ``run``.  Each
    iteration simulates ``population`` candidates on every training draw in one batch;
    every tuner's first candidate is the defaults (CMA-ES: the mean it starts from).
    The search is in the unit box of the search coordinates (bayes: TPE in the
    parameters' own units, log-scaled where the search is).  Returns the best
    candidate, its training objective and the best objective after each iteration
    against the trajectories simulated so far."""
    t = spec.tune
    seed = t.seed if seed is None else seed
    space = spec.space()
    cost = BatchCost.make(spec, seed, t.train_trajectories, "hard")
    lo, hi = space.bounds()
    u0 = (space.coordinates(spec.defaults()) - lo) / (hi - lo)
    ask, tell = _tuner(method, t, space, u0, run)
    iterations = t.budget // (t.population * t.train_trajectories)
    best, best_u, curve = math.inf, u0, []
    bar = tqdm(total=iterations, desc=f"{method} run {run}", unit="iter", disable=not progress, file=sys.stderr)
    for i in range(iterations):
        us = np.clip(ask(i), 0.0, 1.0)
        costs = np.asarray(_population_costs(cost, space, jnp.asarray(lo + us * (hi - lo)))[0])
        objective = aggregate(t, costs, axis=1)
        objective = np.where(np.isfinite(objective), objective, np.inf)
        tell(us, objective)
        if objective.min() < best:
            best, best_u = float(objective.min()), us[np.argmin(objective)]
        curve.append({"trajectories": (i + 1) * t.population * t.train_trajectories, "best": best})
        bar.set_postfix_str(f"best {best:.6g}", refresh=False)
        bar.update()
    bar.close()
    return {
        "tuned": space.as_settings(lo + best_u * (hi - lo)),
        "train_cost": best,
        "curve": curve,
        "train_trajectories": iterations * t.population * t.train_trajectories,
        "iterations": iterations,
    }


def _tuner(method: str, t: TuneSettings, space: Space, u0: np.ndarray, run: int):
    """``ask(i)``: the candidates of iteration ``i`` (rows, unit box); ``tell(us, objective)``."""
    d, P = space.dimension, t.population
    if method == "cmaes":
        import cmaes

        # Its mean starts at the defaults; its bounds resample candidates until inside,
        # so a non-finite objective is the closed loop's, ranked last.
        es = cmaes.CMA(mean=u0, sigma=t.cmaes_sigma, bounds=np.tile([0.0, 1.0], (d, 1)), population_size=P, seed=run)
        ask = lambda i: np.array([es.ask() for _ in range(P)])
        return ask, lambda us, c: es.tell(list(zip(us, np.minimum(c, 1e300))))
    if method == "random":
        rng = np.random.default_rng(run)
        ask = lambda i: np.vstack([u0[None], rng.uniform(size=(P - 1, d))]) if i == 0 else rng.uniform(size=(P, d))
        return ask, lambda us, c: None
    if method == "bayes":
        import optuna

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        study = optuna.create_study(sampler=optuna.samplers.TPESampler(seed=run, multivariate=True))
        lo, hi = space.bounds()
        box = space.native_box()
        study.enqueue_trial(dict(zip(space.labels, space.native(lo + u0 * (hi - lo)))))
        trials = []

        def ask(i):
            trials[:] = [study.ask() for _ in range(P)]
            native = np.array([[tr.suggest_float(k, a, b, log=g) for k, a, b, g in box] for tr in trials])
            return (space.from_native(native) - lo) / (hi - lo)

        def tell(us, c):
            for tr, v in zip(trials, c):
                study.tell(tr, float(min(v, 1e300)))

        return ask, tell
    raise ValueError(f"tune.method: unknown tuner {method!r}")


def grid_search(spec: TuneSpec, store, *, progress=False) -> dict:
    """Every grid point on the training draws with the hard law, run by the sweep
    engine into ``store`` (resumable: rerunning finishes it); the best point.

    Grid trajectory ``i`` is grid point ``i % G`` on training draw ``i // G``, the same
    draws the gradient tuning uses."""
    t = spec.tune
    n = math.prod(len(a.values) for a in spec.grid) * t.train_trajectories
    sweep = spec.draws(t.seed, spec.grid, law="hard", trajectories=n)
    run_sweep(sweep, store, progress=progress)
    # A store made earlier with more training draws holds these n (the same draws, by
    # index) and more: the grid is decided on exactly the n.
    ds = open_sweep(store)
    ds = ds.isel(trajectory=ds["trajectory"].values < n)
    if ds.sizes["trajectory"] != n:
        raise TuneError(f"{store}: expected {n} grid trajectories, found {ds.sizes['trajectory']}")
    metrics = [ds[k].values for k in ("mean_e2", "mean_tau2", "tv_per_s", "peak_tau", "max_z_q4")]
    kind = spec.base.run.controller
    eps = ds["eps"].values if "eps" in ds else (spec.base.controller.value(kind, "eps") if t.layer_weight else None)
    cost = np.asarray(trajectory_cost(t, *metrics, eps))
    point = ds["grid_point"].values
    costs = np.array([float(aggregate(t, cost[point == g])) for g in range(sweep.n_grid)])
    costs[~np.isfinite(costs)] = np.inf  # a point with a non-finite trajectory is out
    values = np.array(np.meshgrid(*(a.values for a in spec.grid), indexing="ij")).reshape(len(spec.grid), -1).T
    points = [{a.name: float(v) for a, v in zip(spec.grid, row)} for row in values]
    best = int(np.argmin(costs))
    return {"best": points[best], "costs": costs.tolist(), "points": points, "trajectories": n}


def evaluate(spec: TuneSpec, params_sets: dict) -> dict:
    """Held-out objective (hard law) of each parameter set on the test draws, its mean
    tracking cost, and each draw's cost (``"per_draw"``: the same draws for every set,
    for paired comparisons)."""
    t = spec.tune
    cost = BatchCost.make(spec, t.seed + 1, t.test_trajectories, "hard")
    out = {}
    for name, params in params_sets.items():
        c, status, e2 = map(np.asarray, _costs(cost, {k: jnp.asarray(v, float) for k, v in params.items()}))
        failed = int(np.sum(status != 0))
        out[name] = {"cost": float(aggregate(t, c)), "tracking": float(e2.mean()), "failed": failed, **params}
        out[name]["per_draw"] = c
    return out


def paired_ratio(a, b) -> tuple[float, float]:
    """``mean(a) / mean(b)`` of per-draw costs on the same draws, and its standard
    error (delta method: the spread of ``a_i - r b_i``, so what the draws have in
    common cancels)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or a.shape != b.shape:
        raise ValueError(f"paired_ratio needs two equal-length sets of >= 2 costs, got {a.shape} and {b.shape}")
    r = a.mean() / b.mean()
    se = (a - r * b).std(ddof=1) / (math.sqrt(len(a)) * b.mean())
    return float(r), float(se)


def run_tune(spec: TuneSpec, out_dir, *, progress=True) -> dict:
    """The grid search (when the spec has a grid), each tuner's runs and the held-out
    evaluation of every result; writes ``tuned.toml``, ``evaluation.json``,
    ``evaluation.md``, ``progress.csv`` and ``progress.png``, and for the gradient
    tuner ``loss.csv`` and ``loss.png``, to ``out_dir``."""
    out = check_writable(out_dir, folder=True)
    t = spec.tune
    space = spec.space()
    grid = grid_search(spec, out / "grid_store", progress=progress) if spec.grid else None  # resumable: first
    runs = []
    for r in range(t.repeats):
        for method in t.methods:
            start, seed = time.perf_counter(), t.seed + 2 * r
            if method == "gradient":
                result = tune(spec, seed=seed, progress=progress)
            else:
                result = black_box(spec, method, seed=seed, run=r, progress=progress)
            runs.append({"method": method, "run": r, "seed": seed, "seconds": time.perf_counter() - start, **result})
    sets = {"default": {k: np.asarray(v).tolist() for k, v in spec.defaults().items()}}
    if grid:
        sets["grid_best"] = grid["best"]
    sets.update({f"{m['method']} {m['run']}": m["tuned"] for m in runs})
    ev = evaluate(spec, sets)
    default = ev["default"]["cost"]
    methods = {}
    for method in t.methods:
        mine = [m for m in runs if m["method"] == method]
        per_run = [
            {
                "run": m["run"],
                "seed": m["seed"],
                "cost": e["cost"],
                "reduction": default / e["cost"],
                "tracking_reduction": ev["default"]["tracking"] / e["tracking"],
                "trajectories": m["train_trajectories"],
                "iterations": m["iterations"],
                "seconds": m["seconds"],
                "train_objective": m["train_cost"],
                "failed": e["failed"],
                "parameters": m["tuned"],
            }
            for m, e in ((m, ev[f"{method} {m['run']}"]) for m in mine)
        ]
        costs = np.array([r["cost"] for r in per_run])
        methods[method] = {
            "cost": float(costs.mean()),
            "cost_std": float(costs.std(ddof=1)) if len(costs) > 1 else 0.0,
            "reduction": default / float(costs.mean()),
            "tracking_reduction": float(np.mean([r["tracking_reduction"] for r in per_run])),
            "trajectories": float(np.mean([r["trajectories"] for r in per_run])),
            "iterations": float(np.mean([r["iterations"] for r in per_run])),
            "runs": per_run,
        }
    evaluation = {
        "default_cost": default,
        "default_tracking": ev["default"]["tracking"],
        "objective": t.objective if t.objective == "mean" else f"cvar {t.cvar_alpha:g}",
        "parameter_dimension": space.dimension,
        "test_trajectories": t.test_trajectories,
        "methods": methods,
        "parameters": {k: {n: v[n] for n in t.parameters} for k, v in ev.items()},
        "failed_test_trajectories": {k: v["failed"] for k, v in ev.items()},
    }
    gradient = next((m for m in runs if m["method"] == "gradient"), None)
    if gradient:
        evaluation.update(
            tuned_cost=ev["gradient 0"]["cost"],
            tune_trajectories=gradient["train_trajectories"],
            starts=gradient["starts"],
            mode=gradient["mode"],
            temperature=t.temperature,
        )
    if grid:
        evaluation.update(grid_best_cost=ev["grid_best"]["cost"], grid_trajectories=grid["trajectories"])
        if gradient:
            ratio, se = paired_ratio(ev["gradient 0"]["per_draw"], ev["grid_best"]["per_draw"])
            evaluation.update(tuned_vs_grid_best=ratio, tuned_vs_grid_best_se=se)
    first = runs[0]
    fragment = f"# Tuned by arfbl-jax tune ({first['method']}, run 0); paste into a simulate configuration.\n"
    for section in ("controller", "gains"):
        tuned = {k: v for k, v in first["tuned"].items() if param_setting(k)[0] == section}
        if tuned:
            fragment += f"[{section}]\n" + "".join(f"{k} = {v!r}\n" for k, v in tuned.items())
    fragment += f"# The step they were tuned and evaluated with:\n[integrator]\ndt = {spec.base.integrator.dt!r}\n"
    texts = {
        "tuned.toml": fragment,
        "evaluation.json": json.dumps(evaluation, indent=2) + "\n",
        "evaluation.md": _evaluation_table(evaluation, ev, space),
        "progress.csv": "method,run,trajectories,train_objective\n"
        + "".join(f"{m['method']},{m['run']},{x},{y!r}\n" for m in runs for x, y in _curve(m, t)),
    }
    figures = {"progress.png": _progress_figure(runs, methods, t)}
    if gradient:
        keys = ["run", "start", "step", "loss", "accepted", "screened", *space.labels]
        log = [{"run": m["run"], **row} for m in runs if m["method"] == "gradient" for row in m["log"]]
        texts["loss.csv"] = ",".join(keys) + "\n" + "".join(",".join(repr(r[k]) for k in keys) + "\n" for r in log)
        figures["loss.png"] = _loss_figure(gradient["log"])
    _write_outputs(out, texts, figures)
    return evaluation


def _curve(run: dict, t: TuneSettings) -> list[tuple[int, float]]:
    """A run's best training objective against the trajectories simulated so far (the
    gradient tuner's: its smoothed loss, step by step over its starts)."""
    if run["method"] != "gradient":
        return [(c["trajectories"], c["best"]) for c in run["curve"]]
    best, out = math.inf, []
    for k, row in enumerate(run["log"]):
        best = min(best, row["loss"]) if np.isfinite(row["loss"]) else best
        out.append(((k + 1) * t.train_trajectories, best))
    return out


def _evaluation_table(evaluation: dict, ev: dict, space: Space) -> str:
    lines = [
        f"Held-out objective ({evaluation['objective']}) on {evaluation['test_trajectories']} draws, hard law; "
        f"defaults {evaluation['default_cost']:.6g} (tracking cost mean ||e||^2 {evaluation['default_tracking']:.6g}); "
        f"{space.dimension} tuned coordinates.",
        "",
        "| tuner | held-out (mean +- std over runs) | reduction vs defaults | tracking reduction | trajectories "
        "| iterations | runs |",
        "|---|---|---|---|---|---|---|",
    ]
    for method, m in evaluation["methods"].items():
        lines.append(
            f"| {method} | {m['cost']:.6g} +- {m['cost_std']:.2g} | {m['reduction']:.3f} | "
            f"{m['tracking_reduction']:.3f} | {m['trajectories']:.0f} | {m['iterations']:.0f} | {len(m['runs'])} |"
        )
    if "tuned_vs_grid_best" in evaluation:
        lines += [
            "",
            f"Grid best {evaluation['grid_best_cost']:.6g} ({evaluation['grid_trajectories']} trajectories); "
            f"gradient run 0 / grid best = {evaluation['tuned_vs_grid_best']:.4f} "
            f"+- {evaluation['tuned_vs_grid_best_se']:.4f} (standard error over the paired draws).",
        ]
    lines += ["", "| gains | " + " | ".join(space.labels) + " | held-out | failed |"]
    lines.append("|---|" + "---|" * (space.dimension + 2))
    for k, v in ev.items():
        values = space.native(space.coordinates({n: v[n] for n in space.names}))
        lines.append(f"| {k} | " + " | ".join(f"{x:.4g}" for x in values) + f" | {v['cost']:.6g} | {v['failed']} |")
    return "\n".join(lines) + "\n"


def _write_outputs(out: Path, texts: dict[str, str], figures: dict[str, "Figure"]) -> None:
    """Write ``texts`` and ``figures`` (name -> content) to ``out``.  The folder holds
    one run's outputs, never two runs' mixed: the last run's are removed first, so an
    interrupted write leaves some of this run's and none of the last one's."""
    for name in OUTPUTS:
        (out / name).unlink(missing_ok=True)
    for name, text in texts.items():
        write_text(out / name, text)
    for name, fig in figures.items():
        save_figure(fig, out / name)


OUTPUTS = (
    "tuned.toml",
    "evaluation.json",
    "evaluation.md",
    "progress.csv",
    "progress.png",
    "progress.pdf",
    "loss.csv",
    "loss.png",
    "loss.pdf",
)


@styled
def _progress_figure(runs, methods, t) -> "Figure":
    fig = new_figure(figsize=(TWO_COLUMNS, 3.2), layout="tight")
    train, held = fig.subplots(1, 2)
    for i, method in enumerate(methods):
        color = f"C{i}"
        for m in (m for m in runs if m["method"] == method):
            x, y = zip(*_curve(m, t))
            train.loglog(x, y, color=color, alpha=0.6, label=method if m["run"] == 0 else None)
        r = methods[method]["runs"]
        held.loglog([q["trajectories"] for q in r], [q["cost"] for q in r], "o", color=color, label=method)
    train.set_xlabel("trajectories simulated")
    train.set_ylabel("best training objective (gradient: smoothed law)")
    held.set_xlabel("trajectories simulated")
    held.set_ylabel("held-out objective (hard law)")
    train.legend()
    held.legend()
    return fig


@styled
def _loss_figure(log) -> "Figure":
    fig = new_figure(figsize=(ONE_COLUMN * 1.4, 3.0), layout="tight")
    ax = fig.subplots()
    for start in sorted({r["start"] for r in log}):
        run = [r for r in log if r["start"] == start]
        ax.semilogy([r["step"] for r in run], [r["loss"] for r in run], "o-", ms=3, label=f"start {start}")
    ax.legend()
    ax.set_xlabel("step")
    ax.set_ylabel("training loss (smoothed law)")
    return fig
