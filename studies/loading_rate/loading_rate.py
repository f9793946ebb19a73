"""Quasi-static check: the UCS peak at the example's platen velocity and at half of it.

Spec section 6: halving the platen velocity should change the peak by < 2 %. Writes
results/<device>-<date>.json and .md with both runs' peak, E, nu and wall time.

    python3 studies/loading_rate/loading_rate.py [--config examples/ucs.toml] [--device cpu]
"""
import argparse
import datetime
import json
import os
import tempfile

from warpfdem import config, labtests


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="examples/ucs.toml")
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    base = config.load(args.config)
    v0 = base["test"]["platen_velocity"]
    rows = []
    for v in (v0, v0 / 2):
        over = [f"test.platen_velocity={v}", "output.pictures=false", "output.progress=false", "output.snapshots=0"]
        if args.device:
            over.append(f'solver.device="{args.device}"')
        cfg = config.load(args.config, over)
        with tempfile.TemporaryDirectory() as d:
            s = labtests.run_test(cfg, out_dir=d)
        rows.append(dict(platen_velocity=v, peak_stress=s["peak_stress"], youngs_modulus=s["youngs_modulus"],
                         poisson_ratio=s["poisson_ratio"], steps=s["steps"], wall_seconds=s["wall_seconds"],
                         device=s["device"], status=s["status"]))
    change = rows[1]["peak_stress"] / rows[0]["peak_stress"] - 1
    result = dict(config=args.config, date=datetime.date.today().isoformat(), runs=rows, peak_change=change)
    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, f"{rows[0]['device'].replace(':', '')}-{result['date']}")
    with open(stem + ".json", "w") as f:
        json.dump(result, f, indent=2)
    lines = [f"# Loading-rate check ({args.config}, {rows[0]['device']}, {result['date']})", "",
             "| platen velocity [m/s] | peak [MPa] | E [GPa] | nu | steps | wall [s] |", "|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['platen_velocity']:.4g} | {r['peak_stress'] / 1e6:.3f} | {r['youngs_modulus'] / 1e9:.3f} | "
                     f"{r['poisson_ratio']:.4f} | {r['steps']} | {r['wall_seconds']:.1f} |")
    lines += ["", f"Peak change when halving the velocity: {100 * change:+.2f} %"]
    with open(stem + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
