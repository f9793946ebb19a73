"""Batched candidate evaluation (issue 6): K UCS candidates side by side in one model
(warpfdem.lab.run_batch) against the same K candidates run one after the other
(warpfdem.lab.run_lab), for K = 1, 2, 4, 8.

Candidates differ in cohesion (0.8 ... 1.2 x 20 MPa). Both sides take history rows at one
fixed interval, the smallest of the candidates' coarse intervals (about
output.history_points rows to the estimated peak; what the batch used by default before
warpfdem.lab made the interval adaptive), and the single runs get the batch's time step,
so both sides do the same work per candidate; the table gives the wall time of each side,
the speed-up and the largest relative peak difference.

    python studies/batch_eval/batch_eval.py --write-meshes          # here (needs gmsh)
    python studies/batch_eval/batch_eval.py --device cuda           # GPU host (meshes from files)
    python studies/batch_eval/batch_eval.py --device cpu --ks 1,2 --element-size 0.004   # small CPU run
    python studies/batch_eval/batch_eval.py --write-meshes --element-size 0.001     # issue 20 item 4, here
    python studies/batch_eval/batch_eval.py --device cuda --ks 1,4,16 --element-size 0.001 --no-singles

--no-singles: the batches only (wall time per specimen, K = 16 without 16 single runs
beside it); --max-steps: a step limit (a smoke test of the script on the CPU).

Meshes are read from .gpu_meshes/batch/ (git-ignored; --write-meshes writes them with
meshio), so the GPU host needs no gmsh. Results: results/<device>-<date>.json and .md.
"""
import argparse
import datetime
import os
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.dirname(HERE))
MESH_DIR = os.path.join(ROOT, ".gpu_meshes", "batch")

MAT = dict(density=2200.0, youngs_modulus=23e9, poisson_ratio=0.21, tensile_strength=6e6, cohesion=20e6,
           internal_friction_deg=32.0, mode1_energy=12.5, mode2_energy=62.5, fracture_penalty=230e9,
           contact_penalty=230e9, damping=0.1)


def mesh_path(width, height, h):
    return os.path.join(MESH_DIR, f"ucs_{width * 1e3:g}x{height * 1e3:g}_h{h * 1e3:g}.vtu")


def write_meshes(width, height, sizes):
    from warpfdem import mesh

    os.makedirs(MESH_DIR, exist_ok=True)
    for h in sizes:
        m = mesh.rectangle(width, height, h, seed=1)
        mesh.to_meshio(m).write(mesh_path(width, height, h))
        print(f"wrote {mesh_path(width, height, h)} ({len(m.triangles)} triangles)")


def configs(k, args, time_step=0.0):
    from warpfdem import lab

    out = []
    for i in range(k):
        f = 0.8 + 0.4 * i / max(k - 1, 1)
        out.append(lab.validate_config(dict(
            test=dict(kind="ucs", width=args.width, height=args.height, platen_velocity=args.velocity,
                      platen_friction_deg=5.0),
            mesh=dict(element_size=args.element_size, file=mesh_path(args.width, args.height, args.element_size)),
            material=dict(MAT, cohesion=20e6 * f),
            solver=dict(device=args.device, precision=args.precision, time_step=time_step, profile=args.profile,
                        contact_breakage_chunks=args.breakage_chunks,
                        **({"max_steps": args.max_steps} if args.max_steps else {})),
            output=dict(pictures=False, progress=False, snapshots=0, history_points=100, checkpoint_every=0))))
    return out


def fixed_interval(cfgs):
    """The history interval [steps] both sides use: the smallest of the candidates' coarse intervals
    in the batch's model (an adaptive interval would differ between the batch, which advances by the
    smallest its running specimens ask for, and each single run, so their peaks would not compare)."""
    from warpfdem import lab

    probe = lab.LabRun(cfgs)  # builds the model and its solver only (not timed)
    return probe.coarse_interval


def specimen_arguments(ap, ks="1,2,4,8", element_size=0.0025):
    """The options of the batched UCS specimens (configs() reads them; studies/bench_contact's
    redetect_breakage.py builds the same batches)."""
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--precision", default="float32")
    ap.add_argument("--ks", default=ks)
    ap.add_argument("--width", type=float, default=0.05)
    ap.add_argument("--height", type=float, default=0.1)
    ap.add_argument("--element-size", type=float, default=element_size)
    ap.add_argument("--velocity", type=float, default=0.1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    specimen_arguments(ap)
    ap.add_argument("--write-meshes", action="store_true")
    ap.add_argument("--no-singles", action="store_true", help="time the batches only (no K single runs)")
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    ap.add_argument("--max-steps", type=int, default=0, help="solver.max_steps (0: the default)")
    ap.add_argument("--breakage-chunks", type=int, default=1,
                    help="solver.contact_breakage_chunks (1: every breakage re-detects at the next chunk)")
    ap.add_argument("--profile", action="store_true",
                    help="solver.profile: wait for the device after each phase, so phase_seconds splits the step")
    args = ap.parse_args()
    if args.write_meshes:
        write_meshes(args.width, args.height, [args.element_size])
        return
    import benchtools
    import warp as wp
    from warpfdem import lab
    from warpfdem.device import resolve_device

    dev = resolve_device(args.device)
    name, details = benchtools.device_description(dev)
    runs = []
    tmp = tempfile.mkdtemp(prefix="batch_eval_")
    for k in [int(x) for x in args.ks.split(",")]:
        interval = fixed_interval(configs(k, args))
        t = time.perf_counter()
        res = lab.run_batch(configs(k, args), interval=interval)
        wp.synchronize_device(dev)
        t_batch = time.perf_counter() - t
        dt = res[0].time_step
        t_single = diff = steps_singles = None
        if not args.no_singles:
            t = time.perf_counter()
            singles = [lab.run_lab(c, out_dir=os.path.join(tmp, f"k{k}_{i}"), interval=interval)
                       for i, c in enumerate(configs(k, args, time_step=dt))]
            wp.synchronize_device(dev)
            t_single = time.perf_counter() - t
            diff = max(abs(r.peak_stress / s.peak_stress - 1) for r, s in zip(res, singles))
            steps_singles = sum(s.steps for s in singles)
        runs.append(dict(k=k, batch_wall_s=t_batch, batch_wall_s_per_specimen=t_batch / k, singles_wall_s=t_single,
                         speedup=None if t_single is None else t_single / t_batch,
                         max_peak_rel_diff=diff, steps_batch=max(r.steps for r in res),
                         steps_singles=steps_singles, time_step=dt, interval=interval,
                         triangles_per_specimen=res[0].triangles,
                         peaks_mpa=[r.peak_stress / 1e6 for r in res], status=[r.status for r in res],
                         # where the batch's wall time went: host phases (device time too with --profile),
                         # chunks, graph replays and contact re-detections (the same for every specimen)
                         phase_seconds=res[0].phase_seconds, loop_counters=res[0].loop_counters))
        print(f"K={k}: batch {t_batch:.1f} s ({t_batch / k:.2f} s per specimen)"
              + ("" if t_single is None else f", {k} single runs {t_single:.1f} s, speed-up {t_single / t_batch:.2f}, "
                 f"max peak difference {diff:.2e}"), flush=True)
    doc = dict(study="batch_eval", device=name, device_kind="cpu" if dev.is_cpu else "cuda", details=details,
               date=datetime.date.today().isoformat(), commit=benchtools.git_commit(), precision=args.precision,
               contact_breakage_chunks=args.breakage_chunks,
               specimen=dict(width=args.width, height=args.height, element_size=args.element_size,
                             platen_velocity=args.velocity), runs=runs,
               command=" ".join(sys.argv))

    def merge(old, new):
        done = {r["k"] for r in new["runs"]}
        new["runs"] += [r for r in old["runs"] if r["k"] not in done and old.get("specimen") == new["specimen"]]

    def markdown(d):
        L = [f"# batch_eval on {d['device']} ({d['precision']}, {d['date']}, commit {d['commit']})", "",
             f"UCS {d['specimen']['width'] * 1e3:g} x {d['specimen']['height'] * 1e3:g} mm, h = "
             f"{d['specimen']['element_size'] * 1e3:g} mm, platens {d['specimen']['platen_velocity']:g} m/s; "
             f"`{d['command']}`", "",
             "| K | triangles each | batch [s] | per specimen [s] | K single runs [s] | speed-up | max peak difference | "
             "steps (batch / singles) | status |",
             "|---|---|---|---|---|---|---|---|---|"]
        f = lambda x, spec: "-" if x is None else format(x, spec)  # noqa: E731
        for r in d["runs"]:
            L.append(f"| {r['k']} | {r.get('triangles_per_specimen', '')} | {r['batch_wall_s']:.1f} | "
                     f"{r['batch_wall_s'] / r['k']:.2f} | {f(r['singles_wall_s'], '.1f')} | {f(r['speedup'], '.2f')} | "
                     f"{f(r['max_peak_rel_diff'], '.1e')} | {r['steps_batch']} / {f(r['steps_singles'], '')} | "
                     f"{r['status'][0][:24] if r.get('status') else ''} |")
        return "\n".join(L) + "\n"

    path, md = benchtools.write_results(doc, args.out, merge, lambda r: r["k"], markdown)
    print(md)
    print("wrote", path)


if __name__ == "__main__":
    main()
