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
