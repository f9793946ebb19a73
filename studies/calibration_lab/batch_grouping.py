"""Which order of a batched round's runs wastes the least: a batch steps until its longest run ends.

A friction (phi_i) round of K = 8 candidates, as the search's first round places them (24 runs: the UCS
and both biaxials of each), is run here run by run (a batched specimen keeps its single run's steps,
tests/test_lab_batch.py); its batches of calibration.batch_size are then cut from three orders (ORDERS:
the search's, by test as calibrate orders them, by the measured steps) and each batch is charged what
it steps: its longest run's steps x its summed triangles (every specimen of a batch steps until the
last one ends; a stopped one is fixed, not removed).

    python3 studies/calibration_lab/batch_grouping.py mortar_cpu --start runs/calibration_lab/mortar_cpu \\
        --out runs/batch_grouping --device cpu       # -> results/<device>-<date>-<commit>-<material>.{json,md}
    python3 studies/calibration_lab/batch_grouping.py mortar_cpu --from-json results/<stem>.json  # tables again
    python3 studies/calibration_lab/batch_grouping.py mortar --from-cache results/<gpu round>/cache --sims 56-79 \
        --stem <device>-<date>-<commit>-mortar-round2    # a round a calibration ran (its sims' numbers LO-HI)

--start: a finished (or stopped) calibration of the same file: the phi_i search starts from its first
phi_i candidate and cohesion (calibration.json), as that calibration's did.
"""
import argparse
import datetime
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


class _RoundDone(Exception):
    pass


def first_round(material: str, start: str, out: str, device: str | None, k: int, batch_size: int):
    """The K-candidate phi_i search's first round, run run by run: [(job, LabResult)]."""
    from warpfdem import calibrate as cal

    tg = cal.load_targets(os.path.join(HERE, f"{material}.toml"))
    tg["calibration"].update(candidates=k, batch=False, batch_size=batch_size)
    if device:
        tg["solver"]["device"] = device
    c = cal.Calibrator(tg, out)
    hist = json.load(open(os.path.join(start, "calibration.json")))["history"]["compressive"]
    first = next(h for h in hist if "internal_friction_deg" in h)
    c.p.update(internal_friction_deg=first["internal_friction_deg"], cohesion=first["cohesion"])  # (x0, c0)
    real, got = c.simulate, []

    def once(step, jobs, **kw):
        got.extend(zip(jobs, real(step, jobs, **kw)))
        raise _RoundDone

    c.simulate = once
    try:
        c._phi_search()
    except _RoundDone:
        pass
    return got


def round_from_cache(cache: str, lo: int, hi: int) -> list[dict]:
    """The phi_i round's runs (compressive UCS and biaxials) among a calibration's cached sims lo..hi, in the
    order the search listed them (their sims' numbers)."""
    runs = []
    for f in sorted(os.listdir(cache)):
        if f.startswith("linear"):
            continue
        e = json.load(open(os.path.join(cache, f)))
        name, r = os.path.basename(e["dir"]), e["result"]
        if "_compressive_" in name and lo <= int(name[:3]) <= hi:
            runs.append(dict(sim=name, kind=r["test"], conf=r["confining_pressure"],
                             phi=r["config"]["material"]["internal_friction_deg"],
                             cohesion=r["config"]["material"]["cohesion"], steps=r["steps"], triangles=r["triangles"],
                             status=r["status"].split(":")[0], peak_MPa=r["peak_stress"] / 1e6, device=r["device"]))
    return sorted(runs, key=lambda x: x["sim"])


def label(x: dict) -> str:
    """ucs, or biaxial and its confinement [MPa]."""
    return x["kind"] + (" " + format(x["conf"] / 1e6, "g") + " MPa" if x["kind"] == "biaxial" else "")


#: the orders compared: the search's (consecutive as the round lists its runs: candidates ascending, each
#: with its UCS and biaxials; calibrate's before a481d91 and again from b820c06 to its re-landing), by test
#: (kind, confinement, then the candidate: calibrate.run_length's order in a phi_i round), and by the measured
#: steps (what no estimate knows ahead: the least summed longest run for the batch size)
ORDERS = {
    "as listed (the search)": None,
    "by test (calibrate)": lambda x: ({"bd": 0, "ucs": 1}.get(x["kind"], 2), x["conf"], x["phi"]),
    "by measured steps": lambda x: x["steps"],
}


def grouping_costs(runs: list[dict], batch_size: int) -> dict:
    """Each order's batches, their longest runs and summed (longest steps x triangles)."""
    from warpfdem import calibrate as cal

    out = {}
    for name, key in ORDERS.items():
        order = sorted(runs, key=key) if key is not None else list(runs)
        groups = cal.batch_groups(order, batch_size)
        out[name] = dict(batches=[[label(x) + f" {x['phi']:.1f}" for x in g] for g in groups],
                         longest=[max(x["steps"] for x in g) for g in groups],
                         triangle_steps=sum(max(x["steps"] for x in g) * sum(x["triangles"] for x in g)
                                            for g in groups))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("material", choices=("mortar_cpu", "granite_cpu", "mortar", "granite"))
    ap.add_argument("--start", help="a calibration folder of the same file (calibration.json)")
    ap.add_argument("--from-json", help="a results/*.json of this script: recompute the tables from its runs")
    ap.add_argument("--from-cache", help="a calibration cache: the round of sims --sims of a calibration that ran")
    ap.add_argument("--sims", help="LO-HI: the sims' numbers (their folder names' first digits) of that round")
    ap.add_argument("--stem", help="results/<stem>.{json,md} for --from-cache")
    ap.add_argument("--out", default="runs/batch_grouping")
    ap.add_argument("--device", default=None)
    ap.add_argument("--candidates", type=int, default=8)
    ap.add_argument("--batch-size", type=int, default=8)
    args = ap.parse_args()
    if args.from_json:
        res = json.load(open(args.from_json))
        runs, stem = res["runs"], os.path.splitext(os.path.basename(args.from_json))[0]
    elif args.from_cache:
        if not (args.sims and args.stem):
            ap.error("--from-cache needs --sims LO-HI and --stem")
        runs = round_from_cache(args.from_cache, *(int(x) for x in args.sims.split("-")))
        stem = args.stem
        res = dict(material=args.material, commit=args.stem, device=runs[0]["device"] if runs else "?",
                   candidates=len({round(x["phi"], 6) for x in runs}), batch_size=args.batch_size, runs=runs)
    else:
        if not args.start:
            ap.error("--start is required (or --from-json)")
        got = first_round(args.material, args.start, os.path.join(args.out, args.material), args.device,
                             args.candidates, args.batch_size)
        runs = [dict(kind=j[0], conf=j[2], phi=j[1]["internal_friction_deg"], cohesion=j[1]["cohesion"],
                     steps=r.steps, triangles=r.triangles, status=r.status, peak_MPa=r.peak_stress / 1e6)
                for j, r in got]
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=HERE).stdout.strip()
        dev = "cpu" if (args.device or "cpu") == "cpu" else args.device
        stem = f"{dev}-{datetime.date.today()}-{commit}-{args.material}"
        res = dict(material=args.material, commit=commit, device=dev, candidates=args.candidates,
                   batch_size=args.batch_size, runs=runs)
    res = {k: v for k, v in res.items() if k in ("material", "commit", "device", "candidates", "batch_size", "runs")}
    res.update(grouping_costs(runs, res["batch_size"]))
    res["run_triangle_steps"] = sum(x["steps"] * x["triangles"] for x in runs)
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    json.dump(res, open(os.path.join(HERE, "results", stem + ".json"), "w"), indent=1)
    first = next(iter(ORDERS))
    base = res[first]["triangle_steps"]
    lines = [f"# Batch grouping of a phi_i round: {res['material']}, K = {res['candidates']}, batch_size = "
             f"{res['batch_size']} ({res['device']}, {res['commit']})", "",
             "| run | phi_i [deg] | steps | triangles | peak [MPa] | status |", "|---|---|---|---|---|---|"]
    lines += [f"| {label(x)} | {x['phi']:.2f} | {x['steps']} | {x['triangles']} | {x['peak_MPa']:.2f} | "
              f"{x['status']} |" for x in runs]
    lines += ["", "| order | longest run of each batch | triangle-steps (x as listed) |", "|---|---|---|"]
    for name in ORDERS:
        g = res[name]
        lines.append(f"| {name} | {', '.join(str(s) for s in g['longest'])} | {g['triangle_steps']:.4g} "
                     f"({g['triangle_steps'] / base:.2f}) |")
    lines.append(f"\nThe runs alone (no batch waits): {res['run_triangle_steps']:.4g} triangle-steps "
                 f"({res['run_triangle_steps'] / base:.2f} of as listed).")
    for name in ORDERS:
        lines.append(f"\n{name}: " + " | ".join(", ".join(b) for b in res[name]["batches"]))
    open(os.path.join(HERE, "results", stem + ".md"), "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":  # the calibration's worker processes import this file: run only here
    sys.exit(main())
