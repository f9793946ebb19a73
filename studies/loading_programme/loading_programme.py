"""The loading programme (test.loading): does a fast elastic stage keep the peak, E and nu?

Runs the UCS and BD examples (examples/ucs.toml, examples/bd.toml, pictures and snapshots
off) with test.loading = "constant" and with "two_speed" (the platens at test.fast_factor x
the quasi-static speed through the elastic stage, slowing down over 5 P-wave transits so
that they are at the quasi-static speed from test.quasi_static_from x the estimated peak
strain on, or from the first cracking), and tabulates steps, wall time, strength (UCS
peak, BD bts), E_avg, E_tan50, nu, the quasi-static indicators and where the programme
slowed down, each against the constant-speed run.

    python3 studies/loading_programme/loading_programme.py [--device cpu] [--tests ucs,bd]
        [--programmes two_speed,two_speed:f=8,two_speed:q=0.7] [--mesh-ucs FILE --mesh-bd FILE]
        [--element-size H] [--max-steps N] [--report-only]

A programme "two_speed:f=8:q=0.7" sets test.fast_factor = 8, test.quasi_static_from = 0.7.
--mesh-*: pre-written specimen meshes (hosts without gmsh). Each finished run goes to
results/.partial-<device>.jsonl at once and a rerun continues from it. Writes
results/<device>-<date>-<commit>.json and .md.
"""
import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.dirname(HERE))
import benchtools  # noqa: E402

EXAMPLES = {"ucs": os.path.join(ROOT, "examples", "ucs.toml"), "bd": os.path.join(ROOT, "examples", "bd.toml")}


def run_one(test, programme, args):
    from warpfdem import lab

    over = ["output.pictures=false", "output.snapshots=0", "output.event_snapshots=0", "output.checkpoint_every=0",
            "output.progress=false", f'solver.device="{args.device}"']
    mesh = getattr(args, f"mesh_{test}")
    if mesh:
        over.append(f'mesh.file="{os.path.abspath(mesh)}"')
    if args.element_size:
        over.append(f"mesh.element_size={args.element_size}")
    if args.max_steps:
        over.append(f"solver.max_steps={args.max_steps}")
    cfg = lab.load_config(EXAMPLES[test], over + benchtools.loading_overrides(programme))
    with tempfile.TemporaryDirectory() as d:
        r = lab.run_lab(cfg, out_dir=d)
    return dict(test=test, programme=programme, status=r.status, steps=r.steps, wall_seconds=r.wall_seconds,
                triangles=r.triangles, strength=r.strength, peak_stress=r.peak_stress, peak_strain=r.peak_strain,
                E_avg=r.youngs_modulus, E_tan50=r.E_tan50, nu=r.poisson_ratio, elastic_fit_r2=r.elastic_fit_r2,
                quasi_static=r.quasi_static, loading=r.loading, device=r.device, history_rows=r.history_rows,
                post_peak_rows=r.post_peak_rows, energy_balance_error=r.energy_balance_error)


def _rel(a, b):
    try:
        return a / b - 1.0
    except (TypeError, ZeroDivisionError):
        return float("nan")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--tests", default="ucs,bd")
    ap.add_argument("--programmes", default="two_speed", help="comma list, each compared with 'constant'")
    ap.add_argument("--mesh-ucs", default=None)
    ap.add_argument("--mesh-bd", default=None)
    ap.add_argument("--element-size", type=float, default=0.0, help="[m] (0: the examples')")
    ap.add_argument("--max-steps", type=int, default=0, help="a step limit (a smoke test of the script)")
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args(argv)
    tests = args.tests.split(",")
    programmes = ["constant"] + [p for p in args.programmes.split(",") if p and p != "constant"]
    os.makedirs(args.out, exist_ok=True)
    tag = f"{args.device.replace(':', '')}{'-h' + format(args.element_size * 1e3, 'g') + 'mm' if args.element_size else ''}"
    partial = os.path.join(args.out, f".partial-{tag}.jsonl")
    done = {}
    if os.path.exists(partial) and not args.max_steps:
        for line in open(partial):
            r = json.loads(line)
            done[(r["test"], r["programme"])] = r
    for test in tests:
        for prog in programmes:
            if (test, prog) in done or args.report_only:
                continue
            r = run_one(test, prog, args)
            done[(test, prog)] = r
            print(f"{test} {prog}: {r['status'][:30]}, {r['steps']} steps, {r['wall_seconds']:.1f} s, "
                  f"strength {r['strength'] / 1e6:.3f} MPa", flush=True)
            if not args.max_steps:
                with open(partial, "a") as log:
                    log.write(json.dumps(r) + "\n")
    rows = [done[(t, p)] for t in tests for p in programmes if (t, p) in done]
    if not rows:
        print("nothing finished yet")
        return 1
    commit = os.environ.get("BENCH_GIT_COMMIT") or subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE).stdout.strip() or "unknown"
    date = datetime.date.today().isoformat()
    import warp as wp

    dev = wp.get_device(rows[0]["device"])
    device = benchtools.device_description(dev)[0]
    for r in rows:
        base = done.get((r["test"], "constant"))
        r["vs_constant"] = None if base is None else dict(
            steps=r["steps"] / base["steps"], strength=_rel(r["strength"], base["strength"]),
            E_avg=_rel(r["E_avg"], base["E_avg"]), E_tan50=_rel(r["E_tan50"], base["E_tan50"]),
            nu=_rel(r["nu"], base["nu"]), wall=r["wall_seconds"] / base["wall_seconds"])
    result = dict(date=date, commit=commit, device=device, element_size=args.element_size or None,
                  max_steps=args.max_steps or None, runs=rows)
    name = ("cpu" if dev.is_cpu else benchtools.slug(device)) + tag[len(args.device.replace(":", "")):]
    stem = os.path.join(args.out, f"{name}-{date}-{commit}"
                        + ("-partial" if args.max_steps else ""))
    with open(stem + ".json", "w") as f:
        json.dump(result, f, indent=1)
    pct = lambda x: "" if x is None or x != x else f"{100 * x:+.2f} %"  # noqa: E731
    lines = [f"# Loading programme against constant speed ({device}, {date}, {commit})", "",
             "Examples as shipped (pictures, snapshots off). Strength: UCS peak, BD bts. E_avg / E_tan50 / nu: ISRM "
             "(lab/measure.py), 3-D. Indicators (20-90 % of the peak): platen force mismatch, kinetic / platen work. "
             "Slowed: where the programme began to slow down (axial strain, and why).", "",
             "| test | programme | triangles | status | steps | x steps | wall [s] | strength [MPa] | change | "
             "E_avg [GPa] | change | E_tan50 change | nu | change | mismatch | KE/W | slowed at strain (why) |",
             "|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        c = r["vs_constant"] or {}
        q, ld = r["quasi_static"] or {}, r["loading"] or {}
        slowed = (f"{ld['switch_strain']:.3g} ({ld['switch_reason']})" if ld.get("switch_strain") is not None
                  else ("-" if ld.get("loading") == "constant" else "never"))
        lines.append(
            f"| {r['test']} | {r['programme']} | {r['triangles']} | {r['status'][:24]} | {r['steps']} | "
            f"{c.get('steps', float('nan')):.3f} | {r['wall_seconds']:.0f} | {r['strength'] / 1e6:.3f} | "
            f"{pct(c.get('strength'))} | {(r['E_avg'] or float('nan')) / 1e9:.3f} | {pct(c.get('E_avg'))} | "
            f"{pct(c.get('E_tan50'))} | {r['nu'] if r['nu'] is not None else float('nan'):.4f} | {pct(c.get('nu'))} | "
            f"{q.get('force_mismatch', float('nan')):.2%} | {q.get('kinetic_ratio', float('nan')):.2e} | {slowed} |")
    with open(stem + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
