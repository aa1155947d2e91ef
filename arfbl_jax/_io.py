"""Writing runs to disk: netCDF via xarray, written atomically."""

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import xarray as xr

from ._config import to_toml
from ._simulate import Solution

_SERIES = ("q", "q_des", "e", "edot", "tau", "rho", "z_norm", "V_dot")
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
    m = sol.metrics
    return {
        "ss_rms": float(m.ss_rms),
        "max_e": float(m.max_e),
        "peak_tau": [float(x) for x in np.asarray(m.peak_tau)],
        "tv_per_s": float(m.tv_per_s),
        "final_rho": float(m.final_rho),
        "mean_rho_ss": float(m.mean_rho_ss),
        "max_z_ss": float(m.max_z_ss),
        "mean_e2": float(m.mean_e2),
        "mean_tau2": float(m.mean_tau2),
        "rho_q3": float(m.rho_q3),
        "max_z_q4": float(m.max_z_q4),
        "status": int(sol.status),
    }


def solution_dataset(sol: Solution, cfg: dict | None = None) -> xr.Dataset:
    """One run as an ``xarray.Dataset`` with dimensions ``time`` and ``joint``; the
    resolved configuration and the metrics are attributes."""
    data = {}
    for name in _SERIES:
        x = np.asarray(getattr(sol.obs, name))
        dims = ("time", "joint") if x.ndim == 2 else ("time",)
        data[name] = xr.Variable(dims, x, {"units": _UNITS[name]})
    ds = xr.Dataset(data, coords={"time": np.asarray(sol.ts), "joint": [1, 2]})
    ds["time"].attrs["units"] = "s"
    for key, value in metrics_dict(sol).items():
        ds.attrs[f"metric_{key}"] = np.asarray(value) if isinstance(value, list) else value
    if cfg is not None:
        ds.attrs["config"] = to_toml(cfg)
        for section, values in cfg.items():
            for key, value in values.items():
                if value is None:
                    continue
                if isinstance(value, bool):
                    value = int(value)
                elif isinstance(value, list):  # netCDF attributes are at most 1-d
                    value = json.dumps(value)
                ds.attrs[f"config_{section}_{key}"] = value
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


def write_netcdf(ds: xr.Dataset, path: str | Path) -> None:
    atomic_write(path, lambda tmp: ds.to_netcdf(tmp, engine="netcdf4"))
