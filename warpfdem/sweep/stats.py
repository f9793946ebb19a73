"""Statistics over mesh-seed repeats: mean, standard deviation and a Student-t confidence interval per
factor level, and the figures (strength against element size with scatter bands; histograms).

Only runs whose test is complete (past the post-peak drop) enter the statistics; the counts
of the others are reported beside them (n_runs, n_complete). A level of one complete run has
a mean but no spread (std and the interval are NaN).
"""
from __future__ import annotations

import math
import os

SEED_KEY = "mesh.seed"
#: the quantities: name -> (column, unit scale, unit label)
QUANTITIES = {
    "ucs": ("ucs", 1e-6, "MPa"),
    "bts": ("bts", 1e-6, "MPa"),
    "E": ("youngs_modulus", 1e-9, "GPa"),
    "nu": ("poisson_ratio", 1.0, ""),
    "peak": ("peak_stress", 1e-6, "MPa"),  # biaxial levels only (for UCS and BD it is ucs, or P / D)
}
STATS_CSV = "stats.csv"
STATS_MD = "stats.md"
FIG_SIZE = "strength_vs_element_size.png"
FIG_HIST = "histograms.png"


def t_interval(values, confidence: float = 0.95) -> dict:
    """n, mean, std (n - 1), standard error and the two-sided Student-t interval of the mean."""
    import numpy as np
    from scipy import stats

    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    n = len(x)
    nan = float("nan")
    if n == 0:
        return dict(n=0, mean=nan, std=nan, sem=nan, ci_low=nan, ci_high=nan, cv=nan)
    mean = float(x.mean())
    if n == 1:
        return dict(n=1, mean=mean, std=nan, sem=nan, ci_low=nan, ci_high=nan, cv=nan)
    std = float(x.std(ddof=1))
    sem = std / math.sqrt(n)
    half = float(stats.t.ppf(0.5 + confidence / 2.0, n - 1)) * sem
    return dict(n=n, mean=mean, std=std, sem=sem, ci_low=mean - half, ci_high=mean + half,
                cv=std / abs(mean) if mean else nan)


def group_keys(df, factors) -> list:
    """The columns a level is made of: the test kind and every factor except the seed."""
    keys = [c for c in factors if c != SEED_KEY and c in df.columns]
    return (["test"] if "test" in df.columns else []) + keys


def seed_statistics(df, factors, confidence: float = 0.95):
    """One row per (level, quantity): the level's factor values, the quantity, n_runs, n_complete and
    t_interval's columns, in the quantity's unit (MPa, GPa, -)."""
    import pandas as pd

    keys = group_keys(df, factors)
    ok = df[(df.get("task_status", "ok") == "ok")] if "task_status" in df.columns else df
    out = []
    sizes = df.groupby(keys, dropna=False).size() if keys else None
    groups = ok.groupby(keys, dropna=False, sort=True) if keys else [((), ok)]
    for level, g in groups:
        level = level if isinstance(level, tuple) else (level,)
        complete = g[g["status"] == "complete"] if "status" in g.columns else g
        test = dict(zip(keys, level)).get("test")
        for q, (col, scale, unit) in QUANTITIES.items():
            if col not in g.columns or complete[col].isna().all() or (q == "peak" and test != "biaxial"):
                continue
            s = t_interval((complete[col].astype(float) * scale).tolist(), confidence)
            n_all = int(sizes[level if len(keys) > 1 else level[0]]) if keys else len(df)
            out.append(dict(zip(keys, level), quantity=q, unit=unit, n_runs=n_all, n_complete=len(complete), **s))
    return pd.DataFrame(out)


def write_statistics(out_dir: str, df, factors, confidence: float = 0.95, title: str = "") -> dict:
    """stats.csv, stats.md and the figures of a results table; returns {"stats": DataFrame, "files": [...]}."""
    st = seed_statistics(df, factors, confidence)
    files = []
    if st.empty:
        return dict(stats=st, files=files)
    p = os.path.join(out_dir, STATS_CSV)
    st.to_csv(p + ".tmp", index=False)
    os.replace(p + ".tmp", p)
    files.append(p)
    p = os.path.join(out_dir, STATS_MD)
    with open(p + ".tmp", "w") as f:
        f.write(markdown(st, factors, confidence, title))
    os.replace(p + ".tmp", p)
    files.append(p)
    files += figures(out_dir, df, st, factors, confidence)
    return dict(stats=st, files=files)


def markdown(st, factors, confidence: float = 0.95, title: str = "") -> str:
    """The statistics as a Markdown table (one line per level and quantity)."""
    keys = [c for c in st.columns if c == "test" or c in factors]
    pct = f"{confidence:.0%}"
    head = keys + ["quantity", "n", "mean", "std", f"{pct} CI (t)", "cv"]
    lines = [f"# {title}\n" if title else "",
             f"Seed statistics: mean, standard deviation (n - 1) and the {pct} Student-t interval of the mean "
             "over the complete runs of each level (n of n_runs).\n",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, r in st.iterrows():
        unit = f" {r['unit']}" if r["unit"] else ""
        cells = [_fmt(r[k]) for k in keys] + [r["quantity"] + (f" [{r['unit']}]" if r["unit"] else ""),
                                               f"{r['n']} of {r['n_runs']}", _fmt(r["mean"]), _fmt(r["std"]),
                                               f"{_fmt(r['ci_low'])} - {_fmt(r['ci_high'])}{unit}"
                                               if math.isfinite(r["ci_low"]) else "-",
                                               f"{r['cv']:.1%}" if math.isfinite(r["cv"]) else "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(x for x in lines if x is not None) + "\n"


def _fmt(v):
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        return f"{v:.4g}"
    return str(v)


def _save(plt, fig, out_dir, name, dpi) -> str:
    """Lay out, write and close one figure; its path."""
    fig.tight_layout()
    path = os.path.join(out_dir, name)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _strength_column(test: str) -> str:
    return {"bd": "bts", "ucs": "ucs"}.get(test, "peak_stress")


def figures(out_dir: str, df, st, factors, confidence: float = 0.95) -> list[str]:
    """strength_vs_element_size.png (when mesh.element_size is a factor) and histograms.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    written = []
    keys = group_keys(df, factors)
    ok = df[(df["task_status"] == "ok") & (df["status"] == "complete")] if "status" in df.columns else df
    tests = sorted(ok["test"].dropna().unique()) if "test" in ok.columns else []
    h_key = "mesh.element_size"
    if h_key in factors and tests:
        others = [k for k in keys if k not in ("test", h_key)]
        fig, axes = plt.subplots(1, len(tests), figsize=(5.2 * len(tests), 4.2), squeeze=False)
        for ax, test in zip(axes[0], tests):
            q = {"bd": "bts", "ucs": "ucs"}.get(test, "peak")
            col = _strength_column(test)
            sub = ok[ok["test"] == test]
            sst = st[(st["test"] == test) & (st["quantity"] == q)] if "test" in st.columns else st[st["quantity"] == q]
            levels = sst.groupby(others, dropna=False) if others else [((), sst)]
            for j, (lev, g) in enumerate(levels):
                lev = lev if isinstance(lev, tuple) else (lev,)
                label = ", ".join(f"{k}={_fmt(v)}" for k, v in zip(others, lev)) or None
                g = g.sort_values(h_key)
                h = g[h_key].to_numpy() * 1e3
                color = f"C{j}"
                ax.fill_between(h, g["mean"] - g["std"], g["mean"] + g["std"], color=color, alpha=0.12, lw=0)
                ax.fill_between(h, g["ci_low"], g["ci_high"], color=color, alpha=0.3, lw=0)
                ax.plot(h, g["mean"], "-o", color=color, label=label, ms=4)
                pts = sub
                for k, v in zip(others, lev):
                    pts = pts[pts[k] == v]
                jitter = (np.random.default_rng(0).random(len(pts)) - 0.5) * 0.04 * max(float(np.ptp(h)) if len(h) else 1.0, 1e-9)
                ax.scatter(pts[h_key].to_numpy() * 1e3 + jitter, pts[col].to_numpy() * 1e-6, s=10,
                           color=color, alpha=0.6, zorder=3)
            ax.set_xlabel("element size h [mm]")
            ax.set_ylabel({"bd": "BTS", "ucs": "UCS"}.get(test, "peak axial stress") + " [MPa]")
            ax.set_title(f"{test.upper()}: seeds, mean, {confidence:.0%} t-interval (dark), +-1 std (light)",
                         fontsize=8.5)
            ax.invert_xaxis()
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
        written.append(_save(plt, fig, out_dir, FIG_SIZE, 130))
    # histograms: a row per level, a column per quantity
    if not ok.empty and keys:
        groups = list(ok.groupby(keys, dropna=False, sort=True))
        qs = [("strength", None, 1e-6, "MPa")] + [(q, c, s, u) for q, (c, s, u) in QUANTITIES.items()
                                                   if q in ("E", "nu") and c in ok.columns]
        if groups:
            fig, axes = plt.subplots(len(groups), len(qs), figsize=(3.0 * len(qs), 1.9 * len(groups) + 0.6),
                                     squeeze=False)
            for i, (lev, g) in enumerate(groups):
                lev = lev if isinstance(lev, tuple) else (lev,)
                name = ", ".join(f"{k.split('.')[-1]}={_fmt(v)}" for k, v in zip(keys, lev))
                test = dict(zip(keys, lev)).get("test", "ucs")
                for j, (q, col, scale, unit) in enumerate(qs):
                    ax = axes[i][j]
                    col = col or _strength_column(test)
                    q = q if q != "strength" else {"bd": "BTS", "ucs": "UCS"}.get(test, "peak")
                    vals = (g[col].dropna().astype(float) * scale).to_numpy()
                    if len(vals):
                        ax.hist(vals, bins=min(10, max(3, len(vals))), color=f"C{j}", alpha=0.75)
                        ax.axvline(vals.mean(), color="k", lw=1)
                    ax.set_title(f"{name}\n{q}{f' [{unit}]' if unit else ''}, n={len(vals)}", fontsize=7)
                    ax.tick_params(labelsize=7)
            written.append(_save(plt, fig, out_dir, FIG_HIST, 110))
    return written
