"""Mesh-seed scatter of the UCS and BD examples' strengths and moduli at three element sizes (warpfdem.sweep).

    python studies/seed_scatter/run.py                    # the full study: ucs.toml + bd.toml (16 seeds x 3 h
                                                          #   each; a GPU host or a cluster: see README.md)
    python studies/seed_scatter/run.py --reduced          # what a 2-core CPU finishes: h 8, 6.25, 5 mm, 8 seeds
    python studies/seed_scatter/run.py --scheduler tcp://head:8786     # or slurm (the files' [jobqueue])

Each test is one sweep (its directory under --out keeps every run's summary, history and
crack events; a rerun skips the finished runs). The combined table, the seed statistics
(mean, std, 95 % Student-t interval of UCS, BTS, E, nu per element size), the figures and the
provenance go to results/<device>-<date>-<commit>[-reduced]/.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
TESTS = ("ucs", "bd")
#: the reduced version's element sizes [m] (6.25, 8 and 10 elements across 50 mm) and seeds
REDUCED_H = [0.008, 0.00625, 0.005]
REDUCED_SEEDS = 8


def git_commit() -> str:
    """The commit the code came from: BENCH_GIT_COMMIT when run from an exported tree (git archive), else HEAD
    (with -dirty where warpfdem/, kernels/, examples/ or this study differ from it)."""
    if os.environ.get("BENCH_GIT_COMMIT"):
        return os.environ["BENCH_GIT_COMMIT"]
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "warpfdem", "kernels", "studies/seed_scatter",
                                "examples"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
        return out + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "cpu"


def results_folder(df, here, suffix=""):
    """Where a sweep study's results go and what they ran on: (folder, devices, date, commit), the folder
    results/<device>-<date>-<commit><suffix> beside the study (device "cpu" or the CUDA names)."""
    devices = sorted(set(df["device"].dropna().astype(str)))
    slug = "cpu" if devices == ["cpu"] else "-".join(d.replace(":", "") for d in devices)
    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d")
    commit = git_commit()
    return os.path.join(here, "results", f"{slug}-{date}-{commit}{suffix}"), devices, date, commit


def write_rows_and_provenance(folder, df, prov, argv):
    """results.csv (every run's row, less the long columns) and provenance.json (prov + python, cpu, command)."""
    os.makedirs(folder, exist_ok=True)
    keep = [c for c in df.columns if c not in ("config", "warnings", "worker", "host", "run_dir")]
    df[keep].to_csv(os.path.join(folder, "results.csv"), index=False)
    prov = dict(prov, cpu=cpu_name(), python=platform.python_version(),
                command=" ".join([os.path.relpath(sys.argv[0], ROOT)] + (argv or sys.argv[1:])))
    with open(os.path.join(folder, "provenance.json"), "w") as f:
        json.dump(prov, f, indent=2, default=str)


def fill_mesh_cache(s, folder):
    """Mesh the specimen of every run of sweep s with gmsh into the mesh cache folder."""
    from warpfdem import mesh
    from warpfdem.lab.config import validate
    from warpfdem.lab.specimen import specimen_mesh

    os.environ[mesh.MESH_CACHE_ENV] = os.path.abspath(folder)
    for r in s.runs:
        specimen_mesh(validate(r.config))
    print(f"{s.name}: {len(s.runs)} specimens meshed into {folder}", flush=True)


def main(argv=None):
    from warpfdem import sweep
    from warpfdem.config import read_toml

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reduced", action="store_true", help=f"h = {REDUCED_H} m, {REDUCED_SEEDS} seeds (a CPU)")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per element size (default: the files' 16, "
                                                             f"reduced {REDUCED_SEEDS})")
    ap.add_argument("--sizes", default=None, help="element sizes [m], a comma list, instead of the files' (the "
                                                  "results folder gets -h<sizes in mm>)")
    ap.add_argument("--tests", default="ucs,bd", help="ucs,bd (default both)")
    ap.add_argument("--loading", default=None, help="test.loading for every run (e.g. two_speed: ~0.47x the UCS "
                                                    "steps, studies/loading_programme; the folder gets -<loading>)")
    ap.add_argument("--scheduler", default=None, help="local (default) | ADDRESS | slurm | pbs | lsf")
    ap.add_argument("--workers", type=int, default=None, help="local worker processes")
    ap.add_argument("--out", default=None, help="sweep directories (default runs/seed_scatter[_reduced])")
    ap.add_argument("--results", default=None, help="results folder (default results/<device>-<date>-<commit>)")
    ap.add_argument("--fill-mesh-cache", metavar="DIR", default=None,
                    help="only mesh every run's specimen into the mesh cache DIR (WARPFDEM_MESH_CACHE) and stop: "
                         "a GPU host without gmsh then runs the study with WARPFDEM_MESH_CACHE=DIR")
    args = ap.parse_args(argv)

    sizes = [float(x) for x in args.sizes.split(",")] if args.sizes else None
    sizes_mm = [f"{x * 1e3:g}" for x in sizes or []]
    out = args.out or os.path.join(ROOT, "runs", "seed_scatter" + ("_reduced" if args.reduced else ""))
    frames, summaries, factors = [], {}, ["mesh.element_size", "mesh.seed"]
    t0 = time.perf_counter()
    for test in args.tests.split(","):
        path = os.path.join(HERE, f"{test}.toml")
        data = read_toml(path, "sweep file")
        if args.reduced:
            data["grid"]["mesh.element_size"] = list(REDUCED_H)
            data["sweep"]["seeds"] = REDUCED_SEEDS
            data["sweep"]["name"] += "_reduced"
        if args.seeds:
            data["sweep"]["seeds"] = args.seeds
        if sizes:
            data["grid"]["mesh.element_size"] = sizes
            data["sweep"]["name"] += "_h" + "_".join(sizes_mm)
        if args.loading:
            data.setdefault("base", {}).setdefault("test", {})["loading"] = args.loading
            data["sweep"]["name"] += "_" + args.loading
        s = sweep.load(path, data=data, scheduler=args.scheduler, workers=args.workers)
        if args.fill_mesh_cache:
            fill_mesh_cache(s, args.fill_mesh_cache)
            continue
        res = sweep.run_sweep(s, os.path.join(out, test))
        summaries[test] = {k: v for k, v in res.items() if k not in ("stats",)}
        frames.append(sweep.read_table(os.path.join(out, test)))
        print(f"{test}: {res['runs']} runs, {res['ok']} with a result ({res['complete']} complete), "
              f"{res['failed']} failed, {res['wall_seconds']:.0f} s", flush=True)
    wall = time.perf_counter() - t0
    if args.fill_mesh_cache:
        print(f"mesh cache {args.fill_mesh_cache} filled in {wall:.0f} s", flush=True)
        return 0

    import pandas as pd

    df = pd.concat(frames, ignore_index=True)
    suffix = (("-reduced" if args.reduced else "") + ("-h" + "-".join(sizes_mm) if sizes else "")
              + (f"-{args.loading}" if args.loading else ""))
    res_dir, devices, date, commit = results_folder(df, HERE, suffix)
    res_dir = args.results or res_dir
    write_rows_and_provenance(res_dir, df, dict(
        study="seed_scatter", reduced=args.reduced, loading=args.loading or "constant", date=date,
        git_commit=commit, devices=devices,
        device=cpu_name() if devices == ["cpu"] else ",".join(devices), cores=os.cpu_count(), wall_seconds=wall,
        runs=len(df), sweeps=summaries, run_wall_seconds_total=float(df["wall_seconds"].fillna(0).sum())), argv)
    st = sweep.write_statistics(res_dir, df, factors, title="Seed scatter of the UCS and BD examples")
    for name in ("sweep.json",):
        for test in args.tests.split(","):
            src = os.path.join(out, test, name)
            if os.path.exists(src):
                shutil.copy(src, os.path.join(res_dir, f"{test}_{name}"))
    print(f"results in {os.path.relpath(res_dir, ROOT)}: {', '.join(os.path.basename(p) for p in st['files'])}; "
          f"{wall:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
