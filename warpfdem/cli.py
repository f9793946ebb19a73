"""Command line: `warpfdem run CONFIG.toml`, `warpfdem run --resume DIR` and `warpfdem render run.h5`.

Every error warpfdem raises on purpose (bad config, bad mesh, unstable step) ends the
process with exit code 2 and one line on stderr naming the problem.
"""
from __future__ import annotations

import argparse
import json
import sys

from .errors import ConfigError, WarpFDEMError


def _run(args):
    from .lab import LabRun, files, load_config
    from .lab.result import json_safe

    overrides = list(args.set or [])
    if args.device:
        overrides.append(f'solver.device="{args.device}"')
    if args.resume:
        if args.out:
            raise ConfigError("--resume DIR continues the run in DIR: leave out --out")
        done = files.finished_status(args.resume)
        if done:
            print(f"warpfdem: {args.resume} is already complete ({done}): nothing to resume", file=sys.stderr)
            return 0
        # the run directory's saved config, unless one is given (it must match the saved one)
        data = None if args.config else files.saved_config(args.resume)
        cfg = load_config(args.config, overrides, data=data)
        result = LabRun([cfg], out_dirs=[args.resume], resume=True).run()[0]
    else:
        if not args.config:
            raise ConfigError("give a CONFIG file to run (or --resume DIR to continue a run)")
        cfg = load_config(args.config, overrides)
        result = LabRun([cfg], out_dirs=[args.out or cfg.output.dir]).run()[0]
    shown = {k: v for k, v in result.to_json().items() if k != "config"}
    print(json.dumps(json_safe(shown), indent=2))
    return 0 if result.complete else 1


def _render(args):
    from . import render
    from .io import read_run

    run = read_run(args.run)
    out = args.out or args.run.rsplit(".", 1)[0] + f"_{args.field}.png"
    if args.animation:
        render.animation(run, args.animation, field=args.field)
        print(args.animation)
    render.fracture_png(run, out, frame=args.frame, field=args.field)
    print(out)
    return 0


def _calibrate(args):
    from . import calibrate

    res = calibrate.calibrate(args.targets, args.out, device=args.device,
                              log=lambda msg: print(msg, file=sys.stderr, flush=True))
    print(f"{res['status']}: {res['simulations']} simulations, {res['wall_seconds']:.0f} s; "
          f"report {args.out}/report.md, config {args.out}/calibrated.toml")
    if res["message"]:
        print(res["message"], file=sys.stderr)
    return 0 if res["status"] == "converged" else 1


def main(argv=None):
    parser = argparse.ArgumentParser(prog="warpfdem", description="2-D FDEM simulation of fracturing rock on Warp")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run a laboratory test (UCS, BD, biaxial) from a TOML config")
    run.add_argument("config", nargs="?", help="TOML configuration ([test], [mesh], [material], [solver], [output])")
    run.add_argument("--resume", metavar="DIR", default=None,
                     help="continue the killed run in DIR from its last checkpoint (its saved config unless CONFIG)")
    run.add_argument("--out", default=None, help="run directory (default: output.dir)")
    run.add_argument("--device", default=None, help="cpu | cuda (default: solver.device, auto = CUDA if present)")
    run.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override a config value")
    run.set_defaults(func=_run)

    ren = sub.add_parser("render", help="pictures and an animation of a finished run")
    ren.add_argument("run", help="run.h5 of a finished (or killed) run")
    ren.add_argument("--field", default="von_mises", help="von_mises | stress_xx | stress_yy | stress_xy | damage")
    ren.add_argument("--frame", type=int, default=-1, help="snapshot index (default: the last)")
    ren.add_argument("--out", default=None, help="PNG path")
    ren.add_argument("--animation", default=None, help="also write a GIF of every snapshot here")
    ren.set_defaults(func=_render)

    cal = sub.add_parser("calibrate", help="calibrate the material against laboratory targets (report.md, calibrated.toml)")
    cal.add_argument("targets", help="TOML targets file ([targets], [specimens], [tolerances], [start], [bounds], ...)")
    cal.add_argument("--out", required=True, help="output directory")
    cal.add_argument("--device", default=None, help="cpu | cuda (default: solver.device of the targets file)")
    cal.set_defaults(func=_calibrate)

    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except WarpFDEMError as err:
        print(f"warpfdem: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"warpfdem: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
