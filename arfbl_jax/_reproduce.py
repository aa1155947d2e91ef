"""``arfbl-jax reproduce``: the paper's experiments on the embedded defaults, with
figures like the paper's and the claims of experiments.md decided with numbers."""

import copy
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import _config
from ._gp import model_quality
from ._io import atomic_write, metrics_dict
from ._simulate import Integrator, simulate


def _run(setup: _config.Setup):
    # A 1 ms save grid: the claims are decided on the 1 ms samples.
    integ = Integrator(dt=setup.integrator.dt, save_dt=1e-3, solver=setup.integrator.solver)
    fn = jax.jit(lambda p, c, r, e0: simulate(p, c, r, e0=e0, t1=setup.t1, integrator=integ))
    sol = fn(setup.plant, setup.controller, setup.reference, setup.e0)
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
        runs[name] = _run(_config.build(_with(base, **kw)))
    return {"config": base, "runs": runs}


def experiment2(cfg: dict | None = None) -> dict:
    """Experiment 2 (GP model from 50 samples): FBL vs ARFBL (``k_rho = 500``), hard
    law.  The GP is fitted once and shared by both controllers."""
    base = _with(
        cfg or _config.resolve({}), switching={"law": "hard"}, model={"kind": "gp"}, controller={"k_rho": 500.0}
    )
    plant = _config.build_plant(base)
    model, data, fit = _config.build_gp(base, plant)
    reference = _config.build_reference(base)
    setup = _config.Setup(
        plant,
        None,
        reference,
        jnp.asarray(base["run"]["e0"], dtype=float),
        base["run"]["t1"],
        _config.build_integrator(base),
    )
    runs = {
        name: _run(
            dataclasses.replace(
                setup,
                controller=_config.build_controller(_with(base, run={"controller": kind}), plant, model, reference),
            )
        )
        for name, kind in (("FBL", "fbl"), ("ARFBL", "arfbl"))
    }
    quality = model_quality(model, setup.plant, jax.random.key(base["gp"]["data_seed"] + 10_000))
    return {"config": base, "runs": runs, "fit": fit, "data": data, "quality": quality}


def claims_experiment2(exp) -> list[dict]:
    cfg, runs = exp["config"], exp["runs"]
    t1, eps = cfg["run"]["t1"], cfg["controller"]["eps"]
    f, a = runs["FBL"][1], runs["ARFBL"][1]
    ss_f, ss_a = float(f.metrics.ss_rms), float(a.metrics.ss_rms)
    late = a.ts >= 0.75 * t1 - 1e-12
    rho_T = float(a.obs.rho[-1])
    rho_75 = float(a.obs.rho[np.argmax(late)])
    z_late = float(np.max(a.obs.z_norm[late]))
    peak_f, peak_a = [float(x) for x in f.metrics.peak_tau], [float(x) for x in a.metrics.peak_tau]
    tv_f, tv_a = float(f.metrics.tv_per_s), float(a.metrics.tv_per_s)
    seeds = {"data_seed": cfg["gp"]["data_seed"], "fit_seed": cfg["gp"]["fit_seed"]}
    return [
        {"claim": 3, "holds": ss_f >= 0.05, "evidence": {"ss_rms_fbl_gp": ss_f, "threshold": 0.05, **seeds}},
        {
            "claim": 4,
            "holds": ss_a <= 0.5 * ss_f,
            "evidence": {
                "ss_rms_arfbl_gp": ss_a,
                "ss_rms_fbl_gp": ss_f,
                "ratio": ss_a / ss_f,
                "threshold": 0.5,
                **seeds,
            },
        },
        {
            "claim": 5,
            "holds": all(x <= y for x, y in zip(peak_a, peak_f)) and tv_a <= tv_f,
            "evidence": {
                "peak_tau_arfbl": peak_a,
                "peak_tau_fbl": peak_f,
                "tv_per_s_arfbl": tv_a,
                "tv_per_s_fbl": tv_f,
                **seeds,
            },
        },
        {
            "claim": 6,
            "holds": rho_T > 0 and rho_T - rho_75 <= 0.01 * rho_T and z_late < eps,
            "evidence": {"rho_T": rho_T, "rho_0.75T": rho_75, "max_z_norm_last_quarter": z_late, "eps": eps, **seeds},
        },
    ]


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
            "claim": 1,
            "holds": ratio <= 1.5,
            "evidence": {
                "ss_rms_arfbl": float(a.metrics.ss_rms),
                "ss_rms_rfbl": float(r.metrics.ss_rms),
                "ratio": ratio,
                "threshold": 1.5,
            },
        },
        {
            "claim": 2,
            "holds": abs(rho_a - rho_rfbl) <= 0.25 * rho_rfbl,
            "evidence": {
                "rho_arfbl_T": rho_a,
                "mean_rho_rfbl_second_half": rho_rfbl,
                "relative_gap": abs(rho_a - rho_rfbl) / rho_rfbl,
                "threshold": 0.25,
            },
        },
        {
            "claim": 7,
            "holds": z_max < eps,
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
    lines = [
        "# Claims of the paper, checked",
        "",
        "Decided by the tests of experiments.md on the paper's hard switching law.",
        "",
        "| claim | statement | holds | evidence |",
        "|---|---|---|---|",
    ]
    for c in claims:
        ev = "; ".join(f"{k} = {_fmt(v)}" for k, v in c["evidence"].items())
        text = CLAIM_TEXT[c["claim"]].replace("|", "\\|")
        lines.append(f"| {c['claim']} | {text} | {'yes' if c['holds'] else '**no**'} | {ev} |")
    for title, rows in tables.items():
        lines += [
            "",
            f"## {title}",
            "",
            "| run | ss_rms [rad] | max norm(e) [rad] | peak tau [N m] | TV/s [N m/s] | final rho | status |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, m in rows.items():
            lines.append(
                f"| {name} | {m['ss_rms']:.4g} | {m['max_e']:.4g} | {_fmt(m['peak_tau'])} | "
                f"{m['tv_per_s']:.4g} | {m['final_rho']:.4g} | {m['status']} |"
            )
    return "\n".join(lines) + "\n"


def _gp_markdown(exp2) -> str:
    fit, q = exp2["fit"], exp2["quality"]
    g = exp2["config"]["gp"]
    lines = [
        "",
        "## Experiment 2: the GP model",
        "",
        f"Data: {exp2['data'].X.shape[0]} samples (data_seed = {g['data_seed']}, noise_std = {g['noise_std']}); "
        f"fit: {g['n_restarts']} restarts x {g['n_steps']} adam steps (fit_seed = {g['fit_seed']}).",
        "",
        "| joint | lengthscales (q1, q2, qd1, qd2, qdd1, qdd2) | variance | noise std | NMLL (best) | NMLL of the restarts |",
        "|---|---|---|---|---|---|",
    ]
    for j in range(fit.nmll.shape[0]):
        lines.append(
            f"| {j + 1} | {_fmt([float(x) for x in fit.lengthscale[j]])} | {float(fit.variance[j]):.4g} | "
            f"{float(fit.noise_std[j]):.3g} | {float(fit.nmll[j]):.4g} | {_fmt([float(x) for x in fit.restart_nmll[j]])} |"
        )
    lines += ["", f"Model quality on {q['n_states']} held-out states along 4 fresh references:", ""]
    lines += [f"- {k}: {_fmt(v)}" for k, v in q.items() if k != "n_states"]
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
    progress(
        "  RFBL bounds: " + ", ".join(f"{k} = {float(getattr(b, k)):.4g}" for k in ("alpha", "M_max", "Phi", "Q_M"))
    )

    progress("experiment 2: GP model from 50 samples (FBL, ARFBL with k_rho = 500)")
    exp2 = experiment2()
    claims += claims_experiment2(exp2)
    tables["Experiment 2 runs (GP model)"] = {k: metrics_dict(s) for k, (_, s) in exp2["runs"].items()}
    fit = exp2["fit"]
    progress(
        f"  GP fit: NMLL per joint = {np.asarray(fit.nmll).round(3).tolist()}; "
        f"held-out torque RMSE = {np.round(exp2['quality']['torque_rmse'], 4).tolist()} N m"
    )
    extra = _gp_markdown(exp2)

    figures = {
        "fig2_arfbl_vs_rfbl.png": lambda p: _figure_tracking(
            exp1["runs"], ["ARFBL", "RFBL"], "Experiment 1: ARFBL vs RFBL (perturbed model)", p
        ),
        "fig3_rho.png": lambda p: _figure_rho(exp1["runs"], ["ARFBL", "RFBL"], "Experiment 1: rho of ARFBL vs RFBL", p),
        "fig4_gp_fbl_vs_arfbl.png": lambda p: _figure_tracking(
            exp2["runs"], ["FBL", "ARFBL"], "Experiment 2: FBL vs ARFBL with the GP model", p
        ),
        "fig5_gp_rho.png": lambda p: _figure_rho(
            exp2["runs"], ["ARFBL"], "Experiment 2: rho of ARFBL with the GP model", p
        ),
    }
    for name, draw in figures.items():
        atomic_write(out / name, lambda tmp, draw=draw: draw(tmp + ".png") or Path(tmp + ".png").replace(tmp))
    claims = sorted(claims, key=lambda c: c["claim"])
    atomic_write(out / "claims.json", lambda tmp: Path(tmp).write_text(json.dumps(claims, indent=2) + "\n"))
    atomic_write(out / "claims.md", lambda tmp: Path(tmp).write_text(claims_markdown(claims, tables) + extra))
    for c in claims:
        progress(
            f"  claim {c['claim']}: {'holds' if c['holds'] else 'does NOT hold'}  "
            + ", ".join(f"{k}={_fmt(v)}" for k, v in c["evidence"].items())
        )
    progress(f"wrote {out}/ in {time.perf_counter() - start:.1f} s")
    return claims
