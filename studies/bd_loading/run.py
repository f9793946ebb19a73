"""BD loading geometries: crack origin and BTS of flat platens, ISRM jaws and cushion strips (warpfdem.sweep).

    python studies/bd_loading/run.py [--seeds N] [--sizes 0.002,0.001] [--loadings flat,jaws] [--scheduler ...]

Runs bd_loading.toml (the BD example over test.bd_loading x mesh.element_size x seeds) and writes
results/<device>-<date>-<commit>/: results.csv (every run's row), origin.md / origin.csv (per
loading and h: complete runs, BTS mean and standard deviation, the share of runs whose first
Mode I break lies within BD_ORIGIN_MAX x D of the centre, the mean distance) and provenance.json.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.join(ROOT, "studies", "seed_scatter"))
from run import results_folder, write_rows_and_provenance  # noqa: E402  (seed_scatter's results helpers)


def origin_table(df):
    """One row per (loading, h): runs, complete, BTS mean/std [MPa], central share, mean distance / D."""
    import numpy as np

    rows = []
    for (loading, h), g in df.groupby(["test.bd_loading", "mesh.element_size"], sort=False):
        ok = g[g["status"] == "complete"]
        found = ok[ok["bd_crack_origin.found"] == True]  # noqa: E712 (a column of objects)
        bts = ok["bts"].astype(float) / 1e6
        rows.append({"bd_loading": loading, "h_mm": 1e3 * float(h), "runs": len(g), "complete": len(ok),
                     "bts_mean_MPa": float(bts.mean()) if len(ok) else np.nan,
                     "bts_std_MPa": float(bts.std(ddof=1)) if len(ok) > 1 else np.nan,
                     "central_share": float((found["bd_crack_origin.valid"] == True).mean()) if len(found)  # noqa: E712
                     else np.nan,
                     "origin_distance_mean_D": float(found["bd_crack_origin.distance"].astype(float).mean())
                     if len(found) else np.nan,
                     "steps_mean": float(ok["steps"].astype(float).mean()) if len(ok) else np.nan,
                     "wall_mean_s": float(ok["wall_seconds"].astype(float).mean()) if len(ok) else np.nan})
    import pandas as pd

    return pd.DataFrame(rows)


def main(argv=None):
    from warpfdem import sweep
    from warpfdem.config import read_toml
    from warpfdem.lab.measure import BD_ORIGIN_MAX

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=None, help="seeds per cell (default: the file's)")
    ap.add_argument("--sizes", default=None, help="element sizes [m], a comma list (default: the file's)")
    ap.add_argument("--loadings", default=None, help="a comma list of test.bd_loading (default: all three)")
    ap.add_argument("--scheduler", default=None, help="local (default) | ADDRESS | slurm | pbs | lsf")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--out", default=os.path.join(ROOT, "runs", "bd_loading"))
    ap.add_argument("--results", default=None, help="results folder (default results/<device>-<date>-<commit>)")
    args = ap.parse_args(argv)

    path = os.path.join(HERE, "bd_loading.toml")
    data = read_toml(path, "sweep file")
    if args.seeds:
        data["sweep"]["seeds"] = args.seeds
    if args.sizes:
        data["grid"]["mesh.element_size"] = [float(x) for x in args.sizes.split(",")]
    if args.loadings:
        data["grid"]["test.bd_loading"] = args.loadings.split(",")
    t0 = time.perf_counter()
    s = sweep.load(path, data=data, scheduler=args.scheduler, workers=args.workers)
    res = sweep.run_sweep(s, args.out)
    df = sweep.read_table(args.out)
    wall = time.perf_counter() - t0
    out, devices, date, commit = results_folder(df, HERE)
    out = args.results or out
    write_rows_and_provenance(out, df, dict(study="bd_loading", date=date, git_commit=commit, devices=devices,
                                            wall_seconds=wall, runs=len(df),
                                            sweep={k: v for k, v in res.items() if k != "stats"}), argv)
    tab = origin_table(df)
    tab.to_csv(os.path.join(out, "origin.csv"), index=False)
    with open(os.path.join(out, "origin.md"), "w") as f:
        f.write(f"# BD crack origin and BTS by loading geometry ({', '.join(devices)}, {date}, {commit})\n\n"
                f"central share: complete runs whose first Mode I break lies within {BD_ORIGIN_MAX:g} D of the "
                f"centre (ISRM validity); distance in D.\n\n")
        try:
            f.write(tab.to_markdown(index=False, floatfmt=".3g"))
        except ImportError:  # pandas' markdown needs tabulate
            f.write("```\n" + tab.to_string(index=False) + "\n```")
        f.write("\n")
    print(tab.to_string(index=False), flush=True)
    print(f"results in {os.path.relpath(out, ROOT)}; {wall:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
