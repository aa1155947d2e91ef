"""Training a learned residual (:class:`arfbl_jax.ResidualPolicy`) through the batched
closed loop: reverse-mode gradients of the tuning cost with respect to all of its
weights, on draws resampled at every step."""

import dataclasses
import math
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from ..controllers._residual import ResidualPolicy
from ._schema import ConfigError
from ._tune import BatchCost, LearnSettings, TuneSpec, aggregate

# The check draws are the training seed's first ones; each step's training batch is a
# block of draws after them, so no step trains on the draws early stopping judges by.
_CHECK_BLOCK = 1


def _batch(spec: TuneSpec, sampler, start: int, n: int, law: str, surrogate: str | None = None) -> BatchCost:
    """The draws ``start .. start + n - 1`` of ``sampler`` as a :class:`BatchCost` under
    the switching law ``law`` (``"smooth"``: the tuner's smoothing)."""
    return BatchCost.of(spec, sampler, jnp.arange(start, start + n), law, surrogate)


@eqx.filter_jit
def _loss_and_grad(cost: BatchCost, values: dict, policy: ResidualPolicy):
    params, static = eqx.partition(policy, eqx.is_array)

    def objective(params):
        costs = cost(values, eqx.combine(params, static))[0]
        return aggregate(cost.terms, costs)

    return jax.value_and_grad(objective)(params)


@eqx.filter_jit
def _held_out(cost: BatchCost, values: dict, policy: ResidualPolicy | None):
    return cost(values, policy)


def _check(cost: BatchCost, values: dict, policy: ResidualPolicy) -> tuple[float, int]:
    """The objective on the check draws and how many of them failed."""
    costs, status, _ = map(np.asarray, _held_out(cost, values, policy))
    return float(aggregate(cost.terms, costs)), int(np.sum(status != 0))


def _settings(spec: TuneSpec, overrides: dict) -> LearnSettings:
    """``spec.learn`` with ``overrides`` (checked as the settings are: ``learn.KEY``)."""
    unknown = set(overrides) - {f.name for f in dataclasses.fields(LearnSettings)}
    if unknown:
        raise ConfigError(f"learn: unknown settings {sorted(unknown)}; see [learn] in docs/config.md")
    return dataclasses.replace(spec.learn, **overrides)


def _windowed(spec: TuneSpec, window: float | None) -> TuneSpec:
    """``spec`` whose runs cut their derivatives every ``window`` seconds (none: itself)."""
    return spec if window is None else dataclasses.replace(spec, base=spec.windowed_base(window))


def _start(spec: TuneSpec, learn: LearnSettings, policy: ResidualPolicy | None, key):
    """The training seed's sampler, the default values, the check draws, the policy (a
    new one from ``key``, default the training seed's) and its check cost."""
    t = spec.tune
    sampler = spec.draws(t.seed).sampler()
    if policy is None:
        key = jax.random.key(t.seed) if key is None else key
        policy = ResidualPolicy(
            key, spec.base.n_joints, width=learn.width, depth=learn.depth, out_scale=learn.out_scale
        )
    values = {k: jnp.asarray(v) for k, v in spec.defaults().items()}
    check = _batch(spec, sampler, 0, t.check_trajectories or t.train_trajectories, "hard")
    return sampler, values, check, policy, _check(check, values, policy)[0]


def _result(policy, log, check_cost, default_check_cost, trajectories) -> dict:
    return {
        "policy": policy,
        "log": log,
        "check_cost": check_cost,
        "default_check_cost": default_check_cost,
        "trajectories": trajectories,
    }


def train_policy(
    spec: TuneSpec,
    policy: ResidualPolicy | None = None,
    *,
    key=None,
    progress: bool = True,
    **settings,
) -> dict:
    """Train ``policy`` (default: a new :class:`ResidualPolicy` of ``[learn]``'s width,
    depth and output scale, its last layer zero) on top of ``spec``'s controller at its
    base values, by adam (``learn.learning_rate``, the gradient clipped to global norm
    ``learn.clip``) on ``spec``'s cost (``[tune]``: tracking, effort, chattering and
    torque-limit terms, their mean or CVaR over the draws).  ``settings`` override
    ``[learn]``'s (``steps=50``).

    Each step trains on ``tune.train_trajectories`` new draws (reference, model
    perturbation, noise, the ``[random]`` axes) with the smoothed law; every
    ``learn.check_every`` steps the policy is judged with the hard law on
    ``tune.check_trajectories`` fixed draws that no step trains on, and training stops
    after ``learn.patience`` checks without a lower cost.  Reverse mode runs through the
    loop's checkpoints (one per save block), so its memory grows with T only by one
    state per block; ``learn.window`` truncates it (the gradient through the state cut
    every so many seconds).  Returns ``{"policy": the best checked, "log": [...],
    "check_cost", "default_check_cost", "trajectories"}`` (trajectories simulated in
    all, checks included)."""
    t, learn = spec.tune, _settings(spec, settings)
    steps, check_every, patience = learn.steps, learn.check_every, learn.patience
    train_spec = _windowed(spec, learn.window)
    sampler, values, check, policy, default_cost = _start(spec, learn, policy, key)
    n, n_check = t.train_trajectories, check.keys.shape[0]
    optim = optax.chain(optax.clip_by_global_norm(learn.clip), optax.adam(learn.learning_rate))
    state = optim.init(eqx.filter(policy, eqx.is_array))
    best, best_policy, stale, log, simulated = default_cost, policy, 0, [], n_check
    bar = tqdm(total=steps, desc="policy", unit="step", disable=not progress, file=sys.stderr)
    for step in range(steps):
        batch = _batch(train_spec, sampler, n_check * _CHECK_BLOCK + step * n, n, "smooth", learn.surrogate)
        loss, grads = _loss_and_grad(batch, values, policy)
        simulated += n
        row = {"step": step, "loss": float(loss), "check_cost": math.nan, "check_failures": 0}
        if np.isfinite(row["loss"]):
            updates, state = optim.update(grads, state, eqx.filter(policy, eqx.is_array))
            policy = eqx.apply_updates(policy, updates)
        if (step + 1) % check_every == 0 or step + 1 == steps:
            cost, failures = _check(check, values, policy)
            simulated += n_check
            row.update(check_cost=cost, check_failures=int(failures))
            if np.isfinite(cost) and cost < best and failures == 0:
                best, best_policy, stale = cost, policy, 0
            else:
                stale += 1
        log.append(row)
        bar.set_postfix_str(f"loss {row['loss']:.4g} check best {best:.4g}", refresh=False)
        bar.update()
        if stale >= patience:
            break
    bar.close()
    return _result(best_policy, log, best, default_cost, simulated)


def _summary(terms, costs, status, e2) -> dict:
    """The objective, 95th percentile and worst cost, the mean tracking cost over the
    draws that did not fail, and the failures."""
    ok = status == 0
    if not ok.any():
        nan = math.nan
        return {"cost": nan, "p95": nan, "worst": nan, "tracking": nan, "failed": int(costs.size), "draws": costs.size}
    return {
        "cost": float(aggregate(terms, costs[ok])),
        "p95": float(np.percentile(costs[ok], 95)),
        "worst": float(costs[ok].max()),
        "tracking": float(np.mean(e2[ok])),
        "failed": int((~ok).sum()),
        "draws": int(costs.size),
    }


def evaluate_policy(spec: TuneSpec, policies: dict, gains: dict | None = None) -> dict:
    """The defaults, each of ``policies`` (name -> :class:`ResidualPolicy`, on top of the
    default values) and each of ``gains`` (name -> parameter values, as ``tune``'s
    ``"tuned"``) on ``tune.test_trajectories`` held-out draws (the seed after the
    training seed's, as the tuners' evaluation) with the hard law: for each, the
    objective, the 95th percentile and the worst draw's cost, the mean tracking cost
    ``mean ||e||^2`` and the draws that failed (diverged or worse).  Each ``[ood]``
    scenario's numbers, on the same held-out draws with its fixed values, are under
    ``"ood"``, and the worst draw of them all is ``"ood_worst"``."""
    t = spec.tune
    scenarios = {"": (), **dict(spec.ood)}
    costs = {k: BatchCost.make(spec, t.seed + 1, t.test_trajectories, "hard", v) for k, v in scenarios.items()}
    defaults = {k: jnp.asarray(v) for k, v in spec.defaults().items()}
    runs = {"default": (defaults, None), **{k: (defaults, p) for k, p in policies.items()}}
    runs.update({k: ({n: jnp.asarray(v) for n, v in g.items()}, None) for k, g in (gains or {}).items()})
    out = {}
    for name, (values, policy) in runs.items():
        held = {k: _summary(t, *map(np.asarray, _held_out(c, values, policy))) for k, c in costs.items()}
        out[name] = held.pop("")
        if held:
            out[name].update(ood=held, ood_worst=max(h["worst"] for h in held.values()))
    return out


@eqx.filter_jit
def _population_loss(cost: BatchCost, values: dict, params, static):
    """The objective of each of a population of policies (``params`` stacked on a
    leading axis) on the same draws: one batch of candidates x draws."""
    return jax.vmap(lambda p: aggregate(cost.terms, cost(values, eqx.combine(p, static))[0]))(params)


def evolve_policy(
    spec: TuneSpec,
    policy: ResidualPolicy | None = None,
    *,
    generations: int = 50,
    key=None,
    progress: bool = True,
    **settings,
) -> dict:
    """The black-box baseline on the same weights: OpenAI's evolution strategy
    (Salimans et al. 2017), antithetic Gaussian perturbations of all the policy's
    weights (``learn.es_sigma``), their costs on the generation's
    ``tune.train_trajectories`` new draws (the smoothed law, as :func:`train_policy`),
    centred ranks as fitness, and adam (``learn.es_learning_rate``) on the estimated
    gradient.  ``learn.es_population`` pairs a generation; ``settings`` override
    ``[learn]``'s.  The check, the result and its accounting are :func:`train_policy`'s
    (checked after every generation; no early stopping: the budget is spent)."""
    t, learn = spec.tune, _settings(spec, settings)
    if generations < 1:
        raise ValueError(f"evolve_policy: generations must be >= 1, got {generations}")
    population, sigma = learn.es_population, learn.es_sigma
    sampler, values, check, policy, default_cost = _start(spec, learn, policy, None)
    n, n_check = t.train_trajectories, check.keys.shape[0]
    key = jax.random.key(t.seed + 1) if key is None else key
    params, static = eqx.partition(policy, eqx.is_array)
    optim = optax.adam(learn.es_learning_rate)
    state = optim.init(params)
    best, best_policy, log, simulated = default_cost, policy, [], n_check
    bar = tqdm(total=generations, desc="es", unit="generation", disable=not progress, file=sys.stderr)
    for g in range(generations):
        key, k = jax.random.split(key)
        leaves, tree = jax.tree.flatten(params)
        noise = [
            jax.random.normal(kk, (population, *x.shape)) for kk, x in zip(jax.random.split(k, len(leaves)), leaves)
        ]
        candidates = jax.tree.unflatten(
            tree, [jnp.concatenate([x + sigma * e, x - sigma * e]) for x, e in zip(leaves, noise)]
        )
        batch = _batch(spec, sampler, n_check * _CHECK_BLOCK + g * n, n, "smooth")
        losses = np.asarray(_population_loss(batch, values, candidates, static))
        simulated += 2 * population * n
        ranks = np.argsort(np.argsort(np.nan_to_num(losses, nan=np.inf))) / (losses.size - 1) - 0.5
        weight = jnp.asarray(ranks[:population] - ranks[population:])  # antithetic pairs
        grad = jax.tree.unflatten(tree, [jnp.tensordot(weight, e, axes=1) / (2 * population * sigma) for e in noise])
        updates, state = optim.update(grad, state, params)
        params = eqx.apply_updates(params, updates)
        cost, failures = _check(check, values, eqx.combine(params, static))
        simulated += n_check
        if np.isfinite(cost) and cost < best and failures == 0:
            best, best_policy = cost, eqx.combine(params, static)
        log.append({"step": g, "loss": float(np.nanmean(losses)), "check_cost": cost, "check_failures": int(failures)})
        bar.set_postfix_str(f"loss {log[-1]['loss']:.4g} check best {best:.4g}", refresh=False)
        bar.update()
    bar.close()
    return _result(best_policy, log, best, default_cost, simulated)
