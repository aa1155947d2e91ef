import os
import shutil
import sys
import tempfile
from pathlib import Path

# This suite compiles thousands of programs that run for milliseconds: XLA's elemental
# emitters, LLVM without its optimisation passes, and each program as one LLVM module
# (with both cores busy, splitting a module to compile its parts in parallel costs
# more than it saves) compile them faster.  The tests compare results made under the
# same flags bit for bit, and others to tolerances far above rounding.  Set before JAX
# starts its backend, so the xdist workers, notebook kernels and command-line
# subprocesses inherit them.
_FLAGS = (
    "--xla_cpu_use_fusion_emitters=false",
    "--xla_backend_optimization_level=0",
    "--xla_cpu_parallel_codegen_split_count=1",
)
for _flag in _FLAGS:
    if _flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_flag}".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).parent))  # helpers.py, scipy_hard_law.py

import arfbl_jax as aj  # noqa: E402


@pytest.fixture
def strict_promotion():
    """Strict dtype promotion for tests of the package's own numerics (optax and
    GPJax promote implicitly, so it cannot be global)."""
    with jax.numpy_dtype_promotion("strict"):
        yield


@pytest.fixture(scope="session")
def plant():
    return aj.RRArm()


@pytest.fixture(scope="session")
def model(plant):
    return aj.nominal_model(plant)


@pytest.fixture(scope="session")
def reference():
    return aj.SinusoidReference.random(jax.random.key(0))


@pytest.fixture(scope="session")
def gains():
    return aj.Gains.default()


def pytest_configure(config):
    """One persistent compilation cache for the whole run, made by the first process:
    the xdist workers, the notebooks' kernels and the command-line subprocesses inherit
    it through the environment, and compile many of the same closed loops."""
    if "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return
    config._arfbl_cache = tempfile.mkdtemp(prefix="arfbl-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = config._arfbl_cache
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    jax.config.update("jax_compilation_cache_dir", config._arfbl_cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)


# xdist hands the files to its two workers in collection order (--no-loadscope-reorder
# in pyproject.toml): the longest go first, so that the workers end together.
LONGEST_FIRST = ("test_sweep_processes.py", "test_gp.py", "test_loop.py", "test_simulate.py", "test_sweep.py")


def pytest_collection_modifyitems(items):
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file's order kept


def pytest_unconfigure(config):
    cache = getattr(config, "_arfbl_cache", None)
    if cache is not None:
        shutil.rmtree(cache, ignore_errors=True)


@pytest.fixture(scope="module")
def reference_store(tmp_path_factory):
    """The store of helpers.SPEC, made by the command line in this process."""
    from helpers import _spec

    from arfbl_jax._cli import main

    tmp = tmp_path_factory.mktemp("ref")
    assert main(["sweep", str(_spec(tmp)), "--out", str(tmp / "store")]) == 0
    return tmp / "store"


@pytest.fixture(scope="module")
def reference_run(reference_store):
    return aj.open_sweep(reference_store)
