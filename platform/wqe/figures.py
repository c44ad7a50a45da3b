"""The report's figures (paper Figs. 3-5, paired differences, IQM, tuning), drawn with matplotlib's Agg backend.

Each function draws from tables or records already computed or loaded (:mod:`wqe.analysis`): none opens a
session or computes a statistic. Agg renders in-process with the fonts matplotlib ships: no browser, display
or network, so a figure is drawn the same way on a fresh machine, a cluster node or in CI. Each figure is
saved as ``NAME.svg`` and ``NAME.png`` (:mod:`wqe.report` lists them).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from wqe.analysis import series
from wqe.analysis.runs import EnsembleRecord, StudyRecords
from wqe.rl.config import MemberConfig
from wqe.vocab import BEST_SINGLE, ENV_TD, group_order, variant_suffix

FORMATS = ("svg", "png")
COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf"]


def _plt():  # noqa: ANN202
    import matplotlib

    matplotlib.use("Agg")  # in-process rendering: no display, browser or network
    import matplotlib.pyplot as plt

    plt.rcParams.update({"figure.dpi": 110, "savefig.bbox": "tight", "font.size": 9,
                         "svg.hashsalt": "wqe", "svg.fonttype": "none"})
    return plt


def _save(fig: Any, out: Path, name: str) -> list[Path]:
    paths = []
    for ext in FORMATS:
        p = out / f"{name}.{ext}"
        fig.savefig(p, metadata={"Date": None} if ext == "svg" else None)
        paths.append(p)
    _plt().close(fig)
    return paths


def _err(rows: list[dict[str, Any]]) -> list[list[float]]:
    lo = [r["mean"] - r["ci_low"] if math.isfinite(r["ci_low"]) else 0.0 for r in rows]
    hi = [r["ci_high"] - r["mean"] if math.isfinite(r["ci_high"]) else 0.0 for r in rows]
    return [lo, hi]


def fig_final(final: list[dict[str, Any]], mode: str, aggregations: list[str], out: Path) -> list[Path]:
    """Fig. 3: bars of mean final performance with 95% CIs, a panel per env, groups along x."""
    plt = _plt()
    rows = [r for r in final if r["mode"] == mode and math.isfinite(r["mean"])]
    envs = sorted({r["env"] for r in rows})
    if not envs:
        return []
    fig, axes = plt.subplots(1, len(envs), figsize=(max(4.5, 3.2 * len(envs)) * 1.3, 3.4), squeeze=False)
    for ax, env in zip(axes[0], envs):
        mine = [r for r in rows if r["env"] == env]
        groups = group_order([r["group"] for r in mine if r["aggregation"] != BEST_SINGLE])
        width = 0.8 / max(1, len(aggregations))
        for j, agg in enumerate(aggregations):
            pts = [next((r for r in mine if r["group"] == g and r["aggregation"] == agg), None) for g in groups]
            xs = [i + (j - (len(aggregations) - 1) / 2) * width for i, p in enumerate(pts) if p]
            ps = [p for p in pts if p]
            if ps:
                ax.bar(xs, [p["mean"] for p in ps], width, yerr=_err(ps), capsize=2, color=COLORS[j % len(COLORS)],
                       label=agg)
        best = next((r for r in mine if r["aggregation"] == BEST_SINGLE), None)
        if best:
            ax.axhline(best["mean"], color="k", lw=1, ls="--", label="best single")
            if math.isfinite(best["ci_low"]):
                ax.axhspan(best["ci_low"], best["ci_high"], color="k", alpha=0.08)
        ax.set_xticks(range(len(groups)), groups, rotation=30 if len(groups) > 3 else 0, ha="right" if len(groups) > 3 else "center")
        ax.set_title(env)
        ax.set_ylabel("final performance (mean, 95% CI)")
    # Outside the panels, right of the last: a legend inside would cover bars or the best single's band.
    axes[0][-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    fig.suptitle(f"Final performance, {mode} mode", y=1.03)
    return _save(fig, out, f"fig3-final-{mode}")


def fig_curves(data: StudyRecords, env: str, mode: str, out: Path) -> list[Path]:
    """Fig. 4: mean test return with 95% CI bands per aggregation, a panel per group."""
    plt = _plt()
    cells = [c for c in series.cell_curves(data.runs, data.points, env=env, mode=mode, max_points=200)
             if c.curve.runs]
    cells += [c for c in series.cell_curves(data.runs, data.points, env=env, aggregation=BEST_SINGLE, max_points=200)
              if c.curve.runs and mode != "online"]
    groups = group_order([c.group for c in cells if c.group != BEST_SINGLE])
    if not groups:
        return []
    if len(groups) > 8:  # random studies: one panel of every ensemble's runs pooled would hide the cells
        groups = groups[:8]
    aggs = list(dict.fromkeys(c.aggregation for c in cells if c.aggregation != BEST_SINGLE))
    cols = min(4, len(groups))
    rows_n = -(-len(groups) // cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(3.3 * cols, 2.6 * rows_n), squeeze=False, sharex=True)
    best = [c for c in cells if c.aggregation == BEST_SINGLE]
    handles: dict[str, Any] = {}
    for ax, g in zip(axes.flat, groups):
        ns = sorted({c.curve.runs for c in cells if c.group == g})
        for j, agg in enumerate(aggs):
            c = next((c for c in cells if c.group == g and c.aggregation == agg), None)
            if c is None:
                continue
            m = [e.mean for e in c.curve.estimates]
            lo = [e.ci_low if math.isfinite(e.ci_low) else e.mean for e in c.curve.estimates]
            hi = [e.ci_high if math.isfinite(e.ci_high) else e.mean for e in c.curve.estimates]
            ax.fill_between(c.curve.step, lo, hi, color=COLORS[j % len(COLORS)], alpha=0.2, lw=0)
            handles[agg], = ax.plot(c.curve.step, m, color=COLORS[j % len(COLORS)], lw=1.2, label=agg)
        for c in best[:1]:
            handles["best single"], = ax.plot(c.curve.step, [e.mean for e in c.curve.estimates], color="k", lw=1,
                                              ls="--", label="best single")
        ax.set_title(f"{g} (n={ns[0] if len(ns) == 1 else f'{ns[0]}-{ns[-1]}'} per cell)", fontsize=8)
    # One legend for every panel, under them: inside, it would cover the curves of some panel.
    fig.legend(list(handles.values()), list(handles), fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.04),
               ncol=min(4, len(handles)))
    for ax in list(axes.flat)[len(groups):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("training steps")
    for ax in axes[:, 0]:
        ax.set_ylabel("test return")
    fig.suptitle(f"Learning curves, {env}, {mode} mode (mean, 95% CI)", y=1.02)
    return _save(fig, out, f"fig4-curves-{slug(env)}-{mode}")


def fig_weights(data: StudyRecords, ensemble: EnsembleRecord, aggregation: str, mode: str, out: Path) -> list[Path]:
    """Fig. 5: W per member and its action-choice fraction over training, one ensemble."""
    plt = _plt()
    w = series.ensemble_weights(data.runs, data.points, ensemble.id, len(ensemble.members), aggregation, mode,
                                max_points=200)
    if not w.runs:
        return []
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3))
    for k, config in enumerate(ensemble.members):
        name = config.get("label") or MemberConfig(**config).short()
        role = config.get("role") or ""
        label = f"{k}: {role + ' ' if role and not name.startswith(role) else ''}{name}"[:48]
        style = "-" if config.get("role") != "bad" else ":"
        a.plot(w.step, [x if x is not None else math.nan for x in w.weights[k]], style, color=COLORS[k % len(COLORS)],
               lw=1.5 if config.get("role") == "good" else 1, label=label)
        b.plot(w.step, [x if x is not None else math.nan for x in w.choice_fraction[k]], style,
               color=COLORS[k % len(COLORS)], lw=1.5 if config.get("role") == "good" else 1)
    a.set_title("critic weight W (Eq. 10)")
    b.set_title("fraction of test steps its action was chosen")
    for ax in (a, b):
        ax.set_xlabel("training steps")
    fig.legend(*a.get_legend_handles_labels(), fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.04),
               ncol=2)  # under the panels: W traces near 0 or 1 would run under a legend inside
    fig.suptitle(f"{ensemble.env} · {ensemble.group} · {aggregation} · {mode} (mean over {w.runs} runs)", y=1.04)
    levels = variant_suffix(aggregation)  # a factor level's figure beside the baseline's: its own file
    suffix = "-env-td" if levels == ENV_TD else "-" + slug(levels[1:]) if levels else ""
    return _save(fig, out, f"fig5-weights-{slug(ensemble.env)}-{slug(ensemble.group)}{suffix}")


def fig_paired(paired: list[dict[str, Any]], mode: str, out: Path, ref: str = "softmax_tderror") -> list[Path]:
    """Forest plot: ``ref`` minus each other aggregation, mean difference and 95% CI, per env."""
    plt = _plt()
    rows = []
    for r in paired:
        if r["mode"] != mode or ref not in (r["a"], r["b"]):
            continue
        sign = 1.0 if r["a"] == ref else -1.0
        other = r["b"] if r["a"] == ref else r["a"]
        lo, hi = sorted((sign * r["ci_low"], sign * r["ci_high"]))
        rows.append((f"{r['env']}: {ref} − {other}", sign * r["mean_diff"], lo, hi, r["n"]))
    if not rows:
        return []
    fig, ax = plt.subplots(figsize=(6.5, 0.45 * len(rows) + 1))
    for i, (label, m, lo, hi, n) in enumerate(rows):
        ax.errorbar([m], [i], xerr=[[m - lo if math.isfinite(lo) else 0], [hi - m if math.isfinite(hi) else 0]],
                    fmt="o", color=COLORS[0], capsize=3)
        ax.text(m, i + 0.3, f"n={n}", fontsize=6, ha="center")
    ax.axvline(0, color="k", lw=0.8)
    ax.set_yticks(range(len(rows)), [r[0] for r in rows])
    ax.invert_yaxis()
    ax.set_xlabel("paired difference in final performance (mean, 95% CI)")
    ax.set_title(f"Paired differences, {mode} mode")
    return _save(fig, out, f"paired-{mode}")


def fig_iqm(robust: list[dict[str, Any]], mode: str, out: Path) -> list[Path]:
    """IQM of normalised scores with its stratified-bootstrap 95% CI per aggregation."""
    plt = _plt()
    rows = [r for r in robust if r["mode"] == mode and math.isfinite(r["iqm"])]
    if not rows:
        return []
    fig, ax = plt.subplots(figsize=(6, 0.45 * len(rows) + 1))
    for i, r in enumerate(rows):
        lo = r["iqm"] - r["iqm_ci_low"] if math.isfinite(r["iqm_ci_low"]) else 0
        hi = r["iqm_ci_high"] - r["iqm"] if math.isfinite(r["iqm_ci_high"]) else 0
        ax.errorbar([r["iqm"]], [i], xerr=[[lo], [hi]], fmt="s", color=COLORS[i % len(COLORS)], capsize=3)
        if math.isfinite(r["p_improve_vs_average"]):
            ax.text(r["iqm"], i + 0.3, f"P(> average) = {r['p_improve_vs_average']:.2f}", fontsize=6, ha="center")
    ax.set_yticks(range(len(rows)), [r["aggregation"] for r in rows])
    ax.invert_yaxis()
    ax.set_xlabel("IQM of scores normalised per env × group (95% stratified-bootstrap CI)")
    ax.set_title(f"Robust aggregate, {mode} mode")
    return _save(fig, out, f"iqm-{mode}")


def fig_tuning(rows: list[dict[str, Any]], out: Path) -> list[Path]:
    """Tuning studies: best so far against environment steps per tuner, retrained picks, ensembles."""
    plt = _plt()
    tuners = list(dict.fromkeys(r["method"] for r in rows if r["kind"] == "tuner"))
    if not tuners:
        return []
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, t in enumerate(tuners):
        pts = [r for r in rows if r["kind"] == "tuner" and r["method"] == t]
        xs, m = [r["env_steps"] for r in pts], [r["mean"] for r in pts]
        lo = [r["ci_low"] if math.isfinite(r["ci_low"]) else r["mean"] for r in pts]
        hi = [r["ci_high"] if math.isfinite(r["ci_high"]) else r["mean"] for r in pts]
        ax.fill_between(xs, lo, hi, color=COLORS[i % len(COLORS)], alpha=0.15, lw=0)
        ax.plot(xs, m, "o-", ms=3, color=COLORS[i % len(COLORS)], label=f"{t}: best so far")
        for r in rows:
            if r["kind"] == "retrain" and r["method"] == t and r["n"]:
                ax.errorbar([r["env_steps"]], [r["mean"]], yerr=_err([r]), fmt="D", color=COLORS[i % len(COLORS)],
                            capsize=3, label=f"{t}: pick retrained (n={r['n']})")
    for j, r in enumerate(r for r in rows if r["kind"] == "ensemble"):
        color = COLORS[(len(tuners) + j) % len(COLORS)]
        if math.isfinite(r["ci_low"]):
            ax.axhspan(r["ci_low"], r["ci_high"], color=color, alpha=0.1)
        ax.errorbar([r["env_steps"]], [r["mean"]], yerr=_err([r]), fmt="s", color=color, capsize=3,
                    label=f"ensemble {r['method']} (n={r['n']})")
    ax.set_xlabel("environment steps spent")
    ax.set_ylabel("performance (mean, 95% CI over seeds)")
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)  # clear of the curves
    ax.set_title("Tuning one member vs an ensemble of random members")
    return _save(fig, out, "tuning")


def slug(s: str) -> str:
    """``s`` safe as a file name: anything but letters, digits and ``-_.`` becomes ``_``."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in s)
