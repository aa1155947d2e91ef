"""Monte-Carlo and parameter sweeps: batched ``vmap`` over trajectories, streamed to
an on-disk store that survives interruption.

Trajectory ``i`` is defined by its index alone (:meth:`SweepSpec.split`): its static
variant (controller kind x model: the base model, or a GP per draw with each of
``gp_samples`` samples) is ``variants[i % S]``, controller fastest; with
``j = i // S``, its grid point is ``j % G`` and its random draw is ``r = j // G``,
whose randomness is ``fold_in(key(seed), r)``.  So every controller and model sees the
same references, perturbations and GP data sets (paired comparisons; the GP data of
draw ``r`` are one identification trajectory, so data sets of different sizes are
nested; it is fitted once for all the draw's controllers).

Every compiled program runs ``sweep.batch`` trajectories of one variant, whatever the
chunk, so a trajectory's numbers do not depend on the chunk size, on how often the
sweep was interrupted, or on its neighbours in the batch: bit for bit, on one machine
and device count.  Other batch sizes and device counts compile differently and agree
only to the last bits (about 1e-13 relative), which the hard law's chattering can
amplify; ``batch`` is therefore part of the spec a store is checked against.

The store is a folder: ``spec.json`` (the spec and its hash, written first) and
``chunks/FIRST-END.CHECKSUM.nc``, one netCDF file per finished range of trajectories,
written to a temporary name and renamed, so a killed sweep leaves only whole chunks
behind.  The checksum (SHA-256 of the file) is verified on resume (a damaged chunk is
simulated again) and on :func:`open_sweep` (refused).  Every chunk carries the layout
as coordinates: ``variant``, ``grid_point`` and ``draw`` of each trajectory.
"""

import bisect
import contextlib
import dataclasses
import fcntl
import functools
import hashlib
import json
import math
import multiprocessing
import os
import re
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr
from tqdm import tqdm

from ..controllers._registry import controller_entry, load_plugins, spec_folder
from ..core._files import atomic_write, check_writable, to_netcdf
from ..core._process import die_with_parent
from ..core._programs import persistent_jit
from ..core._references import AbstractReference
from ..plants._dynamics import AbstractModel
from ..plants._gp import MIN_SAMPLES, GPModel, fit_gp
from ..sim._io import METRICS, PER_JOINT
from ..sim._simulate import GP_IN_FLOAT32
from ._experiment import (
    Experiment,
    Params,
    _memory,
    check_controller,
    check_model,
    param_names,
    param_setting,
)
from ._schema import (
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

MAX_TRAJECTORIES = 10**9
# Grid axes that change a program's structure, not a traced value: each value compiles
# its own programs.  Name -> the setting it overrides.
STATIC_AXES = {"control_dt": ("loop", "control_dt")}
# Params whose value, when known, selects a cheaper program (no noise draws, no friction
# terms): kept concrete unless they are an axis; so are the controllers' parameters
# declared with static_zero.
_CONCRETE_UNLESS_AXIS = ("q_noise", "viscous", "coulomb", "payload_mass", "t_on", "t_off")


class SweepError(ValueError):
    """A sweep store cannot be used (another spec's, or not a store)."""


class LapackError(SweepError):
    """The sweep's program calls LAPACK and this process has several CPU devices."""


@dataclass(frozen=True)
class SweepSettings(Section):
    name = "sweep"
    trajectories: int = setting(
        1000,
        "trajectories in the sweep (the command line's --trajectories overrides it)",
        check=lambda v: 1 <= v <= MAX_TRAJECTORIES,
        allowed=f"in [1, {MAX_TRAJECTORIES:.0e}]",
    )
    chunk_size: int = setting(4096, "trajectories per chunk (one file); does not change any number", **at_least(1))
    batch: int = setting(
        1024,
        "trajectories per compiled program, of one variant (a chunk's last is padded; so is a GP "
        "fit's). A trajectory's numbers depend on it in the last bits: part of the store's identity",
        **at_least(1),
    )
    seed: int = setting(0, "draw r's randomness is fold_in(key(seed), r)", **SEED)
    controllers: tuple[str, ...] = setting(
        ("arfbl",), "controllers run on every draw: registered names (`arfbl-jax controllers`)"
    )
    models: tuple[Literal["base", "gp"], ...] = setting(
        ("base",), "`base`: the base model (perturbed per draw if perturbation_delta > 0); `gp`: a GP fitted per draw"
    )
    gp_samples: tuple[int, ...] = setting(
        (), "`gp`: one variant per data-set size (default: base.gp.n_samples)", **at_least(MIN_SAMPLES)
    )
    random_reference: bool = setting(True, "a random reference per draw (else the base reference for all)")
    perturbation_delta: float = setting(
        0.0, "per draw, each model parameter x U[1 - delta, 1 + delta] (the `delta` axis)", **half_open(0, 1)
    )


@dataclass(frozen=True)
class StoreSettings(Section):
    name = "store"
    time_series: bool = setting(False, "also store e, tau and rho over time")
    decimate: int = setting(10, "time series: every this many save steps", **at_least(1))


@dataclass(frozen=True)
class Axis:
    """A grid axis: a :class:`Params` field and its values."""

    name: str
    values: tuple[float, ...]


@dataclass(frozen=True)
class RandomAxis:
    """A random axis: a :class:`Params` field drawn per draw from ``U[lo, hi]``, or
    log-uniformly."""

    name: str
    kind: Literal["uniform", "log_uniform"]
    lo: float
    hi: float

    def sample(self, u):
        if self.kind == "uniform":
            return self.lo + (self.hi - self.lo) * u
        return jnp.exp(jnp.log(self.lo) + (jnp.log(self.hi) - jnp.log(self.lo)) * u)


@dataclass(frozen=True)
class SweepSpec:
    """A sweep: a base experiment, its variants (controllers x models), grid and
    random axes over :class:`Params`, the number of draws and the store's options.

    `[grid]` gives axes as lists (`k_rho = [500.0, 2000.0]`), `[random]` as
    `{uniform = [lo, hi]}` or `{log_uniform = [lo, hi]}`; the axes are the fields of
    `arfbl_jax.Params`, each value checked as the setting it overrides. `[base.*]` is a
    run's configuration."""

    sweep: SweepSettings = field(default_factory=SweepSettings)
    grid: tuple[Axis, ...] = ()
    random: tuple[RandomAxis, ...] = ()
    base: Experiment = field(default_factory=Experiment)
    store: StoreSettings = field(default_factory=StoreSettings)
    schema_notes = f"""
`[grid]` and `[random]`: the axes are the fields of `arfbl_jax.Params` and the registered
controllers' parameters (`arfbl-jax controllers`); a value must pass the check of the
setting it overrides (`k_rho` that of `controller.k_rho`, `delta` that of `model.delta`,
...). `[grid]` also takes
{", ".join(f"`{k}` (`{'.'.join(v)}`)" for k, v in STATIC_AXES.items())}: each of its
values compiles programs of its own. Random axes are drawn
in the order of their names, axis n from `fold_in(key, 1000 + n)` of the draw's key."""

    def __post_init__(self):
        sw, base = self.sweep, self.base
        for c in sw.controllers:
            check_controller("sweep.controllers", c)
        if not sw.controllers or len(set(sw.controllers)) < len(sw.controllers):
            raise ConfigError(f"sweep.controllers: a non-empty list of distinct names, got {list(sw.controllers)}")
        for c in sw.controllers:
            base.controller.check_for(c, "base.controller")
        params = param_names()
        grid_names = [a.name for a in self.grid]
        for a in self.grid:
            if a.name not in params and a.name not in STATIC_AXES:
                raise ConfigError(f"unknown grid axis grid.{a.name}; allowed: {', '.join((*params, *STATIC_AXES))}")
            if not a.values:
                raise ConfigError(f"grid.{a.name}: expected a non-empty list of numbers")
            if a.name in STATIC_AXES:
                section, key = STATIC_AXES[a.name]
                for v in a.values:
                    try:
                        base.replace(**{section: {key: v}})
                    except ConfigError as err:
                        raise ConfigError(f"grid.{a.name} = {v}: {err}") from None
            else:  # a parameter's allowed values are an interval (as for a random axis): its ends decide
                if any(math.isnan(v) for v in a.values):
                    raise ConfigError(f"grid.{a.name}: a value is NaN")
                for v in {min(a.values), max(a.values)}:
                    base.check_param(a.name, v, f"grid.{a.name}")
        for a in self.random:
            if a.name not in params:
                raise ConfigError(f"unknown random axis random.{a.name}; allowed: {', '.join(params)}")
            if a.name in grid_names:
                raise ConfigError(f"random.{a.name}: {a.name} is already a grid axis")
            if not a.lo < a.hi or (a.kind == "log_uniform" and a.lo <= 0):
                raise ConfigError(f"random.{a.name}: need lo < hi (and lo > 0 for log_uniform), got [{a.lo}, {a.hi}]")
            for v in (a.lo, a.hi):
                base.check_param(a.name, v, f"random.{a.name}")
        if not sw.models or len(set(sw.models)) < len(sw.models):
            raise ConfigError(f"sweep.models: a non-empty list of distinct 'base', 'gp', got {list(sw.models)}")
        if sw.gp_samples and "gp" not in sw.models:
            raise ConfigError("sweep.gp_samples: given, but sweep.models has no 'gp'")
        if base.model.kind == "gp" and self.perturbed:
            raise ConfigError(
                "sweep.perturbation_delta: model perturbations need an analytic model, not base.model.kind = gp"
            )
        if "gp" in sw.models and {"t_on", "t_off"} & set(self.axis_names):
            raise ConfigError(
                "sweep.models = gp: t_on and t_off cannot be axes (the GP's data are the arm's before it)"
            )
        for c in sw.controllers:
            for m in sw.models:
                gp = m == "gp" or base.model.kind == "gp"
                check_model("sweep.controllers", c, gp, base.controller, "base.controller", self.axis_names)
        if "gp" in sw.models and base.integrator.precision == "float32":
            raise ConfigError(f"sweep.models = gp: base.integrator.precision = float32: {GP_IN_FLOAT32}")
        for key in ("data_file", "model_file"):
            if "gp" in sw.models and getattr(base.gp, key) is not None:
                raise ConfigError(f"sweep.models = gp draws a data set per draw: base.gp.{key} cannot be used")
        need = sw.batch * base.run_bytes(series=self.store.time_series)
        if need > _memory() / 2:
            raise ConfigError(
                f"sweep.batch = {sw.batch}: a batch takes about {need / 2**30:.3g} GiB, more than half of this "
                f"machine's {_memory() / 2**30:.3g} GiB; a smaller batch"
            )
        if "gp" in sw.models and not sw.gp_samples:
            object.__setattr__(self, "sweep", dataclasses.replace(sw, gp_samples=(base.gp.n_samples,)))

    @classmethod
    def from_dict(cls, raw: dict) -> "SweepSpec":
        if not isinstance(raw, dict):
            raise ConfigError("a sweep spec must be a table")
        allowed = ("sweep", "grid", "random", "base", "store")
        for section in raw:
            if section not in allowed:
                raise ConfigError(f"unknown section [{section}]; allowed: {', '.join(allowed)}")
        grid = tuple(Axis(k, convert(f"grid.{k}", v, tuple[float, ...])) for k, v in _table(raw, "grid").items())
        return cls(
            sweep=from_dict(SweepSettings, _table(raw, "sweep"), "sweep"),
            grid=grid,
            random=random_axes(_table(raw, "random")),
            base=from_dict(Experiment, _table(raw, "base"), "base"),
            store=from_dict(StoreSettings, _table(raw, "store"), "store"),
        )

    @classmethod
    def load(cls, path) -> "SweepSpec":
        """Read a sweep spec (TOML)."""
        with spec_folder(Path(path).resolve().parent):
            return cls.from_dict(read_toml(path))

    # -- layout ------------------------------------------------------------------

    @property
    def perturbed(self) -> bool:
        names = {a.name for a in (*self.grid, *self.random)}
        return self.sweep.perturbation_delta > 0 or "delta" in names

    @property
    def variants(self) -> tuple[tuple[str, str, int], ...]:
        """The static variants ``(controller, model, gp_samples)``, controller
        fastest; ``gp_samples`` is 0 for the base model."""
        sw = self.sweep
        models = [("base", 0)] * ("base" in sw.models) + [("gp", n) for n in sw.gp_samples]
        return tuple((c, m, n) for m, n in models for c in sw.controllers)

    @property
    def n_grid(self) -> int:
        return math.prod(len(a.values) for a in self.grid)

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in (*self.grid, *self.random))

    def static(self, index) -> np.ndarray:
        """Per trajectory ``index`` (NumPy), the position of its value on each static
        grid axis: shape ``(*index.shape, n_static)``."""
        _, g, _ = self.split(np.asarray(index))
        pos = np.unravel_index(g, tuple(len(a.values) for a in self.grid)) if self.grid else ()
        return np.stack([p for a, p in zip(self.grid, pos) if a.name in STATIC_AXES] or [0 * g], -1)

    def static_values(self, pos) -> tuple[tuple[str, float], ...]:
        """The static axes' ``(name, value)`` at positions ``pos`` (a row of :meth:`static`)."""
        axes = [a for a in self.grid if a.name in STATIC_AXES]
        return tuple((a.name, a.values[int(i)]) for a, i in zip(axes, pos))

    def split(self, index):
        """``(variant, grid point, draw)`` of trajectory ``index`` (NumPy or JAX)."""
        n_var = len(self.variants)
        j = index // n_var
        return index % n_var, j % self.n_grid, j // self.n_grid

    def definition(self) -> "SweepSpec":
        """This spec without what does not define the trajectories (their number and
        the chunk size): what a store is checked against, and what compiles."""
        return dataclasses.replace(self, sweep=dataclasses.replace(self.sweep, trajectories=1, chunk_size=1))

    def hash(self) -> str:
        definition = _plain(self.definition())
        if self.base.residual.policy is not None:  # the weights define the trajectories, not the file's name
            definition["residual_sha256"] = hashlib.sha256(Path(self.base.residual.policy).read_bytes()).hexdigest()
        text = json.dumps(definition, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def sampler(self) -> "Sampler":
        base = self.base
        arm = base.make_arm()
        plant = base.identified_plant()  # the GP's data
        return Sampler(self.definition(), plant, arm, base.make_model(arm), base.make_reference())


def _plain(x):
    """:func:`dataclasses.asdict` without its copy of every value (a grid axis may hold a
    million), as JSON writes it."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _plain(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, list | tuple):
        return x if all(type(v) is float for v in x) else [_plain(v) for v in x]
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    return x


def random_axes(table: dict) -> tuple[RandomAxis, ...]:
    """A ``[random]`` table (``name = {uniform = [lo, hi]}`` or ``{log_uniform = [lo,
    hi]}``) as random axes, in the order of their names (the order they are drawn in)."""
    axes = []
    for k, dist in table.items():
        if not (isinstance(dist, dict) and len(dist) == 1 and next(iter(dist)) in ("uniform", "log_uniform")):
            raise ConfigError(f"random.{k}: expected {{uniform = [lo, hi]}} or {{log_uniform = [lo, hi]}}")
        ((kind, bounds),) = dist.items()
        lohi = convert(f"random.{k}.{kind}", bounds, tuple[float, ...])
        if len(lohi) != 2:
            raise ConfigError(f"random.{k}.{kind}: expected [lo, hi], got {list(lohi)}")
        axes.append(RandomAxis(k, kind, *lohi))
    return tuple(sorted(axes, key=lambda a: a.name))


def _table(raw, name):
    value = raw.get(name, {})
    if not isinstance(value, dict):
        raise ConfigError(f"[{name}] must be a table")
    return value


class Sampler(eqx.Module):
    """The draws of a sweep: trajectory index -> parameters, reference, model."""

    spec: SweepSpec = eqx.field(static=True)
    plant: AbstractModel  # [plant]'s true arm: the GP data (a friction axis makes its own per trajectory)
    arm: AbstractModel  # the plant as its model knows it (no payload, no friction)
    base_model: AbstractModel
    base_reference: AbstractReference

    def params(self, index, kind: str) -> tuple[Params, jax.Array]:
        """The parameters of trajectory ``index`` for the controller ``kind``, its axis
        values traced, and its draw's key."""
        spec = self.spec
        _, g, r = spec.split(index)
        values = {}
        if spec.grid:
            idx = jnp.unravel_index(g, tuple(len(a.values) for a in spec.grid))
            values = {a.name: jnp.asarray(a.values)[i] for a, i in zip(spec.grid, idx) if a.name not in STATIC_AXES}
        key = jax.random.fold_in(jax.random.key(spec.sweep.seed), r)
        for n, a in enumerate(spec.random):
            values[a.name] = a.sample(jax.random.uniform(jax.random.fold_in(key, 1000 + n)))
        return spec.base.make_params(kind, **{"delta": spec.sweep.perturbation_delta, **values}), key

    def key(self, index) -> jax.Array:
        """The key of trajectory ``index``'s draw."""
        return jax.random.fold_in(jax.random.key(self.spec.sweep.seed), self.spec.split(index)[2])

    def draw(self, index, kind: str) -> tuple[Params, AbstractReference, AbstractModel]:
        """Parameters (for the controller ``kind``), reference and (base-kind) model of
        trajectory ``index``."""
        params, key = self.params(index, kind)
        k_ref, k_model = jax.random.split(jax.random.fold_in(key, 1))
        random = self.spec.sweep.random_reference
        ref = self.spec.base.draw_reference(k_ref, params.amplitude, self.base_reference, random)
        model = self.arm.random_perturbation(k_model, params.delta) if self.spec.perturbed else self.base_model
        return params, ref, model

    def noise_key(self, index) -> jax.Array:
        """The key of trajectory ``index``'s measurement noise (its draw's: paired
        controllers see the same noise)."""
        return jax.random.fold_in(self.key(index), 3)

    def gp(self, index, n_samples: int) -> tuple[GPModel, jax.Array]:
        """The GP model of trajectory ``index``, fitted (``base.gp``) to its draw's own
        identification data (``n_samples`` samples of one reference-type trajectory of
        the draw's amplitude), and the fit's summed NMLL."""
        params, key = self.params(index, self.spec.sweep.controllers[0])  # its amplitude, which all share
        k_data, k_fit = jax.random.split(jax.random.fold_in(key, 2))
        gp = self.spec.base.gp
        data = self.spec.base.identification_data(k_data, self.plant, n_samples, params.amplitude)
        fit = fit_gp(data, key=k_fit, n_restarts=gp.n_restarts, max_iters=gp.max_iters, gtol=gp.gtol)
        return GPModel.from_fit(data, fit), jnp.sum(fit.nmll)

    def known(self, exp: Experiment, params: Params, kind: str) -> Params:
        """``params`` (for the controller ``kind``) with ``exp``'s values, known at trace
        time, in place of the fields that select a cheaper program when they are 0 (no
        noise draws, no friction terms, no term a static-zero parameter sizes) and are
        not an axis."""
        static = [k for k, p in controller_entry(kind).params.items() if p.static_zero]
        for name in (*_CONCRETE_UNLESS_AXIS, *static):
            if name not in self.spec.axis_names:
                section, key = param_setting(name)
                value = (
                    exp.controller.value(kind, key) if section == "controller" else getattr(getattr(exp, section), key)
                )
                value = None if value is None else np.asarray(value, dtype=float)
                params = eqx.tree_at(lambda p, name=name: getattr(p, name), params, value, is_leaf=lambda x: x is None)
        return params

    def trajectory(self, kind, exp: Experiment, params, ref, model, bounds, key) -> dict:
        """Simulate one drawn trajectory with controller ``kind`` under ``exp`` (the base
        experiment with the static axes' values; both static) and noise key ``key``;
        its record."""
        spec = self.spec
        params = self.known(exp, params, kind)
        ctrl = exp.make_controller(model, params, kind=kind, bounds=bounds)
        sol = exp.simulate(exp.make_plant(params), ctrl, ref, params, key=key, throw=False)
        rec = {name: getattr(sol.metrics, name) for name in METRICS}
        rec.update(status=sol.status, **{a: getattr(params, a) for a in spec.axis_names if a not in STATIC_AXES})
        rec.update({name: value for name, (value, _) in ref.record().items()})
        if spec.store.time_series:
            d = spec.store.decimate
            rho = sol.obs.diagnostics.get("rho", jnp.full(sol.ts.shape, jnp.nan))
            rec.update(ts_e=sol.obs.e[::d], ts_tau=sol.obs.tau[::d], ts_rho=rho[::d])
        return rec


def _refuse_lapack(program: str) -> None:
    """Several CPU devices in one process (``--devices``, ``JAX_NUM_CPU_DEVICES``) share XLA's thread
    pool, and its batched LAPACK kernels (LU, Cholesky, triangular solves) wait on that
    pool from inside it: with every thread in such a kernel, the program deadlocks.  A
    chunk program that calls one is refused before it runs."""
    calls = sorted(set(re.findall(r"lapack_\w+", program)))
    if calls:
        raise LapackError(
            f"this sweep's program calls LAPACK ({', '.join(calls)}: RFBL's bounds on arms of more than "
            "2 joints, GP fits or GP variances), which deadlocks with several CPU devices in one process; "
            "run it with one CPU device (no --devices, JAX_NUM_CPU_DEVICES unset) and --jobs N for more cores"
        )


@persistent_jit
def _fit_chunk(sampler: Sampler, n_samples: int, idx):
    # One draw after another: vmapped L-BFGS loops hang XLA's CPU runtime (_gp._fit_one).
    return jax.lax.map(lambda i: sampler.gp(i, n_samples), idx)


def _packaged(sampler: Sampler, variant: tuple, *args) -> bool:
    # The chunk builds its controller inside the trace: a user's factory may change
    # between processes without the program's key knowing.
    return controller_entry(variant[0]).factory.__module__.split(".")[0] == "arfbl_jax"


@functools.partial(persistent_jit, keep=_packaged)
def _run_chunk(sampler: Sampler, variant: tuple, exp: Experiment, idx, gp=None):
    """Records of trajectories ``idx`` of ``variant`` under ``exp`` (the base experiment
    with their static axes' values); ``gp = (models, nmll)``: their GP models, one per
    trajectory (fitted once per draw for all its controllers)."""
    kind, model_kind, n_samples = variant
    params, ref, model = jax.vmap(lambda i: sampler.draw(i, kind))(idx)
    nmll = jnp.full(idx.shape, jnp.nan)
    if model_kind == "gp":
        model, nmll = gp
    bounds = None
    if "bounds" in controller_entry(kind).needs:  # the search grids are large: batches of 16 keep memory at O(grid)
        make = lambda pmr: exp.make_bounds(exp.make_plant(sampler.known(exp, pmr[0], kind)), *pmr[1:])
        bounds = jax.lax.map(make, (params, model, ref), batch_size=16)
    keys = jax.vmap(sampler.noise_key)(idx)
    rec = jax.vmap(lambda *a: sampler.trajectory(kind, exp, *a))(params, ref, model, bounds, keys)
    return {**rec, "gp_samples": jnp.full(idx.shape, n_samples), "gp_nmll": nmll}


def _run(sampler: Sampler, indices: np.ndarray) -> dict:
    """Records of the trajectories ``indices`` (any order), as NumPy arrays.  Each
    variant's trajectories run in programs of ``sweep.batch`` (rounded up to the device
    count; the last one padded with repeats, dropped after), so that every program has
    one shape whatever the chunk: a trajectory's numbers do not depend on the chunk it
    is in, bit for bit (XLA compiles other batch sizes differently, in the last bits)."""
    spec = sampler.spec
    devices = jax.local_devices()
    sharding = jax.sharding.NamedSharding(
        jax.sharding.Mesh(np.array(devices), ("batch",)), jax.sharding.PartitionSpec("batch")
    )
    size = -(-spec.sweep.batch // len(devices)) * len(devices)
    n_var = len(spec.variants)
    s = indices % n_var
    several_cpus = len(devices) > 1 and devices[0].platform == "cpu"

    def batches(program, args, a, extra=None):
        # program(*args, batch of a[, the same rows of extra]), one batch of ``size``
        # (sharded over the local devices) after another, results concatenated.
        out = []
        for b in range(0, a.size, size):
            part = a[b : b + size]
            pad = lambda x: np.concatenate([x, np.repeat(x[-1:], size - x.shape[0], 0)])
            rows = jax.tree.map(lambda x: pad(np.asarray(x)[b : b + size]), extra)
            batch = (*args, jax.device_put(jnp.asarray(pad(part)), sharding), *([] if extra is None else [rows]))
            if several_cpus and not out:
                _refuse_lapack(program.text(*batch))
            res = program(*batch)
            out.append(jax.tree.map(lambda x: np.asarray(x)[: part.size], res))
        return jax.tree.map(lambda *x: np.concatenate(x), *out)

    fitted = {}  # gp_samples -> (draws j = i // n_var, their fits)
    for n in {n for _, m, n in spec.variants if m == "gp"}:
        ks = [k for k, (_, m, nk) in enumerate(spec.variants) if m == "gp" and nk == n]
        j = np.unique(indices[np.isin(s, ks)] // n_var)
        if j.size:  # a fit depends on the draw and grid point of j only
            fitted[n] = (j, batches(_fit_chunk, (sampler, n), j * n_var + ks[0]))
    parts = []
    pos = spec.static(indices)
    for k, variant in enumerate(spec.variants):
        for row in np.unique(pos[s == k], axis=0):
            sel = (s == k) & np.all(pos == row, axis=-1)
            idx, static = indices[sel], spec.static_values(row)
            exp = spec.base.replace(**{STATIC_AXES[k][0]: {STATIC_AXES[k][1]: v} for k, v in static})
            gp = None
            if variant[1] == "gp":
                j, fits = fitted[variant[2]]
                gp = jax.tree.map(lambda a: a[np.searchsorted(j, idx // n_var)], fits)
            rec = batches(_run_chunk, (sampler, variant, exp), idx, gp)
            rec.update(index=idx, controller=np.full(idx.size, variant[0]), model=np.full(idx.size, variant[1]))
            rec.update({name: np.full(idx.size, v) for name, v in static})
            parts.append(rec)
    out = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    order = np.argsort(out["index"])
    return {k: v[order] for k, v in out.items()}


_DIMS = {
    **dict.fromkeys(PER_JOINT, ("trajectory", "joint")),
    "ts_e": ("trajectory", "time", "joint"),
    "ts_tau": ("trajectory", "time", "joint"),
    "ts_rho": ("trajectory", "time"),
}


def _chunk_dataset(rec: dict, sampler: Sampler) -> xr.Dataset:
    # What the reference records of each draw, with its dimensions (the sinusoid's omega).
    spec = sampler.spec
    reference = {k: ("trajectory", *dims) for k, (_, dims) in sampler.base_reference.record().items()}
    dims = {**_DIMS, **reference}
    data = {k: (dims.get(k, ("trajectory",)), v) for k, v in rec.items() if k != "index"}
    index = rec["index"].astype(np.int64)
    variant, grid_point, draw = spec.split(index)
    coords = {"trajectory": index, "variant": ("trajectory", variant), "grid_point": ("trajectory", grid_point)}
    # The spec's hash: a chunk copied from another store (another seed, another grid) is
    # recognised as foreign, whatever its name.
    ds = xr.Dataset(data, coords={**coords, "draw": ("trajectory", draw)}, attrs={"spec_hash": spec.hash()})
    if spec.store.time_series:
        save_dt = spec.base.integrator.save_dt * spec.store.decimate
        ds = ds.assign_coords(time=np.arange(ds.sizes["time"]) * save_dt)
    return ds


_CHUNK = re.compile(r"(\d+)-(\d+)\.([0-9a-f]{16})\.nc")


def _checksum(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def _chunks(store: Path) -> list[tuple[int, int, Path]]:
    """The chunk files of ``store`` as ``(first, end, path)``, sorted.  A chunk is named
    ``FIRST-END.CHECKSUM.nc`` (trajectories ``FIRST..END-1``, the first 16 hex digits
    of its SHA-256); another file, or two chunks that overlap, raise ``SweepError``."""
    out = []
    for p in (store / "chunks").iterdir():
        if p.name.startswith(".") and p.name.endswith(".tmp"):
            continue  # being written, or left by a killed writer
        m = _CHUNK.fullmatch(p.name)
        if not m or int(m[1]) >= int(m[2]):
            raise SweepError(f"{p}: not a chunk of this store (chunks are named FIRST-END.CHECKSUM.nc); remove it")
        out.append((int(m[1]), int(m[2]), p))
    out.sort()
    for (_, b0, p0), (a1, _, p1) in zip(out, out[1:]):
        if a1 < b0:
            raise SweepError(
                f"{store}: chunks {p0.name} and {p1.name} hold the same trajectories (from {a1}): "
                "two writers with different chunk sizes, or a copy; remove one of them"
            )
    return out


def _faults(chunks, spec_hash: str) -> dict[Path, str]:
    """What is wrong with each chunk that is not this store's as written: its content
    (checksum), the trajectories it holds against those of its name, or the spec that
    made it (a chunk copied in from elsewhere)."""
    faults = {}
    for a, b, p in chunks:
        if _checksum(p) != _CHUNK.fullmatch(p.name)[3]:
            faults[p] = "damaged (checksum does not match)"
            continue
        try:
            with xr.open_dataset(p, engine="netcdf4") as f:
                held, made_by = f["trajectory"].values, f.attrs.get("spec_hash")
        except (OSError, ValueError, KeyError) as err:
            faults[p] = f"unreadable ({err})"
            continue
        if not np.array_equal(held, np.arange(a, b)):
            lo, hi = (int(held.min()), int(held.max()) + 1) if held.size else (0, 0)
            faults[p] = f"holds trajectories {lo}-{hi}, not those of its name"
        elif made_by != spec_hash:
            faults[p] = f"made by another spec (hash {made_by}, this store's {spec_hash})"
    return faults


def _read_meta(path: Path) -> dict:
    try:
        meta = json.loads(path.read_text())
        if not (isinstance(meta, dict) and isinstance(meta.get("hash"), str) and isinstance(meta.get("spec"), dict)):
            raise ValueError("expected an object with 'hash' and 'spec'")
        missing = [k for k in ("sweep", "grid", "random", "base", "store") if k not in meta["spec"]]
        if missing:
            raise ValueError(f"its spec lacks {', '.join(missing)}")
        if not isinstance(meta["spec"]["sweep"].get("trajectories"), int):
            raise ValueError("its spec gives no sweep.trajectories")
        return meta
    except (ValueError, UnicodeDecodeError) as err:
        raise SweepError(f"{path}: not a sweep store's spec ({err})") from None


def _open_store(store: Path, spec: SweepSpec) -> None:
    """Create the store, or check that it is this spec's.  ``spec.json`` is written
    before ``chunks/``: a store killed in between is a store with no chunks."""
    meta = {"hash": spec.hash(), "spec": _plain(spec), "plugins": _plugin_folders(spec)}
    path = store / "spec.json"
    if jax.process_index() > 0:  # process 0 creates the store
        deadline = time.time() + 600
        while not path.exists() and time.time() < deadline:
            time.sleep(0.5)
    if not path.exists():
        # Shards may create the store at once: each writes the same spec.json, and a
        # temporary file is another writer's unless it is old (a killed creation).
        entries = list(store.iterdir()) if store.is_dir() else []
        writing = [p for p in entries if p.name.startswith(".spec.json.") and p.name.endswith(".tmp")]
        if not path.exists():  # not renamed by another writer meanwhile
            if store.exists() and (not store.is_dir() or len(entries) > len(writing)):
                raise SweepError(f"{store} exists and is not a sweep store")
            for p in writing:
                with contextlib.suppress(FileNotFoundError):
                    if time.time() - p.stat().st_mtime > 60:
                        p.unlink()
            atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=1)))
    old = _read_meta(path)
    if old["hash"] != meta["hash"]:
        raise SweepError(
            f"{store} was started with a different spec (hash {old['hash']}, this spec {meta['hash']}); "
            "use a new store, or the original spec"
        )
    if old["spec"]["sweep"]["trajectories"] < spec.sweep.trajectories:  # extended: complete means all of them
        atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=1)))
    (store / "chunks").mkdir(exist_ok=True)


def _plugin_folders(spec: SweepSpec) -> dict[str, str]:
    """Where each of the spec's plugin modules was imported from (a module file's
    folder), so that a report in another process, elsewhere, imports it again."""
    files = {m: getattr(sys.modules.get(m), "__file__", None) for m in spec.base.run.plugins}
    return {m: str(Path(f).parent) for m, f in files.items() if f is not None and Path(f).name != "__init__.py"}


def _import_plugins(folders: dict[str, str]) -> None:
    """Import each plugin module of :func:`_plugin_folders` from its folder (else ``sys.path``)."""
    for module, folder in folders.items():
        with spec_folder(folder):
            load_plugins((module,))


def _missing(a: int, b: int, done: list[tuple[int, int]]) -> np.ndarray:
    """The indices in ``[a, b)`` outside the sorted, disjoint ranges ``done``."""
    todo = np.ones(b - a, bool)
    for d0, d1 in done[max(bisect.bisect_right(done, (a, a)) - 1, 0) :]:
        if d0 >= b:
            break
        todo[max(d0, a) - a : max(min(d1, b) - a, 0)] = False
    return np.arange(a, b)[todo]


@contextlib.contextmanager
def _writing(store: Path, shards, n_shards: int, chunk: int):
    """Hold the store for these shards of ``n_shards`` with chunks of ``chunk``, or raise
    ``SweepError`` naming the process that holds it.  Shards of one layout write
    disjoint chunks and may run at once; a second writer of a shard, or a writer of
    another layout (its chunks would overlap), is refused at once.  The locks are
    ``flock``s, released by the system when their process ends, however it ends."""
    me = f"pid {os.getpid()} on {socket.gethostname()}"
    held = []

    def lock(path: Path, mode) -> bool:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, mode)
        except BlockingIOError:
            os.close(fd)
            return False
        held.append(fd)
        return True

    def owner(path: Path) -> str:
        with contextlib.suppress(OSError):
            return path.read_text().strip() or "another process"
        return "another process"

    try:
        layout = store / f".layout-{n_shards}-{chunk}.lock"
        lock(layout, fcntl.LOCK_SH)  # shared; waits while another writer checks it (below)
        for other in store.glob(".layout-*.lock"):
            if other == layout:
                continue
            if not lock(other, fcntl.LOCK_EX | fcntl.LOCK_NB):
                n, c = other.stem.split("-")[1:]
                raise SweepError(
                    f"{store} is being written by {owner(other.with_suffix('.owner'))} in {n} shard(s) of "
                    f"{c} trajectories a chunk: this run's chunks would overlap its; wait for it to end"
                )
            os.close(held.pop())
        for k in shards:
            path = store / f".shard-{k}-of-{n_shards}.lock"
            if not lock(path, fcntl.LOCK_EX | fcntl.LOCK_NB):
                raise SweepError(f"{store}: shard {k}/{n_shards} is being written by {owner(path)}; wait for it to end")
            os.pwrite(held[-1], f"{me}\n".encode(), 0)
            os.ftruncate(held[-1], len(me) + 1)
        layout.with_suffix(".owner").write_text(me + "\n")
        yield
    finally:
        for fd in held:
            os.close(fd)


def run_sweep(
    spec: SweepSpec,
    store,
    *,
    trajectories: int | None = None,
    chunk_size: int | None = None,
    shard: tuple[int, int] | None = None,
    jobs: int = 1,
    progress=True,
    _locked: bool = False,
) -> dict:
    """Run (or resume) the sweep into ``store``; returns counts.  Chunks that are not as
    this store wrote them (damaged: their checksum; copied in: the trajectories they
    hold or the spec that made them) are simulated again.  A second writer of the same
    shard, or one with another chunk size or shard count, is refused while the first
    runs (``SweepError`` naming its process).

    Chunks are the ranges ``[c * chunk_size, (c + 1) * chunk_size)`` less what is done.
    Shard ``k`` of ``n`` (``shard = (k, n)``: independent processes, e.g. a SLURM
    array, with no coordinator) or process ``k`` of ``n`` under ``jax.distributed``
    takes the chunks with ``c % n == k``; all write to the same store (a shared file
    system), each its own files, and together they make the store one process makes,
    bit for bit.  ``jobs = n`` runs the ``n`` shards here, in processes pinned to a
    core each (docs/benchmarks.md, Cores and devices).
    """
    if jobs < 1:
        raise ConfigError(f"--jobs: need at least 1, got {jobs}")
    if jobs > 1 and (shard is not None or jax.process_count() > 1):
        raise ConfigError("--jobs: runs the shards itself; leave --shard out, and not under jax.distributed")
    if shard is not None:
        k, n_shards = shard
        if not 0 <= k < n_shards:
            raise ConfigError(f"--shard: need 0 <= K < N, got {k}/{n_shards}")
        if jax.process_count() > 1:
            raise ConfigError("--shard: not under jax.distributed (its processes already share the chunks)")
    store = Path(store)
    if trajectories is not None:
        try:
            sw = dataclasses.replace(spec.sweep, trajectories=trajectories)
        except ConfigError as err:
            raise ConfigError(f"--trajectories: {str(err).split(': ', 1)[1]}") from None
        spec = dataclasses.replace(spec, sweep=sw)
    chunk = chunk_size or spec.sweep.chunk_size
    _open_store(store, spec)
    k, n_proc = shard or (jax.process_index(), jax.process_count())
    with contextlib.ExitStack() as stack:
        if not _locked:  # --jobs: the parent holds its shards' locks
            stack.enter_context(_writing(store, range(jobs) if jobs > 1 else [k], max(jobs, n_proc), chunk))
        return _resume(spec, store, chunk, (k, n_proc), jobs, progress)


def _resume(spec: SweepSpec, store: Path, chunk: int, shard: tuple[int, int], jobs: int, progress) -> dict:
    n = spec.sweep.trajectories
    check_writable(store / "chunks", folder=True)  # before the first chunk is simulated
    for stale in (store / "chunks").glob(".*.tmp"):  # a write is renamed within seconds: older ones were killed
        with contextlib.suppress(FileNotFoundError):  # renamed meanwhile by another writer
            if time.time() - stale.stat().st_mtime > 60:
                stale.unlink()
    chunks = _chunks(store)
    damaged = _faults(chunks, spec.hash())
    for p, fault in damaged.items():
        print(f"{p}: {fault}; simulating it again", file=sys.stderr)
        p.unlink()
    if jobs > 1:  # the shards find the store clean
        return _run_jobs(spec, store, chunk, jobs, progress)
    done = [(a, b) for a, b, p in chunks if p not in damaged]
    n_done = sum(max(min(b, n) - a, 0) for a, b in done)
    k, n_proc = shard
    sampler = spec.sampler()
    finished = 0
    bar = tqdm(total=n, initial=n_done, unit="traj", disable=not progress, file=sys.stderr, smoothing=0.1)
    with bar:
        for c in range(k * chunk, n, n_proc * chunk):
            idx = _missing(c, min(c + chunk, n), done)
            # A chunk is a contiguous index range: split at gaps so names stay ranges.
            for part in np.split(idx, np.nonzero(np.diff(idx) != 1)[0] + 1) if idx.size else ():
                ds = _chunk_dataset(_run(sampler, part), sampler)
                name = store / "chunks" / f"{part[0]:09d}-{part[-1] + 1:09d}.nc"
                named = lambda tmp, name=name: name.with_suffix(f".{_checksum(tmp)}.nc")
                atomic_write(name, lambda tmp, ds=ds, name=name: to_netcdf(ds, tmp, name), name=named)
                bar.update(part.size)
            finished += idx.size
    return {"trajectories": n, "already_done": int(n_done), "simulated": int(finished)}


def _shard_worker(spec, store, chunk, shard, cpu, plugins):
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C reaches the parent, which stops its shards
    tqdm.set_lock(threading.RLock())  # not a named semaphore, which a shard stopped by SIGTERM would leak
    if cpu is not None:  # before the first computation starts XLA's thread pool
        os.sched_setaffinity(0, {cpu})
    die_with_parent()
    _import_plugins(plugins)  # a spawned process has the built-in controllers only
    run_sweep(spec, store, chunk_size=chunk, shard=shard, progress=False, _locked=True)


def _run_jobs(spec, store, chunk, jobs, progress) -> dict:
    """``run_sweep`` over ``jobs`` shards in child processes, with one progress bar."""
    n = spec.sweep.trajectories
    count = lambda: sum(max(min(b, n) - a, 0) for a, b, _ in _chunks(store))
    n_done = count()
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [None]
    context = multiprocessing.get_context("spawn")  # no fork of a process that runs XLA
    procs = [
        context.Process(
            target=_shard_worker, args=(spec, store, chunk, (k, jobs), cpus[k % len(cpus)], _plugin_folders(spec))
        )
        for k in range(jobs)
    ]
    bar = tqdm(total=n, initial=n_done, unit="traj", disable=not progress, file=sys.stderr, smoothing=0.1)
    try:
        with bar:
            for p in procs:
                p.start()
            while any(p.is_alive() for p in procs):
                time.sleep(1.0)
                bar.update(count() - bar.n)
    finally:  # interrupted: the shards stop too; their finished chunks stay
        for p in procs:
            if p.is_alive():
                p.terminate()
            p.join()
    failed = [k for k, p in enumerate(procs) if p.exitcode != 0]
    if failed:
        raise SweepError(f"--jobs: shards {failed} of {jobs} failed (their messages above); run again to resume")
    return {"trajectories": n, "already_done": int(n_done), "simulated": int(count() - n_done)}


def open_sweep(store) -> xr.Dataset:
    """A sweep store as one ``xarray.Dataset`` along ``trajectory`` (the finished
    trajectories; ``attrs['complete']`` says whether all are there).  Every chunk's
    checksum is verified: a damaged store raises ``SweepError`` naming the chunks."""
    store = Path(store)
    meta_path = store / "spec.json"
    if not meta_path.exists():
        raise SweepError(f"{store} is not a sweep store (no spec.json)")
    meta = _read_meta(meta_path)
    chunks = _chunks(store) if (store / "chunks").is_dir() else []
    if not chunks:
        raise SweepError(f"{store} holds no finished trajectories yet")
    damaged = _faults(chunks, meta["hash"])
    if damaged:
        raise SweepError(
            f"{store}: chunks not as this store wrote them: "
            f"{'; '.join(f'{p.name} {fault}' for p, fault in damaged.items())}; "
            "`arfbl-jax sweep` with the store's spec simulates them again"
        )
    parts = []
    for _, _, p in chunks:
        with xr.open_dataset(p, engine="netcdf4") as f:
            parts.append(f.load())
    ds = xr.concat(parts, "trajectory")
    ds.attrs.update(
        spec=json.dumps(meta["spec"]),
        spec_hash=meta["hash"],
        plugins=json.dumps(meta.get("plugins", {})),
        complete=int(ds.sizes["trajectory"] == meta["spec"]["sweep"]["trajectories"]),
    )
    return ds


def stored_spec(ds: xr.Dataset) -> SweepSpec:
    """The spec of an opened store (:func:`open_sweep`); its plugins are imported from
    where the sweep imported them, else from ``sys.path``."""
    _import_plugins(json.loads(ds.attrs.get("plugins", "{}")))
    raw = json.loads(ds.attrs["spec"])
    base = Experiment(**{f.name: f.type(**raw["base"][f.name]) for f in dataclasses.fields(Experiment)})
    return SweepSpec(
        sweep=SweepSettings(**raw["sweep"]),
        grid=tuple(Axis(a["name"], tuple(a["values"])) for a in raw["grid"]),
        random=tuple(RandomAxis(**a) for a in raw["random"]),
        base=base,
        store=StoreSettings(**raw["store"]),
    )
