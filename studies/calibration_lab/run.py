"""Calibrations at laboratory resolution (issue 21, item 4): the mortar and a stiff granite, h = 1 mm.

    python studies/calibration_lab/run.py mortar [--device cuda] [--out DIR]     # or granite
    python studies/calibration_lab/run.py mortar --fill-mesh-cache DIR          # a GPU host without gmsh

Each is `warpfdem calibrate <name>.toml --out DIR`: the simulation cache (DIR/cache) lets a killed or
time-limited calibration go on where it stopped when run again with the same DIR.
--fill-mesh-cache meshes every specimen the calibration will run (UCS, BD, biaxial at h and at the
convergence sizes) into DIR (WARPFDEM_MESH_CACHE) and exits.
"""
import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def fill_mesh_cache(path, folder):
    os.environ["WARPFDEM_MESH_CACHE"] = folder
    from warpfdem import calibrate
    from warpfdem.lab import validate_config
    from warpfdem.lab.specimen import Specimen

    tg = calibrate.load_targets(path)
    c = calibrate.Calibrator(tg, "", dry_run=True)
    for h in [c.h] + c.finer_sizes():
        for kind, conf in [("ucs", 0.0), ("bd", 0.0)] + [("biaxial", b["confining_pressure"])
                                                        for b in tg["targets"]["biaxial"][:1]]:
            t0 = time.perf_counter()
            n = len(Specimen.from_config(validate_config(c.config_data(kind, c.material(), conf, h=h))).mesh.triangles)
            print(f"{kind} h={h * 1e3:.3g} mm: {n} triangles, {time.perf_counter() - t0:.1f} s", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("material", choices=("mortar", "granite", "mortar_cpu", "granite_cpu"))
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", default=None, help="calibration folder (default runs/calibration_lab/<material>)")
    ap.add_argument("--fill-mesh-cache", default=None, metavar="DIR")
    args = ap.parse_args()
    path = os.path.join(HERE, f"{args.material}.toml")
    if args.fill_mesh_cache:
        fill_mesh_cache(path, args.fill_mesh_cache)
        return 0
    from warpfdem import calibrate

    out = args.out or os.path.join(os.path.dirname(os.path.dirname(HERE)), "runs", "calibration_lab", args.material)
    res = calibrate.calibrate(path, out, device=args.device, log=lambda m: print(m, file=sys.stderr, flush=True))
    print(f"{res['status']}: {res['simulations']} simulations + {res['linear_solves']} linear solves, "
          f"{res['wall_seconds']:.0f} s. {res['message']}")
    return 0 if res["status"] == "converged" else 1


if __name__ == "__main__":  # the calibration's worker processes import this file: run only here
    sys.exit(main())
