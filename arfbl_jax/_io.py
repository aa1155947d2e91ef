"""Writing runs to disk: netCDF via xarray, written atomically."""

import dataclasses
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import xarray as xr

from ._simulate import Metrics, Observation, Solution, Status

METRICS = tuple(f.name for f in dataclasses.fields(Metrics))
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
    for f in dataclasses.fields(Observation):
        x = np.asarray(getattr(sol.obs, f.name))
        dims = ("time", "joint") if x.ndim == 2 else ("time",)
        data[f.name] = xr.Variable(dims, x, {"units": _UNITS[f.name]})
    ds = xr.Dataset(data, coords={"time": np.asarray(sol.ts), "joint": [1, 2]})
    ds["time"].attrs["units"] = "s"
    for key, value in metrics_dict(sol).items():
        ds.attrs[f"metric_{key}"] = np.asarray(value) if isinstance(value, list) else value
    ds.attrs["status_message"] = Status(int(sol.status)).message
    if experiment is not None:
        ds.attrs["config"] = experiment.to_toml()
        for section in dataclasses.fields(experiment):
            for key, value in dataclasses.asdict(getattr(experiment, section.name)).items():
                if value is None:
                    continue
                if isinstance(value, bool):
                    value = int(value)
                elif isinstance(value, tuple):  # netCDF attributes are at most 1-d
                    value = json.dumps(value)
                ds.attrs[f"config_{section.name}_{key}"] = value
    return ds


def atomic_write(path: str | Path, write) -> None:
    """Call ``write(tmp_path)`` and move the result to ``path`` only if it succeeded."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text(path: str | Path, text: str) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def write_netcdf(ds: xr.Dataset, path: str | Path) -> None:
    atomic_write(path, lambda tmp: ds.to_netcdf(tmp, engine="netcdf4"))


def save_figure(fig, path: str | Path, dpi: int = 100) -> None:
    """A ``matplotlib.figure.Figure`` as PNG, written atomically."""
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))
