"""Time to a first result: a new process's first ``simulate_batch`` call (tracing,
lowering, XLA's compile and the run) with no cache, with an empty cache, with JAX's
compilation cache alone warm, and with the package's cache warm (compiled and traced
programs).  Each measurement is its own process; the arms are the RR arm and the
Panda, ARFBL with the default hard law, B = 8, T = 0.5 s.

    python sweeps/benchmark_first_call.py

Prints a table and, last, one JSON line (``first_call_s_<arm>_<mode>``).
"""

import json
import os
import subprocess
import sys
import tempfile
import time

CHILD = """
import sys, time, json
t0 = time.perf_counter()
import jax, jax.numpy as jnp
import arfbl_jax as aj
from arfbl_jax import robots
import arfbl_jax.core._programs as programs
arm, traced = sys.argv[1], sys.argv[2] == "1"
aj.enable_compilation_cache()
if not traced:  # JAX's compilation cache alone
    programs._folder = lambda: None
if arm == "panda":
    plant = robots.panda(); model = plant.scaled(mass=1.1, size=0.95); n = 7
    kw = dict(amplitude=0.1, home=jnp.asarray(robots.HOME["panda"]))
else:
    plant = aj.RRArm(); model = aj.nominal_model(plant); n = 2; kw = {}
refs = jax.vmap(lambda k: aj.SinusoidReference.random(k, n_joints=n, **kw))(jax.random.split(jax.random.key(1), 8))
ctrl = aj.ARFBL(model, aj.Gains.default(n), k_rho=1000.0, eps=0.5)
t1 = time.perf_counter()
sol = jax.block_until_ready(aj.simulate_batch(plant, ctrl, refs, t1=0.5))
t2 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "first_call_s": t2 - t1, "ss_rms": float(sol.metrics.ss_rms.sum()).hex()}))
"""


def _child(arm: str, cache: str, traced: bool) -> dict:
    env = {**os.environ, "ARFBL_JAX_CACHE_DIR": cache}
    done = subprocess.run(
        [sys.executable, "-c", CHILD, arm, "1" if traced else "0"], env=env, capture_output=True, text=True
    )
    if done.returncode != 0:
        raise RuntimeError(done.stderr)
    return json.loads(done.stdout.splitlines()[-1])


def main():
    summary = {}
    print(f"{'arm':>6} {'mode':>28} {'first call [s]':>15}")
    for arm in ("rr", "panda"):
        with tempfile.TemporaryDirectory() as xla_only, tempfile.TemporaryDirectory() as full:
            runs = {
                "off": _child(arm, "off", True),
                "empty_cache": _child(arm, full, True),
                "compiled_cache_warm": (_child(arm, xla_only, False), _child(arm, xla_only, False))[1],
                "compiled_and_traced_warm": _child(arm, full, True),
            }
        if len({r["ss_rms"] for r in runs.values()}) != 1:
            raise RuntimeError(f"{arm}: the modes gave different numbers: {runs}")
        for mode, r in runs.items():
            print(f"{arm:>6} {mode:>28} {r['first_call_s']:>15.2f}")
            summary[f"first_call_s_{arm}_{mode}"] = round(r["first_call_s"], 3)
        summary[f"{arm}_warm_vs_compiled_cache"] = round(
            runs["compiled_cache_warm"]["first_call_s"] / runs["compiled_and_traced_warm"]["first_call_s"], 2
        )
    print(json.dumps(summary))


if __name__ == "__main__":
    t = time.perf_counter()
    main()
    print(f"# {time.perf_counter() - t:.0f} s", file=sys.stderr)
