"""The persistent compilation cache: a second process loads what the first compiled
and computes the same bits; a broken cache is a warning, never a failure."""

import os
import subprocess
import sys
import warnings

import pytest

import arfbl_jax as aj

PROGRAM = """
import jax, arfbl_jax as aj
hits = []
jax.monitoring.register_event_listener(lambda name, **kw: hits.append(name) if name.endswith("cache_hits") else None)
print("folder", aj.enable_compilation_cache())
plant = aj.RRArm()
ctrl = aj.ARFBL(aj.nominal_model(plant), aj.Gains.default())
ref = aj.SinusoidReference.random(jax.random.key(0))
hits.clear()  # the closed loop's program alone
ss = jax.jit(lambda r: aj.simulate(plant, ctrl, r, t1=0.2).metrics.ss_rms)(ref)
print("hits", len(hits), "ss_rms", float(ss).hex())
"""


def _run(folder):
    env = {**os.environ, "ARFBL_JAX_CACHE_DIR": str(folder)}
    done = subprocess.run([sys.executable, "-c", PROGRAM], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    lines = dict(line.split(" ", 1) for line in done.stdout.splitlines())
    hits, _, ss = lines["hits"].partition(" ss_rms ")
    return lines["folder"], int(hits), ss, done.stderr


def test_a_second_process_loads_the_first_ones_programs(tmp_path):
    folder = tmp_path / "cache"
    where, hits, ss, _ = _run(folder)
    assert where == str(folder) and hits == 0 and any(folder.iterdir())
    _, hits_again, ss_again, _ = _run(folder)
    assert hits_again == 1 and ss_again == ss  # bit for bit
    for entry in folder.iterdir():  # damaged entries: compiled again, with JAX's warning
        if entry.is_file():
            entry.write_bytes(b"not a compiled program")
    _, hits_damaged, ss_damaged, stderr = _run(folder)
    assert hits_damaged == 0 and ss_damaged == ss
    assert "Error reading persistent compilation cache entry" in stderr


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
