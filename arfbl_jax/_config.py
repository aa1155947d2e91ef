"""TOML run configuration: one file fully specifies one simulation.

Every key has a default (the paper's setup plus the conventions of experiments.md);
unknown keys, wrong types and out-of-range values raise ``ConfigError`` naming the key.
"""

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._bounds import robust_bounds
from ._controllers import ARFBL, FBL, RFBL, Gains, Switching
from ._dynamics import RRArm, nominal_model, random_perturbation
from ._gp import GPData, GPModel, fit_gp, identification_data
from ._references import SinusoidReference
from ._simulate import RK4, Integrator


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


@dataclass(frozen=True)
class _Key:
    type: type | tuple
    default: Any
    check: Any = None  # predicate on the value
    allowed: str = ""  # what the predicate allows, for the message


_pos = lambda v: v > 0
_nonneg = lambda v: v >= 0
_ARM = {f.name: _Key(float, f.default, _pos, "> 0") for f in dataclasses.fields(RRArm)}
_ARM["gravity"] = _Key(float, 9.8, _nonneg, ">= 0")
_SOLVERS = {
    "rk4": RK4,
    "tsit5": diffrax.Tsit5,
    "dopri5": diffrax.Dopri5,
    "dopri8": diffrax.Dopri8,
    "heun": diffrax.Heun,
}
_ARM_FACTORS = ("m1", "m2", "l1", "l2", "lc1", "lc2", "I1", "I2")

SCHEMA: dict[str, dict[str, _Key]] = {
    "run": {
        "controller": _Key(str, "arfbl", lambda v: v in ("fbl", "rfbl", "arfbl"), "one of fbl, rfbl, arfbl"),
        "t1": _Key(float, 10.0, _pos, "> 0"),
        "e0": _Key((float, list), 0.0),
    },
    "plant": {k: v for k, v in _ARM.items()},
    "model": {
        "kind": _Key(
            str,
            "nominal",
            lambda v: v in ("exact", "nominal", "scaled", "random", "gp"),
            "one of exact, nominal, scaled, random, gp",
        ),
        "mass_factor": _Key(float, 1.1, _pos, "> 0"),
        "length_factor": _Key(float, 0.95, _pos, "> 0"),
        "seed": _Key(int, 0, _nonneg, ">= 0"),
        "delta": _Key(float, 0.2, lambda v: 0 <= v < 1, "in [0, 1)"),
        **{f"{k}_factor": _Key(float, 1.0, _pos, "> 0") for k in _ARM_FACTORS},
    },
    "gp": {
        "data_seed": _Key(int, 0, _nonneg, ">= 0"),
        "data_file": _Key(str, None),
        "n_samples": _Key(int, 50, lambda v: v >= 5, ">= 5"),
        "rate": _Key(float, 1.0, _pos, "> 0"),
        "noise_std": _Key(float, 0.0, _nonneg, ">= 0"),
        "fit_seed": _Key(int, 0, _nonneg, ">= 0"),
        "n_restarts": _Key(int, 8, lambda v: v >= 1, ">= 1"),
        "n_steps": _Key(int, 300, lambda v: v >= 1, ">= 1"),
        "learning_rate": _Key(float, 0.05, _pos, "> 0"),
    },
    "reference": {
        "seed": _Key(int, 0, _nonneg, ">= 0"),
        "omega": _Key(list, None),
        "amplitude": _Key(float, 0.25, _nonneg, ">= 0"),
        "n_terms": _Key(int, 3, lambda v: v >= 1, ">= 1"),
        "omega_min": _Key(float, math.pi, _pos, "> 0"),
        "omega_max": _Key(float, 3 * math.pi, _pos, "> 0"),
    },
    "gains": {
        "kp": _Key(float, 100.0, _pos, "> 0"),
        "kd": _Key(float, 20.0, _pos, "> 0"),
        "p": _Key(float, 1000.0, _pos, "> 0"),
    },
    "controller": {
        "k_rho": _Key(float, 1000.0, _pos, "> 0"),
        "eps": _Key(float, 0.5, _pos, "> 0"),
        "eps1": _Key(float, 0.0, _nonneg, ">= 0"),
        "margin": _Key(float, 1e-3, _nonneg, ">= 0"),
        "velocity_factor": _Key(float, 1.5, _pos, "> 0"),
    },
    "switching": {
        "law": _Key(str, "hard", lambda v: v in ("hard", "smooth"), "hard or smooth"),
        "temperature": _Key(float, 0.1, _pos, "> 0"),
        "vdot_scale": _Key(float, 1.0, _pos, "> 0"),
        "kernel": _Key(str, "sigmoid", lambda v: v in ("sigmoid", "smoothstep"), "sigmoid or smoothstep"),
    },
    "integrator": {
        "dt": _Key(float, 1e-3, _pos, "> 0"),
        "save_dt": _Key(float, 1e-2, _pos, "> 0"),
        "adaptive": _Key(bool, False),
        "solver": _Key(str, "rk4", lambda v: v in _SOLVERS, f"one of {', '.join(_SOLVERS)}"),
        "rtol": _Key(float, 1e-8, _pos, "> 0"),
        "atol": _Key(float, 1e-10, _pos, "> 0"),
        "max_steps": _Key(int, 1_000_000, _pos, "> 0"),
    },
}


def _check_type(name, value, kind):
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if float in kinds and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, bool) and bool not in kinds:
        raise ConfigError(f"{name}: expected {_type_names(kinds)}, got a boolean")
    if not isinstance(value, kinds):
        raise ConfigError(f"{name}: expected {_type_names(kinds)}, got {type(value).__name__} {value!r}")
    return value


def _type_names(kinds):
    names = {float: "a number", int: "an integer", str: "a string", bool: "true/false", list: "a list"}
    return " or ".join(names[k] for k in kinds)


def _float_array(name, value, shape=None):
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: expected numbers, got {value!r}") from None
    if shape is not None and arr.shape != shape:
        raise ConfigError(f"{name}: expected shape {shape}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name}: values must be finite")
    return arr


def resolve(raw: dict) -> dict:
    """The full configuration: ``raw`` validated and completed with defaults."""
    if not isinstance(raw, dict):
        raise ConfigError("configuration must be a table")
    out = {}
    for section in raw:
        if section not in SCHEMA:
            raise ConfigError(f"unknown section [{section}]; allowed: {', '.join(SCHEMA)}")
        if not isinstance(raw[section], dict):
            raise ConfigError(f"[{section}] must be a table")
    for section, keys in SCHEMA.items():
        given = raw.get(section, {})
        for key in given:
            if key not in keys:
                raise ConfigError(f"unknown key {section}.{key}; allowed: {', '.join(keys)}")
        values = {}
        for key, spec in keys.items():
            name = f"{section}.{key}"
            if given.get(key) is None:  # absent (a resolved file may hold None)
                values[key] = spec.default
                continue
            value = _check_type(name, given[key], spec.type)
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"{name}: must be finite, got {value}")
            if spec.check is not None and not spec.check(value):
                raise ConfigError(f"{name}: must be {spec.allowed}, got {value!r}")
            values[key] = value
        out[section] = values
    _check_cross(out)
    return out


def _check_cross(cfg):
    ref = cfg["reference"]
    if ref["omega_max"] < ref["omega_min"]:
        raise ConfigError("reference.omega_max: must be >= reference.omega_min")
    if ref["omega"] is not None:
        omega = _float_array("reference.omega", ref["omega"])
        if omega.ndim != 2 or omega.shape[0] != 2:
            raise ConfigError(f"reference.omega: expected a list of 2 lists (one per joint), got shape {omega.shape}")
    e0 = cfg["run"]["e0"]
    if isinstance(e0, list):
        _float_array("run.e0", e0, (2,))
    integ = cfg["integrator"]
    if integ["adaptive"] and integ["solver"] == "rk4":
        raise ConfigError(
            "integrator.solver: rk4 has no error estimate; use tsit5, dopri5 or dopri8 with adaptive = true"
        )
    try:
        build_integrator(cfg)
        _ratio_ok(cfg["run"]["t1"], integ["save_dt"])
    except ValueError as err:
        raise ConfigError(f"integrator: {err}") from None


def _ratio_ok(t1, save_dt):
    r = t1 / save_dt
    if abs(r - round(r)) > 1e-9 * r:
        raise ValueError(f"run.t1 = {t1} must be a whole multiple of save_dt = {save_dt}")


def read_toml(path, what: str, error=None) -> dict:
    """A TOML file as a dict; a missing file or bad TOML raises ``error`` naming it."""
    error = error or ConfigError
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise error(f"{what} not found: {path}") from None
    except tomllib.TOMLDecodeError as err:
        raise error(f"{path}: invalid TOML: {err}") from None


def load(path: str | Path) -> dict:
    """Read and resolve a TOML configuration file."""
    return resolve(read_toml(path, "configuration file"))


def to_toml(cfg: dict) -> str:
    """A resolved configuration as TOML text (``None`` values are left out)."""
    lines = []
    for section, values in cfg.items():
        lines.append(f"[{section}]")
        for key, value in values.items():
            if value is not None:
                lines.append(f"{key} = {_toml_value(value)}")
        lines.append("")
    return "\n".join(lines)


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, float) else str(v)


# -- building the simulation objects ------------------------------------------------


def build_integrator(cfg) -> Integrator:
    i = cfg["integrator"]
    return Integrator(
        dt=i["dt"],
        save_dt=i["save_dt"],
        adaptive=i["adaptive"],
        solver=_SOLVERS[i["solver"]](),
        rtol=i["rtol"],
        atol=i["atol"],
        max_steps=i["max_steps"],
    )


def build_plant(cfg) -> RRArm:
    return RRArm(**cfg["plant"])


def build_model(cfg, plant):
    m = cfg["model"]
    if m["kind"] == "exact":
        return plant
    if m["kind"] == "nominal":
        return nominal_model(plant, mass_factor=m["mass_factor"], length_factor=m["length_factor"])
    if m["kind"] == "scaled":
        return plant.scaled(**{k: m[f"{k}_factor"] for k in _ARM_FACTORS})
    if m["kind"] == "gp":
        return build_gp(cfg, plant)[0]
    return random_perturbation(jax.random.key(m["seed"]), plant, m["delta"])


def build_gp(cfg, plant):
    """(GPModel, GPData, GPFit) as ``[gp]`` says: data from ``data_file`` or generated
    from ``data_seed``; hyperparameters fitted with restarts from ``fit_seed``."""
    g, r = cfg["gp"], cfg["reference"]
    if g["data_file"] is not None:
        try:
            data = GPData.load(g["data_file"])
        except ValueError as err:
            raise ConfigError(f"gp.data_file: {err}") from None
    else:
        data = identification_data(
            jax.random.key(g["data_seed"]),
            plant,
            n_samples=g["n_samples"],
            rate=g["rate"],
            amplitude=r["amplitude"],
            n_terms=r["n_terms"],
            noise_std=g["noise_std"],
        )
    fit = _fit_gp_jit(data, jax.random.key(g["fit_seed"]), g["n_restarts"], g["n_steps"], g["learning_rate"])
    return GPModel.from_fit(data, fit), data, fit


@eqx.filter_jit
def _fit_gp_jit(data, key, n_restarts, n_steps, learning_rate):
    return fit_gp(data, key=key, n_restarts=n_restarts, n_steps=n_steps, learning_rate=learning_rate)


def build_reference(cfg) -> SinusoidReference:
    r = cfg["reference"]
    if r["omega"] is not None:
        return SinusoidReference(jnp.asarray(r["omega"], dtype=float), r["amplitude"])
    return SinusoidReference.random(
        jax.random.key(r["seed"]),
        n_terms=r["n_terms"],
        amplitude=r["amplitude"],
        omega_min=r["omega_min"],
        omega_max=r["omega_max"],
    )


def build_gains(cfg) -> Gains:
    g = cfg["gains"]
    return Gains(jnp.full(2, g["kp"]), jnp.full(2, g["kd"]), g["p"])


def build_controller(cfg, plant, model, reference):
    c, kind = cfg["controller"], cfg["run"]["controller"]
    gains = build_gains(cfg)
    switching = Switching(**cfg["switching"])
    if kind == "fbl":
        return FBL(model, gains)
    if kind == "rfbl":
        try:
            bounds = robust_bounds(plant, model, reference, t1=cfg["run"]["t1"], velocity_factor=c["velocity_factor"])
        except ValueError as err:
            raise ConfigError(f"run.controller = rfbl: {err}") from None
        return RFBL(model, gains, bounds, eps=c["eps"], margin=c["margin"], switching=switching)
    return ARFBL(model, gains, k_rho=c["k_rho"], eps=c["eps"], eps1=c["eps1"], switching=switching)


@dataclass(frozen=True)
class Setup:
    """Everything :func:`arfbl_jax.simulate` needs, built from a configuration."""

    plant: Any
    controller: Any
    reference: SinusoidReference
    e0: Any
    t1: float
    integrator: Integrator


def build(cfg: dict) -> Setup:
    plant = build_plant(cfg)
    model = build_model(cfg, plant)
    reference = build_reference(cfg)
    controller = build_controller(cfg, plant, model, reference)
    e0 = jnp.asarray(cfg["run"]["e0"], dtype=float)
    return Setup(plant, controller, reference, e0, cfg["run"]["t1"], build_integrator(cfg))
