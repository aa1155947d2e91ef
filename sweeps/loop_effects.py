"""Experiment 1's ARFBL run (RR arm, nominal model, k_rho = 1000, eps = 0.5, hard law,
T = 10 s) with the real-robot effects of ``[loop]`` switched on one by one: sampled
at 1 kHz (zero-order hold, 4 plant steps of 0.25 ms), position noise, estimated
velocities, torque limits, friction the model does not know.  Prints one row per
loop and, last, one JSON object.

    python sweeps/loop_effects.py
"""

import json

from arfbl_jax import Experiment

NOISE = 1e-4  # rad: about one count of a 16-bit encoder (2 pi / 65,536 = 9.6e-5 rad)
STEPS = [
    ("continuous (the paper's)", {}, {}),
    ("1 kHz ZOH", {"control_dt": 1e-3}, {}),
    ("+ position noise 1e-4 rad", {"control_dt": 1e-3, "q_noise": NOISE}, {}),
    ("+ filtered velocity, 100 Hz", {"control_dt": 1e-3, "q_noise": NOISE, "velocity": "filtered"}, {}),
    (
        "+ torque limits 60 / 15 N m",
        {"control_dt": 1e-3, "q_noise": NOISE, "velocity": "filtered", "torque_limit": [60.0, 15.0]},
        {},
    ),
    (
        "+ friction 0.5 N m s/rad, 0.5 N m",
        {"control_dt": 1e-3, "q_noise": NOISE, "velocity": "filtered", "torque_limit": [60.0, 15.0]},
        {"viscous": 0.5, "coulomb": 0.5},
    ),
]


def main():
    out = []
    print(f"{'loop':36s} {'ss_rms [rad]':>12s} {'TV/s [N m/s]':>13s} {'rho(T)':>8s} {'max ||z|| q4':>12s}")
    for name, loop, plant in STEPS:
        integrator = {"dt": 2.5e-4} if loop else {}
        exp = Experiment.from_dict({"loop": loop, "plant": plant, "integrator": integrator})
        sol = exp.simulate(*exp.build(), throw=False)
        m = sol.metrics
        row = {
            "loop": name,
            "ss_rms": float(m.ss_rms),
            "tv_per_s": float(m.tv_per_s),
            "final_rho": float(m.final_rho),
            "max_z_q4": float(m.max_z_q4),
            "status": int(sol.status),
        }
        out.append(row)
        print(
            f"{name:36s} {row['ss_rms']:12.4g} {row['tv_per_s']:13.4g} {row['final_rho']:8.4g} {row['max_z_q4']:12.3g}"
        )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
