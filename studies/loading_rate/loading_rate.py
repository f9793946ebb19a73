"""Quasi-static defaults over the range users run: does halving the platen velocity move the peak?

Spec section 6: a test is quasi-static when halving the platen velocity changes its peak by
< 2 %. This runs a matrix of UCS and BD specimens (Young's modulus 10-80 GPa, specimens
20-100 mm, element sizes 1-4 mm: the cases a 2-core CPU can run; h 0.5 mm at 100 mm is
the lab-scale GPU case) with the lab defaults (material.damping left out = the lab default,
test.platen_velocity = 0 = automatic), each at that velocity and at half of it, and tabulates
the peak change and the quasi-static indicators of both runs. Strengths scale with E as the
mortar's do (f_t = E/4333, c = E/1182), so every case has the mortar's peak strain.

    python3 studies/loading_rate/loading_rate.py [--device cpu] [--cases all|quick] [--jobs 2]

Writes results/<device>-<date>-<commit>.json and .md; each finished case goes to
results/.partial-<device>.jsonl at once, and a rerun continues from it.
"""
import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor, as_completed

HERE = os.path.dirname(os.path.abspath(__file__))

#: (test, specimen size [m] (W of a UCS with H = 2 W, or D), element size [m], E [Pa])
CASES = [
    ("ucs", 0.02, 0.002, 80e9), ("ucs", 0.05, 0.004, 80e9), ("bd", 0.1, 0.004, 30e9),
    ("ucs", 0.1, 0.004, 10e9), ("bd", 0.05, 0.004, 10e9), ("bd", 0.05, 0.002, 10e9),
    ("ucs", 0.02, 0.001, 10e9), ("ucs", 0.05, 0.0025, 30e9), ("bd", 0.02, 0.001, 80e9),
    ("ucs", 0.1, 0.004, 80e9), ("ucs", 0.05, 0.002, 10e9), ("bd", 0.05, 0.002, 80e9),
]
QUICK = [CASES[0], CASES[1], CASES[2]]


def data_for(kind, size, h, E, device, velocity=0.0):
    test = dict(kind=kind, platen_velocity=velocity, platen_friction_deg=5.0)
    if kind == "bd":
        test["diameter"] = size
    else:
        test.update(width=size, height=2 * size)
    material = dict(density=2200.0, youngs_modulus=E, poisson_ratio=0.2, tensile_strength=E / 4333.0,
                    cohesion=E / 1182.0, internal_friction_deg=35.0, fracture_friction_deg=30.0,
                    mode1_energy=30.0 * E / 26e9, mode2_energy=150.0 * E / 26e9)  # no damping: the lab default
    return dict(test=test, mesh=dict(element_size=h, seed=1), material=material,
                solver=dict(device=device, precision="float32"),
                output=dict(pictures=False, progress=False, snapshots=0, checkpoint_every=0))


def run_case(case, device):
    from warpfdem import lab

    kind, size, h, E = case
    out = []
    v0 = None
    for factor in (1.0, 0.5):
        cfg = lab.validate_config(data_for(kind, size, h, E, device))
        if v0 is None:
            v0 = lab.config.platen_velocity(cfg)
        cfg = cfg.replace(**{"test.platen_velocity": v0 * factor})
        with tempfile.TemporaryDirectory() as d:
            r = lab.run_lab(cfg, out_dir=d)
        out.append(dict(velocity=v0 * factor, strength=r.strength, status=r.status, steps=r.steps,
                        wall_seconds=r.wall_seconds, triangles=r.triangles, quasi_static=r.quasi_static,
                        device=r.device, damping=r.config["material"]["damping"]))
    change = out[1]["strength"] / out[0]["strength"] - 1
    return dict(test=kind, size=size, element_size=h, youngs_modulus=E, runs=out, strength_change=change)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--cases", choices=("all", "quick"), default="all")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    ap.add_argument("--report-only", action="store_true",
                    help="tabulate the cases finished so far (the partial file) without running more")
    args = ap.parse_args()
    cases = CASES if args.cases == "all" else QUICK
    # each finished case goes to a JSON-lines file at once (a long matrix loses nothing when stopped)
    os.makedirs(args.out, exist_ok=True)
    partial = os.path.join(args.out, f".partial-{args.device}.jsonl")
    done = {}
    if os.path.exists(partial):
        for line in open(partial):
            r = json.loads(line)
            done[(r["test"], r["size"], r["element_size"], r["youngs_modulus"])] = r
    todo = [] if args.report_only else [c for c in cases if tuple(c) not in done]
    with ProcessPoolExecutor(max(1, args.jobs)) as ex, open(partial, "a") as log:
        futures = [ex.submit(run_case, c, args.device) for c in todo]
        for fut in as_completed(futures):
            r = fut.result()
            done[(r["test"], r["size"], r["element_size"], r["youngs_modulus"])] = r
            log.write(json.dumps(r) + "\n")
            log.flush()
            print(f"{r['test']} {r['size']} m h {r['element_size']} E {r['youngs_modulus']:.3g}: "
                  f"{100 * r['strength_change']:+.2f} %", flush=True)
    rows = [done[tuple(c)] for c in cases if tuple(c) in done]
    missing = [c for c in cases if tuple(c) not in done]
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=HERE).stdout.strip() or "unknown"
    date = datetime.date.today().isoformat()
    device = rows[0]["runs"][0]["device"].replace(":", "")
    result = dict(date=date, commit=commit, device=device, cases=rows, not_run=[list(c) for c in missing],
                  max_abs_change=max(abs(r["strength_change"]) for r in rows))
    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, f"{device}-{date}-{commit}")
    with open(stem + ".json", "w") as f:
        json.dump(result, f, indent=2)
    lines = [f"# Halving the platen velocity, lab defaults ({device}, {date}, {commit})", "",
             "Strength: UCS peak axial stress, or BD bts = 2P/(pi D). Velocity: the automatic one "
             "(test.platen_velocity = 0) and half of it; damping: the lab default. Indicators (before the peak, "
             "20-90 % of it): largest platen force mismatch and kinetic / platen work.", "",
             "| test | size [mm] | h [mm] | E [GPa] | triangles | v [m/s] | strength [MPa] | at v/2 | change | "
             "mismatch | KE/W | steps (v) | wall v + v/2 [s] |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        a, b = r["runs"]
        q = a["quasi_static"]
        lines.append(f"| {r['test']} | {r['size'] * 1e3:g} | {r['element_size'] * 1e3:g} | "
                     f"{r['youngs_modulus'] / 1e9:g} | {a['triangles']} | {a['velocity']:.3g} | "
                     f"{a['strength'] / 1e6:.3f} | {b['strength'] / 1e6:.3f} | {100 * r['strength_change']:+.2f} % | "
                     f"{q['force_mismatch']:.2%} | {q['kinetic_ratio']:.2e} | {a['steps']} | "
                     f"{a['wall_seconds'] + b['wall_seconds']:.0f} |")
    lines += ["", f"Largest change: {100 * result['max_abs_change']:.2f} % (target < 2 %)."]
    if missing:
        lines += ["", "Not run in this round (the matrix was cut short; run the script again to continue from "
                  "the partial file):", ""]
        lines += [f"- {t} {size * 1e3:g} mm, h {h * 1e3:g} mm, E {E / 1e9:g} GPa" for t, size, h, E in missing]
    with open(stem + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    if not missing:
        os.unlink(partial)
    print("\n".join(lines))
    return 0 if result["max_abs_change"] < 0.02 else 1


if __name__ == "__main__":
    sys.exit(main())
