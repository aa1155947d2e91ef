"""What one training step of a learned residual costs: the gradient of a batch's cost
with respect to every weight of the policy (reverse mode through the loop's
checkpoints, the smoothed law), against the batch's cost alone with and without the
policy (the held-out program, the hard law), on a learning spec's draws (its [learn]
surrogate and window as training uses them).  Reports the first call's trace-and-lower
and XLA compile times, XLA's temporary buffers of the gradient (its peak working
memory beyond the arguments), best-of-3 wall times and sim-s/s.  The last line
printed is one JSON object.

    python sweeps/benchmark_learn.py sweeps/learn_panda.toml             # its batch and T
    python sweeps/benchmark_learn.py sweeps/learn_loop.toml --t1 4.0     # memory against T
"""

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp

import arfbl_jax as aj
from arfbl_jax.experiments import _learn


def _compiled(f, *args):
    t0 = time.perf_counter()
    lowered = f.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    return compiled, t1 - t0, time.perf_counter() - t1


def _best(f, *args, repeats=3):
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t)
    return best


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("spec", help="a learning spec (TOML)")
    parser.add_argument("--batch", type=int, help="draws a step (default: tune.train_trajectories)")
    parser.add_argument("--t1", type=float, help="horizon [s] (default: the spec's)")
    args = parser.parse_args()
    spec = aj.TuneSpec.load(args.spec)
    if args.t1 is not None:
        spec = dataclasses.replace(spec, base=spec.base.replace(run={"t1": args.t1}))
    batch = args.batch or spec.tune.train_trajectories
    sampler = spec.draws(spec.tune.seed).sampler()
    values = {k: jnp.asarray(v) for k, v in spec.defaults().items()}
    learn = spec.learn
    policy = aj.ResidualPolicy(jax.random.key(0), spec.base.n_joints, width=learn.width, depth=learn.depth)
    smooth = _learn._batch(_learn._windowed(spec, learn.window), sampler, 0, batch, "smooth", learn.surrogate)
    hard = _learn._batch(spec, sampler, 0, batch, "hard")
    grad, grad_trace, grad_compile = _compiled(_learn._loss_and_grad, smooth, values, policy)
    memory = grad.compiled.memory_analysis()
    forward, fwd_trace, fwd_compile = _compiled(_learn._held_out, hard, values, policy)
    plain, _, _ = _compiled(_learn._held_out, hard, values, None)
    sim_s = batch * spec.base.run.t1
    t_grad, t_fwd, t_plain = (
        _best(grad, smooth, values, policy),
        _best(forward, hard, values, policy),
        _best(plain, hard, values, None),
    )
    out = {
        "spec": args.spec,
        "robot": spec.base.plant.robot,
        "parameters": policy.n_parameters,
        "batch": batch,
        "t1": spec.base.run.t1,
        "gradient_trace_s": round(grad_trace, 2),
        "gradient_compile_s": round(grad_compile, 2),
        "forward_trace_s": round(fwd_trace, 2),
        "forward_compile_s": round(fwd_compile, 2),
        "gradient_temp_mib": round(memory.temp_size_in_bytes / 2**20, 1),
        "gradient_step_s": round(t_grad, 3),
        "gradient_sim_s_per_s": round(sim_s / t_grad, 1),
        "forward_sim_s_per_s": round(sim_s / t_fwd, 1),
        "forward_without_policy_sim_s_per_s": round(sim_s / t_plain, 1),
        "gradient_over_forward": round(t_grad / t_fwd, 2),
        "policy_over_plain": round(t_fwd / t_plain, 3),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    main()
