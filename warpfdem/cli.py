"""Command line: `warpfdem run CONFIG.toml`, `warpfdem run --resume DIR`, `warpfdem render run.h5` and
`warpfdem calibrate TARGETS.toml`.

Every error warpfdem raises on purpose (bad config, bad mesh, unstable step, a file it
cannot write) ends the process with exit code 2 and one line on stderr naming it. Exit
codes of `run`: 0 the test is complete (past its post-peak drop); 1 the run ended without
a complete test (its strain limit before a post-peak drop, the step limit, a blow-up: the
summary's status says which); 2 an error; 130 interrupted (Ctrl-C; `--resume DIR`
continues it).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from .config import closest
from .errors import ConfigError, WarpFDEMError

EXIT_INTERRUPTED = 130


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
        out = args.run_dir = args.out or cfg.output.dir
        files.claim_run_dir(out, overwrite=args.overwrite)
        result = LabRun([cfg], out_dirs=[out]).run()[0]
    shown = {k: v for k, v in result.to_json().items() if k != "config"}
    print(json.dumps(json_safe(shown), indent=2))
    return 0 if result.complete else 1


def _render(args):
    from . import render
    from .io import read_run

    try:
        field = render.field_name(args.field)
    except ValueError:
        raise ConfigError(f"--field {args.field!r}: {_choices_hint(args.field, render.FIELD_CHOICES)}") from None
    if args.animation and os.path.splitext(args.animation)[1].lower() != ".gif":
        raise ConfigError(f"--animation {args.animation!r}: the animation is a GIF (name it *.gif)")
    run = read_run(args.run)
    if not run.n_snapshots:
        raise ConfigError(f"{args.run} has no snapshots to draw (output.snapshots = 0, or killed before the first)")
    try:
        i = run.frame_index(args.frame)
    except IndexError as exc:
        raise ConfigError(f"--frame {args.frame}: {exc}") from None
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(args.run)),
                                   "fracture.png" if field == "von_mises" and i == run.n_snapshots - 1
                                   else f"fracture_{field}_{i:04d}.png")
    if os.path.isdir(out):
        out = os.path.join(out, f"fracture_{field}_{i:04d}.png")
    if not out.lower().endswith(".png"):
        raise ConfigError(f"--out {out!r}: a PNG path (*.png) or a directory")
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
        scale = "auto" if args.scale == "auto" else float(args.scale)
    except ValueError:
        raise ConfigError(f"--size {args.size!r} / --scale {args.scale!r}: WxH in pixels, and a number or auto") from None
    backend = None if args.backend == "auto" else args.backend
    written = [render.fracture_png(run, out, frame=i, field=field, deform_scale=scale, size=(w, h), backend=backend)]
    if args.animation:
        written.append(render.animation(run, args.animation, field=field, deform_scale=scale, backend=backend))
    for path in written:
        print(path)
    return 0


def _calibrate(args):
    from . import calibrate

    if args.measure is not None and not args.dry_run:
        raise ConfigError(calibrate.MEASURE_WITHOUT_DRY_RUN)  # before the progress display starts
    if args.dry_run:
        print(calibrate.format_plan(calibrate.calibrate(args.targets, args.out, device=args.device, dry_run=True,
                                                        measure=args.measure)))
        return 0
    if not args.out:
        raise ConfigError("give --out DIR (a rerun into the same DIR resumes from its cache)")
    tg = calibrate.load_targets(args.targets)
    progress = calibrate.Progress(calibrate.plan(tg, args.device)["simulations_one_pass"])
    try:
        res = calibrate.calibrate(args.targets, args.out, device=args.device, log=progress.log, progress=progress)
    finally:
        progress.close()
    print(f"{res['status']}: {res['simulations']} simulations ({res['simulations_run']} ran, "
          f"{res['simulations_cached']} cached), {res['wall_seconds']:.0f} s; "
          f"report {args.out}/report.md, config {args.out}/calibrated.toml")
    if res["message"]:
        print(res["message"], file=sys.stderr)
    return 0 if res["status"] == "converged" else 1


def _sweep(args):
    from .sweep import run_sweep

    res = run_sweep(args.sweep, args.out, scheduler=args.scheduler, workers=args.workers, dry_run=args.dry_run)
    if args.dry_run:
        if "job_script" in res:
            print(f"# the job script dask-jobqueue submits for each of jobqueue.jobs (dry run: nothing submitted; "
                  f"the scheduler address is a placeholder)\n{res['job_script']}")
        return 0
    stats = f"; statistics {', '.join(os.path.relpath(p) for p in res['statistics'])}" if res["statistics"] else ""
    print(f"sweep {res['name']}: {res['runs']} runs ({res['skipped']} already done, {res['ran']} ran): "
          f"{res['ok']} with a result ({res['complete']} complete), {res['failed']} failed; "
          f"{res['wall_seconds']:.0f} s; table {os.path.relpath(res['table'])}{stats}")
    return 0 if res["failed"] == 0 else 1


def _choices_hint(value, choices) -> str:
    close = closest(value, choices)
    hint = f"did you mean {close!r}? " if close else ""
    return f"{hint}(choose from {', '.join(choices)})"


class _Parser(argparse.ArgumentParser):
    """argparse with a did-you-mean for misspelt subcommands and choices, and exit code 2 on one line."""

    def error(self, message):
        import re

        m = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
        if m:
            choices = [c.strip().strip("'") for c in m.group(2).split(",")]
            message = f"invalid choice {m.group(1)!r}: {_choices_hint(m.group(1), choices)}"
        self.exit(2, f"warpfdem: error: {self.prog}: {message}\n")


def parser() -> argparse.ArgumentParser:
    from . import __version__
    from .render import FIELD_CHOICES

    p = _Parser(prog="warpfdem", description="2-D FDEM simulation of fracturing rock on Warp")
    p.add_argument("--version", action="version", version=f"warpfdem {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="run a laboratory test (UCS, BD, biaxial) from a TOML config")
    run.add_argument("config", nargs="?", help="TOML configuration ([test], [mesh], [material], [solver], [output])")
    run.add_argument("--resume", metavar="DIR", default=None,
                     help="continue the killed run in DIR from its last checkpoint (its saved config unless CONFIG)")
    run.add_argument("--out", default=None, help="run directory (default: output.dir)")
    run.add_argument("--overwrite", action="store_true", help="replace a run already in the run directory")
    run.add_argument("--device", default=None, help="cpu | cuda[:N] (default: solver.device; auto = CUDA if present)")
    run.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override a config value")
    run.set_defaults(func=_run)

    ren = sub.add_parser("render", help="a picture (and an animation) of a finished or killed run")
    ren.add_argument("run", help="run.h5 of a finished (or killed) run")
    ren.add_argument("--field", default="von_mises", help=f"one of {', '.join(FIELD_CHOICES)} (default von_mises)")
    ren.add_argument("--frame", type=int, default=-1, help="snapshot index, negative from the end (default -1)")
    ren.add_argument("--out", default=None, help="PNG path or directory (default: beside run.h5)")
    ren.add_argument("--animation", default=None, metavar="GIF", help="also write a GIF of every snapshot here")
    ren.add_argument("--scale", default="auto", help="deformation magnification (default auto)")
    ren.add_argument("--size", default="1200x900", help="picture size WxH in pixels")
    ren.add_argument("--backend", choices=["auto", "pyvista", "matplotlib"], default="auto")
    ren.set_defaults(func=_render)

    cal = sub.add_parser("calibrate", help="calibrate the material against laboratory targets (report.md, calibrated.toml)")
    cal.add_argument("targets", help="TOML targets file ([targets], [specimens], [tolerances], [start], [bounds], ...)")
    cal.add_argument("--out", default=None, help="output directory (required unless --dry-run); a rerun into it "
                     "reuses its finished simulations (DIR/cache)")
    cal.add_argument("--device", default=None, help="cpu | cuda (default: solver.device of the targets file)")
    cal.add_argument("--dry-run", action="store_true",
                     help="validate, list the planned simulations with an estimated time on the device; run nothing")
    cal.add_argument("--measure", type=int, nargs="?", const=200, default=None, metavar="STEPS",
                     help="with --dry-run: time STEPS steps (default 200) of each planned mesh on the device and "
                          "estimate from them instead of the committed rates")
    cal.set_defaults(func=_calibrate)

    swp = sub.add_parser("sweep", help="a parameter sweep / mesh-seed repeats of a lab test on Dask (results table, statistics)")
    swp.add_argument("sweep", help="TOML sweep file ([sweep] base, seeds; [grid]; [sample]; [cluster]; [jobqueue])")
    swp.add_argument("--out", required=True, help="sweep directory (results.parquet/.csv, runs/, stats); a rerun skips done runs")
    swp.add_argument("--scheduler", default=None, metavar="local|ADDRESS|slurm|pbs|lsf",
                     help="where the tasks run (default: cluster.scheduler, local = a LocalCluster for this command)")
    swp.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per GPU, else per core)")
    swp.add_argument("--dry-run", action="store_true", help="validate and list the runs (a batch system: print the job script); run nothing")
    swp.set_defaults(func=_sweep)
    return p


def main(argv=None):
    args = parser().parse_args(argv)
    from .lab.interrupt import guard

    try:
        with guard():
            return args.func(args)
    except (WarpFDEMError, OSError) as err:  # RunFileError is an OSError: a file that cannot be written
        for line in str(err).splitlines() or [type(err).__name__]:
            print(f"warpfdem: error: {line}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        where = getattr(args, "resume", None) or getattr(args, "run_dir", None)
        more = f"; `warpfdem run --resume {where}` continues it from its last checkpoint" if where and \
            args.command == "run" else ""
        print(f"warpfdem: interrupted{more}", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
