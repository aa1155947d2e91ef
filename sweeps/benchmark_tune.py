"""Cost of one gradient of a tuning batch (16 draws, the smoothed law) against one
evaluation of it, in forward mode (``jax.jacfwd``: one tangent per search coordinate,
each draw's gradient) and reverse mode (checkpointed), as ``arfbl-jax tune`` computes
them, by the number of tuned coordinates; RR arm (T = 2 s) and Panda (T = 1 s, 16
coordinates: kp and kd per joint, k_rho, eps).  Ratios are best of 3, interleaved,
in one process; the last line printed is one JSON object.

    python sweeps/benchmark_tune.py            # RR at 2, 4, 6 and 8 coordinates, Panda at 16
    python sweeps/benchmark_tune.py --quick    # RR at 2 and 6
"""

import argparse
import json
import time

import jax
import jax.numpy as jnp

import arfbl_jax as aj
from arfbl_jax.experiments._tune import BatchCost, _costs, _costs_and_gradients

RR = {"run": {"t1": 2.0}}
PANDA = {
    "plant": {"robot": "panda", "payload_mass": 0.1, "payload_com": [0.0, 0.0, 0.05]},
    "model": {"kind": "nominal"},
    "reference": {"amplitude": 0.1, "omega_min": 3.141592653589793, "omega_max": 6.283185307179586},
    "run": {"t1": 1.0},
    "switching": {"sliding": "pointwise"},
}
SETS = {
    2: ["k_rho", "eps"],
    4: ["k_rho", "eps", "eps1", "p"],
    6: ["kp", "kd", "k_rho", "eps"],
    8: ["kp", "kd", "k_rho", "eps", "eps1", "p"],
}


def _wall(f, *args):
    t = time.perf_counter()
    jax.block_until_ready(f(*args))
    return time.perf_counter() - t


def measure(base: dict, parameters: list[str], B=16, repeat=3) -> dict:
    spec = aj.TuneSpec.from_dict({"tune": {"parameters": parameters, "train_trajectories": B}, "base": base})
    space = spec.space()
    cost = BatchCost.make(spec, 0, B, "smooth")
    x = jnp.asarray(space.coordinates(spec.defaults()))
    fns = {
        "value": lambda: _costs(cost, space.values(x)),
        "forward": lambda: _costs_and_gradients(cost, space, x, "forward"),
        "reverse": lambda: _costs_and_gradients(cost, space, x, "reverse"),
    }
    compile_s = {k: _wall(f) for k, f in fns.items()}  # the first call compiles
    best = {k: min(_wall(f) for _ in range(repeat)) for k, f in fns.items()}
    for _ in range(repeat - 1):  # interleaved: a slow moment of the machine hits all three
        for k, f in fns.items():
            best[k] = min(best[k], _wall(f))
    out = {"coordinates": space.dimension, "value_seconds": best["value"]}
    for mode in ("forward", "reverse"):
        out[mode] = best[mode] / best["value"]
        out[f"{mode}_compile_seconds"] = compile_s[mode]
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    rows = []
    for d in (2, 6) if args.quick else (2, 4, 6, 8):
        rows.append({"arm": "rr", **measure(RR, SETS[d])})
        print(json.dumps(rows[-1]), flush=True)
    if not args.quick:
        rows.append({"arm": "panda", **measure(PANDA, SETS[6])})
        print(json.dumps(rows[-1]), flush=True)
    print("| arm | coordinates | one evaluation [s] | forward / evaluation | reverse / evaluation |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['arm']} | {r['coordinates']} | {r['value_seconds']:.3f} | {r['forward']:.2f} | {r['reverse']:.2f} |"
        )
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
