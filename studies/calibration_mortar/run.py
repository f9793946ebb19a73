"""Calibrate the high-strength cement mortar of issue 6 (targets.toml) and write out/report.md.

Usage: python3 studies/calibration_mortar/run.py [--device cuda] [--out DIR]
Cost on a 2-core CPU (float32, h = 2.5 mm): a UCS run ~80 s, a BD ~40 s, a biaxial longer;
the whole procedure is some 20-40 runs. On a GPU pass --device cuda.
"""
import argparse
import os
import sys

from warpfdem import calibrate



def main():
    here = os.path.dirname(os.path.abspath(__file__))
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", default=os.path.join(here, "out"))
    args = ap.parse_args()
    res = calibrate.calibrate(os.path.join(here, "targets.toml"), args.out, device=args.device,
                              log=lambda m: print(m, file=sys.stderr, flush=True))
    print(f"{res['status']}: {res['simulations']} simulations + {res['linear_solves']} linear solves, "
          f"{res['wall_seconds']:.0f} s. {res['message']}")
    if res["verification"]:
        for row in res["verification"]["table"]:
            print(f"  {row['label']:<40s} target {row['target'] / row['unit']:9.4f}  simulated "
                  f"{row['simulated'] / row['unit']:9.4f}  error {row['error'] * 100:+6.2f} %")
        print(f"  BD central share {res['verification']['central_share']:.2f}")
    sys.exit(0 if res["status"] == "converged" else 1)


if __name__ == "__main__":  # the calibration's worker processes import this file: run only here
    main()
