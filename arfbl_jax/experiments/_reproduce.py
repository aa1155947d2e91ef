"""``arfbl-jax reproduce``: the paper's experiments on the embedded defaults, with
figures like the paper's and the claims (:mod:`arfbl_jax.experiments._claims`) decided with
numbers."""

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from ..core._files import check_writable, new_figure, render_figure, write_figure, write_text
from ..core._process import Background
from ..core._style import TWO_COLUMNS, look, styled
from ..plants._gp import fit_diagnostics, model_quality
from ..sim._io import metrics_dict
from ._claims import BY_NUMBER, EQ18_EPS1, decide_claim
from ._experiment import Experiment
from ._schema import ConfigError

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def _run(exp: Experiment, plant, controller, reference):
    # Saved on the sample grid: the figures show every sample the claims are decided on.
    exp = exp.replace(integrator={"save_dt": exp.integrator.sample_dt})
    return jax.tree.map(np.asarray, exp.simulate(plant, controller, reference, throw=False))


def experiment1(exp: Experiment | None = None) -> dict:
    """Experiment 1 (perturbed nominal model): ARFBL vs RFBL (and FBL for context),
    and ARFBL with eq. 18 (``eps1 = 0.1``), all on the hard law."""
    base = (exp or Experiment()).replace(switching={"law": "hard"}, model={"kind": "nominal"})
    runs, bounds = {}, None
    for name, kind, eps1 in (
        ("ARFBL", "arfbl", None),
        ("RFBL", "rfbl", None),
        ("FBL", "fbl", None),
        ("ARFBL_eps1", "arfbl", EQ18_EPS1),
    ):
        e = base.replace(run={"controller": kind}, controller={} if eps1 is None else {"eps1": eps1})
        plant, controller, reference = e.build()
        bounds = controller.bounds if kind == "rfbl" else bounds
        runs[name] = _run(e, plant, controller, reference)
    return {"experiment": base, "runs": runs, "bounds": bounds}


def experiment2(exp: Experiment | None = None) -> dict:
    """Experiment 2 (GP model from 50 samples): FBL vs ARFBL (``k_rho = 500``), hard
    law.  The GP is fitted once and shared by both controllers."""
    base = (exp or Experiment()).replace(switching={"law": "hard"}, model={"kind": "gp"}, controller={"k_rho": 500.0})
    if base.gp.model_file is not None:
        raise ConfigError("gp.model_file: experiment 2 fits its own GP; leave model_file unset")
    plant = base.make_plant()
    model, data, fit = base.make_gp()
    reference = base.make_reference()
    runs = {
        name: _run(base, plant, base.make_controller(model, kind=kind), reference)
        for name, kind in (("FBL", "fbl"), ("ARFBL", "arfbl"))
    }
    quality = model_quality(model, plant, jax.random.key(base.gp.data_seed + 10_000), **base.reference_distribution)
    quality.update(fit_diagnostics(data, fit, model))
    return {"experiment": base, "runs": runs, "model": model, "fit": fit, "data": data, "quality": quality}


# Experiment 3: the Panda with a 0.1 kg tool at the flange that its model does not
# know, and the nominal inertial errors (masses x1.1, sizes x0.95). 0.1 kg is about
# the largest payload for which RFBL's condition alpha < 1 (eq. 8) still holds on the
# Panda (alpha = 0.91; 1.14 at 0.15 kg): a larger one leaves no RFBL to compare with.
# References: home +- 3 x 0.1 rad, frequencies in [pi, 2 pi] rad/s, which keep the
# joints within their position and velocity limits.
PANDA = {
    "plant": {"robot": "panda", "payload_mass": 0.1, "payload_com": [0.0, 0.0, 0.05]},
    "model": {"kind": "nominal"},
    "reference": {"amplitude": 0.1, "omega_min": 3.141592653589793, "omega_max": 6.283185307179586},
    "run": {"t1": 5.0},
}


def experiment3(exp: Experiment | None = None) -> dict:
    """Experiment 3 (ours): the Panda with an unknown payload and inertial errors;
    ARFBL, RFBL (estimated bounds), FBL and ARFBL with eq. 18, hard law."""
    return experiment1(exp or Experiment.from_dict(PANDA))


def claims_experiment3(exp) -> list[dict]:
    claims = claims_experiment1(exp)
    for c in claims:
        c["claim"] = f"{c['claim']}-panda"
    return claims


# Experiment 4: uncertainty that changes in time.  Experiment 1's arm and nominal model;
# a 2 kg point mass (0.44 of link 2's mass) is picked up at the tip at t = 2 s and
# released at t = 5 s, over 0.1 s each.  The paper's ARFBL, ARFBL with each law that
# lets rho decrease (leakage sigma = 1 /s; decay inside the layer k_dec = 1 /s,
# gamma = 0.5), sliding mode with the fixed gain 50 and Slotine-Li with Gamma = I; and,
# with experiment 2's GP model (fitted before the pick-up: it never saw the payload),
# ARFBL, the GP-variance term alone (beta = 2) and ARFBL with it.
PAYLOAD = {"plant": {"payload_mass": 2.0, "payload_t_on": 2.0, "payload_t_off": 5.0, "payload_ramp": 0.1}}
DECREASING = {
    "ARFBL_leakage": {"decrease": "leakage", "sigma": 1.0},
    "ARFBL_layer": {"decrease": "layer", "k_dec": 1.0, "gamma": 0.5},
}
BETA = 2.0
AFTER_RELEASE = 2.0  # [s] claim D1: rho below half its peak this long after the release
TV_CUT, SS_SLACK = 0.1, 1.2  # claim D3: TV/s after the release >= 10 % lower, ss_rms <= 1.2x
DECREASE_CLAIMS = {
    "D1": f"Exp. 4: after the release rho falls below half its peak within {AFTER_RELEASE:g} s; the paper's stays",
    "D2": "Exp. 4: with the decreasing law ||z|| < eps on [0.75 T, T]",
    "D3": f"Exp. 4: TV/s after the release >= {TV_CUT:.0%} lower, ss_rms <= {SS_SLACK} x the paper's law's",
    "D4": "Exp. 4: the alternative tracks at least as well as the paper's ARFBL with the same model (ss_rms <= 1x)",
}
# D4's pairs: the run, and the paper's ARFBL with the same model.
ALTERNATIVES = {
    "slotine_li": ("Slotine_Li", "ARFBL"),
    "gprfbl": ("GPRFBL", "ARFBL_gp"),
    "gp_adaptive": ("ARFBL_gp_variance", "ARFBL_gp"),
}


def experiment4(gp_model=None, exp: Experiment | None = None, *, smc: bool = True) -> dict:
    """Experiment 4 (ours): a payload picked up and released (``PAYLOAD``); ARFBL with
    the paper's law and each of ``DECREASING``, sliding mode (if ``smc``) and Slotine-Li
    with the nominal model; given ``gp_model`` (fitted to the arm without the payload),
    ARFBL, GPRFBL and ARFBL with the variance term with it; hard law."""
    base = (exp or Experiment.from_dict(PAYLOAD)).replace(switching={"law": "hard"}, model={"kind": "nominal"})
    plant, reference = base.make_plant(), base.make_reference()
    model = base.make_model(base.make_arm())
    run = lambda e, model, kind: _run(e, plant, e.make_controller(model, kind=kind), reference)
    # The paper's law as leakage at the rate 0: the same numbers bit for bit (tested),
    # and one compiled program for the three laws.
    runs = {"ARFBL": run(base.replace(controller={"decrease": "leakage", "sigma": 0.0}), model, "arfbl")}
    for name, law in DECREASING.items():
        runs[name] = run(base.replace(controller=law), model, "arfbl")
    if smc:
        runs["SMC"] = run(base, model, "smc")
    runs["Slotine_Li"] = run(base, model, "slotine_li")
    if gp_model is not None:
        gp = base.replace(model={"kind": "gp"})
        runs["ARFBL_gp"] = run(gp, gp_model, "arfbl")
        gp = gp.replace(controller={"beta": BETA})
        runs["GPRFBL"] = run(gp, gp_model, "gprfbl")
        runs["ARFBL_gp_variance"] = run(gp, gp_model, "arfbl")
    return {"experiment": base, "runs": runs, "plant": plant}


# Experiment 4 on the Panda: experiment 3's arm, model errors and references with a
# 2 kg payload (two thirds of its rated 3 kg) 5 cm beyond the flange, held from 1 to
# 2.5 s, T = 5 s.  Sliding mode and the GP are left out (the chain's programs are the
# slow part of reproduce).
PANDA_PAYLOAD = {
    **PANDA,
    "plant": {**PANDA["plant"], "payload_mass": 2.0, "payload_t_on": 1.0, "payload_t_off": 2.5, "payload_ramp": 0.1},
}


def claims_experiment4(exp) -> list[dict]:
    base = exp["experiment"]
    pl, eps = base.plant, base.controller.value("arfbl", "eps")
    released = pl.payload_t_off + pl.payload_ramp
    paper = exp["runs"]["ARFBL"]

    def rho_drop(sol):  # rho a while after the release, against its peak until then
        until = sol.ts <= released + AFTER_RELEASE + 1e-9
        return float(sol.obs.rho[until][-1]), float(sol.obs.rho[until].max())

    def tv_after(sol):
        tau = sol.obs.tau[sol.ts >= released - 1e-9]
        return float(np.abs(np.diff(tau, axis=0)).sum() / (sol.ts[-1] - released))

    p_now, p_peak = rho_drop(paper)
    claims = []
    for name in DECREASING:
        law = name.split("_")[1]
        sol = exp["runs"][name]
        now, peak = rho_drop(sol)
        claims.append(
            {
                "claim": f"D1-{law}",
                "holds": bool(now < 0.5 * peak and p_now >= 0.99 * p_peak),
                "evidence": {"rho_after": now, "rho_peak": peak, "paper_rho_after": p_now, "paper_rho_peak": p_peak},
            }
        )
        z4 = float(sol.metrics.max_z_q4)
        claims.append(
            {"claim": f"D2-{law}", "holds": z4 < eps, "evidence": {"max_z_norm_last_quarter": z4, "eps": eps}}
        )
        tv, tv_p = tv_after(sol), tv_after(paper)
        ss, ss_p = float(sol.metrics.ss_rms), float(paper.metrics.ss_rms)
        claims.append(
            {
                "claim": f"D3-{law}",
                "holds": bool(tv <= (1 - TV_CUT) * tv_p and ss <= SS_SLACK * ss_p),
                "evidence": {"tv_per_s_after": tv, "paper_tv_per_s_after": tv_p, "ss_rms": ss, "paper_ss_rms": ss_p},
            }
        )
    for key, (name, partner) in ALTERNATIVES.items():
        if name not in exp["runs"]:
            continue
        sol, ref = exp["runs"][name], exp["runs"][partner]
        ss, ss_p = float(sol.metrics.ss_rms), float(ref.metrics.ss_rms)
        evidence = {"ss_rms": ss, "paper_law_ss_rms": ss_p, "ratio": ss / ss_p, "max_e": float(sol.metrics.max_e)}
        claims.append(_unless_failed({"claim": f"D4-{key}", "holds": ss <= ss_p, "evidence": evidence}, sol, ref))
    return claims


# Experiment 5: experiments 1 and 2 in the loop a real robot runs.  The controller at
# 1 kHz (the Panda's rate), its torque held while the plant takes 4 steps of 0.25 ms;
# positions with Gaussian noise of 1e-4 rad (about one count of a 16-bit encoder,
# 2 pi / 2^16 = 9.6e-5 rad); velocities by differentiating them through a 100 Hz
# first-order filter; motors saturating at 60 / 15 N m (above the peaks of experiment
# 1's continuous runs, 51 / 4.3 N m); viscous (0.5 N m s/rad) and Coulomb (0.5 N m) friction that no
# model knows.
REAL_LOOP = {
    "loop": {
        "control_dt": 1e-3,
        "q_noise": 1e-4,
        "velocity": "filtered",
        "cutoff": 100.0,
        "torque_limit": [60.0, 15.0],
    },
    "plant": {"viscous": 0.5, "coulomb": 0.5},
    "integrator": {"dt": 2.5e-4},
}
EPS_SCAN = (0.1, 0.3, 1.0, 3.0, 10.0, 30.0)  # the boundary layers of the chattering figure


def experiment5(gp_model, exp: Experiment | None = None) -> dict:
    """Experiment 5 (ours): experiment 1's runs in the real-robot loop (``REAL_LOOP``),
    experiment 2's FBL and ARFBL with its GP ``gp_model`` (which knows no friction), and
    ARFBL over the boundary layers ``EPS_SCAN``; hard law."""
    base = exp or Experiment.from_dict(REAL_LOOP)
    out = experiment1(base)
    base = out["experiment"]
    plant, reference = base.make_plant(), base.make_reference()
    gp = base.replace(controller={"k_rho": 500.0})
    for name, kind in (("FBL_gp", "fbl"), ("ARFBL_gp", "arfbl")):
        out["runs"][name] = _run(gp, plant, gp.make_controller(gp_model, kind=kind), reference)
    model = base.make_model(base.make_arm())
    out["eps_scan"] = {
        eps: _run(base, plant, base.make_controller(model, base.make_params(eps=eps), kind="arfbl"), reference)
        for eps in EPS_SCAN
    }
    return out


def _unless_failed(claim: dict, *sols) -> dict:
    """A claim decided on a run that failed (diverged, non-finite, ...) does not hold,
    whatever its numbers say; the statuses join the evidence."""
    statuses = [int(s.status) for s in sols]
    if any(statuses):
        claim["holds"] = False
        claim["evidence"]["failed_status"] = statuses
    return claim


def _decide(number, runs, arfbl, partner, eps, **context) -> dict:
    """Claim ``number`` on the runs named ``arfbl`` and ``partner`` (None: none)."""
    sols = [runs[arfbl]] + ([runs[partner]] if partner else [])
    metrics = [s.metrics for s in sols] + [None] * (partner is None)
    return _unless_failed(decide_claim(number, *metrics, eps, **context), *sols)


def claims_experiment5(exp) -> list[dict]:
    eps, runs = exp["experiment"].controller.value("arfbl", "eps"), exp["runs"]
    claims = [
        _decide(1, runs, "ARFBL", "RFBL", eps),
        _decide(4, runs, "ARFBL_gp", "FBL_gp", eps),
        _decide(7, runs, "ARFBL_eps1", None, eps),
    ]
    for c in claims:
        c["claim"] = f"{c['claim']}-loop"
    return claims


def claims_experiment1(exp) -> list[dict]:
    eps, runs = exp["experiment"].controller.value("arfbl", "eps"), exp["runs"]
    # RFBL's rho(T) beside the largest rho the step integrates stably in the boundary
    # layer: above it, RFBL's metrics are the step's, not the law's.
    limit = exp["experiment"].rfbl_rho_limit()
    step = (
        {} if limit is None else {"rho_rfbl_T": float(runs["RFBL"].metrics.final_rho), "rfbl_rho_limit": float(limit)}
    )
    return [
        _decide(1, runs, "ARFBL", "RFBL", eps, **step),
        _decide(2, runs, "ARFBL", "RFBL", eps),
        _decide(7, runs, "ARFBL_eps1", None, eps),
    ]


def claims_experiment2(exp) -> list[dict]:
    g, eps, runs = exp["experiment"].gp, exp["experiment"].controller.value("arfbl", "eps"), exp["runs"]
    return [_decide(n, runs, "ARFBL", "FBL", eps, data_seed=g.data_seed, fit_seed=g.fit_seed) for n in (3, 4, 5, 6)]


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
        "Decided by the tests of docs/conventions.md on the paper's hard switching law.",
        "",
        "| claim | statement | holds | evidence |",
        "|---|---|---|---|",
    ]
    for c in claims:
        ev = "; ".join(f"{k} = {_fmt(v)}" for k, v in c["evidence"].items())
        key = str(c["claim"]).split("-")[0]
        text = (DECREASE_CLAIMS[key] if key in DECREASE_CLAIMS else BY_NUMBER[int(key)].statement).replace("|", "\\|")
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
    g = exp2["experiment"].gp
    lines = [
        "",
        "## Experiment 2: the GP model",
        "",
        f"Data: {exp2['data'].X.shape[0]} samples (data_seed = {g.data_seed}, noise_std = {g.noise_std}); "
        f"fit: {g.n_restarts} L-BFGS restarts, to a gradient norm of {g.gtol:g} or {g.max_iters} iterations "
        f"(fit_seed = {g.fit_seed}).",
        "",
        "| joint | lengthscales (q1, q2, qd1, qd2, qdd1, qdd2) | variance | noise std | NMLL (best) "
        "| gradient norm, iterations | NMLL of the restarts |",
        "|---|---|---|---|---|---|---|",
    ]
    for j in range(fit.nmll.shape[0]):
        lines.append(
            f"| {j + 1} | {_fmt([float(x) for x in fit.lengthscale[j]])} | {float(fit.variance[j]):.4g} | "
            f"{float(fit.noise_std[j]):.3g} | {float(fit.nmll[j]):.4g} | "
            f"{float(fit.grad_norm[j]):.1e}, {int(fit.iterations[j])} | "
            f"{_fmt([float(x) for x in fit.restart_nmll[j]])} |"
        )
    lines += ["", f"Model quality on {q['n_states']} held-out states along 4 fresh references:", ""]
    lines += [f"- {k}: {_fmt(v)}" for k, v in q.items() if k != "n_states"]
    return "\n".join(lines) + "\n"


@styled
def _figure_tracking(runs, names, title) -> "Figure":
    ref = runs[names[0]]
    n = ref.obs.q.shape[-1]
    fig = new_figure(figsize=(5.5 * n if n <= 2 else 2.6 * n, 8), layout="tight")
    axes = fig.subplots(3, n, sharex=True, squeeze=False)
    for j in range(n):
        axes[0, j].plot(ref.ts, ref.obs.q_des[:, j], "k--", lw=1, label="reference")
        for name in names:
            s = runs[name]
            axes[0, j].plot(s.ts, s.obs.q[:, j], lw=1, label=name, **look(name))
            axes[1, j].plot(s.ts, s.obs.e[:, j], lw=1, label=name, **look(name))
            axes[2, j].plot(s.ts, s.obs.tau[:, j], lw=0.8, label=name, **look(name))
        axes[0, j].set_title(f"joint {j + 1}")
        axes[0, j].set_ylabel("q [rad]")
        axes[1, j].set_ylabel("e [rad]")
        axes[2, j].set_ylabel("tau [N m]")
        axes[2, j].set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title)
    return fig


@styled
def _figure_rho(runs, names, title) -> "Figure":
    fig = new_figure(figsize=(TWO_COLUMNS, 3.0), layout="tight")
    ax = fig.subplots()
    for name in names:
        ax.plot(runs[name].ts, runs[name].obs.rho, lw=1, label=name, **look(name))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("rho [rad/s^2]")
    ax.set_title(title)
    ax.legend()
    return fig


@styled
def _figure_payload(exp4, title: str) -> "Figure":
    """rho, ||z|| and joint 1's torque of every run of experiment 4, with the payload's
    fraction."""
    runs, plant = exp4["runs"], exp4["plant"]
    eps = exp4["experiment"].controller.value("arfbl", "eps")
    fig = new_figure(figsize=(TWO_COLUMNS, 7.0), layout="tight")
    axes = fig.subplots(3, 1, sharex=True)
    ts = runs["ARFBL"].ts
    held = np.asarray(jax.vmap(plant.fraction)(jnp.asarray(ts)))
    for name, s in runs.items():
        axes[0].plot(s.ts, s.obs.rho, lw=1, label=name, **look(name))
        axes[1].plot(s.ts, s.obs.z_norm, lw=0.8, label=name, **look(name))
        axes[2].plot(s.ts, s.obs.tau[:, 0], lw=0.8, label=name, **look(name))
    axes[1].axhline(eps, color="k", ls="--", lw=1, label="eps")
    for ax in axes:
        ax.fill_between(ts, 0, 1, where=held > 0.5, color="0.9", transform=ax.get_xaxis_transform(), zorder=0)
    axes[0].set(ylabel="rho [rad/s^2]", title=f"Experiment 4: {title} (shaded)")
    axes[1].set(ylabel="||z||", yscale="log")
    axes[2].set(ylabel="tau_1 [N m]", xlabel="t [s]")
    axes[0].legend(fontsize=8)
    return fig


@styled
def _figure_chattering(exp5, continuous) -> "Figure":
    """ARFBL's torque in the real-robot loop against the continuous loop's: over half a
    second, its spectrum over [T/2, T], and TV/s and ss_rms against eps."""
    loop, cont = exp5["runs"]["ARFBL"], continuous["ARFBL"]
    t1 = float(loop.ts[-1])
    fig = new_figure(figsize=(TWO_COLUMNS * 1.5, 3.0), layout="tight")  # three panels: a page's width
    ax_t, ax_f, ax_e = fig.subplots(1, 3)
    for s, name in ((cont, "continuous"), (loop, "1 kHz loop")):
        window = (s.ts >= t1 / 2) & (s.ts <= t1 / 2 + 0.5)
        ax_t.plot(s.ts[window], s.obs.tau[window, 0], lw=0.8, label=name)
        second = s.obs.tau[s.ts >= t1 / 2, 0]
        dt = float(s.ts[1] - s.ts[0])
        amp = np.abs(np.fft.rfft(second - second.mean())) * 2 / second.size
        ax_f.loglog(np.fft.rfftfreq(second.size, dt)[1:], amp[1:], lw=0.6, label=name)
    ax_t.set(xlabel="t [s]", ylabel="tau_1 [N m]", title="ARFBL: joint 1 torque")
    ax_f.set(xlabel="f [Hz]", ylabel="|tau_1| amplitude [N m]", title="its spectrum on [T/2, T]")
    scan = exp5["eps_scan"]
    eps = list(scan)
    ax_e.loglog(eps, [float(scan[e].metrics.tv_per_s) for e in eps], "o-", label="ARFBL TV/s")
    ax_e.axhline(float(exp5["runs"]["FBL"].metrics.tv_per_s), color="k", ls="--", lw=1, label="FBL TV/s")
    ax_e.set(xlabel="eps", ylabel="TV/s [N m/s]", title="1 kHz loop: chattering against eps")
    ax_s = ax_e.twinx()
    ax_s.loglog(eps, [float(scan[e].metrics.ss_rms) for e in eps], "s:", color="C3", label="ARFBL ss_rms")
    ax_s.set_ylabel("ss_rms [rad]")
    ax_s.spines["right"].set_visible(True)  # the style hides right spines; this axis is there
    for ax in (ax_t, ax_f):
        ax.legend(fontsize=8)
    ax_e.legend(fontsize=8, loc="lower left")
    ax_s.legend(fontsize=8, loc="center left")
    return fig


PAYLOAD_TITLE = "a 2 kg payload held from 2 to 5 s"
PANDA_PAYLOAD_TITLE = "the Panda, 2 kg held from 1 to 2.5 s"


def _panda_experiments() -> tuple[dict, dict]:
    """Experiment 3 and experiment 4 on the Panda (the chain's programs, half of the work)."""
    return experiment3(), experiment4(exp=Experiment.from_dict(PANDA_PAYLOAD), smc=False)


def reproduce(out_dir: str | Path = "results", *, jobs: int = 1, progress=print) -> list[dict]:
    """Run the paper's experiments and write figures, ``claims.md`` and ``claims.json``
    to ``out_dir``.  Every file is written atomically.

    ``jobs = 2`` (the command line's default where the machine has two cores or more)
    runs the Panda's experiments in a second, spawned process while this one runs the
    planar arm's; the numbers are the same as with ``jobs = 1``.  A script that asks
    for it calls it under ``if __name__ == "__main__":``, as spawning requires."""
    if jobs not in (1, 2):
        raise ConfigError(f"--jobs: 1 or 2 (the Panda's experiments in a second process), got {jobs}")
    out = check_writable(out_dir, folder=True)
    start = time.perf_counter()
    panda = Background(_panda_experiments) if jobs == 2 else None
    try:
        return _reproduce(out, start, panda, progress)
    finally:
        if panda is not None:
            panda.stop()


def _bounds_line(b) -> str:
    return ", ".join(f"{k} = {float(getattr(b, k)):.4g}" for k in ("alpha", "M_max", "Phi", "Q_M"))


def _reproduce(out: Path, start: float, panda: Background | None, progress) -> list[dict]:
    # The planar arm's experiments first: with ``panda`` the Panda's run meanwhile in
    # its process, and are collected last.
    progress("experiment 1: perturbed nominal model (ARFBL, RFBL, FBL, ARFBL eq. 18)")
    exp1 = experiment1()
    progress("  RFBL bounds: " + _bounds_line(exp1["bounds"]))
    progress("experiment 2: GP model from 50 samples (FBL, ARFBL with k_rho = 500)")
    exp2 = experiment2()
    fit = exp2["fit"]
    progress(
        f"  GP fit: NMLL per joint = {np.asarray(fit.nmll).round(3).tolist()}; "
        f"held-out torque RMSE = {np.round(exp2['quality']['torque_rmse'], 4).tolist()} N m"
    )
    progress(
        "experiment 4: a payload picked up and released (ARFBL: the paper's law, leakage, decay in the layer; "
        "SMC, Slotine-Li; with the GP: ARFBL, the GP-variance term, both)"
    )
    exp4 = experiment4(exp2["model"])
    progress(
        "experiment 5: experiments 1 and 2 in a 1 kHz loop with noise, filtered velocities, torque limits "
        "and friction (ARFBL, RFBL, FBL, ARFBL eq. 18; FBL and ARFBL with the GP)"
    )
    exp5 = experiment5(exp2["model"])
    # The planar arm's figures are drawn while the Panda's process runs: drawing is most
    # of what is left after it.  Written with the rest, at the end.
    figures = {
        "fig2_arfbl_vs_rfbl.png": _figure_tracking(
            exp1["runs"], ["ARFBL", "RFBL"], "Experiment 1: ARFBL vs RFBL (perturbed model)"
        ),
        "fig3_rho.png": _figure_rho(exp1["runs"], ["ARFBL", "RFBL"], "Experiment 1: rho of ARFBL vs RFBL"),
        "fig4_gp_fbl_vs_arfbl.png": _figure_tracking(
            exp2["runs"], ["FBL", "ARFBL"], "Experiment 2: FBL vs ARFBL with the GP model"
        ),
        "fig5_gp_rho.png": _figure_rho(exp2["runs"], ["ARFBL"], "Experiment 2: rho of ARFBL with the GP model"),
        "fig8_loop_tracking.png": _figure_tracking(
            exp5["runs"], ["ARFBL", "RFBL", "FBL"], "Experiment 5: the 1 kHz loop with noise, saturation and friction"
        ),
        "fig9_loop_chattering.png": _figure_chattering(exp5, exp1["runs"]),
        "fig10_payload.png": _figure_payload(exp4, PAYLOAD_TITLE),
    }
    draw = lambda figures: {name: render_figure(fig, dpi=110) for name, fig in figures.items()}
    drawn = draw(figures)
    progress("experiment 3: the Panda, unknown 0.1 kg payload and inertial errors (ARFBL, RFBL, FBL, ARFBL eq. 18)")
    progress("experiment 4 on the Panda: 2 kg held from 1 to 2.5 s (ARFBL: the three laws; Slotine-Li)")
    exp3, exp4_panda = _panda_experiments() if panda is None else panda.result()
    progress("  RFBL bound estimates: " + _bounds_line(exp3["bounds"]))
    figures = {
        "fig6_panda_arfbl_vs_rfbl.png": _figure_tracking(
            exp3["runs"], ["ARFBL", "RFBL", "FBL"], "Experiment 3: the Panda with an unknown payload"
        ),
        "fig7_panda_rho.png": _figure_rho(exp3["runs"], ["ARFBL", "RFBL"], "Experiment 3: rho on the Panda"),
        "fig11_panda_payload.png": _figure_payload(exp4_panda, PANDA_PAYLOAD_TITLE),
    }
    drawn |= draw(figures)

    claims = claims_experiment1(exp1) + claims_experiment2(exp2)
    tables = {
        "Experiment 1 runs": {k: metrics_dict(s) for k, s in exp1["runs"].items()},
        "Experiment 2 runs (GP model)": {k: metrics_dict(s) for k, s in exp2["runs"].items()},
        "Experiment 3 runs (Panda)": {k: metrics_dict(s) for k, s in exp3["runs"].items()},
    }
    panda_claims = claims_experiment3(exp3)
    payload_claims = []
    for exp, suffix, title in ((exp4, "", PAYLOAD_TITLE), (exp4_panda, "-panda", PANDA_PAYLOAD_TITLE)):
        payload_claims.extend({**c, "claim": c["claim"] + suffix} for c in claims_experiment4(exp))
        tables[f"Experiment 4 runs: {title}"] = {k: metrics_dict(s) for k, s in exp["runs"].items()}
    loop_claims = claims_experiment5(exp5)
    tables["Experiment 5 runs (the real-robot loop)"] = {k: metrics_dict(s) for k, s in exp5["runs"].items()}
    tables["Experiment 5: ARFBL over eps (the real-robot loop)"] = {
        f"eps = {e:g}": metrics_dict(s) for e, s in exp5["eps_scan"].items()
    }
    for name, formats in drawn.items():
        write_figure(formats, out / name)
    claims = sorted(claims, key=lambda c: c["claim"]) + panda_claims + payload_claims + loop_claims
    exp2["model"].save(out / "gp_model.npz", exp2["data"], fit)
    write_text(out / "claims.json", json.dumps(claims, indent=2) + "\n")
    write_text(out / "claims.md", claims_markdown(claims, tables) + _gp_markdown(exp2))
    for c in claims:
        progress(
            f"  claim {c['claim']}: {'holds' if c['holds'] else 'does NOT hold'}  "
            + ", ".join(f"{k}={_fmt(v)}" for k, v in c["evidence"].items())
        )
    progress(f"wrote {out}/ in {time.perf_counter() - start:.1f} s")
    return claims
