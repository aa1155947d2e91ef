"""Monte-Carlo and parameter sweeps: chunked ``vmap`` over trajectories, streamed to
an on-disk store that survives interruption.

Trajectory ``i`` is defined by its index alone: its static variant (controller kind x
model: the base model, or a GP per draw with each of ``gp_samples`` samples) is
``variants[i % S]``, controller fastest; with ``j = i // S``, its grid point is
``j % G`` and its random draw is ``r = j // G``, whose randomness is
``fold_in(key(seed), r)``.  So every controller and model sees the same references,
perturbations and GP data sets (paired comparisons; the GP data of draw ``r`` are one
identification trajectory, so data sets of different sizes are nested; it is fitted
once for all the draw's controllers), and a trajectory's numbers do not depend on the
chunk size or on how often the sweep was interrupted (with GP models, and across device
counts, they agree to the last bits, about 1e-13 relative, not bit for bit: XLA compiles
programs of other batch sizes, or partitioned ones, differently).

The store is a folder: ``spec.json`` (the resolved spec and its hash, written first) and
``chunks/*.nc``, one netCDF file per finished chunk, each written to a temporary name
and renamed, so a killed sweep leaves only whole chunks behind.
"""

import copy
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from . import _config
from ._config import ConfigError
from ._controllers import ARFBL, FBL, RFBL, Gains, Switching
from ._dynamics import random_perturbation
from ._gp import MIN_SAMPLES, GPModel, fit_gp, identification_data
from ._io import atomic_write
from ._references import SinusoidReference
from ._simulate import simulate

STATUS = {0: "ok", 1: "non-finite state", 2: "solver failure", 3: "diverged", 4: "rfbl infeasible"}
_AXES = ("k_rho", "eps", "eps1", "p", "kp", "kd", "e0", "temperature", "amplitude", "delta")
_SPEC = {
    "trajectories": (int, 1000),
    "chunk_size": (int, 4096),
    "seed": (int, 0),
    "controllers": (list, ["arfbl"]),
    "models": (list, ["base"]),
    "gp_samples": (list, []),
    "random_reference": (bool, True),
    "perturbation_delta": (float, 0.0),
    "divergence_threshold": (float, math.pi),
}


class SweepError(ValueError):
    """A sweep spec or store is invalid."""


def load_spec(path) -> dict:
    """Read and resolve a sweep spec (TOML)."""
    return resolve_spec(_config.read_toml(path, "sweep spec", SweepError))


def resolve_spec(raw: dict) -> dict:
    """Validate a sweep spec and complete it with defaults."""
    allowed = {"sweep", "grid", "random", "base", "store"}
    for section in raw:
        if section not in allowed:
            raise SweepError(f"unknown section [{section}]; allowed: {', '.join(sorted(allowed))}")
    sweep = {}
    given = raw.get("sweep", {})
    for key in given:
        if key not in _SPEC:
            raise SweepError(f"unknown key sweep.{key}; allowed: {', '.join(_SPEC)}")
    for key, (kind, default) in _SPEC.items():
        value = given.get(key, default)
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise SweepError(f"sweep.{key}: expected {kind.__name__}, got {value!r}")
        sweep[key] = value
    if sweep["trajectories"] < 1 or sweep["chunk_size"] < 1:
        raise SweepError("sweep.trajectories and sweep.chunk_size must be >= 1")
    bad = [c for c in sweep["controllers"] if c not in ("fbl", "rfbl", "arfbl")]
    if bad or not sweep["controllers"]:
        raise SweepError(f"sweep.controllers: must be a non-empty list of fbl, rfbl, arfbl, got {sweep['controllers']}")
    if (
        not sweep["models"]
        or any(m not in ("base", "gp") for m in sweep["models"])
        or len(set(sweep["models"])) < len(sweep["models"])
    ):
        raise SweepError(f"sweep.models: a non-empty list of distinct 'base', 'gp', got {sweep['models']}")
    if any(not isinstance(n, int) or isinstance(n, bool) or n < MIN_SAMPLES for n in sweep["gp_samples"]):
        raise SweepError(f"sweep.gp_samples: integers >= {MIN_SAMPLES}, got {sweep['gp_samples']}")
    if sweep["gp_samples"] and "gp" not in sweep["models"]:
        raise SweepError("sweep.gp_samples: given, but sweep.models has no 'gp'")
    if not 0 <= sweep["perturbation_delta"] < 1:
        raise SweepError("sweep.perturbation_delta: must be in [0, 1)")
    grid = {}
    for key, values in raw.get("grid", {}).items():
        if key not in _AXES:
            raise SweepError(f"unknown grid axis grid.{key}; allowed: {', '.join(_AXES)}")
        if (
            not isinstance(values, list)
            or not values
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)
        ):
            raise SweepError(f"grid.{key}: expected a non-empty list of numbers")
        grid[key] = [float(v) for v in values]
    rand = {}
    for key, dist in raw.get("random", {}).items():
        if key not in _AXES:
            raise SweepError(f"unknown random axis random.{key}; allowed: {', '.join(_AXES)}")
        if key in grid:
            raise SweepError(f"random.{key}: {key} is already a grid axis")
        if not (isinstance(dist, dict) and len(dist) == 1 and next(iter(dist)) in ("uniform", "log_uniform")):
            raise SweepError(f"random.{key}: expected {{uniform = [lo, hi]}} or {{log_uniform = [lo, hi]}}")
        kind, (lo, hi) = next(iter(dist.items()))
        if not lo < hi or (kind == "log_uniform" and lo <= 0):
            raise SweepError(f"random.{key}: need lo < hi (and lo > 0 for log_uniform), got [{lo}, {hi}]")
        rand[key] = {kind: [float(lo), float(hi)]}
    try:
        base = _config.resolve(raw.get("base", {}))
    except ConfigError as err:
        raise SweepError(f"base: {err}") from None
    if base["model"]["kind"] == "gp" and (sweep["perturbation_delta"] > 0 or "delta" in grid or "delta" in rand):
        raise SweepError(
            "sweep.perturbation_delta: model perturbations need an analytic model, not base.model.kind = gp"
        )
    if "gp" in sweep["models"] and not sweep["gp_samples"]:
        sweep["gp_samples"] = [base["gp"]["n_samples"]]
    if "gp" in sweep["models"] and base["gp"]["data_file"] is not None:
        raise SweepError("sweep.models = gp draws a data set per draw: base.gp.data_file cannot be used")
    store = {"time_series": False, "decimate": 10, **raw.get("store", {})}
    if set(store) - {"time_series", "decimate"}:
        raise SweepError(f"unknown key(s) in [store]: {sorted(set(store) - {'time_series', 'decimate'})}")
    if not isinstance(store["time_series"], bool) or not (
        isinstance(store["decimate"], int) and store["decimate"] >= 1
    ):
        raise SweepError("store.time_series must be true/false and store.decimate an integer >= 1")
    return {"sweep": sweep, "grid": grid, "random": rand, "base": base, "store": store}


def spec_hash(spec: dict) -> str:
    """Hash of everything that defines the trajectories (not their number, nor the
    chunk size)."""
    s = copy.deepcopy(spec)
    s["sweep"].pop("trajectories")
    s["sweep"].pop("chunk_size")
    return hashlib.sha256(json.dumps(s, sort_keys=True).encode()).hexdigest()[:16]


class _Layout(eqx.Module):
    """Index arithmetic of the sweep: trajectory -> (controller, grid point, draw)."""

    n_static: int = eqx.field(static=True)
    grid_axes: tuple = eqx.field(static=True)
    grid_shape: tuple = eqx.field(static=True)

    @property
    def n_grid(self):
        return math.prod(self.grid_shape)

    def split(self, index):
        s = index % self.n_static
        j = index // self.n_static
        return s, j % self.n_grid, j // self.n_grid


def variants(spec) -> list[tuple[str, str, int]]:
    """The static variants ``(controller, model, gp_samples)``, controller fastest;
    ``gp_samples`` is 0 for the base model."""
    sw = spec["sweep"]
    models = [("base", 0)] * ("base" in sw["models"]) + [("gp", n) for n in sw["gp_samples"]]
    return [(c, m, n) for m, n in models for c in sw["controllers"]]


def _layout(spec):
    grid = spec["grid"]
    return _Layout(len(variants(spec)), tuple(grid), tuple(len(v) for v in grid.values()))


def _axis_values(spec, layout, g, r):
    """Continuous axis values of grid point ``g`` and draw ``r`` (traced)."""
    base = spec["base"]
    defaults = {
        "k_rho": base["controller"]["k_rho"],
        "eps": base["controller"]["eps"],
        "eps1": base["controller"]["eps1"],
        "p": base["gains"]["p"],
        "kp": base["gains"]["kp"],
        "kd": base["gains"]["kd"],
        "e0": base["run"]["e0"],  # a scalar or one value per joint
        "temperature": base["switching"]["temperature"],
        "amplitude": base["reference"]["amplitude"],
        "delta": spec["sweep"]["perturbation_delta"],
    }
    values = {k: jnp.asarray(v, dtype=float) for k, v in defaults.items()}
    idx = jnp.unravel_index(g, layout.grid_shape) if layout.grid_shape else ()
    for axis, i in zip(layout.grid_axes, idx):
        values[axis] = jnp.asarray(spec["grid"][axis])[i]
    key = jax.random.fold_in(jax.random.key(spec["sweep"]["seed"]), r)
    for n, (axis, dist) in enumerate(sorted(spec["random"].items())):
        ((kind, (lo, hi)),) = dist.items()
        u = jax.random.uniform(jax.random.fold_in(key, 1000 + n))
        values[axis] = (
            lo + (hi - lo) * u if kind == "uniform" else jnp.exp(jnp.log(lo) + (jnp.log(hi) - jnp.log(lo)) * u)
        )
    return values, key


def _perturbed(spec):
    return spec["sweep"]["perturbation_delta"] > 0 or "delta" in spec["grid"] or "delta" in spec["random"]


def _draw(spec, layout, plant, base_model, base_ref, index):
    """Axis values, reference and (base) model of trajectory ``index``."""
    _, g, r = layout.split(index)
    v, key = _axis_values(spec, layout, g, r)
    k_ref, k_model = jax.random.split(jax.random.fold_in(key, 1))
    ref = base_ref
    if spec["sweep"]["random_reference"]:
        b = spec["base"]["reference"]
        ref = SinusoidReference.random(k_ref, n_terms=b["n_terms"], omega_min=b["omega_min"], omega_max=b["omega_max"])
    ref = SinusoidReference(ref.omega, v["amplitude"])
    model = random_perturbation(k_model, plant, v["delta"]) if _perturbed(spec) else base_model
    return v, ref, model


def _gp_draw(spec, layout, plant, index, n_samples):
    """The GP model of trajectory ``index``: fitted (``base.gp`` settings) to draw
    ``r``'s own identification data, ``n_samples`` samples of one reference-type
    trajectory with the draw's amplitude."""
    _, g, r = layout.split(index)
    v, key = _axis_values(spec, layout, g, r)
    k_data, k_fit = jax.random.split(jax.random.fold_in(key, 2))
    gp, ref = spec["base"]["gp"], spec["base"]["reference"]
    data = identification_data(
        k_data,
        plant,
        n_samples=n_samples,
        rate=gp["rate"],
        amplitude=v["amplitude"],
        n_terms=ref["n_terms"],
        noise_std=gp["noise_std"],
    )
    fit = fit_gp(data, key=k_fit, n_restarts=gp["n_restarts"], n_steps=gp["n_steps"], learning_rate=gp["learning_rate"])
    return GPModel.from_fit(data, fit), jnp.sum(fit.nmll)


def _trajectory(spec, layout, kind, plant, v, ref, model, bounds):
    """Simulate one drawn trajectory with controller ``kind`` (static); its record."""
    base = spec["base"]
    gains = Gains(jnp.full(2, v["kp"]), jnp.full(2, v["kd"]), v["p"])
    sw = Switching(
        base["switching"]["law"], v["temperature"], base["switching"]["vdot_scale"], base["switching"]["kernel"]
    )
    infeasible = jnp.asarray(False)
    if kind == "fbl":
        ctrl = FBL(model, gains)
    elif kind == "rfbl":
        infeasible = bounds.alpha >= 1  # eq. 11 has no valid rho: flagged, not averaged
        ctrl = RFBL(model, gains, bounds, eps=v["eps"], margin=base["controller"]["margin"], switching=sw)
    else:
        ctrl = ARFBL(model, gains, k_rho=v["k_rho"], eps=v["eps"], eps1=v["eps1"], switching=sw)
    integ = _config.build_integrator(base)
    sol = simulate(plant, ctrl, ref, e0=v["e0"], t1=base["run"]["t1"], integrator=integ)
    m = sol.metrics
    status = jnp.where((sol.status == 0) & ~(m.max_e <= spec["sweep"]["divergence_threshold"]), 3, sol.status)
    status = jnp.where(infeasible, 4, status)
    rec = {
        "ss_rms": m.ss_rms,
        "max_e": m.max_e,
        "peak_tau": m.peak_tau,
        "tv_per_s": m.tv_per_s,
        "final_rho": m.final_rho,
        "mean_rho_ss": m.mean_rho_ss,
        "max_z_ss": m.max_z_ss,
        "mean_e2": m.mean_e2,
        "mean_tau2": m.mean_tau2,
        "rho_q3": m.rho_q3,
        "max_z_q4": m.max_z_q4,
        "status": status,
        "omega": ref.omega,
        **{axis: v[axis] for axis in (*layout.grid_axes, *sorted(spec["random"]))},
    }
    if spec["store"]["time_series"]:
        d = spec["store"]["decimate"]
        rec.update(ts_e=sol.obs.e[::d], ts_tau=sol.obs.tau[::d], ts_rho=sol.obs.rho[::d])
    return rec


_RUNNERS: dict = {}


class _Runner:
    """The jitted, vmapped (and sharded) function of each controller kind."""

    def __init__(self, spec):
        from ._bounds import robust_bounds

        self.spec = spec
        self.layout = layout = _layout(spec)
        base = spec["base"]
        plant = _config.build_plant(base)
        base_model = _config.build_model(base, plant)
        base_ref = _config.build_reference(base)
        self.devices = jax.local_devices()
        t1, vf = base["run"]["t1"], base["controller"]["velocity_factor"]

        def bounds(model_ref):
            # Coarser grids than robust_bounds' defaults (the local refinement
            # removes most of the grid error): a sweep needs one per trajectory.
            return robust_bounds(plant, *model_ref, t1=t1, velocity_factor=vf, grid=91, coarse=25, vel=7)

        def fit(idx, n_samples):  # lax.map in batches: a fit's memory is O(restarts x n^2)
            return jax.lax.map(lambda i: _gp_draw(spec, layout, plant, i, n_samples), idx, batch_size=32)

        def chunk(idx, gp, variant):
            """Records of trajectories ``idx``; ``gp = (fitted, pos)``: their GP models
            are ``fitted[pos]`` (fitted once per draw for all its controllers)."""
            kind, model_kind, n_samples = variant
            v, ref, model = jax.vmap(lambda i: _draw(spec, layout, plant, base_model, base_ref, i))(idx)
            nmll = jnp.full(idx.shape, jnp.nan)
            if model_kind == "gp":
                model, nmll = jax.tree.map(lambda a: a[gp[1]], gp[0])
            # The bounds' search grids are large: lax.map in small batches keeps memory
            # at O(grid), not O(batch x grid).
            b = jax.lax.map(bounds, (model, ref), batch_size=16) if kind == "rfbl" else None
            sim = lambda v, ref, model, b: _trajectory(spec, layout, kind, plant, v, ref, model, b)
            rec = jax.vmap(sim)(v, ref, model, b)
            return {**rec, "gp_samples": jnp.full(idx.shape, n_samples), "gp_nmll": nmll}

        self.variants = variants(spec)
        self.fns = [jax.jit(lambda idx, gp, var=var: chunk(idx, gp, var)) for var in self.variants]
        self.fits = {n: jax.jit(lambda idx, n=n: fit(idx, n)) for _, m, n in self.variants if m == "gp"}
        mesh = jax.sharding.Mesh(np.array(self.devices), ("batch",))
        self.sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))

    def run(self, indices: np.ndarray, batch: int) -> dict:
        """Records of the trajectories ``indices`` (any order), as NumPy arrays.  Each
        controller's batch is padded (with repeats, dropped after) to ``batch`` rounded
        up to the device count, so every chunk reuses one compiled program."""
        n_static = self.layout.n_static
        s = indices % n_static
        out = {}
        n_dev = len(self.devices)
        size = -(-batch // n_dev) * n_dev

        def put(a):
            # The batch axis is sharded over the local devices (XLA partitions the
            # vmapped program).  Per-device dispatch of a single-device program would
            # keep the last bits independent of the device count, but concurrent
            # executions on XLA's CPU client deadlocked here (2 of 3 runs).  Only the
            # GP fits can outgrow ``size``: a chunk not starting at a draw boundary (a
            # resume with another chunk size) touches up to ``batch + 1`` draws.
            n = max(size, -(-a.size // n_dev) * n_dev)
            return jax.device_put(jnp.asarray(np.concatenate([a, np.repeat(a[-1:], n - a.size)])), self.sharding)

        fitted = {}  # gp_samples -> (draws j = i // n_static, their fits)
        for n, fit in self.fits.items():
            ks = [k for k, (_, m, nk) in enumerate(self.variants) if m == "gp" and nk == n]
            j = np.unique(indices[np.isin(s, ks)] // n_static)
            if j.size:  # a fit depends on the draw and grid point of j only
                fitted[n] = (j, fit(put(j * n_static + ks[0])))
        for k, (kind, model_kind, n) in enumerate(self.variants):
            idx = indices[s == k]
            if idx.size == 0:
                continue
            gp = None
            if model_kind == "gp":
                j, fits = fitted[n]
                gp = (fits, put(np.searchsorted(j, idx // n_static)))
            rec = jax.tree.map(lambda a: np.asarray(a)[: idx.size], self.fns[k](put(idx), gp))
            rec["index"] = idx
            rec["controller"] = np.full(idx.size, kind)
            rec["model"] = np.full(idx.size, model_kind)
            out = rec if not out else {key: np.concatenate([out[key], rec[key]]) for key in out}
        order = np.argsort(out["index"])
        return {k: v[order] for k, v in out.items()}


def _chunk_dataset(rec: dict, spec) -> xr.Dataset:
    dims = {
        "peak_tau": ("trajectory", "joint"),
        "omega": ("trajectory", "joint", "term"),
        "ts_e": ("trajectory", "time", "joint"),
        "ts_tau": ("trajectory", "time", "joint"),
        "ts_rho": ("trajectory", "time"),
    }
    data = {k: (dims.get(k, ("trajectory",)), v) for k, v in rec.items() if k != "index"}
    ds = xr.Dataset(data, coords={"trajectory": rec["index"].astype(np.int64)})
    if spec["store"]["time_series"]:
        save_dt = spec["base"]["integrator"]["save_dt"] * spec["store"]["decimate"]
        ds = ds.assign_coords(time=np.arange(ds.sizes["time"]) * save_dt)
    return ds


def _done_indices(store: Path) -> np.ndarray:
    chunks = sorted((store / "chunks").glob("*.nc"))
    ranges = [tuple(int(x) for x in p.stem.split("-")) for p in chunks]
    if not ranges:
        return np.zeros(0, dtype=np.int64)
    return np.concatenate([np.arange(a, b) for a, b in ranges])


def _open_store(store: Path, spec: dict) -> None:
    meta = {"hash": spec_hash(spec), "spec": spec}
    path = store / "spec.json"
    if jax.process_index() > 0:  # process 0 creates the store
        deadline = time.time() + 600
        while not path.exists() and time.time() < deadline:
            time.sleep(0.5)
    if path.exists():
        old = json.loads(path.read_text())
        if old["hash"] != meta["hash"]:
            raise SweepError(
                f"{store} was started with a different spec (hash {old['hash']}, this spec {meta['hash']}); "
                "use a new store, or the original spec"
            )
        return
    if store.exists() and any(store.iterdir()):
        raise SweepError(f"{store} exists and is not a sweep store")
    (store / "chunks").mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=1)))


def run_sweep(
    spec: dict, store, *, trajectories: int | None = None, chunk_size: int | None = None, progress=True
) -> dict:
    """Run (or resume) the sweep into ``store``; returns counts.

    Under ``jax.distributed`` (``jax.process_count() > 1``), process ``k`` of ``n``
    takes the trajectories of the chunks ``c = i // chunk_size`` with ``c % n == k``;
    all processes write to the same store (a shared file system), each its own files.
    """
    store = Path(store)
    spec = copy.deepcopy(spec)
    if trajectories is not None:
        if trajectories < 1:
            raise SweepError("--trajectories must be >= 1")
        spec["sweep"]["trajectories"] = trajectories
    chunk = chunk_size or spec["sweep"]["chunk_size"]
    _open_store(store, spec)
    n = spec["sweep"]["trajectories"]
    for stale in (store / "chunks").glob(".*.tmp"):  # left by a killed writer
        stale.unlink()
    done = _done_indices(store)
    todo = np.setdiff1d(np.arange(n), done)
    k, n_proc = jax.process_index(), jax.process_count()
    todo = todo[(todo // chunk) % n_proc == k]
    key = spec_hash(spec)
    if key not in _RUNNERS:  # compiled functions are reused by later calls in a process
        _RUNNERS.clear()
        _RUNNERS[key] = _Runner(spec)
    runner = _RUNNERS[key]
    start, finished = time.perf_counter(), 0
    for a in range(0, todo.size, chunk):
        idx = todo[a : a + chunk]
        # A chunk is a contiguous index range: split at gaps so names stay ranges.
        for part in np.split(idx, np.nonzero(np.diff(idx) != 1)[0] + 1):
            ds = _chunk_dataset(runner.run(part, -(-chunk // runner.layout.n_static)), spec)
            name = store / "chunks" / f"{part[0]:09d}-{part[-1] + 1:09d}.nc"
            atomic_write(name, lambda tmp, ds=ds: ds.to_netcdf(tmp, engine="netcdf4"))
        finished += idx.size
        if progress:
            rate = finished / (time.perf_counter() - start)
            eta = (todo.size - finished) / rate
            print(
                f"\r{done.size + finished}/{n} trajectories  {rate:.0f} traj/s  ETA {eta:.0f} s",
                end="",
                file=sys.stderr,
                flush=True,
            )
    if progress and todo.size:
        print(file=sys.stderr)
    return {"trajectories": n, "already_done": int(done.size), "simulated": int(todo.size)}


def open_sweep(store) -> xr.Dataset:
    """A sweep store as one ``xarray.Dataset`` along ``trajectory`` (the finished
    trajectories; ``attrs['complete']`` says whether all are there)."""
    store = Path(store)
    meta_path = store / "spec.json"
    if not meta_path.exists():
        raise SweepError(f"{store} is not a sweep store (no spec.json)")
    meta = json.loads(meta_path.read_text())
    chunks = sorted((store / "chunks").glob("*.nc"))
    if not chunks:
        raise SweepError(f"{store} holds no finished trajectories yet")
    parts = []
    for p in chunks:
        with xr.open_dataset(p, engine="netcdf4") as f:
            parts.append(f.load())
    ds = xr.concat(parts, "trajectory").sortby("trajectory")
    ds.attrs.update(
        spec=json.dumps(meta["spec"]),
        spec_hash=meta["hash"],
        complete=int(ds.sizes["trajectory"] == meta["spec"]["sweep"]["trajectories"]),
    )
    return ds
