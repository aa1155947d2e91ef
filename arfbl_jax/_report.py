"""``arfbl-jax report``: summary tables and plots of a sweep store."""

import csv
import io
import json
from pathlib import Path

import numpy as np

from ._io import atomic_write
from ._sweep import STATUS, open_sweep

METRICS = ("ss_rms", "max_e", "peak_tau", "tv_per_s", "final_rho", "mean_rho_ss", "max_z_ss")
PERCENTILES = (5, 25, 50, 75, 95)


def _metric(ds, name):
    x = ds[name].values
    return x.max(-1) if name == "peak_tau" else x  # peak over joints


def summarise(ds) -> list[dict]:
    """Rows: per controller, and per controller and value of each grid/random axis;
    percentiles over the trajectories with status 0 (the others are counted)."""
    spec = json.loads(ds.attrs["spec"])
    groups = [("all", None)] + [(axis, None) for axis in spec["grid"]]
    rows = []
    ctrl = ds["controller"].values.astype(str)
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


def paired_claims(ds) -> list[dict] | None:
    """For sweeps with both ARFBL and RFBL: claims 1 and 2 of experiments.md decided on
    every paired draw (same reference and model), and the fraction of draws where each
    holds, per value of each grid axis.  Pairs with a failed member are excluded."""
    spec = json.loads(ds.attrs["spec"])
    kinds = spec["sweep"]["controllers"]
    if "arfbl" not in kinds or "rfbl" not in kinds:
        return None
    S = len(kinds)
    idx = ds["trajectory"].values
    pos = {int(i): n for n, i in enumerate(idx)}
    a_idx = [i for i in idx if i % S == kinds.index("arfbl") and i - kinds.index("arfbl") + kinds.index("rfbl") in pos]
    a = np.array([pos[int(i)] for i in a_idx], dtype=int)
    r = np.array([pos[int(i) - kinds.index("arfbl") + kinds.index("rfbl")] for i in a_idx], dtype=int)
    ok = (ds["status"].values[a] == 0) & (ds["status"].values[r] == 0)
    a, r = a[ok], r[ok]
    ratio = ds["ss_rms"].values[a] / ds["ss_rms"].values[r]
    rho_rfbl = ds["mean_rho_ss"].values[r]
    gap = np.abs(ds["final_rho"].values[a] - rho_rfbl) / rho_rfbl
    rows = []
    for axis in ["all", *spec["grid"]]:
        values = [None] if axis == "all" else spec["grid"][axis]
        for value in values:
            sel = np.ones(a.size, bool) if value is None else ds[axis].values[a] == value
            rows.append(
                {
                    "axis": axis,
                    "value": "" if value is None else value,
                    "pairs": int(sel.sum()),
                    "excluded_pairs": int((~ok).sum()) if value is None else "",
                    "claim1_fraction": float(np.mean(ratio[sel] <= 1.5)) if sel.any() else float("nan"),
                    "median_ss_ratio": float(np.median(ratio[sel])) if sel.any() else float("nan"),
                    "claim2_fraction": float(np.mean(gap[sel] <= 0.25)) if sel.any() else float("nan"),
                    "median_rho_gap": float(np.median(gap[sel])) if sel.any() else float("nan"),
                }
            )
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
    ctrl = ds["controller"].values.astype(str)
    ok = ds["status"].values == 0
    kinds = list(dict.fromkeys(ctrl))
    fig, axes = plt.subplots(1, len(METRICS), figsize=(4 * len(METRICS), 3.5))
    for ax, m in zip(axes, METRICS):
        x = _metric(ds, m)
        ax.boxplot([x[(ctrl == k) & ok] for k in kinds], tick_labels=kinds, showfliers=False)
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
    paired = paired_claims(ds)
    text = _markdown(rows, ds) + ("\n" + _paired_markdown(paired) if paired else "")
    atomic_write(out / "summary.md", lambda tmp: Path(tmp).write_text(text))
    atomic_write(out / "summary.csv", lambda tmp: Path(tmp).write_text(_csv(rows)))
    _plots(ds, out)
    return rows
