"""What ordering a batched round's runs by expected length (calibrate.run_length, a481d91) saves.

A friction (phi_i) round of K = 8 candidates, as the search's first round places them (24 runs: the UCS
and both biaxials of each), is run here run by run (a batched specimen keeps its single run's steps,
tests/test_lab_batch.py); its batches of calibration.batch_size are then cut two ways, in the order
the round lists its runs (before a481d91) and sorted by run_length, and each batch is charged what it
steps: its longest run's steps x its summed triangles (every specimen of a batch steps until the last
one ends; a stopped one is fixed, not removed). Also the dry run's seconds of each grouping at the
H100 rate (calibrate.DEVICE_RATES), from the same measured steps.

    python3 studies/calibration_lab/batch_grouping.py mortar_cpu --start runs/calibration_lab/mortar_cpu \\
        --out runs/batch_grouping --device cpu       # -> results/<device>-<date>-<commit>-<material>.{json,md}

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
    return c, got


def label(x: dict) -> str:
    """ucs, or biaxial and its confinement [MPa]."""
    return x["kind"] + (" " + format(x["conf"] / 1e6, "g") + " MPa" if x["kind"] == "biaxial" else "")


def grouping_costs(c, got, batch_size: int) -> dict:
    """Each grouping's summed (longest steps x triangles) and dry-run seconds at the H100 rate."""
    from warpfdem import calibrate as cal

    runs = []
    for job, r in got:
        data = c.config_data(job[0], job[1], job[2], test_keys=job[4] if len(job) > 4 else None)
        runs.append(dict(kind=job[0], conf=job[2], phi=job[1]["internal_friction_deg"], steps=r.steps,
                         triangles=r.triangles, status=r.status, peak_MPa=r.peak_stress / 1e6,
                         length=cal.run_length(data), est=cal.estimate_run(data)))
    rate = cal.DEVICE_RATES["cuda"]
    out = {}
    for name, key in (("as listed", None), ("run_length", lambda x: x["length"])):
        groups = cal.batch_groups(runs, batch_size, key=key)
        # each batch as the dry run charges one model of its runs, with the measured steps
        secs = sum(cal.round_seconds([dict(x["est"], steps=x["steps"]) for x in g], rate, True) for g in groups)
        out[name] = dict(
            batches=[[label(x) + f" {x['phi']:.1f}" for x in g] for g in groups],
            longest=[max(x["steps"] for x in g) for g in groups],
            triangle_steps=sum(max(x["steps"] for x in g) * sum(x["triangles"] for x in g) for g in groups),
            dry_run_seconds_h100=secs)
    out["runs"] = [{k: v for k, v in x.items() if k not in ("length", "est")} for x in runs]
    out["run_triangle_steps"] = sum(x["steps"] * x["triangles"] for x in runs)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("material", choices=("mortar_cpu", "granite_cpu", "mortar", "granite"))
    ap.add_argument("--start", required=True, help="a calibration folder of the same file (calibration.json)")
    ap.add_argument("--out", default="runs/batch_grouping")
    ap.add_argument("--device", default=None)
    ap.add_argument("--candidates", type=int, default=8)
    ap.add_argument("--batch-size", type=int, default=8)
    args = ap.parse_args()
    c, got = first_round(args.material, args.start, os.path.join(args.out, args.material), args.device,
                         args.candidates, args.batch_size)
    res = grouping_costs(c, got, args.batch_size)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=HERE).stdout.strip()
    dev = "cpu" if (args.device or "cpu") == "cpu" else args.device
    stem = f"{dev}-{datetime.date.today()}-{commit}-{args.material}"
    res.update(material=args.material, commit=commit, device=dev, candidates=args.candidates,
               batch_size=args.batch_size)
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    json.dump(res, open(os.path.join(HERE, "results", stem + ".json"), "w"), indent=1)
    base = res["as listed"]["triangle_steps"]
    lines = [f"# Batch grouping of a phi_i round: {args.material}, K = {args.candidates}, batch_size = "
             f"{args.batch_size} ({dev}, {commit})", "",
             "| run | phi_i [deg] | steps | triangles | peak [MPa] | status |", "|---|---|---|---|---|---|"]
    lines += [f"| {label(x)} | {x['phi']:.2f} | {x['steps']} | {x['triangles']} | {x['peak_MPa']:.2f} | {x['status']} |"
              for x in res["runs"]]
    lines += ["", "| grouping | longest run of each batch | triangle-steps (x listed) | dry run at the H100 rate [s] |",
              "|---|---|---|---|"]
    for name in ("as listed", "run_length"):
        g = res[name]
        lines.append(f"| {name} | {', '.join(str(s) for s in g['longest'])} | {g['triangle_steps']:.4g} "
                     f"({g['triangle_steps'] / base:.2f}) | {g['dry_run_seconds_h100']:.0f} |")
    lines.append(f"\nThe runs alone (no batch waits): {res['run_triangle_steps']:.4g} triangle-steps "
                 f"({res['run_triangle_steps'] / base:.2f} of as listed).")
    for name in ("as listed", "run_length"):
        lines.append(f"\n{name}: " + " | ".join(", ".join(b) for b in res[name]["batches"]))
    open(os.path.join(HERE, "results", stem + ".md"), "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":  # the calibration's worker processes import this file: run only here
    sys.exit(main())
