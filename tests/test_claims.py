import dataclasses

import numpy as np
import pytest

import arfbl_jax as aj
from arfbl_jax.experiments import _claims


def metrics(**values):
    """Metrics with every field 1 (peak_tau: one per joint), but ``values``."""
    base = {f.name: np.ones(2) if f.name == "peak_tau" else 1.0 for f in dataclasses.fields(aj.Metrics)}
    return aj.Metrics(**{**base, **values})


def holds(number, arfbl, partner, eps=0.5):
    return aj.decide_claim(number, arfbl, partner, eps)["holds"]


def test_every_claim_is_decided_at_its_threshold():
    one = metrics()
    # 1: ss_rms(ARFBL) <= 1.5 ss_rms(RFBL)
    assert holds(1, metrics(ss_rms=1.5), one) and not holds(1, metrics(ss_rms=1.5 + 1e-9), one)
    # 2: |rho_ARFBL(T) - RFBL's mean rho on [T/2, T]| <= 0.25 of that mean
    assert holds(2, metrics(final_rho=0.75), one) and not holds(2, metrics(final_rho=0.74), one)
    assert holds(2, metrics(final_rho=1.25), one) and not holds(2, metrics(final_rho=1.26), one)
    # 3: FBL's ss_rms >= 0.05 rad (the partner is FBL)
    assert holds(3, one, metrics(ss_rms=0.05)) and not holds(3, one, metrics(ss_rms=0.0499))
    # 4: ss_rms(ARFBL) <= 0.5 ss_rms(FBL)
    assert holds(4, metrics(ss_rms=0.5), one) and not holds(4, metrics(ss_rms=0.51), one)
    # 5: every joint's peak and the TV at most FBL's
    assert holds(5, one, one)
    assert not holds(5, metrics(peak_tau=np.array([1.0, 1.01])), one)
    assert not holds(5, metrics(tv_per_s=1.01), one)
    # 6: rho(T) > 0, settled within 1 % over the last quarter, ||z|| < eps there
    assert holds(6, metrics(rho_q3=0.995, max_z_q4=0.49), one)
    assert not holds(6, metrics(rho_q3=0.98, max_z_q4=0.49), one)
    assert not holds(6, metrics(rho_q3=0.995, max_z_q4=0.5), one)
    assert not holds(6, metrics(final_rho=0.0, rho_q3=0.0, max_z_q4=0.1), one)
    # 7: ||z|| < eps on [T/2, T] with eq. 18
    assert holds(7, metrics(max_z_ss=0.49), None) and not holds(7, metrics(max_z_ss=0.5), None)


def test_claims_decide_batches_as_single_runs():
    rng = np.random.default_rng(0)
    n = 50
    batch = {
        f.name: rng.uniform(0.01, 2.0, (n, 2) if f.name == "peak_tau" else n) for f in dataclasses.fields(aj.Metrics)
    }
    other = {k: rng.uniform(0.01, 2.0, v.shape) for k, v in batch.items()}
    eps = rng.uniform(0.3, 1.0, n)
    for claim in aj.CLAIMS:
        together, _ = claim.decide(aj.Metrics(**batch), aj.Metrics(**other), eps)
        one = lambda d, i: aj.Metrics(**{k: v[i] for k, v in d.items()})
        single = [claim.decide(one(batch, i), one(other, i), eps[i])[0] for i in range(n)]
        np.testing.assert_array_equal(together, single)
        assert 0 < np.mean(together) < 1 or claim.number == 6  # both outcomes occur (6 needs rho settled)


def test_statements_state_their_thresholds():
    text = {c.number: c.statement for c in aj.CLAIMS}
    assert sorted(text) == list(range(1, 8))
    for number, threshold in ((1, _claims.SS_RATIO_RFBL), (2, _claims.RHO_GAP), (3, _claims.FBL_FAILS)):
        assert str(threshold) in text[number]
    assert {c.partner for c in aj.CLAIMS} == {"rfbl", "fbl", None}


def test_unknown_claim_is_refused():
    with pytest.raises(KeyError):
        aj.decide_claim(8, metrics(), metrics(), 0.5)


def test_a_claim_on_a_failed_run_does_not_hold():
    """reproduce's claims: numbers that would decide a claim do not count when a run
    they come from failed (here ARFBL diverged while its ss_rms looks excellent)."""
    from arfbl_jax.experiments._reproduce import claims_experiment2

    run = lambda m, status: aj.Solution(np.zeros(1), None, m, np.asarray(status))
    runs = {"ARFBL": run(metrics(ss_rms=0.1), aj.Status.DIVERGED), "FBL": run(metrics(ss_rms=1.0), aj.Status.SUCCESS)}
    by = {c["claim"]: c for c in claims_experiment2({"experiment": aj.Experiment(), "runs": runs})}
    assert by[4]["evidence"]["ratio"] == pytest.approx(0.1)  # the numbers alone would hold
    assert not by[4]["holds"] and by[4]["evidence"]["failed_status"] == [int(aj.Status.DIVERGED), 0]
    runs["ARFBL"] = run(metrics(ss_rms=0.1), aj.Status.SUCCESS)
    assert {c["claim"]: c for c in claims_experiment2({"experiment": aj.Experiment(), "runs": runs})}[4]["holds"]
