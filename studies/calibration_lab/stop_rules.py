#!/usr/bin/env python3
"""What a stop rule would do to a finished run, from its full history (issue 21: the friction round's cost).

A lab run's rows up to a stop are the same whatever stops it later (the rule reads rows, it does not
change them), so each rule's effect is read off the full history of a run stopped by the default rule
(stress below 0.7 x peak): the peak it would report (the largest row up to its stop) and the steps
it would take. Rules: `drop x` (test.stop_after_peak = x) and `past x` (test.stop_past_peak_strain = x:
the strain (1 + x) x the running peak's), both once joints have broken.

    python studies/calibration_lab/stop_rules.py results/<dir>/histories   # -> <dir>/stop_rules.md
"""
import glob
import json
import os
import sys

import numpy as np
import pandas as pd

RULES = [("drop", 0.9), ("drop", 0.8), ("past", 0.3), ("past", 0.5), ("past", 1.0)]


def apply(h: pd.DataFrame, kind: str, x: float) -> tuple[float, int]:
    """(peak [Pa], steps) of the run had `kind x` stopped it (the last row where it never triggers)."""
    s, e, b, step = (h[k].to_numpy() for k in ("axial_stress", "axial_strain", "broken", "step"))
    peak, at = 0.0, 0
    for i in range(len(s)):
        if s[i] > peak:
            peak, at = s[i], i
        if b[i] > 0 and peak > 0 and ((kind == "drop" and s[i] < x * peak) or (kind == "past" and e[i] > (1 + x) * e[at])):
            return peak, int(step[i])
    return peak, int(step[-1])


def main(folder):
    lines = ["# Stop rules read off full histories (studies/calibration_lab/stop_rules.py)", "",
             "Per run: its peak and steps as run (stress below 0.7 x peak), then for each rule the change of the "
             "peak it would report and the share of the steps it would take.", "",
             "| run | phi_i [deg] | peak [MPa] | steps | " + " | ".join(f"{k} {x:g}" for k, x in RULES) + " |",
             "|---|---:|---:|---:|" + "---:|" * len(RULES)]
    for path in sorted(glob.glob(os.path.join(folder, "*.csv.gz"))):
        name = os.path.basename(path)[: -len(".csv.gz")]
        h = pd.read_csv(path)
        with open(os.path.join(folder, name + ".summary.json")) as f:
            phi = json.load(f)["config"]["material"]["internal_friction_deg"]
        peak, steps = float(h["axial_stress"].max()), int(h["step"].iloc[-1])
        cells = []
        for k, x in RULES:
            p, n = apply(h, k, x)
            cells.append(f"{100 * (p / peak - 1):+.2f} %, {n / steps:.2f}")
        lines.append(f"| {name} | {phi:.1f} | {peak / 1e6:.1f} | {steps} | " + " | ".join(cells) + " |")
    out = os.path.join(os.path.dirname(os.path.abspath(folder)), "stop_rules.md")
    with open(out, "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else
         os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                      "nvidia-h200-2026-12-25-68e8f27-ba1a540-mortar-partial", "histories"))
