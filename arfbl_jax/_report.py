"""``arfbl-jax report``: summary tables and plots of a sweep store."""

import csv
import io
import json
from pathlib import Path

import numpy as np

from ._io import atomic_write
from ._sweep import STATUS, open_sweep, variants

METRICS = ("ss_rms", "max_e", "peak_tau", "tv_per_s", "final_rho", "mean_rho_ss", "max_z_ss")
PERCENTILES = (5, 25, 50, 75, 95)


def _metric(ds, name):
    x = ds[name].values
    return x.max(-1) if name == "peak_tau" else x  # peak over joints


def labels(ds) -> np.ndarray:
    """Per trajectory: the controller, and its model where a sweep has several
    (``"arfbl / gp50"``)."""
    ctrl = ds["controller"].values.astype(str)
    spec = json.loads(ds.attrs["spec"])
    if spec["sweep"].get("models", ["base"]) == ["base"]:
        return ctrl
    n = ds["gp_samples"].values
    model = np.where(ds["model"].values.astype(str) == "gp", np.char.add("gp", n.astype(str)), "base")
    return np.char.add(np.char.add(ctrl, " / "), model)


def summarise(ds) -> list[dict]:
    """Rows: per controller (and model), and per controller and value of each
    grid/random axis; percentiles over the trajectories with status 0 (the others are
    counted)."""
    spec = json.loads(ds.attrs["spec"])
    groups = [("all", None)] + [(axis, None) for axis in spec["grid"]]
    rows = []
    ctrl = labels(ds)
    status = ds["status"].values
    for kind in dict.fromkeys(ctrl):
        for axis, _ in groups:
            values = [None] if axis == "all" else sorted(set(ds[axis].values.tolist()))
            for value in values:
                sel = ctrl == kind
                if value is not None:
                    sel &= ds[axis].values == value
                ok = sel & (status == 0)
                row = {
                    "controller": kind,
                    "axis": axis,
                    "value": "" if value is None else value,
                    "n": int(sel.sum()),
                    "n_ok": int(ok.sum()),
                    **{f"n_{STATUS[s].replace(' ', '_')}": int((sel & (status == s)).sum()) for s in (1, 2, 3, 4)},
                }
                for m in METRICS:
                    x = _metric(ds, m)[ok]
                    for p in PERCENTILES:
                        row[f"{m}_p{p}"] = float(np.percentile(x, p)) if x.size else float("nan")
                    row[f"{m}_mean"] = float(x.mean()) if x.size else float("nan")
                rows.append(row)
    return rows


def _pairs(ds, first, second):
    """Positions ``(a, b)`` of the trajectories of controller ``first`` and their
    partners of controller ``second`` on the same draw, grid point and model, both with
    status 0; and the number of pairs excluded for a failed member."""
    spec = json.loads(ds.attrs["spec"])
    kinds = spec["sweep"]["controllers"]
    n_static = len(variants(spec))
    fa, fb = kinds.index(first), kinds.index(second)
    idx = ds["trajectory"].values
    pos = {int(i): n for n, i in enumerate(idx)}
    a_idx = [int(i) for i in idx if (i % n_static) % len(kinds) == fa and int(i) - fa + fb in pos]
    a = np.array([pos[i] for i in a_idx], dtype=int)
    b = np.array([pos[i - fa + fb] for i in a_idx], dtype=int)
    ok = (ds["status"].values[a] == 0) & (ds["status"].values[b] == 0)
    return a[ok], b[ok], int((~ok).sum())


def _axis_rows(ds, a, spec, stats):
    """``stats(sel)`` for all pairs and per value of each grid axis and model."""
    rows = []
    lab = labels(ds)
    axes = [("all", [None])] + [(axis, spec["grid"][axis]) for axis in spec["grid"]]
    if len(set(lab)) > len(spec["sweep"]["controllers"]):
        models = {x.split(" / ")[1] for x in lab}
        axes.append(("model", sorted(models, key=lambda m: (m != "base", int(m[2:]) if m != "base" else 0))))
    for axis, values in axes:
        for value in values:
            if value is None:
                sel = np.ones(a.size, bool)
            elif axis == "model":
                sel = np.char.endswith(lab[a], " / " + value)
            else:
                sel = ds[axis].values[a] == value
            if sel.any():
                rows.append(
                    {"axis": axis, "value": "" if value is None else value, "pairs": int(sel.sum()), **stats(sel)}
                )
    return rows


def paired_claims(ds) -> list[dict] | None:
    """For sweeps with both ARFBL and RFBL: claims 1 and 2 of experiments.md decided on
    every paired draw (same reference and model), and the fraction of draws where each
    holds, per value of each grid axis.  Pairs with a failed member are excluded."""
    spec = json.loads(ds.attrs["spec"])
    kinds = spec["sweep"]["controllers"]
    if "arfbl" not in kinds or "rfbl" not in kinds:
        return None
    a, r, excluded = _pairs(ds, "arfbl", "rfbl")
    ratio = ds["ss_rms"].values[a] / ds["ss_rms"].values[r]
    rho_rfbl = ds["mean_rho_ss"].values[r]
    gap = np.abs(ds["final_rho"].values[a] - rho_rfbl) / rho_rfbl
    rows = _axis_rows(
        ds,
        a,
        spec,
        lambda sel: {
            "claim1_fraction": float(np.mean(ratio[sel] <= 1.5)),
            "median_ss_ratio": float(np.median(ratio[sel])),
            "claim2_fraction": float(np.mean(gap[sel] <= 0.25)),
            "median_rho_gap": float(np.median(gap[sel])),
        },
    )
    rows[0]["excluded_pairs"] = excluded
    return rows


def gp_claims(ds) -> list[dict] | None:
    """For sweeps with GP models and both FBL and ARFBL: claims 3-6 of experiments.md
    on every GP data set (FBL and ARFBL with the same fitted GP), as fractions of the
    data sets where each holds."""
    spec = json.loads(ds.attrs["spec"])
    kinds = spec["sweep"]["controllers"]
    if "gp" not in spec["sweep"].get("models", []) or "arfbl" not in kinds or "fbl" not in kinds:
        return None
    a, f, excluded = _pairs(ds, "arfbl", "fbl")
    gp = ds["model"].values.astype(str)[a] == "gp"
    a, f = a[gp], f[gp]
    v = lambda name, i: ds[name].values[i]
    ss_a, ss_f = v("ss_rms", a), v("ss_rms", f)
    eps = v("eps", a) if "eps" in ds else np.full(a.size, spec["base"]["controller"]["eps"])
    rho_T, rho_75 = v("final_rho", a), v("rho_q3", a)
    c3 = ss_f >= 0.05
    c4 = ss_a <= 0.5 * ss_f
    c5 = np.all(v("peak_tau", a) <= v("peak_tau", f), -1) & (v("tv_per_s", a) <= v("tv_per_s", f))
    c6 = (rho_T > 0) & (rho_T - rho_75 <= 0.01 * rho_T) & (v("max_z_q4", a) < eps)
    rows = _axis_rows(
        ds,
        a,
        spec,
        lambda sel: {
            "claim3_fraction": float(np.mean(c3[sel])),
            "median_ss_rms_fbl": float(np.median(ss_f[sel])),
            "claim4_fraction": float(np.mean(c4[sel])),
            "median_ss_ratio": float(np.median(ss_a[sel] / ss_f[sel])),
            "claim5_fraction": float(np.mean(c5[sel])),
            "claim6_fraction": float(np.mean(c6[sel])),
        },
    )
    rows[0]["excluded_pairs"] = excluded
    return rows


def _paired_markdown(rows) -> str:
    lines = [
        "## Claims 1 and 2 on paired draws (ARFBL vs RFBL, same reference and model)",
        "",
        "| axis | value | pairs | claim 1 holds (ratio <= 1.5) | median ss_rms ratio | claim 2 holds (gap <= 0.25) | median rho gap |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['axis']} | {r['value']} | {r['pairs']} | {r['claim1_fraction']:.0%} | {r['median_ss_ratio']:.3g} | "
            f"{r['claim2_fraction']:.0%} | {r['median_rho_gap']:.3g} |"
        )
    if rows and rows[0]["excluded_pairs"]:
        lines.append(f"\n{rows[0]['excluded_pairs']} pairs excluded (a member failed or RFBL was infeasible).")
    return "\n".join(lines) + "\n"


def _gp_markdown(rows) -> str:
    lines = [
        "## Claims 3-6 per GP data set (FBL and ARFBL with the same fitted GP)",
        "",
        "| axis | value | data sets | claim 3 holds (FBL ss >= 0.05) | median FBL ss_rms | claim 4 holds (ratio <= 0.5) "
        "| median ss ratio ARFBL/FBL | claim 5 holds | claim 6 holds |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['axis']} | {r['value']} | {r['pairs']} | {r['claim3_fraction']:.0%} | {r['median_ss_rms_fbl']:.3g} | "
            f"{r['claim4_fraction']:.0%} | {r['median_ss_ratio']:.3g} | {r['claim5_fraction']:.0%} | "
            f"{r['claim6_fraction']:.0%} |"
        )
    if rows and rows[0]["excluded_pairs"]:
        lines.append(f"\n{rows[0]['excluded_pairs']} pairs excluded (a member failed).")
    return "\n".join(lines) + "\n"


def _markdown(rows, ds) -> str:
    lines = [
        f"# Sweep summary ({ds.sizes['trajectory']} trajectories, complete = {bool(ds.attrs['complete'])})",
        "",
        "Percentiles over trajectories with status 0; failed trajectories are counted, never averaged.",
        "",
    ]
    for m in METRICS:
        lines += [
            f"## {m}",
            "",
            "| controller | axis | value | n ok / n | failed | "
            + " | ".join(f"p{p}" for p in PERCENTILES)
            + " | mean |",
            "|---|---|---|---|---|" + "---|" * (len(PERCENTILES) + 1),
        ]
        for r in rows:
            failed = r["n"] - r["n_ok"]
            cells = " | ".join(f"{r[f'{m}_p{p}']:.4g}" for p in PERCENTILES)
            lines.append(
                f"| {r['controller']} | {r['axis']} | {r['value']} | {r['n_ok']} / {r['n']} | {failed} | {cells} | {r[f'{m}_mean']:.4g} |"
            )
        lines.append("")
    return "\n".join(lines)


def _csv(rows) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def _plots(ds, out: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec = json.loads(ds.attrs["spec"])
    ctrl = labels(ds)
    ok = ds["status"].values == 0
    kinds = list(dict.fromkeys(ctrl))
    fig, axes = plt.subplots(1, len(METRICS), figsize=(4 * len(METRICS), 3.5))
    for ax, m in zip(axes, METRICS):
        x = _metric(ds, m)
        ax.boxplot([x[(ctrl == k) & ok] for k in kinds], tick_labels=kinds, showfliers=False)
        ax.tick_params(axis="x", labelrotation=90 if len(kinds) > 3 else 0)
        ax.set_title(m)
        if m in ("ss_rms", "max_e"):
            ax.set_yscale("log")
    fig.tight_layout()
    atomic_write(out / "distributions.png", lambda tmp: fig.savefig(tmp, format="png", dpi=100))
    plt.close(fig)
    axes_grid = list(spec["grid"])
    if len(axes_grid) >= 2:
        a, b = axes_grid[:2]
        va, vb = spec["grid"][a], spec["grid"][b]
        fig, axs = plt.subplots(1, len(kinds), figsize=(5 * len(kinds), 4), squeeze=False)
        for ax, k in zip(axs[0], kinds):
            med = np.full((len(va), len(vb)), np.nan)
            for i, x in enumerate(va):
                for j, y in enumerate(vb):
                    sel = (ctrl == k) & ok & (ds[a].values == x) & (ds[b].values == y)
                    if sel.any():
                        med[i, j] = np.median(ds["ss_rms"].values[sel])
            im = ax.imshow(med, origin="lower", aspect="auto", cmap="viridis")
            ax.set_xticks(range(len(vb)), [f"{y:g}" for y in vb])
            ax.set_yticks(range(len(va)), [f"{x:g}" for x in va])
            ax.set_xlabel(b)
            ax.set_ylabel(a)
            ax.set_title(f"{k}: median ss_rms [rad]")
            fig.colorbar(im, ax=ax)
        fig.tight_layout()
        atomic_write(out / f"heatmap_{a}_{b}.png", lambda tmp: fig.savefig(tmp, format="png", dpi=100))
        plt.close(fig)


def report(store, out) -> list[dict]:
    out = Path(out)
    ds = open_sweep(store)
    rows = summarise(ds)
    paired, gp = paired_claims(ds), gp_claims(ds)
    text = _markdown(rows, ds) + ("\n" + _paired_markdown(paired) if paired else "")
    text += "\n" + _gp_markdown(gp) if gp else ""
    atomic_write(out / "summary.md", lambda tmp: Path(tmp).write_text(text))
    atomic_write(out / "summary.csv", lambda tmp: Path(tmp).write_text(_csv(rows)))
    _plots(ds, out)
    return rows
