"""Sweeps in processes of their own: killed and resumed, sharded, on several CPU
devices, with fused loops, as jobs, and the command line's default setting (a file of
its own so that the test run can give it a worker of its own)."""

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import GP_SPEC, SPEC, _records, _spec

import arfbl_jax as aj
from arfbl_jax._cli import main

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
        cmd = [sys.executable, "-c", _KILLED, "sweep", str(spec), "--out", str(store), "--devices", "1"]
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
    with pytest.raises(aj.SweepError, match=f"{first.name} damaged.*{second.name} damaged"):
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


TWO_DEVICES = [sys.executable, "-m", "arfbl_jax._cli", "sweep", "--devices", "2"]


@pytest.mark.slow  # the fused loops' test runs two devices in the default run
def test_several_cpu_devices_run_a_sweep_and_refuse_lapack(tmp_path, reference_run):
    """``--devices 2``: one process with two CPU devices, the batch
    sharded over them; the store agrees with one device's (to rounding: the halves
    compile as programs of their own).  A GP sweep, whose fits call LAPACK, is refused
    before it runs instead of deadlocking."""
    spec = _spec(tmp_path)
    store = tmp_path / "two-devices"
    proc = subprocess.run([*TWO_DEVICES, str(spec), "--out", str(store)], capture_output=True, timeout=600)
    assert proc.returncode == 0, proc.stderr.decode()[-2000:]
    for k, v in _records(reference_run).items():
        np.testing.assert_allclose(aj.open_sweep(store)[k].values, v, rtol=1e-9, err_msg=k)
    gp = _spec(tmp_path, GP_SPEC, "gp.toml")
    proc = subprocess.run([*TWO_DEVICES, str(gp), "--out", str(tmp_path / "gp")], capture_output=True, timeout=600)
    assert proc.returncode == 2 and "calls LAPACK (lapack_dpotrf_ffi" in proc.stderr.decode()
    assert not (tmp_path / "gp" / "chunks").exists() or not list((tmp_path / "gp" / "chunks").glob("*.nc"))


def test_device_counts_a_process_cannot_have_are_refused(tmp_path, capsys):
    """A process whose JAX has started cannot change its devices, and says so; so do
    a count below one and devices beside ``--jobs``."""
    import jax

    jax.devices()  # this process's JAX has started, whichever tests ran before
    spec = _spec(tmp_path)
    out = ["--out", str(tmp_path / "not-run")]
    assert main(["sweep", str(spec), *out, "--devices", "2"]) == 2
    assert main(["sweep", str(spec), *out, "--devices", "0"]) == 2
    assert main(["sweep", str(spec), *out, "--devices", "2", "--jobs", "2"]) == 2
    err = capsys.readouterr().err
    assert "--devices: JAX has already started in this process" in err and "--devices: need at least 1, got 0" in err
    assert "--devices: each of --jobs' processes runs on one core" in err and not (tmp_path / "not-run").exists()


@pytest.mark.slow
def test_rfbl_with_its_bounds_on_several_cpu_devices(tmp_path):
    """RFBL on the RR arm searches its bounds inside the chunk program (LAPACK-free):
    two devices give one device's store to rounding, and the claims on its pairs count
    the RFBL runs whose rho is beyond the 1 ms step's limit."""
    rfbl = _spec(tmp_path, RFBL_SPEC, "rfbl.toml")
    assert main(["sweep", str(rfbl), "--out", str(tmp_path / "rfbl-one")]) == 0
    proc = subprocess.run(
        [*TWO_DEVICES, str(rfbl), "--out", str(tmp_path / "rfbl-two")], capture_output=True, timeout=600
    )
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


CORES = len(os.sched_getaffinity(0))
LAPACK_PLUGIN = """
import jax.numpy as jnp
import arfbl_jax as aj


class SolvedFBL(aj.AbstractController):
    model: aj.AbstractModel
    gains: aj.Gains

    def init_state(self, n_joints):
        return ()

    def torque(self, state, s):
        u = s.qdd_des + self.gains.kp * s.e + self.gains.kd * s.edot
        M = self.model.M(s.q)  # M M^-1 tau: LAPACK's LU under vmap, on purpose
        return M @ jnp.linalg.solve(M, self.model.inverse_dynamics(s.q, s.qdot, u)), ()


aj.register_controller("solved_fbl", lambda model, gains, params: SolvedFBL(model, gains), {})
"""


@pytest.mark.skipif(CORES < 2, reason="the default setting is one device per core")
def test_by_default_a_lapack_program_runs_in_a_process_per_core(tmp_path, capsys):
    """A sweep with no flags takes one device per core with fused loops, and says so;
    one whose program calls LAPACK (here a plugin controller's solve) runs as one
    process per core instead, and gives one device's store (to rounding: its loops
    are fused)."""
    (tmp_path / "lapack_plugin.py").write_text(LAPACK_PLUGIN)
    text = '[sweep]\ntrajectories = 6\nbatch = 3\ncontrollers = ["solved_fbl"]\n'
    spec = _spec(tmp_path, text + '[base.run]\nplugins = ["lapack_plugin"]\nt1 = 0.2\n', "lapack.toml")
    cli = [sys.executable, "-m", "arfbl_jax._cli", "sweep", str(spec), "--out", str(tmp_path / "auto")]
    proc = subprocess.run(cli, capture_output=True, timeout=600, cwd=tmp_path.parent)
    assert proc.returncode == 0, proc.stderr.decode()[-2000:]
    err = proc.stderr.decode()
    assert f"sweep: {CORES} CPU devices, one per core, fused loops" in err
    assert f"calls LAPACK; {CORES} processes instead, one per core" in err
    assert main(["sweep", str(spec), "--out", str(tmp_path / "one"), "--devices", "1"]) == 0
    auto, one = (aj.open_sweep(tmp_path / n) for n in ("auto", "one"))
    assert auto.attrs["complete"] and auto.sizes["trajectory"] == 6
    for k in ("ss_rms", "max_e", "peak_tau", "status"):
        np.testing.assert_allclose(auto[k].values, one[k].values, rtol=1e-9, err_msg=k)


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


def _workers(pid: int) -> list[int]:
    """The multiprocessing workers that process ``pid`` spawned (not its resource tracker)."""
    out = []
    for proc in Path("/proc").glob("[0-9]*"):
        with contextlib.suppress(OSError, IndexError, ValueError):
            ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (proc / "cmdline").read_bytes()
            if ppid == pid and b"spawn_main" in cmdline and b"resource_tracker" not in cmdline:
                out.append(int(proc.name))
    return out


def test_jobs_make_the_one_process_store(tmp_path, reference_run, capsys):
    """``--jobs 2``: the shards in two child processes, pinned to a core each, make the
    store of one process, bit for bit; its workers die with it (``kill -9`` of the
    parent), and the store resumes; bad counts are refused."""
    spec, store = _spec(tmp_path), tmp_path / "jobs"
    parent = subprocess.Popen(
        [sys.executable, "-m", "arfbl_jax._cli", "sweep", str(spec), "--out", str(store), "--jobs", "2"]
    )
    deadline = time.time() + 120
    while len(workers := _workers(parent.pid)) < 2 and time.time() < deadline and parent.poll() is None:
        time.sleep(0.05)
    assert len(workers) == 2, "the two workers did not start"
    parent.kill()
    parent.wait()
    deadline = time.time() + 20
    while any(Path(f"/proc/{w}").exists() for w in workers) and time.time() < deadline:
        time.sleep(0.05)
    assert not any(Path(f"/proc/{w}").exists() for w in workers), "a worker outlived its parent"
    assert main(["sweep", str(spec), "--out", str(store), "--jobs", "2"]) == 0
    assert "12 trajectories (" in capsys.readouterr().out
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


@pytest.mark.slow
def test_an_interrupt_while_compiling_exits_130_every_time(tmp_path):
    """Ctrl-C at moments through the first chunk's compile (and, with ``--jobs``, its
    shards'): one line, exit 130, no crash of the interpreter's shutdown, no leaked
    semaphore."""
    spec, store = _spec(tmp_path), tmp_path / "store"
    for delay, jobs in [(0.2, []), (1.0, []), (2.5, []), (4.0, []), (2.0, ["--jobs", "2"])]:
        proc = subprocess.Popen(
            [sys.executable, "-m", "arfbl_jax._cli", "sweep", str(spec), "--out", str(store), *jobs],
            stderr=subprocess.PIPE,
            text=True,
            env=dict(os.environ, ARFBL_JAX_CACHE_DIR="off"),
        )
        while store.joinpath("spec.json").exists() is False and proc.poll() is None:
            time.sleep(0.02)  # the store is made just before the first program is traced
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        err = proc.communicate(timeout=60)[1]
        assert proc.returncode in (0, 130), (delay, jobs, proc.returncode, err[-2000:])
        if proc.returncode == 130:
            assert err.rstrip().endswith(": interrupted"), err[-2000:]
        assert "Traceback" not in err and "Exception ignored" not in err and "leaked" not in err, err[-2000:]
        shutil.rmtree(store)


def test_an_interrupt_that_a_callback_swallows_still_ends_the_command(tmp_path):
    """An interrupt raised where Python ignores exceptions (JAX's garbage collection
    callback, a ``__del__``) ends the command line with 130 instead of running on."""
    script = (
        "import sys\n"
        "from arfbl_jax import _cli\n"
        "sys.unraisablehook = _cli._unraisable\n"
        "class Dying:\n"
        "    def __del__(self):\n"
        "        raise KeyboardInterrupt\n"
        "Dying()\n"
        "print('ran on')\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 130 and "ran on" not in proc.stdout, proc
    assert proc.stderr.strip() == "arfbl-jax: interrupted"
