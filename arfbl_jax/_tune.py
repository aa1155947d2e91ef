"""Gradient-based tuning of ARFBL's ``k_rho`` and ``eps`` (and optionally ``eps1``,
``kp``, ``kd``, ``p``) through the smoothed closed loop, evaluated honestly on held-out
draws with the paper's hard law, against the defaults and the best point of a grid
sweep over the same parameters.

Training and test draws (reference and perturbed model) come from the sweep machinery:
draw ``r`` of seed ``s`` is ``fold_in(key(s), r)``; training uses ``seed``, the
held-out test ``seed + 1``.
"""

import copy
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import _config
from ._controllers import ARFBL, Gains, Switching
from ._io import atomic_write
from ._simulate import simulate
from ._sweep import SweepError, _draw, _layout, open_sweep, resolve_spec, run_sweep

PARAMS = {  # name: (box lower, box upper) — all positive, optimised in log space
    "k_rho": (1.0, 1e6),
    "eps": (1e-3, 10.0),
    "eps1": (1e-4, 10.0),
    "kp": (1.0, 1e4),
    "kd": (0.1, 1e3),
    "p": (1e-1, 1e6),
}
_TUNE = {
    "parameters": (list, ["k_rho", "eps"]),
    "train_trajectories": (int, 16),
    "check_trajectories": (int, 16),  # not given: train_trajectories (resolve_tune_spec)
    "test_trajectories": (int, 256),
    "seed": (int, 0),
    "steps": (int, 40),
    "learning_rate": (float, 0.15),
    "patience": (int, 8),
    "temperature": (float, 0.1),
    "effort_weight": (float, 0.0),
    "tv_weight": (float, 0.0),
    "perturbation_delta": (float, 0.2),
    "mode": (str, "forward"),
    "max_log_gradient": (float, 10.0),
    "kernel": (str, "smoothstep"),
    "vdot_scale": (float, 30.0),
    "starts": (list, []),
    "max_screened_fraction": (float, 0.125),
}


def load_tune_spec(path) -> dict:
    """Read and resolve a tuning spec (TOML)."""
    return resolve_tune_spec(_config.read_toml(path, "tune spec", SweepError))


def resolve_tune_spec(raw: dict) -> dict:
    for section in raw:
        if section not in ("tune", "grid", "base"):
            raise SweepError(f"unknown section [{section}]; allowed: base, grid, tune")
    tune = {}
    for key in raw.get("tune", {}):
        if key not in _TUNE:
            raise SweepError(f"unknown key tune.{key}; allowed: {', '.join(_TUNE)}")
    for key, (kind, default) in _TUNE.items():
        value = raw.get("tune", {}).get(key, default)
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
            raise SweepError(f"tune.{key}: expected {kind.__name__}, got {value!r}")
        tune[key] = value
    bad = [p for p in tune["parameters"] if p not in PARAMS]
    if bad or not tune["parameters"]:
        raise SweepError(f"tune.parameters: choose from {', '.join(PARAMS)}, got {tune['parameters']}")
    if tune["kernel"] not in ("sigmoid", "smoothstep"):
        raise SweepError(f"tune.kernel: sigmoid or smoothstep, got {tune['kernel']!r}")
    if tune["mode"] not in ("forward", "reverse"):
        raise SweepError(f"tune.mode: forward or reverse, got {tune['mode']!r}")
    for key in ("train_trajectories", "steps", "patience"):
        if tune[key] < 1:
            raise SweepError(f"tune.{key}: must be >= 1")
    if "check_trajectories" not in raw.get("tune", {}):
        tune["check_trajectories"] = tune["train_trajectories"]
    if tune["check_trajectories"] < tune["train_trajectories"]:
        raise SweepError(
            f"tune.check_trajectories: must be >= train_trajectories = {tune['train_trajectories']} "
            f"(the training draws come first), got {tune['check_trajectories']}"
        )
    if tune["test_trajectories"] < 2:
        raise SweepError("tune.test_trajectories: must be >= 2 (the evaluation reports a standard error)")
    for key in ("learning_rate", "temperature", "vdot_scale", "max_log_gradient"):
        if not tune[key] > 0:
            raise SweepError(f"tune.{key}: must be > 0")
    if not 0 <= tune["max_screened_fraction"] < 0.5:
        raise SweepError(f"tune.max_screened_fraction: must be in [0, 0.5), got {tune['max_screened_fraction']}")
    for i, start in enumerate(tune["starts"]):
        if not isinstance(start, dict) or not start or set(start) - set(tune["parameters"]):
            raise SweepError(
                f"tune.starts[{i}]: a table of values for some of the tuned parameters "
                f"{tune['parameters']}, e.g. {{k_rho = 10000.0}}; got {start!r}"
            )
        for name, value in start.items():
            lo, hi = PARAMS[name]
            if not isinstance(value, int | float) or isinstance(value, bool) or not lo <= value <= hi:
                raise SweepError(f"tune.starts[{i}].{name}: a number in [{lo:g}, {hi:g}], got {value!r}")
    grid = raw.get("grid", {})
    if set(grid) != set(tune["parameters"]):
        raise SweepError(f"[grid] must give values for exactly the tuned parameters {tune['parameters']}")
    # The draws reuse the sweep machinery (one ARFBL "sweep" per seed).
    sweep = resolve_spec(
        {
            "sweep": {"controllers": ["arfbl"], "perturbation_delta": tune["perturbation_delta"]},
            "grid": grid,
            "base": raw.get("base", {}),
        }
    )
    return {"tune": tune, "grid": sweep["grid"], "base": sweep["base"], "draws": sweep}


def _draws(spec, seed, n):
    s = copy.deepcopy(spec["draws"])
    s["sweep"]["seed"] = seed
    s["grid"] = {}  # one grid point: draw r is trajectory r
    layout = _layout(s)
    base = s["base"]
    plant = _config.build_plant(base)
    model0 = _config.build_model(base, plant)
    ref0 = _config.build_reference(base)
    v, ref, model = jax.vmap(lambda i: _draw(s, layout, plant, model0, ref0, i))(jnp.arange(n))
    return plant, ref, model


def _defaults(spec):
    b = spec["base"]
    return {
        "k_rho": b["controller"]["k_rho"],
        "eps": b["controller"]["eps"],
        "eps1": max(b["controller"]["eps1"], 1e-3),
        "kp": b["gains"]["kp"],
        "kd": b["gains"]["kd"],
        "p": b["gains"]["p"],
    }


def _trajectory_cost(t, mean_e2, mean_tau2, tv_per_s):
    """One trajectory's cost from its metrics (simulated, or read from a sweep store)."""
    return mean_e2 + t["effort_weight"] * mean_tau2 + t["tv_weight"] * tv_per_s


def make_cost(spec, plant, refs, models, *, law):
    """Batch cost ``mean_batch(mean ||e||^2 + effort_weight mean ||tau||^2 +
    tv_weight TV/s)`` as a function of the parameter dict (``per_draw=True``: each
    draw's cost, unaveraged), with each draw's status."""
    t = spec["tune"]
    base = spec["base"]
    integ = _config.build_integrator(base)
    defaults = _defaults(spec)

    def one(params, ref, model):
        p = {**defaults, **params}
        gains = Gains(jnp.full(2, p["kp"]), jnp.full(2, p["kd"]), p["p"])
        eps1 = p["eps1"] if "eps1" in params else base["controller"]["eps1"]
        ctrl = ARFBL(
            model,
            gains,
            k_rho=p["k_rho"],
            eps=p["eps"],
            eps1=eps1,
            switching=Switching(law, t["temperature"], t["vdot_scale"], t["kernel"]),
        )
        sol = simulate(
            plant, ctrl, ref, e0=jnp.asarray(base["run"]["e0"], float), t1=base["run"]["t1"], integrator=integ
        )
        m = sol.metrics
        cost = _trajectory_cost(t, m.mean_e2, m.mean_tau2, m.tv_per_s)
        return cost, sol.status

    def cost(params, per_draw=False):
        c, status = jax.vmap(one, in_axes=(None, 0, 0))(params, refs, models)
        return (c if per_draw else jnp.mean(c)), status

    return cost


def _clip_log(names, x):
    lo = jnp.log(jnp.array([PARAMS[n][0] for n in names]))
    hi = jnp.log(jnp.array([PARAMS[n][1] for n in names]))
    return jnp.clip(x, lo, hi)


def tune(spec, *, progress=True) -> dict:
    """Adam in log space on the smoothed batch cost, from the defaults and from each of
    ``tune.starts`` (a start gives some parameters, the rest are the defaults), each
    stopped early on its training loss.  Returns the loss log and the tuned
    parameters: a start's best point, and with several starts the one whose cost with
    the hard law is lowest on the first ``check_trajectories`` draws of the training
    seed (the training draws, then fresh ones: the descents have fitted the training
    draws; by default the training draws only; those runs are counted too).

    Safeguards: where the gains make the 1 ms discrete loop unstable in the boundary
    layer (the regime in which the hard law chatters), a draw's tangent grows
    exponentially and its gradient is meaningless (non-finite, or |d log cost / d log
    param| above ``max_log_gradient``).  Up to ``max_screened_fraction`` of the
    draws may be such isolated accidents: they are left out of that step's gradient
    (the mean gradient of the others is used).  More of them means the cliff itself
    (leaving them out would bias the gradient towards it: the draws that chatter are
    the ones left out), so the step is undone and the step length halved, and
    doubled again (up to the schedule's) after each good step: the optimiser backs
    off the chattering cliff instead of being thrown by it, and keeps moving along it.
    Unless the batch loss, which counts every draw, is the lowest yet: past the cliff
    it rises (the chattering draws' torque variation), so a point where it fell is no
    cliff, however many tangents blew up there (some draw sets have several such
    draws at every gain worth having: docs/tuning.md, seed 6).
    """
    t = spec["tune"]
    names = t["parameters"]
    plant, refs, models = _draws(spec, t["seed"], t["train_trajectories"])
    cost = make_cost(spec, plant, refs, models, law="smooth")

    def loss(x, per_draw):
        c = cost(dict(zip(names, jnp.exp(x))), per_draw)[0]
        return c, c

    # (costs, their gradients): per draw in forward mode, where they come at no extra
    # cost (one tangent per parameter, batched by jacfwd, one shared primal), so a draw
    # whose tangent blew up can be screened out; of the mean in reverse mode.
    def grad_fn(x):
        if t["mode"] == "reverse":
            g, c = jax.grad(loss, has_aux=True)(x, False)
            return c[None], g[None]  # the mean, as one row
        g, c = jax.jacfwd(loss, has_aux=True)(x, True)
        return c, g

    grad_fn = jax.jit(grad_fn)
    log, candidates = [], []
    for i, start in enumerate([{}, *t["starts"]]):
        p0 = {**_defaults(spec), **start}
        x0 = jnp.log(jnp.array([p0[n] for n in names], dtype=float))
        run, x, value = _descend(t, names, grad_fn, x0, i, progress)
        log += run
        candidates.append({"start": i, **{n: float(v) for n, v in zip(names, jnp.exp(x))}, "smooth_cost": value})
    n = t["train_trajectories"] * len(log)
    if len(candidates) > 1:
        # The smoothed loss is a surrogate (at large k_rho it departs from the hard law):
        # the starts' results are compared on the hard law, on more draws than the
        # descents fitted (16 draws order two gains a factor 2 apart in k_rho as the
        # held-out draws do only 2 times in 3: docs/tuning.md).
        hard = jax.jit(make_cost(spec, *_draws(spec, t["seed"], t["check_trajectories"]), law="hard"))
        for c in candidates:
            c["hard_cost"] = float(hard({k: jnp.asarray(c[k]) for k in names})[0])
        n += t["check_trajectories"] * len(candidates)
    best = min(candidates, key=lambda c: np.nan_to_num(c.get("hard_cost", c["smooth_cost"]), nan=np.inf))
    tuned = {k: best[k] for k in names}
    return {"tuned": tuned, "log": log, "starts": candidates, "train_trajectories": n}


def _descend(t, names, grad_fn, x, start, progress):
    """One safeguarded adam run from ``x``: (its log, best x, best training loss)."""
    optim = optax.adam(optax.cosine_decay_schedule(t["learning_rate"], t["steps"], alpha=0.1))
    state = optim.init(x)
    log, best, best_x, stale, scale, prev = [], math.inf, x, 0, 1.0, None
    begin = time.perf_counter()
    for step in range(t["steps"]):
        costs, grads = map(np.asarray, grad_fn(x))
        value = float(np.mean(costs))
        with np.errstate(all="ignore"):
            log_grad = grads / costs[:, None]
            sane = np.all(np.isfinite(log_grad), axis=1) & (np.abs(log_grad).max(axis=1) <= t["max_log_gradient"])
        # Too many screened draws means the cliff, unless the loss is the lowest yet.
        few = (~sane).sum() <= t["max_screened_fraction"] * len(sane)
        ok = bool(np.isfinite(value) and sane.any() and (few or value < best))
        grad = jnp.asarray(grads[sane].mean(axis=0)) if ok else None
        log.append(
            {
                "start": start,
                "step": step,
                "loss": value,
                "accepted": int(ok),
                "screened": int((~sane).sum()),
                **{n: float(v) for n, v in zip(names, jnp.exp(x))},
            }
        )
        if ok and value < best:
            best, best_x, stale = value, x, 0
        else:
            stale += 1
        if progress:
            print(
                f"\rstart {start}  step {step + 1}/{t['steps']}  loss {value:.6g}  best {best:.6g}  "
                + " ".join(f"{n} {log[-1][n]:.4g}" for n in names)
                + ("" if ok else " (rejected)")
                + (f" ({(~sane).sum()} draws screened)" if ok and not sane.all() else "")
                + f"  {(time.perf_counter() - begin) / (step + 1):.1f} s/step",
                end="",
                file=sys.stderr,
                flush=True,
            )
        if stale >= t["patience"]:
            break
        if not ok:
            if prev is None:
                raise SweepError(
                    f"tune: the gradient at start {start} is unusable (loss {value:.3g}, "
                    f"d log cost / d log param per draw = {log_grad.tolist()}); "
                    "start from other gains or a larger temperature"
                )
            # Back to the last good point; the same adam step, half as long.
            (x, state, grad), scale = prev, scale / 2
        else:
            scale = min(1.0, 2 * scale)  # a trust region: it grows back after a good step
        prev = (x, state, grad)
        updates, state = optim.update(grad, state, x)
        x = _clip_log(names, x + scale * updates)
    if progress:
        print(file=sys.stderr)
    return log, best_x, best


def grid_search(spec, store, *, progress=False) -> dict:
    """Every grid point on the training draws with the hard law, run by the sweep
    engine into ``store`` (resumable: rerunning finishes it); the best point.

    Grid trajectory ``i`` is grid point ``i % G`` on training draw ``i // G``, the same
    draws the gradient tuning uses."""
    t = spec["tune"]
    s = copy.deepcopy(spec["draws"])
    n_grid = math.prod(len(v) for v in s["grid"].values())
    n = n_grid * t["train_trajectories"]
    s["sweep"].update(seed=t["seed"], trajectories=n, chunk_size=min(n, 4096))
    s["base"]["switching"]["law"] = "hard"
    run_sweep(s, store, progress=progress)
    ds = open_sweep(store)
    cost = _trajectory_cost(t, ds["mean_e2"], ds["mean_tau2"], ds["tv_per_s"])
    point = ds["trajectory"].values % n_grid
    costs = np.array([float(cost.values[point == g].mean()) for g in range(n_grid)])
    costs[~np.isfinite(costs)] = np.inf  # a point with a non-finite trajectory is out
    axes = list(s["grid"])  # grid point g unravels in the sweep's axis order
    values = np.array(np.meshgrid(*s["grid"].values(), indexing="ij")).reshape(len(axes), -1).T
    points = [dict(zip(axes, map(float, v))) for v in values]
    best = int(np.argmin(costs))
    return {"best": points[best], "costs": costs.tolist(), "points": points, "trajectories": n}


def evaluate(spec, params_sets: dict) -> dict:
    """Held-out cost (hard law) of each parameter set on the test draws, with each
    draw's cost (``"per_draw"``: the same draws for every set, for paired comparisons)."""
    t = spec["tune"]
    plant, refs, models = _draws(spec, t["seed"] + 1, t["test_trajectories"])
    batch_cost = make_cost(spec, plant, refs, models, law="hard")
    cost = jax.jit(lambda params: batch_cost(params, per_draw=True))
    out = {}
    for name, params in params_sets.items():
        c, status = cost({k: jnp.asarray(v) for k, v in params.items()})
        c = np.asarray(c)
        out[name] = {"cost": float(c.mean()), "failed": int(np.sum(np.asarray(status) != 0)), **params, "per_draw": c}
    return out


def paired_ratio(a, b) -> tuple[float, float]:
    """``mean(a) / mean(b)`` of per-draw costs on the same draws, and its standard
    error (delta method: the spread of ``a_i - r b_i``, so what the draws have in
    common cancels)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or a.shape != b.shape:
        raise ValueError(f"paired_ratio needs two equal-length sets of >= 2 costs, got {a.shape} and {b.shape}")
    r = a.mean() / b.mean()
    se = (a - r * b).std(ddof=1) / (math.sqrt(len(a)) * b.mean())
    return float(r), float(se)


def run_tune(spec, out_dir, *, progress=True) -> dict:
    out = Path(out_dir)
    names = spec["tune"]["parameters"]
    grid = grid_search(spec, out / "grid_store", progress=progress)  # first: resumable, checks the store
    result = tune(spec, progress=progress)
    defaults = {n: _defaults(spec)[n] for n in names}
    ev = evaluate(spec, {"default": defaults, "grid_best": grid["best"], "tuned": result["tuned"]})
    ratio, se = paired_ratio(ev["tuned"]["per_draw"], ev["grid_best"]["per_draw"])
    evaluation = {
        "default_cost": ev["default"]["cost"],
        "grid_best_cost": ev["grid_best"]["cost"],
        "tuned_cost": ev["tuned"]["cost"],
        "grid_trajectories": grid["trajectories"],
        "tune_trajectories": result["train_trajectories"],
        "test_trajectories": spec["tune"]["test_trajectories"],
        "tuned_vs_grid_best": ratio,
        "tuned_vs_grid_best_se": se,
        "parameters": {k: {n: v[n] for n in names} for k, v in ev.items()},
        "failed_test_trajectories": {k: v["failed"] for k, v in ev.items()},
        "starts": result["starts"],
        "mode": spec["tune"]["mode"],
        "temperature": spec["tune"]["temperature"],
    }
    fragment = "# Tuned by arfbl-jax tune; paste into a simulate configuration.\n"
    sections = {"controller": ("k_rho", "eps", "eps1"), "gains": ("kp", "kd", "p")}
    for section, keys in sections.items():
        tuned = {k: result["tuned"][k] for k in keys if k in result["tuned"]}
        if tuned:
            fragment += f"[{section}]\n" + "".join(f"{k} = {v!r}\n" for k, v in tuned.items())
    fragment += (
        f"# The step they were tuned and evaluated with:\n[integrator]\ndt = {spec['base']['integrator']['dt']!r}\n"
    )
    atomic_write(out / "tuned.toml", lambda tmp: Path(tmp).write_text(fragment))
    keys = ["start", "step", "loss", "accepted", "screened", *names]
    csv = ",".join(keys) + "\n" + "".join(",".join(repr(r[k]) for k in keys) + "\n" for r in result["log"])
    atomic_write(out / "loss.csv", lambda tmp: Path(tmp).write_text(csv))
    atomic_write(out / "evaluation.json", lambda tmp: Path(tmp).write_text(json.dumps(evaluation, indent=2) + "\n"))
    table = ["| gains | " + " | ".join(names) + " | held-out cost | failed |", "|---|" + "---|" * (len(names) + 2)]
    for k, v in ev.items():
        table.append(f"| {k} | " + " | ".join(f"{v[n]:.4g}" for n in names) + f" | {v['cost']:.6g} | {v['failed']} |")
    table.append("")
    table.append(
        f"Trajectories simulated: grid {grid['trajectories']}, tuning {result['train_trajectories']}; "
        f"held-out evaluation on {spec['tune']['test_trajectories']} draws with the hard law; "
        f"tuned / grid best = {ratio:.4f} +- {se:.4f} (standard error over the paired draws)."
    )
    atomic_write(out / "evaluation.md", lambda tmp: Path(tmp).write_text("\n".join(table) + "\n"))
    _plot_loss(result["log"], out / "loss.png")
    return evaluation


def _plot_loss(log, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for start in sorted({r["start"] for r in log}):
        run = [r for r in log if r["start"] == start]
        ax.semilogy([r["step"] for r in run], [r["loss"] for r in run], "o-", ms=3, label=f"start {start}")
    ax.legend()
    ax.set_xlabel("step")
    ax.set_ylabel("training loss (smoothed law)")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100))
    plt.close(fig)
