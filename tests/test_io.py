import dataclasses
import os
import signal
import stat
import types

import numpy as np
import pytest
import xarray as xr

import arfbl_jax as aj
from arfbl_jax.core._files import atomic_write, check_writable, write_netcdf, write_text
from arfbl_jax.sim._io import METRICS, metrics_dict


def test_metrics_dict_follows_the_fields_of_metrics():
    values = {
        f.name: (np.arange(2.0) + i if f.name == "peak_tau" else float(i))
        for i, f in enumerate(dataclasses.fields(aj.Metrics))
    }
    sol = types.SimpleNamespace(metrics=aj.Metrics(**values), status=np.asarray(3))
    d = metrics_dict(sol)
    assert list(d) == [*METRICS, "status"] and d["status"] == 3
    for name, value in values.items():  # every value under its own name
        assert d[name] == (value.tolist() if isinstance(value, np.ndarray) else value)


def test_atomic_write_leaves_nothing_half_written(tmp_path):
    path = tmp_path / "out.txt"
    path.write_text("old")

    def failing(tmp):
        open(tmp, "w").write("partial")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, failing)
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["out.txt"]
    atomic_write(path, lambda tmp: open(tmp, "w").write("new"))
    assert path.read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_ctrl_c_during_a_write_waits_for_it(tmp_path):
    path = tmp_path / "out.txt"

    def interrupted(tmp):
        with open(tmp, "w") as f:
            f.write("first half, ")
            os.kill(os.getpid(), signal.SIGINT)
            f.write("second half")

    with pytest.raises(KeyboardInterrupt):
        atomic_write(path, interrupted)
    assert path.read_text() == "first half, second half"


def test_a_full_disk_is_named(tmp_path, monkeypatch):
    """The netCDF library reports a full disk as "Permission denied" on the temporary
    file: the error says what it is, names the file, and leaves nothing behind."""
    from arfbl_jax.core import _files

    def full(self, path, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(xr.Dataset, "to_netcdf", full)
    monkeypatch.setattr(_files.shutil, "disk_usage", lambda p: types.SimpleNamespace(total=1, used=1, free=4096))
    path = tmp_path / "run.nc"
    with pytest.raises(OSError, match=f"{path}: cannot write netCDF: the disk is full \\(0.00391 MiB free\\)"):
        write_netcdf(xr.Dataset({"x": ("t", np.zeros(3))}), path)
    assert list(tmp_path.iterdir()) == []


def test_written_files_follow_the_umask(tmp_path):
    umask = os.umask(0)
    os.umask(umask)
    write_text(tmp_path / "a.txt", "x")
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == 0o666 & ~umask


def test_netcdf_failure_is_an_oserror_naming_the_file(tmp_path, monkeypatch):
    def full_disk(self, *args, **kwargs):
        raise RuntimeError("NetCDF: HDF error")

    monkeypatch.setattr(xr.Dataset, "to_netcdf", full_disk)
    with pytest.raises(OSError, match="run.nc: cannot write netCDF"):
        write_netcdf(xr.Dataset({"x": ("t", np.zeros(3))}), tmp_path / "run.nc")
    assert list(tmp_path.iterdir()) == []


def test_check_writable_removes_what_a_killed_write_left(tmp_path):
    (tmp_path / ".run.nc.abc123.tmp").write_text("partial")
    (tmp_path / ".other.nc.abc123.tmp").write_text("someone else's")
    check_writable(tmp_path / "run.nc")
    assert [p.name for p in tmp_path.iterdir()] == [".other.nc.abc123.tmp"]
