import functools
import json
import math
import os
import re
import stat
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
import xarray as xr

import arfbl_jax as aj
from arfbl_jax._cli import main
from arfbl_jax.core._process import Background
from arfbl_jax.experiments._reproduce import reproduce

GOOD = """
[run]
controller = "arfbl"
t1 = 0.5
e0 = [0.01, -0.02]

[reference]
omega = [[3.5, 5.0, 7.0], [4.0, 6.0, 8.5]]

[controller]
k_rho = 800
eps = 0.4

[integrator]
save_dt = 0.01

# These tests check the command line, not the law: the pointwise hard law compiles faster.
[switching]
sliding = "pointwise"
"""


def _write(tmp_path, text, name="run.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_simulate_writes_netcdf(tmp_path, plant, gains):
    out = tmp_path / "run.nc"
    assert main(["simulate", str(_write(tmp_path, GOOD)), "--out", str(out)]) == 0
    ds = xr.open_dataset(out)
    for name in ("q", "q_des", "e", "edot", "tau", "rho", "z_norm", "V_dot"):
        assert name in ds.data_vars
    assert ds["q"].dims == ("time", "joint") and ds["rho"].dims == ("time",)
    assert ds.sizes["time"] == 51 and ds.sizes["joint"] == 2
    assert ds.attrs["config_controller_k_rho"] == 800.0
    assert "metric_ss_rms" in ds.attrs and ds.attrs["metric_status"] == 0
    # The same run through the Python API gives the same numbers.
    ref = aj.SinusoidReference(np.array([[3.5, 5.0, 7.0], [4.0, 6.0, 8.5]]), 0.25)
    ctrl = aj.ARFBL(aj.nominal_model(plant), gains, k_rho=800.0, eps=0.4, sliding="pointwise")
    sol = aj.simulate(plant, ctrl, ref, e0=np.array([0.01, -0.02]), t1=0.5)
    np.testing.assert_allclose(ds["q"].values, sol.obs.q, rtol=1e-12)
    assert ds.attrs["metric_ss_rms"] == pytest.approx(float(sol.metrics.ss_rms), rel=1e-12)
    # The stored configuration is complete and loads back to itself.
    again = aj.Experiment.from_dict(__import__("tomllib").loads(ds.attrs["config"]))
    assert again == aj.Experiment.load(tmp_path / "run.toml")


def test_bad_config_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "run.nc"
    assert main(["simulate", str(_write(tmp_path, "[controller]\neps = -0.5\n")), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "controller.eps" in err and err.count("\n") == 1
    assert not out.exists() and list(tmp_path.iterdir()) == [tmp_path / "run.toml"]


def test_a_run_that_fails_leaves_no_folder_behind(tmp_path, capsys):
    (tmp_path / "gp.npz").write_bytes(b"not a zip file")
    config = _write(tmp_path, f"[model]\nkind = 'gp'\n[gp]\nmodel_file = '{tmp_path / 'gp.npz'}'\n")
    assert main(["simulate", str(config), "--out", str(tmp_path / "new" / "run.nc")]) == 2
    assert "gp.npz: not a readable .npz file" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()


def test_failed_run_is_written_with_its_status(tmp_path, capsys):
    out = tmp_path / "run.nc"
    text = (
        GOOD.replace("[controller]", "[model]\nkind = 'scaled'\nm1_factor = 0.3\n[controller]") + "[gains]\nkp = 1.0\n"
    )
    text = text.replace("t1 = 0.5", "t1 = 0.5\ndivergence_threshold = 0.001")
    assert main(["simulate", str(_write(tmp_path, text)), "--out", str(out)]) == 3
    assert "diverged" in capsys.readouterr().out
    ds = xr.open_dataset(out)
    assert ds.attrs["metric_status"] == int(aj.Status.DIVERGED) and "diverged" in ds.attrs["status_message"]


def test_output_paths_are_checked_before_the_run(tmp_path, capsys):
    config = str(_write(tmp_path, GOOD))
    assert main(["simulate", config, "--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert main(["simulate", config, "--out", str(tmp_path / "file" / "run.nc")]) == 2
    assert "cannot write there" in capsys.readouterr().err
    assert main(["simulate", config, "--out", str(tmp_path / "run.nc"), "--save-gp", str(tmp_path / "gp.npz")]) == 2
    assert "--save-gp" in capsys.readouterr().err and not (tmp_path / "run.nc").exists()
    assert main(["reproduce", "--out", str(tmp_path / "file")]) == 2
    assert "cannot write there" in capsys.readouterr().err
    # A link, a pipe or a device at the output path is not replaced by a file.
    os.symlink(tmp_path / "file", tmp_path / "link.nc")
    os.mkfifo(tmp_path / "fifo.nc")
    for special in ("link.nc", "fifo.nc", "/dev/null"):
        path = tmp_path / special
        assert main(["simulate", config, "--out", str(path)]) == 2
        assert f"{path}: exists and is not a regular file" in capsys.readouterr().err
    assert (tmp_path / "link.nc").is_symlink() and (tmp_path / "file").read_text() == ""
    assert stat.S_ISFIFO(os.stat(tmp_path / "fifo.nc").st_mode) and stat.S_ISCHR(os.stat("/dev/null").st_mode)


def test_non_utf8_config_is_named(tmp_path, capsys):
    path = tmp_path / "latin1.toml"
    path.write_bytes("[run]\n# réglage\nt1 = 0.5\n".encode("latin-1"))
    assert main(["simulate", str(path), "--out", str(tmp_path / "run.nc")]) == 2
    assert f"{path}: not UTF-8 text" in capsys.readouterr().err


def test_rfbl_refusal_at_the_command_line(tmp_path, capsys):
    text = "[run]\ncontroller = 'rfbl'\nt1 = 0.1\n[model]\nkind = 'scaled'\nm1_factor = 3.0\nm2_factor = 3.0\nI1_factor = 3.0\nI2_factor = 3.0\n"
    out = tmp_path / "run.nc"
    assert main(["simulate", str(_write(tmp_path, text)), "--out", str(out)]) == 2
    assert "alpha" in capsys.readouterr().err and not out.exists()


def test_simulate_warns_when_rfbl_outruns_the_step(tmp_path, capsys):
    """RFBL's rho (about 45) against the 1 ms step's limit, eps (2785 - kd) / Q_vv: 54.75
    at eps = 0.5, 5.5 at eps = 0.05."""
    base = "[run]\ncontroller = 'rfbl'\nt1 = 0.2\n[bounds]\nq = 31\nq_coarse = 9\nqdot = 3\n"
    for eps, warned in ((0.5, False), (0.05, True)):
        spec = _write(tmp_path, base + f"[controller]\neps = {eps}\n")
        assert main(["simulate", str(spec), "--out", str(tmp_path / f"{eps}.nc")]) == 0
        err = capsys.readouterr().err
        assert ("warning: RFBL's final rho" in err) == warned, err
    assert "exceeds 5.475, the largest the 0.001 s RK4 step integrates stably" in err


def test_command_line_exit_code(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "arfbl_jax._cli",
            "simulate",
            str(tmp_path / "missing.toml"),
            "--out",
            str(tmp_path / "x.nc"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "not found" in proc.stderr
    assert not (tmp_path / "x.nc").exists()


def test_a_background_process_gives_its_value_or_raises_its_error(tmp_path):
    # reproduce's second process: its value comes back, and so does its exception.
    assert Background(functools.partial(math.sqrt, 16.0)).result() == 4.0
    with pytest.raises(ValueError, match="invalid literal"):
        Background(functools.partial(int, "x")).result()
    with pytest.raises(ValueError, match="--jobs: 1 or 2"):
        reproduce(tmp_path / "out", jobs=3)
    assert not (tmp_path / "out").exists()


@pytest.mark.reproduce
def test_reproduce_writes_claims_and_the_readme_reports_them(tmp_path):
    assert main(["reproduce", "--out", str(tmp_path)]) == 0
    by = {c["claim"]: c for c in json.loads((tmp_path / "claims.json").read_text())}
    payload = {f"D{n}-{law}" for n in (1, 2, 3) for law in ("leakage", "layer")} | {"D4-slotine_li"}
    payload |= {f"{c}-panda" for c in payload} | {"D4-gprfbl", "D4-gp_adaptive"}
    assert set(by) == set(range(1, 8)) | {"1-panda", "2-panda", "7-panda", "1-loop", "4-loop", "7-loop"} | payload
    ev = by["D2-layer"]["evidence"]
    assert by["D2-layer"]["holds"] == (ev["max_z_norm_last_quarter"] < ev["eps"])
    ev = by[1]["evidence"]
    assert by[1]["holds"] == (ev["ss_rms_arfbl"] <= 1.5 * ev["ss_rms_rfbl"])
    # The default RFBL run is within the 1 ms step's stable rho; the Panda's is far beyond.
    assert ev["rho_rfbl_T"] < ev["rfbl_rho_limit"] == pytest.approx(54.75, abs=0.01)
    assert by["1-panda"]["evidence"]["rho_rfbl_T"] > 100 * by["1-panda"]["evidence"]["rfbl_rho_limit"]
    ev = by[7]["evidence"]
    assert by[7]["holds"] == (ev["max_z_norm_second_half"] < ev["eps"])
    ev = by["1-panda"]["evidence"]
    assert by["1-panda"]["holds"] == (ev["ss_rms_arfbl"] <= 1.5 * ev["ss_rms_rfbl"])
    ev = by["4-loop"]["evidence"]
    assert by["4-loop"]["holds"] == (ev["ss_rms_arfbl_gp"] <= 0.5 * ev["ss_rms_fbl_gp"])
    figures = ("fig2_arfbl_vs_rfbl.png", "fig3_rho.png", "fig4_gp_fbl_vs_arfbl.png", "fig5_gp_rho.png")
    loop = ("fig8_loop_tracking.png", "fig9_loop_chattering.png", "fig10_payload.png", "fig11_panda_payload.png")
    for png in (*figures, "fig6_panda_arfbl_vs_rfbl.png", "fig7_panda_rho.png", *loop):
        assert (tmp_path / png).read_bytes()[:4] == b"\x89PNG"
    assert "| 1 |" in (tmp_path / "claims.md").read_text()
    # The README's claims table states each outcome as claims.json decides it.
    readme = (Path(__file__).parent.parent / "README.md").read_text()
    rows = re.findall(r"^\| (\d(?:-panda|-loop)?|D\d-[\w-]+) \| [^|]+ \| (yes|no) \|", readme, re.M)
    key = lambda n: int(n) if n.isdigit() else n
    assert {key(n): h == "yes" for n, h in rows} == {n: c["holds"] for n, c in by.items()}


def test_gp_model_from_config(tmp_path, capsys, plant):
    data = aj.identification_data(jax.random.key(4), plant, n_samples=30)
    np.savez(tmp_path / "data.npz", X=np.asarray(data.X), y=np.asarray(data.y))
    text = (
        "[run]\nt1 = 0.2\n[switching]\nsliding = 'pointwise'\n[model]\nkind = 'gp'\n"
        f"[gp]\ndata_file = '{tmp_path / 'data.npz'}'\nn_restarts = 2\nmax_iters = 50\n"
    )
    out = tmp_path / "run.nc"
    assert main(["simulate", str(_write(tmp_path, text)), "--out", str(out)]) == 0
    ds = xr.open_dataset(out)
    assert ds.attrs["config_model_kind"] == "gp" and ds.attrs["metric_status"] == 0
    # The fitted GP, saved and given back as model_file: the same run, without a fit.
    assert (
        main(["simulate", str(_write(tmp_path, text)), "--out", str(out), "--save-gp", str(tmp_path / "gp.npz")]) == 0
    )
    again = text.split("[gp]")[0] + f"[gp]\nmodel_file = '{tmp_path / 'gp.npz'}'\n"
    assert main(["simulate", str(_write(tmp_path, again, "again.toml")), "--out", str(tmp_path / "again.nc")]) == 0
    np.testing.assert_array_equal(xr.open_dataset(tmp_path / "again.nc")["q"], xr.open_dataset(out)["q"])
    bad = text.replace("data.npz", "nothing.npz")
    out2 = tmp_path / "run2.nc"
    assert main(["simulate", str(_write(tmp_path, bad, "bad.toml")), "--out", str(out2)]) == 2
    assert "gp.data_file" in capsys.readouterr().err and not out2.exists()


def test_simulate_a_chain_writes_every_joint(tmp_path):
    # The Panda's first three joints, from its URDF (the whole arm compiles for longer).
    urdf = aj.robots.urdf_path("panda")
    plant = f'[plant]\nrobot = "urdf"\nurdf = "{urdf}"\ntip_link = "panda_link3"\npayload_mass = 0.1\n'
    out = tmp_path / "chain.nc"
    config = _write(tmp_path, plant + '[run]\ncontroller = "fbl"\nt1 = 0.02\n')
    assert main(["simulate", str(config), "--out", str(out)]) == 0
    ds = xr.open_dataset(out)
    assert ds.sizes["joint"] == 3 and list(ds["joint"].values) == [1, 2, 3]
    assert ds.attrs["metric_status"] == 0 and np.all(np.isfinite(ds["tau"].values))


def test_any_error_is_one_line_unless_its_traceback_is_asked_for(tmp_path, capsys, monkeypatch):
    """An exception of a type the command line does not expect (here XLA's
    RESOURCE_EXHAUSTED, a RuntimeError) is one line and exit 2, with a way to see
    where it came from."""
    from arfbl_jax.experiments._experiment import Experiment

    def exhausted(*args, **kwargs):
        raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 800000000000 bytes")

    monkeypatch.setattr(Experiment, "simulate", exhausted)
    argv = ["simulate", str(_write(tmp_path, GOOD)), "--out", str(tmp_path / "x.nc")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "RuntimeError: RESOURCE_EXHAUSTED" in err and "ARFBL_JAX_TRACEBACK=1" in err
    assert not (tmp_path / "x.nc").exists()
    monkeypatch.setenv("ARFBL_JAX_TRACEBACK", "1")
    with pytest.raises(RuntimeError, match="RESOURCE_EXHAUSTED"):
        main(argv)
