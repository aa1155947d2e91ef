"""Tolerances and comparison helpers shared by the tests."""

import jax
import numpy as np

# Two computations of one quantity that differ only in rounding (another program,
# another order of operations): equal to this relative tolerance.
ROUNDING = 1e-12


def batched(f):
    """``jax.vmap(f)``, jitted: run eagerly, each of its operations would compile as a
    program of its own, which costs more than compiling one."""
    return jax.jit(jax.vmap(f))


def assert_tree_allclose(a, b, *, rtol=ROUNDING, atol=ROUNDING):
    """Leafwise ``np.testing.assert_allclose`` over two pytrees of one structure."""
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb, f"tree structures differ: {ta} vs {tb}"
    for x, y in zip(la, lb):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


# A small sweep of the store's tests: ARFBL and FBL on paired draws, one grid axis and
# one random axis.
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
