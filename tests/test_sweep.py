import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import arfbl_jax as aj
from arfbl_jax._cli import main

SPEC = """
[sweep]
trajectories = 12
chunk_size = 5
batch = 4
controllers = ["arfbl", "fbl"]
perturbation_delta = 0.2

[grid]
k_rho = [500.0, 2000.0]

[random]
eps = {uniform = [0.3, 0.7]}

[base.run]
t1 = 0.3

# These tests check the store, not the law: the pointwise hard law compiles faster.
[base.switching]
sliding = "pointwise"
"""


def _spec(tmp_path, text=SPEC, name="spec.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def _records(ds):
    return {
        k: ds[k].values
        for k in ("ss_rms", "max_e", "peak_tau", "tv_per_s", "final_rho", "status", "k_rho", "eps", "omega")
    }


@pytest.fixture(scope="module")
def reference_store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ref")
    assert main(["sweep", str(_spec(tmp)), "--out", str(tmp / "store")]) == 0
    return tmp / "store"


@pytest.fixture(scope="module")
def reference_run(reference_store):
    return aj.open_sweep(reference_store)


def test_layout_and_pairing(reference_run):
    ds = reference_run
    assert ds.sizes["trajectory"] == 12 and ds.attrs["complete"] == 1
    np.testing.assert_array_equal(ds["trajectory"].values, np.arange(12))
    ctrl = ds["controller"].values.astype(str)
    assert list(ctrl[:4]) == ["arfbl", "fbl", "arfbl", "fbl"]
    # i = 2j + s; grid point j % 2, draw j // 2: the two controllers of one (j) share
    # the reference, and both grid points of one draw share it too.
    om = ds["omega"].values
    np.testing.assert_array_equal(om[0], om[1])
    np.testing.assert_array_equal(om[0], om[2])
    assert not np.array_equal(om[0], om[4])
    np.testing.assert_array_equal(ds["k_rho"].values[:4], [500, 500, 2000, 2000])
    assert np.all((ds["eps"].values >= 0.3) & (ds["eps"].values <= 0.7))
    assert np.all(ds["status"].values == 0)
    # The layout is stored: i = 2 (2 g + r) + v for variant v, grid point g, draw r.
    i = ds["trajectory"].values
    np.testing.assert_array_equal(ds["variant"].values, i % 2)
    np.testing.assert_array_equal(ds["grid_point"].values, (i // 2) % 2)
    np.testing.assert_array_equal(ds["draw"].values, i // 4)
    # One trajectory against a direct simulation.
    i = 2  # arfbl, grid point 1 (k_rho = 2000), draw 0
    import jax

    key = jax.random.fold_in(jax.random.key(0), 0)
    k_ref, k_model = jax.random.split(jax.random.fold_in(key, 1))
    ref = aj.SinusoidReference(aj.SinusoidReference.random(k_ref).omega, 0.25)
    plant = aj.RRArm()
    model = aj.random_perturbation(k_model, plant, 0.2)
    ctrl = aj.ARFBL(model, aj.Gains.default(), k_rho=2000.0, eps=float(ds["eps"][i]), sliding="pointwise")
    sol = aj.simulate(plant, ctrl, ref, t1=0.3)
    assert float(ds["ss_rms"][i]) == pytest.approx(float(sol.metrics.ss_rms), rel=1e-10)


def test_chunk_size_does_not_change_results(tmp_path, reference_run):
    # Chunks [0, 12) and [0, 3), [3, 6), ... instead of [0, 5), [5, 10), [10, 12): other
    # chunks, the same programs of batch 4, the same numbers to the last bit.  Then a
    # store resumed with another chunk size: [0, 5) and [5, 12).
    for chunk in (12, 3):
        aj.run_sweep(aj.SweepSpec.load(_spec(tmp_path)), tmp_path / f"c{chunk}", chunk_size=chunk, progress=False)
    spec = aj.SweepSpec.load(_spec(tmp_path))
    aj.run_sweep(spec, tmp_path / "resumed", trajectories=5, progress=False)
    aj.run_sweep(spec, tmp_path / "resumed", chunk_size=7, progress=False)
    for store in ("c12", "c3", "resumed"):
        other = aj.open_sweep(tmp_path / store)
        for k, v in _records(reference_run).items():
            np.testing.assert_array_equal(_records(other)[k], v, err_msg=f"{store}: {k}")


# Runs the CLI with the store's writes patched to SIGKILL the process at one moment:
# KILL_AT = "spec-tmp" (spec.json written to its temporary name, not renamed),
# "spec-renamed" (spec.json in place, no chunks/ yet), "chunk-tmp" (chunk KILL_CHUNK of
# this run written, not renamed) or "chunk-renamed" (that chunk in place).  Deterministic,
# unlike a kill from outside (chunks of this small sweep are written milliseconds apart).
_KILLED = """
import os, signal, sys
from arfbl_jax import _cli
from arfbl_jax.core import _files
from arfbl_jax.experiments import _sweep

kill_at, kill_chunk, chunks = os.environ["KILL_AT"], int(os.environ["KILL_CHUNK"]), []

def atomic_write(path, write, **kw):
    what = "spec" if path.name == "spec.json" else "chunk"
    chunks.extend([path] * (what == "chunk"))
    due = what == "spec" or len(chunks) == kill_chunk
    def dying(tmp):
        write(tmp)
        if due and kill_at == what + "-tmp":
            os.kill(os.getpid(), signal.SIGKILL)
    out = _files.atomic_write(path, dying, **kw)
    if due and kill_at == what + "-renamed":
        os.kill(os.getpid(), signal.SIGKILL)
    return out

_sweep.atomic_write = atomic_write
sys.exit(_cli.main(sys.argv[1:]))
"""


def test_kills_and_damage_leave_a_store_that_resumes_to_the_uninterrupted_one(tmp_path, reference_run, capsys):
    spec = _spec(tmp_path)
    store, chunks = tmp_path / "store", tmp_path / "store" / "chunks"
    # A copy of the session's compilation cache: a process killed while it writes an
    # entry must not leave a cut-short one where the other tests read.
    cache = tmp_path / "cache"
    if "JAX_COMPILATION_CACHE_DIR" in os.environ:
        shutil.copytree(os.environ["JAX_COMPILATION_CACHE_DIR"], cache)
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}

    def killed(at, chunk=0):
        cmd = [sys.executable, "-c", _KILLED, "sweep", str(spec), "--out", str(store)]
        proc = subprocess.run(
            cmd, env={**env, "KILL_AT": at, "KILL_CHUNK": str(chunk)}, capture_output=True, timeout=300
        )
        assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]

    killed("spec-tmp")
    (spec_tmp,) = store.iterdir()
    assert spec_tmp.name.startswith(".spec.json.")  # no spec.json, no chunks/
    os.utime(spec_tmp, (time.time() - 120,) * 2)  # this old, it is a killed creation's, not a shard's
    killed("spec-renamed")
    assert sorted(p.name for p in store.iterdir()) == ["spec.json"]
    killed("chunk-tmp", 2)
    assert len(list(chunks.glob("*.nc"))) == 1 and len(list(chunks.glob(".*.tmp"))) == 1
    partial = aj.open_sweep(store)  # readable after kill -9
    assert partial.attrs["complete"] == 0 and partial.sizes["trajectory"] == 5
    (stale,) = chunks.glob(".*.tmp")
    os.utime(stale, (time.time() - 120,) * 2)  # a temporary file this old is a killed write's
    killed("chunk-renamed", 1)
    assert not stale.exists() and len(list(chunks.glob("*.nc"))) == 2  # chunk [5, 10) of this run
    # Damage: one chunk cut short, 8 bytes of another overwritten.
    first, second = sorted(chunks.glob("*.nc"))
    first.write_bytes(first.read_bytes()[:-100])
    data = bytearray(second.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 8] = b"\x00\xff" * 4
    second.write_bytes(bytes(data))
    with pytest.raises(aj.SweepError, match=f"damaged chunks.*{first.name}, {second.name}"):
        aj.open_sweep(store)
    assert main(["sweep", str(spec), "--out", str(store)]) == 0
    assert capsys.readouterr().err.count("damaged (checksum does not match)") == 2
    ds = aj.open_sweep(store)
    np.testing.assert_array_equal(ds["trajectory"].values, np.arange(12))
    for k, v in _records(reference_run).items():
        np.testing.assert_array_equal(_records(ds)[k], v)


def _together_make(commands, store, reference_run):
    """Run ``commands`` at once; the store they make is ``reference_run``, bit for bit."""
    procs = [subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True) for cmd in commands]
    for p in procs:
        assert p.wait(timeout=600) == 0, p.stderr.read()
    ds = aj.open_sweep(store)
    assert ds.attrs["complete"]
    for k, v in _records(reference_run).items():
        np.testing.assert_array_equal(ds[k].values, v)


def test_shards_make_the_one_process_store(tmp_path, reference_run):
    """``--shard K/N``: independent processes, started together with no coordinator,
    each take every N-th chunk of one store, and together make the store of one
    process, bit for bit; a shard run again has nothing left to do."""
    spec, store = _spec(tmp_path), tmp_path / "sharded"
    cmd = [sys.executable, "-m", "arfbl_jax._cli", "sweep", str(spec), "--out", str(store), "--shard"]
    _together_make([[*cmd, f"{k}/2"] for k in range(2)], store, reference_run)
    names = sorted(p.name.split(".")[0] for p in (store / "chunks").glob("*.nc"))
    assert names == [f"{a:09d}-{min(a + 5, 12):09d}" for a in (0, 5, 10)]
    assert aj.run_sweep(aj.SweepSpec.load(spec), store, shard=(1, 2), progress=False)["simulated"] == 0
    with pytest.raises(SystemExit) as bad:  # argparse: usage, the error, exit status 2
        main(["sweep", str(spec), "--out", str(store), "--shard", "2/2"])
    assert bad.value.code == 2


# RFBL beside ARFBL, with eps drawn wide enough that its rho straddles the step's limit.
RFBL_SPEC = (
    SPEC.replace('["arfbl", "fbl"]', '["arfbl", "rfbl"]')
    .replace("trajectories = 12", "trajectories = 8")
    .replace("[0.3, 0.7]", "[0.3, 3.0]")
    .replace("t1 = 0.3", "t1 = 0.1")
    + "\n[base.bounds]\nq = 11\nq_coarse = 5\nqdot = 3\n"
)


def test_several_cpu_devices_run_a_sweep_and_refuse_lapack(tmp_path, reference_run, capsys):
    """``--devices 2``: one process with two CPU devices, the batch
    sharded over them; the store agrees with one device's (to rounding: the halves
    compile as programs of their own), RFBL's with its bounds too.  A GP sweep, whose
    fits call LAPACK, is refused before it runs instead of deadlocking.  A process whose JAX has started cannot
    change its devices, and says so."""
    spec = _spec(tmp_path)
    cli = [sys.executable, "-m", "arfbl_jax._cli", "sweep", "--devices", "2"]
    store = tmp_path / "two-devices"
    proc = subprocess.run([*cli, str(spec), "--out", str(store)], capture_output=True, timeout=600)
    assert proc.returncode == 0, proc.stderr.decode()[-2000:]
    for k, v in _records(reference_run).items():
        np.testing.assert_allclose(aj.open_sweep(store)[k].values, v, rtol=1e-9, err_msg=k)
    # RFBL on the RR arm searches its bounds inside the chunk program (LAPACK-free).
    rfbl = _spec(tmp_path, RFBL_SPEC, "rfbl.toml")
    assert main(["sweep", str(rfbl), "--out", str(tmp_path / "rfbl-one")]) == 0
    proc = subprocess.run([*cli, str(rfbl), "--out", str(tmp_path / "rfbl-two")], capture_output=True, timeout=600)
    assert proc.returncode == 0, proc.stderr.decode()[-2000:]
    one, two = (aj.open_sweep(tmp_path / f"rfbl-{n}") for n in ("one", "two"))
    for k in ("ss_rms", "max_e", "peak_tau", "tv_per_s", "status", "omega"):
        np.testing.assert_allclose(two[k].values, one[k].values, rtol=1e-9, err_msg=k)
    # The claims on its pairs count the RFBL runs whose rho is beyond the 1 ms step's limit.
    rfbl = one["controller"].values.astype(str) == "rfbl"
    limit = [float(aj.rfbl_rho_limit(aj.Gains.default(), eps, 1e-3)) for eps in one["eps"].values[rfbl]]
    above = one["final_rho"].values[rfbl] > limit
    row = aj.claim_rows(one, "rfbl")[0]
    assert row["pairs"] == 4 and row["rfbl_step_limited_fraction"] == np.mean(above)
    gp = _spec(tmp_path, GP_SPEC, "gp.toml")
    proc = subprocess.run([*cli, str(gp), "--out", str(tmp_path / "gp")], capture_output=True, timeout=600)
    assert proc.returncode == 2 and "calls LAPACK (lapack_dpotrf_ffi" in proc.stderr.decode()
    assert not (tmp_path / "gp" / "chunks").exists() or not list((tmp_path / "gp" / "chunks").glob("*.nc"))
    out = ["--out", str(tmp_path / "not-run")]
    assert main(["sweep", str(spec), *out, "--devices", "2"]) == 2
    assert main(["sweep", str(spec), *out, "--devices", "0"]) == 2
    assert main(["sweep", str(spec), *out, "--devices", "2", "--jobs", "2"]) == 2
    err = capsys.readouterr().err
    assert "--devices: JAX has already started in this process" in err and "--devices: need at least 1, got 0" in err
    assert "--devices: each of --jobs' processes runs on one core" in err and not (tmp_path / "not-run").exists()


FUSED_PROBE = """
import sys
import jax, jax.numpy as jnp
if sys.argv[1] == "fused":
    from arfbl_jax._cli import _fused_loops
    _fused_loops()
loop = jax.jit(lambda x: jax.lax.fori_loop(0, 10, lambda i, y: 2 * y + 1, x))
print("xla_cpu_small_call" in loop.lower(jnp.ones(4096)).compile().as_text())
"""


def test_fused_loops_compile_a_loop_as_one_function(tmp_path, reference_run, capsys):
    """``--fused-loops``: XLA compiles a loop over a 32 kB array, which it would run
    operation by operation, as one function; a sweep so made (on two devices) agrees
    with the default's to rounding.  A process whose JAX has started says it cannot."""
    probe = [sys.executable, "-c", FUSED_PROBE]
    assert [subprocess.run([*probe, m], capture_output=True, text=True).stdout for m in ("fused", "default")] == [
        "True\n",
        "False\n",
    ]
    spec, store = _spec(tmp_path), tmp_path / "fused"
    cli = [sys.executable, "-m", "arfbl_jax._cli", "sweep", str(spec), "--out", str(store)]
    proc = subprocess.run([*cli, "--devices", "2", "--fused-loops"], capture_output=True, timeout=600)
    assert proc.returncode == 0, proc.stderr.decode()[-2000:]
    for k, v in _records(reference_run).items():
        np.testing.assert_allclose(aj.open_sweep(store)[k].values, v, rtol=1e-9, err_msg=k)
    assert main(["sweep", str(spec), "--out", str(tmp_path / "not-run"), "--fused-loops"]) == 2
    assert "--fused-loops: JAX has already started in this process" in capsys.readouterr().err
    assert not (tmp_path / "not-run").exists()


def test_jobs_make_the_one_process_store(tmp_path, reference_run, capsys):
    """``--jobs 2``: the shards in two child processes, pinned to a core each, make the
    store of one process, bit for bit; bad counts are refused."""
    spec, store = _spec(tmp_path), tmp_path / "jobs"
    assert main(["sweep", str(spec), "--out", str(store), "--jobs", "2"]) == 0
    assert "12 trajectories (0 were done, 12 simulated now)" in capsys.readouterr().out
    for k, v in _records(reference_run).items():
        np.testing.assert_array_equal(aj.open_sweep(store)[k].values, v)
    assert main(["sweep", str(spec), "--out", str(store), "--jobs", "0"]) == 2
    assert main(["sweep", str(spec), "--out", str(store), "--jobs", "2", "--shard", "0/2"]) == 2
    err = capsys.readouterr().err
    assert "--jobs: need at least 1, got 0" in err and "--jobs: runs the shards itself" in err


DISTRIBUTED = """
import sys
import jax
jax.distributed.initialize(f"127.0.0.1:{sys.argv[1]}", num_processes=2, process_id=int(sys.argv[2]))
import arfbl_jax as aj
assert jax.process_count() == 2 and len(jax.local_devices()) == 1 and len(jax.devices()) == 2
aj.run_sweep(aj.SweepSpec.load(sys.argv[3]), sys.argv[4], progress=False)
jax.distributed.shutdown()
"""


@pytest.mark.slow
def test_jax_distributed_processes_make_the_one_process_store(tmp_path, reference_run):
    """Two processes under ``jax.distributed`` (coordinator on 127.0.0.1, one CPU device
    each) share the chunks of one store: the store of one process, bit for bit."""
    import socket

    with socket.socket() as sock:  # a free port for the coordinator
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    script, store = tmp_path / "distributed.py", tmp_path / "store"
    script.write_text(DISTRIBUTED)
    cmd = lambda k: [sys.executable, str(script), str(port), str(k), str(_spec(tmp_path)), str(store)]
    _together_make([cmd(k) for k in range(2)], store, reference_run)


def test_strays_and_overlapping_chunks_are_refused(tmp_path, reference_store):
    store = tmp_path / "store"
    shutil.copytree(reference_store, store)
    first = sorted((store / "chunks").glob("*.nc"))[0]
    shutil.copy(first, first.with_name(first.stem + " (copy).nc"))
    for call in (lambda: aj.open_sweep(store), lambda: aj.run_sweep(aj.SweepSpec.load(_spec(tmp_path)), store)):
        with pytest.raises(aj.SweepError, match=r"\(copy\).nc: not a chunk of this store"):
            call()
    first.with_name(first.stem + " (copy).nc").unlink()
    # The same trajectories twice (a second writer with another chunk size): refused.
    shutil.copy(first, first.with_name("000000003-000000008." + first.name.split(".")[1] + ".nc"))
    with pytest.raises(aj.SweepError, match="hold the same trajectories"):
        aj.open_sweep(store)


def test_broken_stores_name_the_problem(tmp_path):
    spec = aj.SweepSpec.load(_spec(tmp_path))
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "spec.json").write_text("{ not json")
    for call in (lambda: aj.open_sweep(tmp_path / "s"), lambda: aj.run_sweep(spec, tmp_path / "s")):
        with pytest.raises(aj.SweepError, match="spec.json: not a sweep store's spec"):
            call()
    with pytest.raises(aj.ConfigError, match="--trajectories: must be in"):
        aj.run_sweep(spec, tmp_path / "t", trajectories=10**12)
    assert not (tmp_path / "t").exists()


def test_changed_spec_is_refused(tmp_path, capsys):
    store = tmp_path / "store"
    assert main(["sweep", str(_spec(tmp_path)), "--out", str(store), "--trajectories", "2"]) == 0
    changed = SPEC.replace("k_rho = [500.0, 2000.0]", "k_rho = [500.0, 3000.0]")
    assert main(["sweep", str(_spec(tmp_path, changed, "b.toml")), "--out", str(store)]) == 2
    assert "different spec" in capsys.readouterr().err
    assert aj.open_sweep(store).sizes["trajectory"] == 2


def test_failures_are_flagged_not_averaged(tmp_path):
    # A violent controller: k_rho huge with a tiny boundary layer and a bad model
    # diverges for some draws; every such trajectory must carry a non-zero status.
    text = SPEC.replace('controllers = ["arfbl", "fbl"]', 'controllers = ["fbl"]').replace(
        "t1 = 0.3", "t1 = 0.3\ndivergence_threshold = 0.001"
    )
    assert main(["sweep", str(_spec(tmp_path, text)), "--out", str(tmp_path / "s")]) == 0
    ds = aj.open_sweep(tmp_path / "s")
    flagged = ds["status"].values == aj.Status.DIVERGED
    assert flagged.any() and np.all(ds["max_e"].values[flagged] > 0.001)
    rows = aj.report(tmp_path / "s", tmp_path / "rep")
    row = next(r for r in rows if r["axis"] == "all")
    assert row["n_diverged"] == flagged.sum() and row["n_ok"] == (~flagged).sum()
    ok = ds["max_e"].values[~flagged]
    if ok.size:
        assert row["max_e_p50"] == pytest.approx(np.percentile(ok, 50))
    assert (tmp_path / "rep" / "summary.csv").exists() and (tmp_path / "rep" / "distributions.png").exists()


@pytest.mark.parametrize(
    "text, match",
    [
        ("[sweep]\ntrajectoires = 3\n", "sweep.trajectoires"),
        ("[grid]\ngain = [1.0]\n", "grid.gain"),
        ("[random]\nk_rho = {normal = [1.0, 2.0]}\n", "random.k_rho"),
        ("[sweep]\ncontrollers = ['pid']\n", "sweep.controllers"),
        ("[sweep]\ncontrollers = ['gprfbl']\n", "sweep.controllers = gprfbl: needs a GP model"),
        (
            "[sweep]\ncontrollers = ['slotine_li']\nmodels = ['gp']\ngp_samples = [10]\n",
            "slotine_li: needs a model linear in its parameters",
        ),
        ("[sweep]\nmodels = ['gp']\n[base.integrator]\nprecision = 'float32'\n", "precision = float32: a GP model"),
        # A parameter that needs a GP model (ARFBL's beta), set or as an axis, with the base model.
        ("[base.controller]\nbeta = 1.0\n", "base.controller.beta: arfbl's beta above 0 needs a GP model"),
        ("[grid]\nbeta = [0.0, 1.0]\n", "base.controller.beta: arfbl's beta above 0 needs a GP model"),
        ("[base.controller]\neps = -1.0\n", "controller.eps"),
        # Axis values pass the check of the setting they override.
        ("[grid]\nkd = [-20.0]\n", "grid.kd: must be > 0"),
        ("[grid]\nk_rho = [1000.0, -1000.0]\n", "grid.k_rho"),
        ("[grid]\ndelta = [1.5]\n", "grid.delta: must be in"),
        ("[grid]\ntemperature = [0.0]\n", "grid.temperature"),
        ("[grid]\ncontrol_dt = [1e-3, 1.5e-3]\n", "grid.control_dt = 0.0015: loop.control_dt"),
        ("[grid]\nviscous = [-1.0]\n", "grid.viscous: must be >= 0"),
        ("[random]\nk_rho = {uniform = [-10.0, 10.0]}\n", "random.k_rho: must be in \\(0, inf\\)"),
        ("[random]\namplitude = {uniform = [0.1]}\n", "random.amplitude"),
        ("[base.run]\ndivergence_threshold = -1.0\n", "run.divergence_threshold"),
        ("[sweep]\nseed = 12345678901234567890\n", "sweep.seed: must be in"),
        ("[base.reference]\nseed = -1\n", "reference.seed"),
        ("[sweep]\ntrajectories = 1000000000000\n", "sweep.trajectories: must be in"),
    ],
)
def test_bad_specs(text, match):
    import tomllib

    with pytest.raises(aj.ConfigError, match=match):
        aj.SweepSpec.from_dict(tomllib.loads(text))


def test_shipped_specs_are_valid():
    sweeps = Path(__file__).parent.parent / "sweeps"
    for name in ("exp1_monte_carlo", "gain_grid", "calibration", "gp_data_sets", "real_loop", "payload"):
        aj.SweepSpec.load(sweeps / f"{name}.toml")
    spec = aj.TuneSpec.load(sweeps / "tune_default.toml")
    # The budget: at most a tenth of the grid's trajectories, in the worst case (every
    # start runs all its steps; each start's result checked on the hard law).
    t = spec.tune
    starts = 1 + len(spec.starts)
    budget = starts * (t.steps * t.train_trajectories + t.check_trajectories)
    grid = math.prod(len(a.values) for a in spec.grid) * t.train_trajectories
    assert budget * 10 <= grid, (budget, grid)


def test_rfbl_in_a_sweep_is_the_single_run(tmp_path):
    """RFBL's bounds in a sweep come from the experiment's own bounds grid, so a drawn
    trajectory equals a single run of the same draw."""
    text = SPEC.replace('["arfbl", "fbl"]', '["rfbl"]').replace("trajectories = 12", "trajectories = 2")
    text += "[base.bounds]\nq = 31\nq_coarse = 9\nqdot = 3\n"
    spec = aj.SweepSpec.from_dict(__import__("tomllib").loads(text))
    aj.run_sweep(spec, tmp_path / "s", progress=False)
    ds = aj.open_sweep(tmp_path / "s")
    sampler = spec.sampler()
    params, ref, model = sampler.draw(1, "arfbl")
    exp = spec.base
    bounds = exp.make_bounds(sampler.plant, model, ref)
    sol = exp.simulate(sampler.plant, exp.make_controller(model, params, kind="rfbl", bounds=bounds), ref, params)
    assert float(ds["final_rho"][1]) == pytest.approx(float(sol.metrics.final_rho), rel=1e-9)
    assert float(ds["ss_rms"][1]) == pytest.approx(float(sol.metrics.ss_rms), rel=1e-6)


@pytest.mark.slow
def test_baselines_in_a_sweep_are_the_single_runs(tmp_path):
    """Slotine-Li with the drawn (perturbed) model, and the GP-variance term with each
    draw's own GP, alone and under ARFBL: vmapped over the draws, each equals its
    single run."""
    import tomllib

    from arfbl_jax.experiments._sweep import _fit_chunk

    text = SPEC.replace('["arfbl", "fbl"]', '["slotine_li"]').replace("trajectories = 12", "trajectories = 2")
    spec = aj.SweepSpec.from_dict(tomllib.loads(text.replace("[grid]\nk_rho = [500.0, 2000.0]\n", "")))
    aj.run_sweep(spec, tmp_path / "sl", progress=False)
    gp_text = GP_SPEC.replace('["arfbl", "fbl"]', '["gprfbl", "arfbl"]').replace("[10, 20]", "[10]")
    gp_text = gp_text.replace("trajectories = 12", "trajectories = 2") + "[base.controller]\nbeta = 2.0\n"
    gp_spec = aj.SweepSpec.from_dict(tomllib.loads(gp_text))
    aj.run_sweep(gp_spec, tmp_path / "gp", progress=False)
    for sp, store, kind, i in (
        (spec, "sl", "slotine_li", 1),
        (gp_spec, "gp", "gprfbl", 0),
        (gp_spec, "gp", "arfbl", 1),
    ):
        ds = aj.open_sweep(tmp_path / store)
        sampler = sp.sampler()
        params, ref, model = sampler.draw(i, "arfbl")
        if store == "gp":  # the sweep's fit, by its program (a fit elsewhere rounds differently)
            model = jax.tree.map(lambda x: x[0], _fit_chunk(sampler, 10, jnp.zeros(2, int))[0])
        exp = sp.base
        sol = exp.simulate(sampler.plant, exp.make_controller(model, params, kind=kind), ref, params)
        assert str(ds["controller"].values[i]) == kind and int(ds["status"][i]) == 0, kind
        assert float(ds["ss_rms"][i]) == pytest.approx(float(sol.metrics.ss_rms), rel=1e-6)
        assert float(ds["final_rho"][i]) == pytest.approx(float(sol.metrics.final_rho), rel=1e-6, abs=1e-12)


GP_SPEC = """
[sweep]
trajectories = 12
chunk_size = 8
batch = 2
seed = 3
controllers = ["arfbl", "fbl"]
models = ["gp"]
gp_samples = [10, 20]

[base.run]
t1 = 0.3

[base.gp]
n_restarts = 2

[base.switching]
sliding = "pointwise"
"""


@pytest.mark.slow
def test_gp_data_size_axis(tmp_path):
    """Each draw's GP is fitted to its own data set, shared by the controllers of
    that draw, and equals a GP built by hand from the documented key derivation."""
    spec = aj.SweepSpec.load(_spec(tmp_path, GP_SPEC))
    aj.run_sweep(spec, tmp_path / "s", progress=False)
    ds = aj.open_sweep(tmp_path / "s")
    n, nmll = ds["gp_samples"].values, ds["gp_nmll"].values
    # i = 4 r + 2 m + c: controller c, size m, draw r.
    np.testing.assert_array_equal(n, [10, 10, 20, 20] * 3)
    assert list(ds["model"].values.astype(str)) == ["gp"] * 12
    np.testing.assert_array_equal(nmll[0::2], nmll[1::2])  # FBL and ARFBL share the fit
    assert len(set(nmll[0::2].tolist())) == 6  # each (draw, size) its own
    # Draw 1, 20 samples, FBL (trajectory 7) rebuilt with the public API.
    plant = spec.base.make_plant()
    key = jax.random.fold_in(jax.random.key(3), 1)
    ref = aj.SinusoidReference.random(jax.random.split(jax.random.fold_in(key, 1))[0])
    k_data, k_fit = jax.random.split(jax.random.fold_in(key, 2))
    data = aj.identification_data(k_data, plant, n_samples=20)
    fit = aj.fit_gp(data, key=k_fit, n_restarts=2)
    sol = aj.simulate(plant, aj.FBL(aj.GPModel.from_fit(data, fit), aj.Gains.default()), ref, t1=0.3)
    # Another compiled program rounds differently, and L-BFGS carries that along its
    # path until it stops at the gradient tolerance (1e-5): equal to that tolerance.
    assert np.all(np.asarray(fit.grad_norm) < 1e-5)
    assert float(jnp.sum(fit.nmll)) == pytest.approx(nmll[7], rel=1e-9)
    assert float(sol.metrics.ss_rms) == pytest.approx(ds["ss_rms"].values[7], rel=1e-5)
    gp = aj.claim_rows(ds, "fbl")
    assert gp[0]["pairs"] == 6 and {r["value"] for r in gp if r["axis"] == "model"} == {"gp10", "gp20"}
    # Resumed with another chunk size: chunk [3, 6) starts inside draw 0 and reaches
    # into draw 1, then [6, 12).  The same records to the last bit (fits and runs in
    # the same programs of batch 2).
    aj.run_sweep(spec, tmp_path / "r", trajectories=3, chunk_size=6, progress=False)
    aj.run_sweep(spec, tmp_path / "r", chunk_size=6, progress=False)
    names = sorted(p.name.split(".")[0] for p in (tmp_path / "r" / "chunks").glob("*.nc"))
    assert names == ["000000000-000000003", "000000003-000000006", "000000006-000000012"]
    resumed = aj.open_sweep(tmp_path / "r")
    np.testing.assert_array_equal(resumed["trajectory"].values, np.arange(12))
    for k in ("ss_rms", "gp_nmll", "tv_per_s", "final_rho"):
        np.testing.assert_array_equal(resumed[k].values, ds[k].values)


def test_report_with_every_pair_failed(tmp_path, reference_run):
    """Claims 3-6 on a GP store in which every pair has a failed member: no pair to
    decide them on, said so (an IndexError before)."""
    import json

    from arfbl_jax.experiments._report import _claims_markdown

    ds = reference_run.copy()
    spec = json.loads(ds.attrs["spec"])
    spec["sweep"].update(models=["gp"], gp_samples=[10])
    ds.attrs["spec"] = json.dumps(spec)
    ds["model"] = ("trajectory", np.full(ds.sizes["trajectory"], "gp"))
    ds["status"] = ("trajectory", np.where(ds["controller"].values.astype(str) == "fbl", 3, 0))
    rows = aj.claim_rows(ds, "fbl")
    assert rows == [{"axis": "all", "value": "", "pairs": 0, "excluded_pairs": 6}]
    assert "No pair to decide them on: in all 6 a member failed." in _claims_markdown(rows, "fbl")


@pytest.mark.slow
def test_chain_sweep_and_report(tmp_path):
    """A sweep of a chain (the Panda's first three joints; notebook 04 sweeps all
    seven of the iiwa's): perturbed arms and references per draw, RFBL with bounds
    estimated per draw, per-joint metrics, a report with a column per joint."""
    text = f"""
[sweep]
trajectories = 8
batch = 4
controllers = ["fbl", "rfbl"]
perturbation_delta = 0.05

[base.plant]
robot = "urdf"
urdf = "{aj.robots.urdf_path("panda")}"
tip_link = "panda_link3"
payload_mass = 0.5

[base.run]
t1 = 0.02
"""
    assert main(["sweep", str(_spec(tmp_path, text)), "--out", str(tmp_path / "s")]) == 0
    ds = aj.open_sweep(tmp_path / "s")
    assert ds.sizes["joint"] == 3 and ds["omega"].shape == (8, 3, 3) and ds["ss_rms_joint"].shape == (8, 3)
    assert np.all(ds["status"].values == 0)
    fbl, rfbl = (ds.where(ds["controller"] == k, drop=True) for k in ("fbl", "rfbl"))
    assert len(np.unique(fbl["ss_rms"].values)) == 4  # every draw its own arm and reference
    np.testing.assert_array_equal(fbl["omega"].values, rfbl["omega"].values)  # paired draws
    assert np.all(rfbl["final_rho"].values > 0) and len(np.unique(rfbl["final_rho"].values)) == 4  # bounds per draw
    np.testing.assert_allclose(np.sqrt(np.sum(ds["ss_rms_joint"].values ** 2, -1)), ds["ss_rms"].values, rtol=1e-12)
    rows = aj.report(tmp_path / "s", tmp_path / "rep")
    assert [r["n_ok"] for r in rows if r["axis"] == "all"] == [4, 4]
    assert (tmp_path / "rep" / "joints.png").exists()
