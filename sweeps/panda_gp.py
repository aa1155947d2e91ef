"""Experiment 2 on the Franka Panda: a GP model (21 inputs, 7 outputs) learned from
N samples of the true arm (experiment 3's setup: 0.1 kg payload, references
home +- 3 x 0.1 rad at [pi, 2 pi] rad/s), FBL against ARFBL (k_rho = 500), hard law,
T = 5 s.  For each data size: the GP's held-out quality and claims 3-6 decided on the
Panda.  The last line printed is one JSON object.

    python sweeps/panda_gp.py                   # N = 50, 100, 200
    python sweeps/panda_gp.py --samples 50 400
"""

import argparse
import json
import time

import numpy as np

from arfbl_jax import Experiment
from arfbl_jax.experiments._reproduce import PANDA, claims_experiment2, experiment2


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, nargs="+", default=[50, 100, 200])
    args = parser.parse_args()
    out = {}
    for n in args.samples:
        t0 = time.perf_counter()
        exp = experiment2(Experiment.from_dict({**PANDA, "gp": {"n_samples": n}}))
        q, runs = exp["quality"], exp["runs"]
        ratio = np.array(q["torque_rmse"]) / np.array(q["torque_rms"])
        row = {
            "torque_rmse_over_rms": ratio.round(3).tolist(),
            "M_rel_error": q["M_rel_error"],
            "n_rel_error": q["n_rel_error"],
            "M_positive_definite_fraction": q["M_positive_definite_fraction"],
            **{f"{k}_ss_rms": float(r.metrics.ss_rms) for k, r in runs.items()},
            **{f"{k}_status": int(r.status) for k, r in runs.items()},
            "claims": {c["claim"]: c["holds"] for c in claims_experiment2(exp)},
            "seconds": round(time.perf_counter() - t0, 1),
        }
        out[n] = row
        print(n, row, flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
