import dataclasses
import types

import numpy as np
import pytest

import arfbl_jax as aj
from arfbl_jax._io import METRICS, atomic_write, metrics_dict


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
