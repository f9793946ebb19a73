"""How a Brazilian disc fails, read off the crack events of `warpfdem sweep` runs: which breaks come first
and whether the splitting crack (Mode I breaks near the centre) has started by the peak.

    python3 studies/calibration_lab/bd_first_breaks.py OUT_DIR [OUT_DIR ...] --csv results/<stem>.csv

OUT_DIR: a sweep's --out folder (its runs/<id>/ with summary.json, history.csv, crack_events.csv). Per run:
the strength, calibrate's crack origin (the first Mode I break's distance from the centre, in D), the
first break of any mode (where and which mode), the breaks up to the peak's row (all, Mode I, Mode I
within BD_ORIGIN_MAX of the centre) and the median distance of the first 20 Mode I breaks.
"""
import argparse
import csv
import json
import math
import os
import sys

import numpy as np


def first_breaks(run_dir: str) -> dict:
    from warpfdem.lab import measure

    s = json.load(open(os.path.join(run_dir, "summary.json")))
    cfg, D = s["config"], s["config"]["test"]["diameter"]
    events = [dict(e, step=int(e["step"]), mode=int(e["mode"]), x=float(e["x"]), y=float(e["y"]))
              for e in csv.DictReader(open(os.path.join(run_dir, "crack_events.csv")))]
    rows = list(csv.DictReader(open(os.path.join(run_dir, "history.csv"))))
    peak_step = int(float(max(rows, key=lambda x: float(x["axial_stress"]))["step"]))
    o = measure.bd_crack_origin(events, (0.0, 0.0), D, peak_step)  # the events' x, y are from the centre

    def r(e):
        return math.hypot(e["x"], e["y"]) / D

    mode1 = [e for e in events if e["mode"] == 1]
    return dict(bd_loading=cfg["test"]["bd_loading"], element_size_mm=cfg["mesh"]["element_size"] * 1e3,
                seed=cfg["mesh"]["seed"], bts_MPa=round(s["bts"] / 1e6, 4),
                origin_D=round(o["distance"], 3), origin_valid=o["valid"],
                first_break_D=round(o.get("first_break_distance", float("nan")), 3),
                first_break_mode=o.get("first_break_mode", 0),
                breaks_to_peak=sum(e["step"] <= peak_step for e in events), mode1_to_peak=o["mode1_before_peak"],
                mode1_to_peak_central=sum(e["step"] <= peak_step and r(e) <= o["max_distance"] for e in mode1),
                first20_mode1_median_D=round(float(np.median([r(e) for e in mode1[:20]])), 3) if mode1
                else float("nan"))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("sweeps", nargs="+")
    ap.add_argument("--csv", required=True)
    args = ap.parse_args()
    rows = [first_breaks(os.path.join(d, "runs", r)) for d in args.sweeps
            for r in sorted(os.listdir(os.path.join(d, "runs")))]
    rows.sort(key=lambda x: (x["bd_loading"], -x["element_size_mm"], x["seed"]))
    with open(args.csv, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    for x in rows:
        print(x)
    return 0


if __name__ == "__main__":
    sys.exit(main())
