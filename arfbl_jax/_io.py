"""Writing runs to disk: netCDF via xarray, written atomically."""

import contextlib
import dataclasses
import glob
import json
import os
import signal
import tempfile
import threading
from pathlib import Path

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


def check_writable(path: str | Path, *, folder: bool = False) -> Path:
    """Before any work: create the folder ``path`` (or the file ``path``'s folder) and
    check that a file can be written in it; remove what a killed earlier write of the
    file ``path`` left behind.  Raises ``OSError`` naming the path."""
    path = Path(path)
    if not folder and path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder; expected the path of a file to write")
    where = path if folder else path.parent
    try:
        where.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=where, prefix=".write-check.", suffix=".tmp")
    except OSError as err:
        raise OSError(f"{where}: cannot write there ({err.strerror or err})") from None
    os.close(fd)
    os.unlink(tmp)
    if not folder:
        for stale in where.glob(f".{glob.escape(path.name)}.*.tmp"):
            stale.unlink(missing_ok=True)
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_MODE = 0o666 & ~_umask()  # what open() would give a new file; mkstemp gives 0600


@contextlib.contextmanager
def _interrupts_deferred():
    """Ctrl-C during a write takes effect when the write is done: an interrupt inside
    HDF5 (netCDF) can leave its lock held and hang the process."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda *_: caught.append(True))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


def atomic_write(path: str | Path, write, *, name=None) -> Path:
    """Call ``write(tmp_path)`` and move the result to ``path`` only if it succeeded
    (to ``name(tmp_path)`` instead, if given: a name made from the content), with the
    mode the umask gives.  Ctrl-C waits for the end of the write.  Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with _interrupts_deferred():
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        try:
            write(tmp)
            final = path if name is None else name(Path(tmp))
            os.chmod(tmp, _MODE)
            os.replace(tmp, final)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    return final


def write_text(path: str | Path, text: str) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def to_netcdf(ds: xr.Dataset, tmp: str | Path, path: str | Path) -> None:
    """``ds.to_netcdf(tmp)`` on the way to ``path``; a failure of the netCDF library (a
    full disk, ...) is an ``OSError`` naming ``path``."""
    try:
        ds.to_netcdf(tmp, engine="netcdf4")
    except RuntimeError as err:
        raise OSError(f"{path}: cannot write netCDF ({err})") from None


def write_netcdf(ds: xr.Dataset, path: str | Path) -> None:
    atomic_write(path, lambda tmp: to_netcdf(ds, tmp, path))


def new_figure(**kw):
    """A ``matplotlib.figure.Figure(**kw)``; matplotlib is imported here, the first time
    a figure is drawn, as most commands draw none and it takes half a second."""
    from matplotlib.figure import Figure

    return Figure(**kw)


def save_figure(fig, path: str | Path, dpi: int = 100) -> None:
    """A ``matplotlib.figure.Figure`` as PNG, written atomically."""
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))
