"""Runs as netCDF datasets: one run's time series, metrics and settings."""

import dataclasses
import json

import numpy as np
import xarray as xr

from ._simulate import Metrics, Observation, Solution, Status

METRICS = tuple(f.name for f in dataclasses.fields(Metrics))
PER_JOINT = tuple(f.name for f in dataclasses.fields(Metrics) if f.metadata["per_joint"])
_UNITS = {
    "q": "rad",
    "q_des": "rad",
    "e": "rad",
    "edot": "rad/s",
    "tau": "N m",
    "rho": "rad/s^2",
    "z_norm": "1",
    "V_dot": "1/s",
}


def metrics_dict(sol: Solution) -> dict:
    """The metrics (and ``status``) of one run as plain Python numbers, by field."""
    out = {}
    for name in METRICS:
        x = np.asarray(getattr(sol.metrics, name))
        out[name] = x.tolist() if x.ndim else float(x)
    return {**out, "status": int(sol.status)}


def solution_dataset(sol: Solution, experiment=None) -> xr.Dataset:
    """One run as an ``xarray.Dataset`` with dimensions ``time`` and ``joint``; the
    metrics, the status and the experiment (TOML, and one attribute per key) are
    attributes."""
    data = {}
    series = {f.name: getattr(sol.obs, f.name) for f in dataclasses.fields(Observation) if f.name != "diagnostics"}
    for name, x in {**series, **sol.obs.diagnostics}.items():
        x = np.asarray(x)
        dims = ("time", "joint") if x.ndim == 2 else ("time",)
        data[name] = xr.Variable(dims, x, {"units": _UNITS[name]} if name in _UNITS else {})
    ds = xr.Dataset(
        data, coords={"time": np.asarray(sol.ts), "joint": np.arange(1, np.asarray(sol.obs.q).shape[-1] + 1)}
    )
    ds["time"].attrs["units"] = "s"
    for key, value in metrics_dict(sol).items():
        ds.attrs[f"metric_{key}"] = np.asarray(value) if isinstance(value, list) else value
    ds.attrs["status_message"] = Status(int(sol.status)).message
    if experiment is not None:
        ds.attrs["config"] = experiment.to_toml()
        for section in dataclasses.fields(experiment):
            settings = getattr(experiment, section.name)
            table = settings.to_table() if hasattr(settings, "to_table") else dataclasses.asdict(settings)
            for key, value in table.items():
                if value is None:
                    continue
                if isinstance(value, bool):
                    value = int(value)
                elif isinstance(value, tuple):  # netCDF attributes are at most 1-d
                    value = json.dumps(value)
                ds.attrs[f"config_{section.name}_{key}"] = value
    return ds


def solution_from_dataset(ds: xr.Dataset) -> Solution:
    """The :class:`Solution` of a run written by :func:`solution_dataset` (``arfbl-jax
    simulate --out``): its time series, metrics and status."""
    fields = [f.name for f in dataclasses.fields(Observation) if f.name != "diagnostics"]
    missing = [name for name in ("time", *fields) if name not in ds.variables]
    missing += [f"metric_{name}" for name in (*METRICS, "status") if f"metric_{name}" not in ds.attrs]
    if missing:
        raise ValueError(f"not a run written by arfbl-jax simulate: it lacks {', '.join(missing)}")
    series = {name: np.asarray(ds[name].values) for name in fields}
    diagnostics = {name: np.asarray(v.values) for name, v in ds.data_vars.items() if name not in series}
    metrics = Metrics(**{name: np.asarray(ds.attrs[f"metric_{name}"], dtype=float) for name in METRICS})
    obs = Observation(**series, diagnostics=diagnostics)
    return Solution(np.asarray(ds["time"].values), obs, metrics, np.asarray(int(ds.attrs["metric_status"])))
