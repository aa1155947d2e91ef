"""``arfbl-jax reproduce``: the paper's experiments on the embedded defaults, with
figures like the paper's and the claims of experiments.md decided with numbers."""

import copy
import json
import time
from pathlib import Path

import jax
import numpy as np

from . import _config
from ._io import atomic_write, metrics_dict
from ._simulate import Integrator, simulate


def _run(cfg):
    setup = _config.build(cfg)
    # A 1 ms save grid: claims 2 and 7 are decided on the 1 ms samples.
    integ = Integrator(dt=setup.integrator.dt, save_dt=1e-3, solver=setup.integrator.solver)
    fn = jax.jit(lambda c, r, e0: simulate(setup.plant, c, r, e0=e0, t1=setup.t1, integrator=integ))
    sol = fn(setup.controller, setup.reference, setup.e0)
    return setup, jax.tree.map(np.asarray, sol)


def _with(cfg, **sections):
    out = copy.deepcopy(cfg)
    for section, values in sections.items():
        out[section].update(values)
    return _config.resolve(out)


def experiment1(cfg: dict | None = None) -> dict:
    """Experiment 1 (perturbed nominal model): ARFBL vs RFBL (and FBL for context),
    and ARFBL with eq. 18 (``eps1 = 0.1``), all on the hard law."""
    base = _with(cfg or _config.resolve({}), switching={"law": "hard"}, model={"kind": "nominal"})
    runs = {}
    for name, kw in {
        "ARFBL": {"run": {"controller": "arfbl"}},
        "RFBL": {"run": {"controller": "rfbl"}},
        "FBL": {"run": {"controller": "fbl"}},
        "ARFBL_eps1": {"run": {"controller": "arfbl"}, "controller": {"eps1": 0.1}},
    }.items():
        runs[name] = _run(_with(base, **kw))
    return {"config": base, "runs": runs}


def _half(sol, t1):
    return sol.ts >= t1 / 2 - 1e-12


def claims_experiment1(exp) -> list[dict]:
    cfg, runs = exp["config"], exp["runs"]
    t1 = cfg["run"]["t1"]
    a, r = runs["ARFBL"][1], runs["RFBL"][1]
    ratio = float(a.metrics.ss_rms / r.metrics.ss_rms)
    rho_rfbl = float(np.mean(r.obs.rho[_half(r, t1)]))
    rho_a = float(a.obs.rho[-1])
    e7 = runs["ARFBL_eps1"][1]
    z_max = float(np.max(e7.obs.z_norm[_half(e7, t1)]))
    eps = cfg["controller"]["eps"]
    return [
        {
            "claim": 1, "holds": ratio <= 1.5,
            "evidence": {"ss_rms_arfbl": float(a.metrics.ss_rms), "ss_rms_rfbl": float(r.metrics.ss_rms),
                         "ratio": ratio, "threshold": 1.5},
        },
        {
            "claim": 2, "holds": abs(rho_a - rho_rfbl) <= 0.25 * rho_rfbl,
            "evidence": {"rho_arfbl_T": rho_a, "mean_rho_rfbl_second_half": rho_rfbl,
                         "relative_gap": abs(rho_a - rho_rfbl) / rho_rfbl, "threshold": 0.25},
        },
        {
            "claim": 7, "holds": z_max < eps,
            "evidence": {"eps1": 0.1, "max_z_norm_second_half": z_max, "eps": eps},
        },
    ]


CLAIM_TEXT = {
    1: "Exp. 1: ARFBL reaches a steady-state error comparable to RFBL (ss_rms(ARFBL) <= 1.5 ss_rms(RFBL))",
    2: "Exp. 1: ARFBL's rho settles near RFBL's (|rho_ARFBL(T) - mean RFBL rho on [T/2, T]| <= 0.25 of that mean)",
    3: "Exp. 2: FBL with the GP model fails to track (ss_rms >= 0.05 rad)",
    4: "Exp. 2: ARFBL with the GP model tracks markedly better (ss_rms <= 0.5 ss_rms(FBL))",
    5: "Exp. 2: ARFBL's torques are smoother and smaller than FBL's (peak |tau_i| and TV/s)",
    6: "Exp. 2: rho grows, then settles in the boundary layer (rho(T) > 0, settled, ||z|| < eps on [0.75 T, T])",
    7: "With eq. 18 (eps1 = 0.1), xi converges to S_eps (||z|| < eps on [T/2, T])",
}


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def claims_markdown(claims, tables) -> str:
    lines = ["# Claims of the paper, checked", "",
             "Decided by the tests of experiments.md on the paper's hard switching law.", "",
             "| claim | statement | holds | evidence |", "|---|---|---|---|"]
    for c in claims:
        ev = "; ".join(f"{k} = {_fmt(v)}" for k, v in c["evidence"].items())
        text = CLAIM_TEXT[c["claim"]].replace("|", "\\|")
        lines.append(f"| {c['claim']} | {text} | {'yes' if c['holds'] else '**no**'} | {ev} |")
    for title, rows in tables.items():
        lines += ["", f"## {title}", "", "| run | ss_rms [rad] | max norm(e) [rad] | peak tau [N m] | TV/s [N m/s] | final rho | status |",
                  "|---|---|---|---|---|---|---|"]
        for name, m in rows.items():
            lines.append(f"| {name} | {m['ss_rms']:.4g} | {m['max_e']:.4g} | {_fmt(m['peak_tau'])} | "
                         f"{m['tv_per_s']:.4g} | {m['final_rho']:.4g} | {m['status']} |")
    return "\n".join(lines) + "\n"


def _figure_tracking(runs, names, title, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    ref = runs[names[0]][1]
    for j in range(2):
        axes[0, j].plot(ref.ts, ref.obs.q_des[:, j], "k--", lw=1, label="reference")
        for name in names:
            s = runs[name][1]
            axes[0, j].plot(s.ts, s.obs.q[:, j], lw=1, label=name)
            axes[1, j].plot(s.ts, s.obs.e[:, j], lw=1, label=name)
            axes[2, j].plot(s.ts, s.obs.tau[:, j], lw=0.8, label=name)
        axes[0, j].set_title(f"joint {j + 1}")
        axes[0, j].set_ylabel("q [rad]")
        axes[1, j].set_ylabel("e [rad]")
        axes[2, j].set_ylabel("tau [N m]")
        axes[2, j].set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _figure_rho(runs, names, title, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name in names:
        s = runs[name][1]
        ax.plot(s.ts, s.obs.rho, lw=1, label=name)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("rho [rad/s^2]")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def reproduce(out_dir: str | Path = "results", *, progress=print) -> list[dict]:
    """Run the paper's experiments and write figures, ``claims.md`` and ``claims.json``
    to ``out_dir``.  Every file is written atomically."""
    out = Path(out_dir)
    start = time.perf_counter()
    progress("experiment 1: perturbed nominal model (ARFBL, RFBL, FBL, ARFBL eq. 18)")
    exp1 = experiment1()
    claims = claims_experiment1(exp1)
    tables = {"Experiment 1 runs": {k: metrics_dict(s) for k, (_, s) in exp1["runs"].items()}}
    b = exp1["runs"]["RFBL"][0].controller.bounds
    progress("  RFBL bounds: " + ", ".join(f"{k} = {float(getattr(b, k)):.4g}" for k in ("alpha", "M_max", "Phi", "Q_M")))

    figures = {
        "fig2_arfbl_vs_rfbl.png": lambda p: _figure_tracking(exp1["runs"], ["ARFBL", "RFBL"], "Experiment 1: ARFBL vs RFBL (perturbed model)", p),
        "fig3_rho.png": lambda p: _figure_rho(exp1["runs"], ["ARFBL", "RFBL"], "Experiment 1: rho of ARFBL vs RFBL", p),
    }
    for name, draw in figures.items():
        atomic_write(out / name, lambda tmp, draw=draw: draw(tmp + ".png") or Path(tmp + ".png").replace(tmp))
    claims = sorted(claims, key=lambda c: c["claim"])
    atomic_write(out / "claims.json", lambda tmp: Path(tmp).write_text(json.dumps(claims, indent=2) + "\n"))
    atomic_write(out / "claims.md", lambda tmp: Path(tmp).write_text(claims_markdown(claims, tables)))
    for c in claims:
        progress(f"  claim {c['claim']}: {'holds' if c['holds'] else 'does NOT hold'}  "
                 + ", ".join(f"{k}={_fmt(v)}" for k, v in c["evidence"].items()))
    progress(f"wrote {out}/ in {time.perf_counter() - start:.1f} s")
    return claims
