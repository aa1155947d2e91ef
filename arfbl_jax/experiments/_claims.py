"""The paper's claims as tests with numbers (docs/conventions.md), each decided from
:class:`arfbl_jax.Metrics`: of single runs (``arfbl-jax reproduce``) or, elementwise,
of arrays of paired draws (``arfbl-jax report``).

Every claim compares ARFBL's metrics with those of a partner run on the same reference
and model: RFBL (claims 1, 2), FBL with the same GP (claims 3-6); claim 7 concerns
ARFBL with eq. 18 alone.
"""

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from ..sim._simulate import Metrics

SS_RATIO_RFBL = 1.5  # claim 1: ss_rms(ARFBL) <= this x ss_rms(RFBL)
RHO_GAP = 0.25  # claim 2: |rho_ARFBL(T) - RFBL's mean rho on [T/2, T]| <= this x that mean
FBL_FAILS = 0.05  # claim 3: FBL with the GP model has ss_rms >= this [rad]
SS_RATIO_FBL = 0.5  # claim 4: ss_rms(ARFBL) <= this x ss_rms(FBL), both with the GP model
SETTLED = 0.01  # claim 6: rho(T) - rho(0.75 T) <= this x rho(T)
EQ18_EPS1 = 0.1  # claim 7 is checked with eq. 18 at this eps1


class Claim(NamedTuple):
    number: int
    partner: str | None  # the controller ARFBL is compared with on the same draw
    statement: str
    decide: Callable  # (arfbl: Metrics, partner: Metrics | None, eps) -> (holds, evidence)
    headline: str | None = None  # the evidence a report summarises by its median


def _claim1(a, r, eps):
    ratio = a.ss_rms / r.ss_rms
    return ratio <= SS_RATIO_RFBL, {"ss_rms_arfbl": a.ss_rms, "ss_rms_rfbl": r.ss_rms, "ratio": ratio}


def _claim2(a, r, eps):
    gap = np.abs(a.final_rho - r.mean_rho_ss) / r.mean_rho_ss
    return gap <= RHO_GAP, {"rho_arfbl_T": a.final_rho, "mean_rho_rfbl_second_half": r.mean_rho_ss, "relative_gap": gap}


def _claim3(a, f, eps):
    return f.ss_rms >= FBL_FAILS, {"ss_rms_fbl_gp": f.ss_rms}


def _claim4(a, f, eps):
    ratio = a.ss_rms / f.ss_rms
    return ratio <= SS_RATIO_FBL, {"ss_rms_arfbl_gp": a.ss_rms, "ss_rms_fbl_gp": f.ss_rms, "ratio": ratio}


def _claim5(a, f, eps):
    holds = np.all(a.peak_tau <= f.peak_tau, axis=-1) & (a.tv_per_s <= f.tv_per_s)
    evidence = {"peak_tau_arfbl": a.peak_tau, "peak_tau_fbl": f.peak_tau, "tv_per_s_arfbl": a.tv_per_s}
    return holds, {**evidence, "tv_per_s_fbl": f.tv_per_s}


def _claim6(a, f, eps):
    rho_T, rho_75 = a.final_rho, a.rho_q3
    holds = (rho_T > 0) & (rho_T - rho_75 <= SETTLED * rho_T) & (a.max_z_q4 < eps)
    return holds, {"rho_T": rho_T, "rho_0.75T": rho_75, "max_z_norm_last_quarter": a.max_z_q4, "eps": eps}


def _claim7(a, _, eps):
    return a.max_z_ss < eps, {"eps1": EQ18_EPS1, "max_z_norm_second_half": a.max_z_ss, "eps": eps}


CLAIMS = (
    Claim(
        1,
        "rfbl",
        f"Exp. 1: ARFBL reaches a steady-state error comparable to RFBL (ss_rms(ARFBL) <= {SS_RATIO_RFBL} ss_rms(RFBL))",
        _claim1,
        "ratio",
    ),
    Claim(
        2,
        "rfbl",
        f"Exp. 1: ARFBL's rho settles near RFBL's (|rho_ARFBL(T) - mean RFBL rho on [T/2, T]| <= {RHO_GAP} of that mean)",
        _claim2,
        "relative_gap",
    ),
    Claim(
        3, "fbl", f"Exp. 2: FBL with the GP model fails to track (ss_rms >= {FBL_FAILS} rad)", _claim3, "ss_rms_fbl_gp"
    ),
    Claim(
        4,
        "fbl",
        f"Exp. 2: ARFBL with the GP model tracks markedly better (ss_rms <= {SS_RATIO_FBL} ss_rms(FBL))",
        _claim4,
        "ratio",
    ),
    Claim(5, "fbl", "Exp. 2: ARFBL's torques are smoother and smaller than FBL's (peak |tau_i| and TV/s)", _claim5),
    Claim(
        6,
        "fbl",
        f"Exp. 2: rho grows, then settles in the boundary layer (rho(T) > 0, rho(T) - rho(0.75 T) <= {SETTLED} rho(T), "
        "||z|| < eps on [0.75 T, T])",
        _claim6,
    ),
    Claim(7, None, f"With eq. 18 (eps1 = {EQ18_EPS1}), xi converges to S_eps (||z|| < eps on [T/2, T])", _claim7),
)
BY_NUMBER = {c.number: c for c in CLAIMS}


def decide_claim(number: int, arfbl: Metrics, partner: Metrics | None, eps, **context) -> dict:
    """Claim ``number`` on single runs: ``{"claim", "holds", "evidence"}`` as plain
    Python values (``context``, e.g. seeds, is added to the evidence)."""
    holds, evidence = BY_NUMBER[number].decide(arfbl, partner, eps)
    evidence = {k: np.asarray(v).tolist() for k, v in evidence.items()}
    return {"claim": number, "holds": bool(holds), "evidence": {**evidence, **context}}
