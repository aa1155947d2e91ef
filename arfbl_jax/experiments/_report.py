"""``arfbl-jax report``: summary tables, claims on paired draws and plots of a sweep
store."""

import csv
import io
import itertools
import math
import re
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from ..controllers._registry import registered_controllers
from ..core._files import check_writable, new_figure, save_figure, write_text
from ..core._style import TWO_COLUMNS, look, styled
from ..sim._io import METRICS, PER_JOINT
from ..sim._simulate import Metrics, Status
from ._claims import CLAIMS
from ._experiment import Experiment, param_setting
from ._sweep import STATIC_AXES, open_sweep, stored_spec

if TYPE_CHECKING:
    from matplotlib.figure import Figure

PERCENTILES = (5, 25, 50, 75, 95)
_FAILED = [s for s in Status if s != Status.SUCCESS]


def _scalar(ds, name) -> np.ndarray:
    x = ds[name].values
    return x.max(-1) if x.ndim == 2 else x  # a per-joint metric: its largest joint


def labels(ds: xr.Dataset) -> np.ndarray:
    """Per trajectory: the controller, and its model where a sweep has several
    (``"arfbl / gp50"``)."""
    ctrl = ds["controller"].values.astype(str)
    if list(stored_spec(ds).sweep.models) == ["base"]:
        return ctrl
    n = ds["gp_samples"].values
    model = np.where(ds["model"].values.astype(str) == "gp", np.char.add("gp", n.astype(str)), "base")
    return np.char.add(np.char.add(ctrl, " / "), model)


def summarise(ds: xr.Dataset) -> list[dict]:
    """Rows: per controller (and model), and per controller and value of each grid
    axis; percentiles of every metric over the trajectories with status 0 (the others
    are counted by status)."""
    spec = stored_spec(ds)
    lab = labels(ds)
    status = ds["status"].values
    rows = []
    for kind in dict.fromkeys(lab):
        for axis in ["all", *(a.name for a in spec.grid)]:
            values = [None] if axis == "all" else sorted(set(ds[axis].values.tolist()))
            for value in values:
                sel = lab == kind
                if value is not None:
                    sel &= ds[axis].values == value
                ok = sel & (status == Status.SUCCESS)
                row = {"controller": kind, "axis": axis, "value": "" if value is None else value}
                row.update(n=int(sel.sum()), n_ok=int(ok.sum()))
                row.update({f"n_{s.name.lower()}": int((sel & (status == s)).sum()) for s in _FAILED})
                for m in METRICS:
                    x = _scalar(ds, m)[ok]
                    for p in PERCENTILES:
                        row[f"{m}_p{p}"] = float(np.percentile(x, p)) if x.size else float("nan")
                    row[f"{m}_mean"] = float(x.mean()) if x.size else float("nan")
                rows.append(row)
    return rows


def _pairs(ds, partner, gp_only=False):
    """Positions ``(a, b)`` of the ARFBL trajectories and their partners of controller
    ``partner`` on the same draw, grid point and model (GP models only if
    ``gp_only``), both with status 0; and the number of pairs with a failed member."""
    keys = np.stack([ds["draw"].values, ds["grid_point"].values, ds["gp_samples"].values], -1)
    ctrl = ds["controller"].values.astype(str)
    arfbl = (ctrl == "arfbl") & ((ds["model"].values.astype(str) == "gp") | (not gp_only))
    where = {tuple(k): i for i, k in enumerate(keys) if ctrl[i] == partner}
    a = np.array([i for i, k in enumerate(keys) if arfbl[i] and tuple(k) in where], dtype=int)
    b = np.array([where[tuple(keys[i])] for i in a], dtype=int)
    ok = (ds["status"].values[a] == Status.SUCCESS) & (ds["status"].values[b] == Status.SUCCESS)
    return a[ok], b[ok], int((~ok).sum())


def _metrics(ds, idx) -> Metrics:
    return Metrics(**{m: ds[m].values[idx] for m in METRICS})


def claim_rows(ds: xr.Dataset, partner: str) -> list[dict] | None:
    """The claims that compare ARFBL with ``partner`` (``"rfbl"``: claims 1-2 on the
    base model; ``"fbl"``: claims 3-6 on each GP data set) decided on every paired
    draw, as the fraction of pairs where each holds (and the median of its headline
    number), for all pairs and per value of each grid axis and model."""
    spec = stored_spec(ds)
    if "arfbl" not in spec.sweep.controllers or partner not in spec.sweep.controllers:
        return None
    if partner == "fbl" and "gp" not in spec.sweep.models:
        return None
    a, b, excluded, decided = _decided(ds, partner)
    if a.size == 0:
        return [{"axis": "all", "value": "", "pairs": 0, "excluded_pairs": excluded}]
    step_limited = None  # RFBL's rho(T) beyond what the step integrates stably (rfbl_rho_limit)
    if partner == "rfbl" and (limit := _rfbl_rho_limits(spec, ds["trajectory"].values[b])) is not None:
        step_limited = ds["final_rho"].values[b] > limit
    lab = labels(ds)[a]
    groups = [("all", "", np.ones(a.size, bool))]
    for axis in spec.grid:
        groups += [(axis.name, v, ds[axis.name].values[a] == v) for v in axis.values]
    if len(set(labels(ds))) > len(spec.sweep.controllers):
        groups += [("model", m.split(" / ")[1], lab == m) for m in dict.fromkeys(lab)]
    rows = []
    for axis, value, sel in groups:
        if not sel.any():
            continue
        row = {"axis": axis, "value": value, "pairs": int(sel.sum())}
        for c, holds, evidence in decided:
            row[f"claim{c.number}_fraction"] = float(np.mean(holds[sel]))
            if c.headline:
                row[f"claim{c.number}_median_{c.headline}"] = float(np.median(evidence[c.headline][sel]))
        if step_limited is not None:
            row["rfbl_step_limited_fraction"] = float(np.mean(step_limited[sel]))
        rows.append(row)
    rows[0]["excluded_pairs"] = excluded
    return rows


def _decided(ds, partner):
    """The pairs ``(a, b)`` of ARFBL and ``partner``, the pairs excluded, and each claim
    against ``partner`` decided on every pair: ``(claim, holds, evidence)``."""
    a, b, excluded = _pairs(ds, partner, gp_only=partner == "fbl")
    eps = ds["eps"].values[a] if "eps" in ds else np.full(a.size, stored_spec(ds).base.controller.value("arfbl", "eps"))
    decided = [(c, *c.decide(_metrics(ds, a), _metrics(ds, b), eps)) for c in CLAIMS if c.partner == partner]
    return a, b, excluded, decided


@styled
def _claims_figure(ds, partner) -> "Figure | None":
    """Per claim against ``partner`` with a headline number: its distribution over the
    paired draws, the pairs where the claim holds and those where it fails stacked."""
    a, _, _, decided = _decided(ds, partner)
    shown = [(c, holds, evidence[c.headline]) for c, holds, evidence in decided if c.headline and a.size]
    if not shown:
        return None
    fig = new_figure(figsize=(TWO_COLUMNS, 2.6 * -(-len(shown) // 2)), layout="tight")
    axes = fig.subplots(-(-len(shown) // 2), 2, squeeze=False).ravel()
    for ax, (c, holds, x) in zip(axes, shown):
        x = np.asarray(x, dtype=float)
        finite = np.isfinite(x)
        log = bool(np.all(x[finite] > 0) and x[finite].max() > 10 * x[finite].min())
        edges = np.histogram_bin_edges(np.log10(x[finite]) if log else x[finite], bins=30)
        edges = 10**edges if log else edges
        parts = [x[finite & holds], x[finite & ~holds]]
        ax.hist(parts, bins=edges, stacked=True, color=[look("arfbl")["color"], "#D55E00"], label=["holds", "fails"])
        if log:
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter("")
        ax.set_xlabel(c.headline)
        ax.set_ylabel("pairs")
        ax.set_title(f"claim {c.number}: holds on {np.mean(holds):.0%} of {holds.size} pairs")
    axes[0].legend()
    for ax in axes[len(shown) :]:
        ax.set_visible(False)
    return fig


def _rfbl_rho_limits(spec, trajectories) -> np.ndarray | None:
    """``Experiment.rfbl_rho_limit`` of each of ``trajectories`` (its gains and eps), or
    ``None`` where the sweep's step is not a fixed RK4 step of the continuous loop."""
    base, sampler = spec.base, spec.sampler()
    if base.rfbl_rho_limit() is None or "control_dt" in spec.axis_names:
        return None
    limit = jax.jit(jax.vmap(lambda i: base.rfbl_rho_limit(sampler.params(i, "rfbl")[0])))
    return np.asarray(limit(jnp.asarray(trajectories)))


def _claims_markdown(rows, partner) -> str:
    claims = [c for c in CLAIMS if c.partner == partner]
    title = "ARFBL vs RFBL, same reference and model" if partner == "rfbl" else "FBL and ARFBL with the same fitted GP"
    lines = [f"## Claims {claims[0].number}-{claims[-1].number} on paired draws ({title})", ""]
    lines += [f"- claim {c.number}: {c.statement}" for c in claims] + [""]
    if rows[0]["pairs"] == 0:
        return "\n".join(lines) + f"\nNo pair to decide them on: in all {rows[0]['excluded_pairs']} a member failed.\n"
    cols = [k for k in rows[0] if k.startswith("claim") or k == "rfbl_step_limited_fraction"]
    lines += ["| axis | value | pairs | " + " | ".join(cols) + " |", "|---|---|---|" + "---|" * len(cols)]
    for r in rows:
        cells = [f"{r[k]:.0%}" if k.endswith("fraction") else f"{r[k]:.3g}" for k in cols]
        lines.append(f"| {r['axis']} | {r['value']} | {r['pairs']} | " + " | ".join(cells) + " |")
    if rows[0]["excluded_pairs"]:
        lines.append(f"\n{rows[0]['excluded_pairs']} pairs excluded (a member failed).")
    if "rfbl_step_limited_fraction" in rows[0]:
        lines.append(
            "\nrfbl_step_limited: pairs whose RFBL rho(T) exceeds what the fixed RK4 step integrates stably "
            "in its boundary layer (arfbl_jax.rfbl_rho_limit); their RFBL metrics depend on the step: "
            "rerun RFBL with a smaller integrator.dt."
        )
    return "\n".join(lines) + "\n"


def _summary_markdown(rows, ds) -> str:
    lines = [
        f"# Sweep summary ({ds.sizes['trajectory']} trajectories, complete = {bool(ds.attrs['complete'])})",
        "",
        "Percentiles over trajectories with status 0; failed trajectories are counted, never averaged.",
        "",
    ]
    for m in METRICS:
        doc = Metrics.__dataclass_fields__[m].metadata
        lines += [
            f"## {m}: {doc['doc']} [{doc['unit']}]",
            "",
            "| controller | axis | value | n ok / n | failed | "
            + " | ".join(f"p{p}" for p in PERCENTILES)
            + " | mean |",
            "|---|---|---|---|---|" + "---|" * (len(PERCENTILES) + 1),
        ]
        for r in rows:
            cells = " | ".join(f"{r[f'{m}_p{p}']:.4g}" for p in PERCENTILES)
            lines.append(
                f"| {r['controller']} | {r['axis']} | {r['value']} | {r['n_ok']} / {r['n']} | {r['n'] - r['n_ok']} | "
                f"{cells} | {r[f'{m}_mean']:.4g} |"
            )
        lines.append("")
    return "\n".join(lines)


def _csv(rows) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def _boxes(ax, values, kinds) -> None:
    """Box plots of ``values``, one per controller in its colour."""
    boxes = ax.boxplot(values, tick_labels=kinds, showfliers=False, patch_artist=True)
    for patch, k in zip(boxes["boxes"], kinds):
        patch.set(facecolor=look(k)["color"], alpha=0.4)
    for median in boxes["medians"]:
        median.set(color="k")


@styled
def _distributions(ds) -> "Figure":
    """A panel per metric that some controller has (rho: not FBL alone): each
    controller's distribution, labelled with the metric's unit."""
    lab = labels(ds)
    ok = ds["status"].values == Status.SUCCESS
    kinds = list(dict.fromkeys(lab))
    shown = [m for m in METRICS if np.isfinite(_scalar(ds, m)[ok]).any()] or list(METRICS)
    cols = 4
    fig = new_figure(figsize=(4 * cols, 3.5 * -(-len(shown) // cols)), layout="tight")
    axes = fig.subplots(-(-len(shown) // cols), cols, squeeze=False).ravel()
    for ax, m in zip(axes, shown):
        x = _scalar(ds, m)
        _boxes(ax, [x[(lab == k) & ok & np.isfinite(x)] for k in kinds], kinds)
        ax.tick_params(axis="x", labelrotation=90 if len(kinds) > 3 else 0)
        largest = " (largest joint)" if m in PER_JOINT else ""
        ax.set_title(f"{m}{largest}")
        ax.set_ylabel(f"[{Metrics.__dataclass_fields__[m].metadata['unit']}]")
        if m in ("ss_rms", "max_e"):
            ax.set_yscale("log")
    for ax in axes[len(shown) :]:
        ax.set_visible(False)
    return fig


@styled
def _joints(ds) -> "Figure":
    """One column per joint, one row per per-joint metric: the distribution of each
    controller's values."""
    lab = labels(ds)
    ok = ds["status"].values == Status.SUCCESS
    kinds = list(dict.fromkeys(lab))
    n = ds.sizes["joint"]
    fig = new_figure(figsize=(max(3 * n, 6), 3.2 * len(PER_JOINT)), layout="tight")
    for row, m in zip(fig.subplots(len(PER_JOINT), n, squeeze=False), PER_JOINT):
        x = ds[m].values
        for j, ax in enumerate(row):
            _boxes(ax, [x[(lab == k) & ok, j] for k in kinds], kinds)
            ax.tick_params(axis="x", labelrotation=90 if len(kinds) > 2 else 0)
            ax.set_title(f"joint {j + 1}: {m}")
            if m == "ss_rms_joint":
                ax.set_yscale("log")
    return fig


HEATMAP_METRICS = ("ss_rms", "tv_per_s")


@styled
def _heatmap(ds, a, b, sel) -> "Figure":
    """Medians of :data:`HEATMAP_METRICS` over grid axes ``a`` x ``b``, for the
    trajectories ``sel``: a row per metric, a column per controller."""
    lab = labels(ds)
    ok = sel & (ds["status"].values == Status.SUCCESS)
    kinds = list(dict.fromkeys(lab))
    fig = new_figure(figsize=(5 * len(kinds), 4 * len(HEATMAP_METRICS)), layout="tight")
    axes = fig.subplots(len(HEATMAP_METRICS), len(kinds), squeeze=False)
    for row, m in zip(axes, HEATMAP_METRICS):
        unit = Metrics.__dataclass_fields__[m].metadata["unit"]
        for ax, k in zip(row, kinds):
            med = np.full((len(a.values), len(b.values)), np.nan)
            for i, x in enumerate(a.values):
                for j, y in enumerate(b.values):
                    cell = (lab == k) & ok & (ds[a.name].values == x) & (ds[b.name].values == y)
                    if cell.any():
                        med[i, j] = np.median(ds[m].values[cell])
            # TV/s spans decades between a smooth and a chattering torque.
            im = ax.imshow(np.log10(med) if m == "tv_per_s" else med, origin="lower", aspect="auto", cmap="viridis")
            ax.set_xticks(range(len(b.values)), [f"{y:g}" for y in b.values])
            ax.set_yticks(range(len(a.values)), [f"{x:g}" for x in a.values])
            ax.set_xlabel(axis_label(b.name))
            ax.set_ylabel(axis_label(a.name))
            ax.set_title(f"{k}: median {m} [{'log10 ' if m == 'tv_per_s' else ''}{unit}]")
            fig.colorbar(im, ax=ax)
    return fig


# At most this many heat maps, one per value of the axes after the first two; more
# values are pooled into one map (the axis plots show each axis alone).
MAX_HEATMAPS = 8


def _heatmaps(ds, grid) -> dict[str, "Figure"]:
    """Heat maps over the first two grid axes, by file name: one per combination of
    the other axes' values that has finished trajectories, or one pooled over them
    where they have more than :data:`MAX_HEATMAPS` combinations."""
    a, b, rest = grid[0], grid[1], grid[2:]
    n = ds.sizes["trajectory"]
    if math.prod(len(r.values) for r in rest) > MAX_HEATMAPS:
        return {f"heatmap_{a.name}_{b.name}.png": _heatmap(ds, a, b, np.ones(n, bool))}
    out = {}
    ok = ds["status"].values == Status.SUCCESS
    for values in itertools.product(*(r.values for r in rest)):
        sel = np.ones(n, bool)
        for r, v in zip(rest, values):
            sel &= ds[r.name].values == v
        if (sel & ok).any():
            suffix = "".join(f"_{r.name}={v:g}" for r, v in zip(rest, values))
            out[f"heatmap_{a.name}_{b.name}{suffix}.png"] = _heatmap(ds, a, b, sel)
    return out


def axis_label(name: str) -> str:
    """A grid axis's name with its unit, where its setting's description gives one in
    brackets (``"q_noise [rad]"``)."""
    section, key = STATIC_AXES.get(name) or param_setting(name)
    if section == "controller":
        docs = [e.params[key].doc for e in registered_controllers().values() if key in e.params]
    else:
        docs = [Experiment.__dataclass_fields__[section].default_factory.__dataclass_fields__[key].metadata["doc"]]
    unit = re.search(r"\[([^],=]+)\]", docs[0]) if docs else None  # not a range such as U[0.8, 1.2]
    return f"{name} [{unit.group(1)}]" if unit else name


def _logarithmic(x: np.ndarray) -> bool:
    """Whether the sorted grid values ``x`` are spaced for a log axis: positive, over a
    decade or more, and not evenly spaced."""
    step = np.diff(x)
    return bool(x.size > 2 and x[0] > 0 and x[-1] >= 10 * x[0] and np.ptp(step) > 0.1 * step.mean())


@styled
def _axis(ds, axis) -> "Figure | None":
    """Each metric's median and interquartile band against the values of the grid
    axis ``axis`` (pooled over the others), a line per controller; a metric no
    controller has (rho for FBL alone) gets no panel."""
    lab = labels(ds)
    ok = ds["status"].values == Status.SUCCESS
    kinds = list(dict.fromkeys(lab))
    x = np.asarray(sorted(axis.values), dtype=float)
    shown = [m for m in METRICS if np.isfinite(_scalar(ds, m)[ok]).any()]
    if not shown:
        return None
    cols = min(4, len(shown))
    fig = new_figure(figsize=(4 * cols, 3.2 * -(-len(shown) // cols)), layout="tight")
    axes = fig.subplots(-(-len(shown) // cols), cols, squeeze=False).ravel()
    for ax, m in zip(axes, shown):
        y = _scalar(ds, m)
        unit = Metrics.__dataclass_fields__[m].metadata["unit"]
        for k in kinds:
            bands = np.full((len(x), 3), np.nan)
            for i, v in enumerate(x):
                cell = y[(lab == k) & ok & (ds[axis.name].values == v)]
                cell = cell[np.isfinite(cell)]
                if cell.size:
                    bands[i] = np.percentile(cell, (25, 50, 75))
            if np.isfinite(bands[:, 1]).any():
                (line,) = ax.plot(x, bands[:, 1], marker="o", ms=3, label=k, **look(k))
                ax.fill_between(x, bands[:, 0], bands[:, 2], color=line.get_color(), alpha=0.2, lw=0)
        if _logarithmic(x):
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter("")
        if m in ("ss_rms", "max_e", "tv_per_s", "mean_e2"):
            ax.set_yscale("log")
        ax.set_xlabel(axis_label(axis.name))
        ax.set_ylabel(f"{m} [{unit}]")
        largest = " (largest joint)" if m in PER_JOINT else ""
        ax.set_title(f"median, 25-75 %: {m}{largest}", fontsize=9)
    axes[0].legend(fontsize=8)
    for ax in axes[len(shown) :]:
        ax.set_visible(False)
    return fig


def report(store, out) -> list[dict]:
    """Write ``summary.md``, ``summary.csv``, ``distributions.png`` (per-joint metrics
    at their largest joint), ``joints.png`` (per-joint metrics, a column per joint),
    ``axis_<name>.png`` (each metric against each grid axis) and heat maps of median
    ss_rms and TV/s over the first two grid axes (one per value of the other axes,
    while they have few), and ``claims_arfbl_vs_<partner>.png`` (each claim's headline
    number over the paired draws) for the sweep in ``store``; each figure as PNG and
    PDF."""
    ds = open_sweep(store)
    out = check_writable(out, folder=True)
    rows = summarise(ds)
    text = _summary_markdown(rows, ds)
    figures = {}
    for partner in ("rfbl", "fbl"):
        claims = claim_rows(ds, partner)
        if claims:
            text += "\n" + _claims_markdown(claims, partner)
            figures[f"claims_arfbl_vs_{partner}.png"] = _claims_figure(ds, partner)
    write_text(out / "summary.md", text)
    write_text(out / "summary.csv", _csv(rows))
    for name, fig in figures.items():
        if fig is not None:
            save_figure(fig, out / name)
    save_figure(_distributions(ds), out / "distributions.png")
    save_figure(_joints(ds), out / "joints.png")
    grid = stored_spec(ds).grid
    for axis in grid:
        fig = _axis(ds, axis)
        if fig is not None:
            save_figure(fig, out / f"axis_{axis.name}.png")
    if len(grid) >= 2:
        for name, fig in _heatmaps(ds, grid).items():
            save_figure(fig, out / name)
    return rows
