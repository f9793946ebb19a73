"""The convergence step a 1 mm calibration will meet, run ahead on any device: calibrate's own
convergence_step (the UCS and BD strengths at the file's h and at its calibration.convergence_sizes)
for a material given here instead of a finished search's.

    python3 studies/calibration_lab/convergence_precheck.py mortar --device cpu \\
        --set youngs_modulus=26.860e9 poisson_ratio=0.2404 tensile_strength=4.066e6 cohesion=18.086e6
    # -> results/<device>-<date>-<commit>-<material>-precheck.{json,md}

--set: the calibration's parameters (Calibrator.p: the input E and nu of the elastic step, f_t, c, phi_i;
the mode I energy follows from the characteristic length of the file's [start], as in the calibration);
the rest are the file's start values. calibration.workers = 2 runs two at a time.
"""
import argparse
import datetime
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("material", choices=("mortar", "granite", "mortar_cpu", "granite_cpu"))
    ap.add_argument("--device", default=None)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default="runs/convergence_precheck")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--write-config", nargs=2, metavar=("KIND", "PATH"),
                    help="write the lab config of test KIND (ucs, bd) with this material to PATH and exit "
                         "(a `warpfdem sweep` base: the strengths over seeds and sizes)")
    args = ap.parse_args()
    from warpfdem import calibrate as cal

    tg = cal.load_targets(os.path.join(HERE, f"{args.material}.toml"))
    tg["calibration"].update(batch=False, workers=args.workers)
    if args.device:
        tg["solver"]["device"] = args.device
    c = cal.Calibrator(tg, os.path.join(args.out, args.material), log=lambda m: print(m, flush=True))
    for kv in args.set:
        k, v = kv.split("=", 1)
        if k not in c.p:
            raise SystemExit(f"--set {k}: not a calibrated parameter (one of {', '.join(sorted(c.p))})")
        c.p[k] = float(v)
    if args.write_config:
        kind, path = args.write_config
        cal.write_config_toml(path, c.config_data(kind, c.material()),
                              [f"# {kind} of {args.material}.toml with " + " ".join(args.set)])
        return 0
    conv = c.convergence_step()
    runs = [s for s in c.sims if s["step"] == "convergence"]
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=HERE).stdout.strip()
    dev = args.device or "auto"
    stem = f"{dev}-{datetime.date.today()}-{commit}-{args.material}-precheck"
    out = dict(material=args.material, device=dev, commit=commit, parameters=dict(c.p), convergence=conv,
               runs=[dict(kind=s["kind"], h=s["element_size"], peak_MPa=s["result"].peak_stress / 1e6,
                          bd_MPa=(s["result"].bts or float("nan")) / 1e6, steps=s["result"].steps,
                          triangles=s["result"].triangles, wall_s=s["wall"], status=s["result"].status,
                          bd_origin=(s["result"].bd_crack_origin or {}).get("distance")) for s in runs])
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    json.dump(out, open(os.path.join(HERE, "results", stem + ".json"), "w"), indent=1, default=str)
    lines = [f"# Convergence pre-check: {args.material} ({dev}, {commit})", "",
             "Parameters: " + ", ".join(f"{k} = {v:.5g}" for k, v in c.p.items()), "",
             "| test | h [mm] | triangles | strength [MPa] | steps | wall [s] | BD origin [D] | status |",
             "|---|---|---|---|---|---|---|---|"]
    for r in out["runs"]:
        s = r["bd_MPa"] if r["kind"] == "bd" else r["peak_MPa"]
        o = "" if r["bd_origin"] is None else f"{r['bd_origin']:.2f}"
        lines.append(f"| {r['kind']} | {r['h'] * 1e3:g} | {r['triangles']} | {s:.3f} | {r['steps']} | "
                     f"{r['wall_s']:.0f} | {o} | {r['status']} |")
    lines += ["", f"UCS {conv['ucs_change'] * 100:+.2f} %, BD {conv['bd_change'] * 100:+.2f} % from h = "
              f"{c.h * 1e3:g} to {conv['finer'] * 1e3:g} mm (tolerance {conv['tolerance'] * 100:g} %): "
              + ("mesh-dependent" if conv["mesh_dependent"] else "within")]
    open(os.path.join(HERE, "results", stem + ".md"), "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":  # the calibration's worker processes import this file: run only here
    sys.exit(main())
