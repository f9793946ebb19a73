"""The pictures of a lab run: the test's curves beside its crack events, and the fracture picture.

UCS / biaxial (ISRM layout): axial stress against axial strain (right), lateral strain
(left, negative in expansion) and volumetric strain; BD: the platen load per unit
thickness against the platen displacement, with the tensile stress 2P/(pi D) on a twin
axis. Beside either: the cumulative crack events against the same abscissa, by mode (what
Irazu and OpenFDEM users read as acoustic emission). PNG at 300 dpi and SVG.
"""
from __future__ import annotations

import math
import os

import numpy as np

MODE_STYLE = {1: ("Mode I", "C0"), 2: ("Mode II", "C3"), 3: ("mixed", "C2")}


def _figure(width_in=10.0, height_in=4.2):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), facecolor="white")
    FigureCanvasAgg(fig)
    return fig


def _peak_label(ax, xs, x, y, text):
    """The peak's label, on the side of the point that has room (never past the axes' edge)."""
    right = x > 0.5 * (np.nanmin(xs) + np.nanmax(xs))
    ax.annotate(text, (x, y), textcoords="offset points", xytext=(-8 if right else 8, 4), fontsize=9, color="C3",
                ha="right" if right else "left", va="bottom")
    ax.set_ylim(top=1.1 * y)


def lab_curves(rows: list[dict], events: list[dict], kind: str, path_stem: str, diameter: float | None = None) -> list[str]:
    """Write <path_stem>.png (300 dpi) and .svg: the test's curve and its crack events; returns the paths."""
    if not rows:
        return []
    col = {k: np.array([r[k] for r in rows], float) for k in rows[0]}
    fig = _figure()
    ax, ax_ev = fig.subplots(1, 2, gridspec_kw=dict(width_ratios=(1.35, 1.0)))
    if kind == "bd":
        x = col["platen_displacement"] * 1e3
        P = col["platen_force"] * 1e-3
        ax.plot(x, P, color="k", lw=1.6)
        k = int(np.argmax(P))
        ax.plot(x[k], P[k], marker="o", color="C3", ls="none")
        _peak_label(ax, x, x[k], P[k], f"peak {P[k]:.3g} kN/m")
        ax.set_xlabel("platen displacement [mm]")
        ax.set_ylabel("load per unit thickness P [kN/m]")
        D = diameter or 1.0
        sec = ax.secondary_yaxis("right", functions=(lambda p: 2 * p * 1e3 / (math.pi * D) * 1e-6,
                                                     lambda s: s * 1e6 * math.pi * D / 2 * 1e-3))
        sec.set_ylabel("tensile stress 2P/(\u03c0D) [MPa]")
        ax.set_title("Brazilian disc: load against displacement", fontsize=11)
        ev_x, ev_label = "platen_displacement", "platen displacement [mm]"
        ev_scale = 1e3
    else:
        s = col["axial_stress"] * 1e-6
        ea = col["axial_strain"] * 1e3
        ax.plot(ea, s, color="k", lw=1.6, label="axial \u03b5$_a$")
        if "lateral_strain" in col:
            ax.plot(col["lateral_strain"] * 1e3, s, color="C0", lw=1.4, ls="--", label="lateral \u03b5$_l$")
            ax.plot(col["volumetric_strain"] * 1e3, s, color="C2", lw=1.4, ls="-.", label="volumetric \u03b5$_v$")
        k = int(np.argmax(s))
        ax.plot(ea[k], s[k], marker="o", color="C3", ls="none")
        _peak_label(ax, np.concatenate([ea, col.get("lateral_strain", ea) * 1e3]), ea[k], s[k], f"peak {s[k]:.3g} MPa")
        ax.axvline(0, color="0.6", lw=0.8)
        ax.set_xlabel("strain [10$^{-3}$] (compression positive)")
        ax.set_ylabel("axial stress \u03c3$_a$ [MPa]")
        ax.legend(fontsize=9, frameon=False, loc="lower left")
        ax.set_title(("UCS" if kind == "ucs" else "biaxial") + ": stress against strain", fontsize=11)
        ev_x, ev_label, ev_scale = "axial_strain", "axial strain [10$^{-3}$]", 1e3
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    # crack events, cumulative by mode, against the curve's abscissa (the row each was seen at)
    row_x = {int(r["step"]): r[ev_x] for r in rows}
    xs = np.array([row_x.get(int(e["step"]), e["axial_strain"]) for e in events], float) * ev_scale
    modes = np.array([e["mode"] for e in events], int)
    order = np.argsort(xs, kind="stable")
    xs, modes = xs[order], modes[order]
    if len(xs):
        ax_ev.step(xs, np.arange(1, len(xs) + 1), where="post", color="k", lw=1.5, label="all")
        for m, (name, c) in MODE_STYLE.items():
            sel = modes == m
            if sel.any():
                ax_ev.step(xs[sel], np.arange(1, sel.sum() + 1), where="post", color=c, lw=1.2, label=name)
        ax_ev.legend(fontsize=9, frameon=False, loc="upper left")
    else:
        ax_ev.text(0.5, 0.5, "no joint broke", transform=ax_ev.transAxes, ha="center", color="0.4")
    ax_ev.set_xlim(ax.get_xlim() if kind == "bd" else (min(0.0, float(np.nanmin(col[ev_x])) * ev_scale),
                                                         float(np.nanmax(col[ev_x])) * ev_scale * 1.02))
    ax_ev.set_ylim(bottom=0)
    ax_ev.set_xlabel(ev_label)
    ax_ev.set_ylabel("broken joints (cumulative)")
    ax_ev.set_title("crack events", fontsize=11)
    ax_ev.grid(True, alpha=0.3)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path_stem)), exist_ok=True)
    out = []
    for ext, kw in ((".png", dict(dpi=300)), (".svg", {})):
        fig.savefig(path_stem + ext, facecolor="white", **kw)
        out.append(path_stem + ext)
    return out


def lab_pictures(out_dir: str, rows: list[dict], events: list[dict], kind: str, diameter: float | None = None):
    """stress_strain.png/.svg (the curves and crack events) and fracture.png of a finished single run."""
    from .. import render
    from ..io import read_run
    from .files import RUN_FILE

    lab_curves(rows, events, kind, os.path.join(out_dir, "stress_strain"), diameter=diameter)
    render.fracture_png(read_run(os.path.join(out_dir, RUN_FILE)), os.path.join(out_dir, "fracture.png"))
