"""The persistent compilation cache: a second process loads what the first compiled
(and, for the package's own programs, what it traced) and computes the same bits; a
broken cache is a warning, never a failure."""

import os
import subprocess
import sys
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import arfbl_jax as aj
from arfbl_jax.core._programs import persistent_jit

PROGRAM = """
import jax, arfbl_jax as aj
hits = []
jax.monitoring.register_event_listener(lambda name, **kw: hits.append(name) if name.endswith("cache_hits") else None)
print("folder", aj.enable_compilation_cache())
plant = aj.RRArm()
# The pointwise law compiles fastest; the suite's other simulate_batch calls keep the
# default treatment's programs in the run's cache.
ctrl = aj.ARFBL(aj.nominal_model(plant), aj.Gains.default(), sliding="pointwise")
ref = aj.SinusoidReference.random(jax.random.key(0))
hits.clear()  # the closed loop's program alone
ss = jax.jit(lambda r: aj.simulate(plant, ctrl, r, t1=0.2).metrics.ss_rms)(ref)
print("hits", len(hits), "ss_rms", float(ss).hex())
import arfbl_jax.sim._simulate as S
traces, simulate = [], S.simulate
S.simulate = lambda *a, **k: traces.append(1) or simulate(*a, **k)  # runs only while tracing
refs = jax.vmap(aj.SinusoidReference.random)(jax.random.split(jax.random.key(1), 2))
batch = aj.simulate_batch(plant, ctrl, refs, t1=0.2).metrics.ss_rms
print("traces", len(traces), "batch", float(batch.sum()).hex())
"""


def _run(folder):
    env = {**os.environ, "ARFBL_JAX_CACHE_DIR": str(folder)}
    done = subprocess.run([sys.executable, "-c", PROGRAM], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    lines = dict(line.split(" ", 1) for line in done.stdout.splitlines())
    hits, _, ss = lines["hits"].partition(" ss_rms ")
    traces, _, batch = lines["traces"].partition(" batch ")
    return lines["folder"], int(hits), ss, int(traces), batch, done.stderr


def test_a_second_process_loads_the_first_ones_programs(tmp_path):
    folder = tmp_path / "cache"
    where, hits, ss, traces, batch, _ = _run(folder)
    assert where == str(folder) and hits == 0 and traces == 1 and len(list((folder / "programs").iterdir())) == 1
    _, hits_again, ss_again, traces_again, batch_again, _ = _run(folder)
    assert hits_again == 1 and ss_again == ss  # bit for bit
    assert traces_again == 0 and batch_again == batch  # the kept program, not a new trace
    for entry in folder.rglob("*"):  # damaged entries: compiled and traced again, with a warning
        if entry.is_file():
            entry.write_bytes(b"not a compiled program")
    _, hits_damaged, ss_damaged, traces_damaged, batch_damaged, stderr = _run(folder)
    assert hits_damaged == 0 and ss_damaged == ss and traces_damaged == 1 and batch_damaged == batch
    assert "Error reading persistent compilation cache entry" in stderr
    assert "program cache entry" in stderr and "unreadable" in stderr


@pytest.fixture
def programs(tmp_path):
    """A compilation cache of the test's own (the run's restored after): its
    ``programs/`` folder."""
    before = jax.config.jax_compilation_cache_dir
    aj.enable_compilation_cache(tmp_path / "cache")
    yield tmp_path / "cache" / "programs"
    aj.enable_compilation_cache(before or "off")


def test_programs_are_kept_only_where_every_class_is_the_packages(programs):
    class Mine(eqx.Module):  # a user's class: its code may change without the key knowing
        x: jax.Array

    traced = []

    def double(tree):
        traced.append(1)
        return jax.tree.map(lambda a: 2 * a, tree)

    gains = aj.Gains.default()
    first = persistent_jit(double)(gains)
    again = persistent_jit(double)(gains)  # a new wrapper loads it, as a new process would
    assert len(traced) == 1 and eqx.tree_equal(first, again)
    assert len(list(programs.iterdir())) == 1
    for _ in range(2):
        assert persistent_jit(double)(Mine(jnp.ones(2))).x.tolist() == [2.0, 2.0]
    jax.grad(lambda k: persistent_jit(double)(eqx.tree_at(lambda g: g.kp, gains, k)).kp.sum())(gains.kp)
    assert len(list(programs.iterdir())) == 1  # neither kept


def test_an_unusable_folder_is_a_warning(tmp_path, monkeypatch):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    before = aj.enable_compilation_cache(tmp_path / "ok")
    try:
        with pytest.warns(UserWarning, match="compiling without a cache"):
            assert aj.enable_compilation_cache(blocker / "cache") is None
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert aj.enable_compilation_cache("off") is None
        monkeypatch.setenv("ARFBL_JAX_CACHE_DIR", "off")
        assert aj.enable_compilation_cache() is None
    finally:
        monkeypatch.delenv("ARFBL_JAX_CACHE_DIR")
        aj.enable_compilation_cache(os.environ.get("JAX_COMPILATION_CACHE_DIR") or "off")
    assert before == tmp_path / "ok"


def test_a_file_that_a_static_string_names_enters_the_key(tmp_path, programs):
    """A program that reads a file while it is traced (a URDF, a policy) is not loaded
    again once the file has changed."""
    traced = []

    def scaled(path, x):
        traced.append(1)
        return x * float(open(path).read())

    data = tmp_path / "scale.txt"
    data.write_text("2")
    assert [persistent_jit(scaled)(str(data), jnp.ones(1)).tolist() for _ in range(2)] == [[2.0]] * 2
    assert len(traced) == 1  # the second wrapper loaded the program
    data.write_text("3")
    assert persistent_jit(scaled)(str(data), jnp.ones(1)).tolist() == [3.0] and len(traced) == 2


def test_a_sweeps_chunks_are_kept_unless_a_user_registered_the_controller(tmp_path, programs, monkeypatch):
    """A sweep's chunk program is kept: a new wrapper (a new process) loads it and
    writes the same store, bit for bit; one of a controller registered by the user is
    traced as usual, since its factory runs inside the trace."""
    from helpers import SPEC, _records, _spec

    from arfbl_jax.experiments import _sweep

    text = SPEC.replace("trajectories = 12", "trajectories = 4").replace("t1 = 0.3", "t1 = 0.05")
    aj.register_controller("fbl_of_mine", lambda model, gains, p: aj.FBL(model, gains))
    try:
        first = aj.run_sweep(aj.SweepSpec.load(_spec(tmp_path, text)), tmp_path / "a", progress=False)
        kept = len(list(programs.iterdir()))
        assert first["simulated"] == 4 and kept >= 2  # a chunk program per controller
        fresh = _sweep.persistent_jit(_sweep._run_chunk.__wrapped__, keep=_sweep._packaged)
        monkeypatch.setattr(_sweep, "_run_chunk", fresh)
        aj.run_sweep(aj.SweepSpec.load(_spec(tmp_path, text)), tmp_path / "b", progress=False)
        assert len(list(programs.iterdir())) == kept and all(p is not None for p in fresh.programs.values())
        for k, v in _records(aj.open_sweep(tmp_path / "a")).items():
            np.testing.assert_array_equal(aj.open_sweep(tmp_path / "b")[k].values, v, err_msg=k)
        mine = _spec(tmp_path, text.replace('["arfbl", "fbl"]', '["fbl_of_mine"]'), "mine.toml")
        aj.run_sweep(aj.SweepSpec.load(mine), tmp_path / "c", progress=False)
        assert len(list(programs.iterdir())) == kept and None in fresh.programs.values()
    finally:
        aj.unregister_controller("fbl_of_mine")
