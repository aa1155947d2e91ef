"""float32 against float64 on the shipped experiments (those of ``arfbl-jax reproduce``)
and on a Monte Carlo batch of experiment 1: the trajectories, rho, every metric and
every claim's decision, each run once in each precision (``integrator.precision``).

GP models are refused in float32 (their weights cancel far below float32's
resolution); their runs are left out, and the GP's own torque error in float32 is
printed instead.  Printed: per experiment and run the largest differences, then each
claim whose decision differs; the last line is one JSON object.

    python sweeps/float32_check.py            # the experiments + 256 random draws
    python sweeps/float32_check.py --quick    # experiment 1 + 32 draws
"""

import argparse
import json

import equinox as eqx
import jax
import numpy as np

import arfbl_jax as aj
from arfbl_jax.experiments import _reproduce as R
from arfbl_jax.sim._io import METRICS


def _in(precision, exp):
    return exp.replace(integrator={"precision": precision})


def _experiments(precision, quick):
    """{name: (results, claims)} of the shipped experiments without GP models."""
    e = lambda d=None: _in(precision, aj.Experiment.from_dict(d or {}))
    runs = {"1": lambda: R.experiment1(e())}
    if not quick:
        runs["3 (Panda)"] = lambda: R.experiment3(e(R.PANDA))
        runs["4"] = lambda: R.experiment4(None, e(R.PAYLOAD))
        runs["4 (Panda)"] = lambda: R.experiment4(exp=e(R.PANDA_PAYLOAD), smc=False)
        runs["5 (loop)"] = lambda: R.experiment1(e(R.REAL_LOOP))
    claims = {"4": R.claims_experiment4, "4 (Panda)": R.claims_experiment4}
    out = {}
    for name, run in runs.items():
        res = run()
        out[name] = (res, claims.get(name, R.claims_experiment1)(res))
    return out


def _gp_error():
    """The largest |tau| error [N m] of experiment 2's GP in float32 over its own data,
    and the largest |tau|."""
    exp = aj.Experiment().replace(model={"kind": "gp"})
    model, data, _ = exp.make_gp()
    n = model.n_joints
    x = np.asarray(model.X)
    tau = jax.vmap(model.inverse_dynamics)(x[:, :n], x[:, n : 2 * n], x[:, 2 * n :])
    to32 = lambda a: jax.numpy.asarray(a, "float32") if eqx.is_inexact_array(a) else a
    with jax.enable_x64(False):
        m32, x32 = jax.tree.map(to32, (model, x))
        tau32 = jax.vmap(m32.inverse_dynamics)(x32[:, :n], x32[:, n : 2 * n], x32[:, 2 * n :])
    return float(np.max(np.abs(np.asarray(tau) - np.asarray(tau32, float)))), float(np.max(np.abs(tau)))


def _relative(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    scale = np.maximum(np.abs(a), 1e-12)
    return float(np.max(np.abs(a - b) / scale))


def _compare_runs(r64, r32):
    """Per run: the largest |dq| [rad], |drho| relative to the run's peak rho, and the
    relative difference of each metric."""
    out = {}
    for name, a in r64.items():
        b = r32[name]
        peak = max(float(np.max(a.obs.rho)), 1e-12)
        out[name] = {
            "max_dq": float(np.max(np.abs(a.obs.q - b.obs.q))),
            "max_drho_rel": float(np.max(np.abs(a.obs.rho - b.obs.rho))) / peak,
            "metrics_rel": {m: _relative(getattr(a.metrics, m), getattr(b.metrics, m)) for m in METRICS},
        }
    return out


def _monte_carlo(n, precision):
    """Metrics of ``n`` random experiment-1 draws (reference and model), ARFBL, hard law."""
    exp = _in(precision, aj.Experiment()).replace(switching={"law": "hard"})
    plant = exp.make_plant()
    keys = jax.random.split(jax.random.key(7), n)

    def one(key):
        kr, km = jax.random.split(key)
        model = aj.random_perturbation(km, plant, 0.2)
        ref = aj.SinusoidReference.random(kr)
        ctrl = exp.make_controller(model, kind="arfbl")
        return aj.simulate(plant, ctrl, ref, t1=exp.run.t1, integrator=exp.make_integrator(), throw=False)

    sol = jax.jit(jax.vmap(one))(keys)
    return {m: np.asarray(getattr(sol.metrics, m)) for m in METRICS}, np.asarray(sol.status)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="experiment 1 and 32 draws only")
    args = parser.parse_args()
    results = {p: _experiments(p, args.quick) for p in ("float64", "float32")}
    summary, flips = {}, []
    print(f"{'experiment / run':>24} {'max |dq| [rad]':>15} {'max |drho|/rho':>15} {'worst metric (rel.)':>28}")
    for name, (res64, claims64) in results["float64"].items():
        res32, claims32 = results["float32"][name]
        runs = _compare_runs(res64["runs"], res32["runs"])
        for run, d in runs.items():
            worst = max(d["metrics_rel"], key=d["metrics_rel"].get)
            label = f"{name} {run}"
            print(
                f"{label:>24} {d['max_dq']:>15.2e} {d['max_drho_rel']:>15.2e} {worst:>18} {d['metrics_rel'][worst]:>9.2e}"
            )
        for c64, c32 in zip(claims64, claims32):
            if c64["holds"] != c32["holds"]:
                flips.append(f"{name}: {c64['claim']}")
                print(f"  claim {c64['claim']}: float64 {c64['holds']}, float32 {c32['holds']}: {c32['evidence']}")
        summary[name] = {"runs": runs, "claims": len(claims64)}
    if not args.quick:
        err, peak = _gp_error()
        print(
            f"experiment 2's GP in float32 (refused by simulate): torque error up to {err:.2f} N m (|tau| <= {peak:.1f})"
        )
        summary["gp_float32_tau_error"] = err
    n = 32 if args.quick else 256
    (m64, s64), (m32, s32) = (_monte_carlo(n, p) for p in ("float64", "float32"))
    rel = {m: np.abs(m64[m] - m32[m]) / np.maximum(np.abs(m64[m]), 1e-12) for m in METRICS}
    print(f"{n} random draws of experiment 1 (ARFBL): relative metric difference, median / max")
    for m in METRICS:
        print(f"  {m:>14}: {np.median(rel[m]):.2e} / {np.max(rel[m]):.2e}")
    print(f"  statuses equal: {bool(np.all(s64 == s32))}")
    summary["monte_carlo"] = {"n": n, **{m: [float(np.median(r)), float(np.max(r))] for m, r in rel.items()}}
    summary["claim_flips"] = flips
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
