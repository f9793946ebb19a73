#!/usr/bin/env python3
"""End-to-end timing: the lab-scale UCS (50 mm x 100 mm, element size 0.5 mm) to the post-peak.

Each --loading programme (default: constant and two_speed, test.loading) is one full run;
all of them go into one results file, each row beside the first (steps, peak, E, nu).

The scene is examples/ucs.toml with mesh.element_size = 0.5 mm (about 47 000 triangles,
71 000 joints): `warpfdem.lab.run_lab` exactly as `warpfdem run` runs it, with
history, snapshots and the energy balance, pictures off. Reported: the wall time of the
whole run (model build, kernel compilation, the run to the post-peak drop, output), the
steps, the step rate, the peak, E, nu, broken joints.

On a slow device (the CPU) the same scene runs for --max-steps steps only: its step
rate then gives the time the whole run would take there (steps of the complete run,
taken from a finished run's JSON given with --full-run, or estimated by scaling the
coarse example's steps with 1/h).

    python3 studies/lab_ucs/lab_ucs.py --device cuda [--mesh FILE]
    python3 studies/lab_ucs/lab_ucs.py --device cpu --max-steps 3000 --full-run results/<gpu>.json

--mesh: a mesh file of the specimen (any format meshio reads), for hosts without gmsh:
write it once with `python3 studies/lab_ucs/lab_ucs.py --write-mesh FILE`.
"""
import argparse
import json
import os
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.dirname(HERE))
import benchtools  # noqa: E402

from warpfdem import lab  # noqa: E402
from warpfdem import mesh as meshmod  # noqa: E402
from warpfdem.lab.run import make_solver  # noqa: E402

CONFIG = os.path.join(ROOT, "examples", "ucs.toml")
ELEMENT_SIZE = 0.0005  # [m]


def overrides(args):
    over = [f"mesh.element_size={args.element_size}", f'solver.precision="{args.precision}"',
            "output.pictures=false", "output.checkpoint_every=0"]  # progress lines: ~20 per run
    if args.device:
        over.append(f'solver.device="{args.device}"')
    if args.mesh:
        over.append(f'mesh.file="{os.path.abspath(args.mesh)}"')
    if args.max_steps:
        over.append(f"solver.max_steps={args.max_steps}")
    if args.profile:
        over.append("solver.profile=true")
    if args.deterministic:  # reruns bit-identical: a programme's effect on the peak apart from the atomics' scatter
        over.append("solver.deterministic=true")
    return over


def _rel(a, b):
    try:
        return a / b - 1.0
    except (TypeError, ZeroDivisionError):
        return float("nan")


# every kernel key of the contact factory contains "contact_forces": that name comes last
KERNELS = ("joint_forces", "apply_loads", "node_travel", "joint_contact", "screen_couples", "touching_couples",
           "corner_forces", "split_step", "shared_node_step", "advance_clock", "contact_forces")


def step_breakdown(cfg, dev, steps):
    """Time of one step and of each of its kernels alone, on a fresh copy of the scene after `steps` steps."""
    spec = lab.build_specimen(cfg)
    solver = make_solver(cfg.solver, spec.model)
    state = spec.model.state()
    solver.step(state, steps)
    unit = solver.graph_steps if solver.use_graphs else 1
    n = 20 * unit
    step_s = benchtools.time_once(lambda: solver.step(state, n), dev) / n
    kernels = benchtools.step_breakdown(solver, state, dev, unit, 0.05, 3)
    return dict(steps=steps, step_us=1e6 * step_s, launches=len(kernels), kernels=kernels,
                kernels_us=sum(k["us_per_launch"] for k in kernels))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default=None, help="cpu | cuda | cuda:N (default: the config's auto)")
    ap.add_argument("--precision", default="float32")
    ap.add_argument("--element-size", type=float, default=ELEMENT_SIZE, help="[m]")
    ap.add_argument("--mesh", default=None, help="specimen mesh file (instead of gmsh)")
    ap.add_argument("--max-steps", type=int, default=0, help="stop after this many steps (rate only)")
    ap.add_argument("--deterministic", action="store_true", help="solver.deterministic = true (fixed-order sums)")
    ap.add_argument("--profile", action="store_true",
                    help="wait for the device after each phase, so phase_seconds attributes device time")
    ap.add_argument("--breakdown-steps", type=int, default=20000,
                    help="after the run, step a fresh copy of the scene this far (platens engaged) and time "
                         "each kernel of its step alone (0: skip)")
    ap.add_argument("--full-run", default=None, help="JSON of a complete run: its steps scale the rate")
    ap.add_argument("--loading", default="constant,two_speed",
                    help="comma list of speed programmes, each a full run, side by side in one results file: "
                         "constant | two_speed[:f=F][:q=Q] (test.fast_factor, test.quasi_static_from)")
    ap.add_argument("--write-mesh", default=None, help="write the specimen mesh to this file and exit")
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    args = ap.parse_args(argv)

    if args.write_mesh:
        base = lab.load_config(CONFIG)
        m = meshmod.rectangle(base.test.width, base.test.height, args.element_size, seed=base.mesh.seed)
        meshmod.to_meshio(m).write(args.write_mesh)
        print(f"wrote {args.write_mesh}: {len(m.triangles)} triangles")
        return

    import warp as wp

    runs = []
    for prog in args.loading.split(","):
        t0 = time.perf_counter()
        cfg = lab.load_config(CONFIG, overrides(args) + benchtools.loading_overrides(prog))
        with tempfile.TemporaryDirectory() as d:
            s = lab.run_lab(cfg, out_dir=d)
            run_h5_mb = os.path.getsize(os.path.join(d, "run.h5")) / 2 ** 20
        wall = time.perf_counter() - t0
        dev = wp.get_device(s.device)
        runs.append(dict(benchtools.provenance(dev, argv), loading=prog, loading_programme=s.loading,
                         precision=s.precision, element_size=args.element_size,
                         mesh=os.path.basename(args.mesh) if args.mesh else "gmsh", triangles=s.triangles,
                         joints=s.joints, time_step=s.time_step, steps=s.steps, status=s.status,
                         wall_seconds=wall, run_seconds=s.wall_seconds, steps_per_second=s.steps / s.wall_seconds,
                         peak_stress=s.peak_stress, youngs_modulus=s.youngs_modulus, E_tan50=s.E_tan50,
                         poisson_ratio=s.poisson_ratio, quasi_static=s.quasi_static, broken_joints=s.broken_joints,
                         energy_balance_error=s.energy_balance_error, run_h5_MiB=round(run_h5_mb, 1),
                         phase_seconds=s.phase_seconds, loop_counters=s.loop_counters))
        r = runs[-1]
        print(f"{prog}: {r['status'][:40]}, {r['steps']} steps, {wall:.1f} s, peak {(r['peak_stress'] or 0) / 1e6:.2f} "
              "MPa", flush=True)
        stem = report(args, argv, runs, dev)  # each finished run is on disk before the next starts
    extra = {}
    if args.breakdown_steps:  # after the runs: a failure here must not lose them
        try:
            extra["breakdown"] = step_breakdown(lab.load_config(CONFIG, overrides(args)), dev, args.breakdown_steps)
        except Exception as exc:  # noqa: BLE001 (reported in the results instead)
            extra["breakdown_error"] = f"{type(exc).__name__}: {exc}"
            print(f"breakdown failed: {extra['breakdown_error']}", flush=True)
        stem = report(args, argv, runs, dev, extra)
    with open(stem + ".md") as f:
        print(f.read())


def report(args, argv, runs, dev, extra=None):
    """Write the results (JSON + md) of the runs so far: after every run, so a call cut short keeps them."""
    # the JSON's top level is the first programme's run (what --full-run and earlier readers read); all in "runs"
    row = dict(runs[0], runs=runs, **(extra or {}))
    base = runs[0]
    for r in runs:
        r["vs_first"] = dict(steps=r["steps"] / base["steps"], wall=r["wall_seconds"] / base["wall_seconds"],
                             peak=_rel(r["peak_stress"], base["peak_stress"]),
                             E=_rel(r["youngs_modulus"], base["youngs_modulus"]),
                             nu=_rel(r["poisson_ratio"], base["poisson_ratio"]))
    name = row["device"]
    if args.max_steps:
        if args.full_run:
            with open(args.full_run) as f:
                full_steps = json.load(f)["steps"]
            basis = f"steps of the complete run in {os.path.basename(args.full_run)}"
        else:
            full_steps = 84_000 * 0.0025 / args.element_size  # the coarse example's steps, scaled by 1/h
            basis = "84 000 steps of examples/ucs.toml (h 2.5 mm) scaled by 1/h"
        row.update(full_run_steps=full_steps, full_run_seconds_estimate=full_steps / row["steps_per_second"],
                   estimate_basis=basis)
    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, f"{benchtools.slug(name) if dev.is_cuda else 'cpu'}-{row['date']}-{row['git_commit']}"
                        + ("-partial" if args.max_steps else "") + ("-profiled" if args.profile else ""))
    with open(stem + ".json", "w") as f:
        json.dump(row, f, indent=1)
    pct = lambda x: "" if x != x else f"{100 * x:+.2f} %"  # noqa: E731
    lines = [f"# Lab-scale UCS, {name}, {row['date']} (commit {row['git_commit']})", "",
             "Loading: test.loading (constant: the example's platen speed throughout; two_speed: fast_factor x it "
             "through the elastic stage, the example's speed from quasi_static_from x the estimated peak strain). "
             "Changes against the first row.", "",
             "| device | precision | h [mm] | loading | triangles | joints | steps | x steps | status | wall [s] | "
             "steps/s | peak [MPa] | change | E [GPa] | change | nu | change | KE/W | broken | balance error |",
             "|---|---|---:|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in runs:
        c = r["vs_first"]
        lines.append(
            f"| {name} | {r['precision']} | {1e3 * args.element_size:g} | {r['loading']} | {r['triangles']} | "
            f"{r['joints']} | {r['steps']} | {c['steps']:.3f} | {r['status'][:40]} | {r['wall_seconds']:.1f} | "
            f"{r['steps_per_second']:.4g} | {(r['peak_stress'] or 0) / 1e6:.2f} | {pct(c['peak'])} | "
            f"{(r['youngs_modulus'] or 0) / 1e9:.2f} | {pct(c['E'])} | {r['poisson_ratio'] or 0:.3f} | {pct(c['nu'])} | "
            f"{(r['quasi_static'] or {}).get('kinetic_ratio', float('nan')):.2e} | {r['broken_joints']['total']} | "
            f"{r['energy_balance_error']:.2e} |")
    for r in runs:  # "contact/..." are the parts of "contact" (a chunk's flags, active set, re-detection)
        ph = r["phase_seconds"] or {}
        lines += ["", f"Host wall time per phase of the run loop [s] ({r['loading']})"
                  + (" (device waited for after each phase)" if ph.get("profiled") else
                     " (not profiled: device time lands in the phase that next reads from the device)") + ": "
                  + ", ".join(f"{k} {v:.2f}" for k, v in ph.items() if k != "profiled")
                  + "; " + ", ".join(f"{k} {v}" for k, v in (r["loop_counters"] or {}).items())]
    if row.get("breakdown"):
        b = row["breakdown"]
        lines += ["", f"Kernels of one step after {b['steps']} steps of a fresh copy (each alone, "
                      f"{'CUDA graph' if dev.is_cuda else 'launches'}): the step takes {b['step_us']:.1f} us "
                      f"({b['launches']} launches); the kernels alone sum to {b['kernels_us']:.1f} us", "",
                  "| kernel | threads | us per launch | share |", "|---|---:|---:|---:|"]
        lines += [f"| {benchtools.kernel_name(k['kernel'], KERNELS)} | "
                  f"{k['dim']} | {k['us_per_launch']:.2f} | {100 * k['share']:.0f} % |" for k in b["kernels"]]
    if args.max_steps:
        lines += ["", f"Partial run ({args.max_steps} steps): the whole run would take about "
                      f"{row['full_run_seconds_estimate']:.0f} s here ({row['estimate_basis']})."]
    lines += ["", f"Command: `{row['command']}`"]
    with open(stem + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    return stem


if __name__ == "__main__":
    main()
