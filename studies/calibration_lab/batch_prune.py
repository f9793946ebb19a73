"""What leaving a batch's stopped specimens out of the contact saves: one phi_i round's batches, A/B.

A batch steps until its longest run ends, and its stopped specimens (fixed where they stand, Control.fix)
kept their couples: post-peak a crushed specimen holds most of a batch's couples, which every step's
contact and every re-detection of the specimens still running went over. Since `LabRun(prune_stopped=True)`
(the default) their triangles leave the active set at its next update (BroadPhase.leave_out). This study
runs the same batches of the friction round with and without, and checks the runs agree: the same steps
and peaks per run (tests/test_lab_batch.py checks the rows; here, whole lab-scale batches).

    # the 2.5 mm round on the CPU, from a finished calibration's first phi_i candidate (as batch_grouping.py):
    python3 studies/calibration_lab/batch_prune.py mortar_cpu --start studies/calibration_lab/results/cpu-2026-12-25-6a09d65-mortar_cpu \\
        --device cpu --batches 0
    # the 1 mm round on a GPU, the earlier searches replayed from a calibration's cache (DIR/<key>.json):
    python3 studies/calibration_lab/batch_prune.py mortar --cache .gpu_run/calib/mortar/cache --batches 0

-> results/<device>-<date>-<commit>-<material>-prune.{json,md}. The pruned batch runs first, so a fresh
machine's kernel compilation lands on it (against the claim).
"""
import argparse
import datetime
import json
import os
import shutil
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.dirname(HERE)]  # batch_grouping, benchtools

import benchtools  # noqa: E402


class _Captured(Exception):
    pass


def phi_round_jobs(c, replay: bool):
    """The jobs of the phi_i search's first round (UCS and biaxials of each candidate), not run: from
    _phi_search at the calibrator's (phi_0, c_0), or (replay) from the whole procedure, its earlier
    rounds read from the calibrator's cache."""
    real, got = c.simulate, []

    def capture(step, jobs, **kw):
        if step == "compressive" and any(j[0] == "biaxial" for j in jobs):
            got.extend(jobs)
            raise _Captured
        if replay:
            return real(step, jobs, **kw)
        raise RuntimeError(f"round {step!r} before the phi_i round: give --cache")

    c.simulate = capture
    try:
        c.run() if replay else c._phi_search()
    except _Captured:
        pass
    c.simulate = real
    return got


def main():
    from warpfdem import calibrate as cal
    from warpfdem import lab

    ap = argparse.ArgumentParser()
    ap.add_argument("material", choices=("mortar_cpu", "granite_cpu", "mortar", "granite"))
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--start", help="a finished calibration of the same file (calibration.json)")
    src.add_argument("--cache", help="a calibration cache (<key>.json files) holding the rounds before phi_i")
    ap.add_argument("--device", default=None)
    ap.add_argument("--batches", default="0", help="comma list of the round's batch indices, or 'all'")
    ap.add_argument("--out", default=None, help="scratch folder (default: a temporary one)")
    args = ap.parse_args()
    out = args.out or tempfile.mkdtemp(prefix="batch_prune_")
    if args.start:
        from batch_grouping import round_calibrator

        c = round_calibrator(args.material, args.start, out, args.device, 8, 8, batch=True)
    else:
        tg = cal.load_targets(os.path.join(HERE, f"{args.material}.toml"))
        if args.device:
            tg["solver"]["device"] = args.device
        shutil.copytree(args.cache, os.path.join(out, cal.CACHE_DIR), dirs_exist_ok=True)
        c = cal.Calibrator(tg, out)
    jobs = phi_round_jobs(c, replay=bool(args.cache))
    items = [dict(kind=j[0], conf=j[2], phi=j[1]["internal_friction_deg"],
                  data=c.config_data(j[0], j[1], j[2], h=j[3] if len(j) > 3 else None, seed=c.seed,
                                     test_keys=j[4] if len(j) > 4 else None)) for j in jobs]
    groups = cal.batch_groups(items, c.tg["calibration"]["batch_size"])
    pick = range(len(groups)) if args.batches == "all" else [int(b) for b in args.batches.split(",")]
    rows = []
    for b in pick:
        for prune in (True, False):
            dirs = [os.path.join(out, f"b{b}_{'prune' if prune else 'keep'}_{i}") for i in range(len(groups[b]))]
            t = time.perf_counter()
            res = lab.run_batch([it["data"] for it in groups[b]], out_dirs=dirs, respace=lab.BATCH_RESPACE,
                                prune_stopped=prune)
            wall = time.perf_counter() - t
            r0 = res[0]
            rows.append(dict(batch=b, prune=prune, wall_s=wall, batch_steps=max(r.steps for r in res),
                             triangles=sum(r.triangles for r in res), detections=r0.loop_counters.get("detections"),
                             phase_seconds=r0.phase_seconds, device=r0.device,
                             runs=[dict(kind=it["kind"], conf=it["conf"], phi=it["phi"], steps=r.steps,
                                        status=r.status, peak_MPa=r.peak_stress / 1e6)
                                   for it, r in zip(groups[b], res)]))
            print(f"batch {b} prune={prune}: {wall:.1f} s, {rows[-1]['batch_steps']} steps, "
                  f"{rows[-1]['detections']} detections", flush=True)
    import warp as wp

    prov = benchtools.provenance(wp.get_device(rows[0]["device"]))
    commit, dev = prov["git_commit"], prov["device"]
    name = "cpu" if prov["device_kind"] == "cpu" else benchtools.slug(dev)
    stem = f"{name}-{datetime.date.today()}-{commit}-{args.material}-prune"
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    json.dump(dict(prov, material=args.material, batches=rows),
              open(os.path.join(HERE, "results", stem + ".json"), "w"), indent=1)
    lines = [f"# Stopped specimens out of the contact: {args.material}, phi_i round ({dev}, {commit})", "",
             "| batch | prune | wall [s] | batch steps | triangles | detections | contact [s] | steps [s] |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ps = r["phase_seconds"]
        lines.append(f"| {r['batch']} | {r['prune']} | {r['wall_s']:.1f} | {r['batch_steps']} | {r['triangles']} | "
                     f"{r['detections']} | {ps.get('contact', float('nan')):.1f} | {ps.get('steps', float('nan')):.1f} |")
    lines += ["", "| batch | run | phi_i [deg] | steps (pruned / kept) | peak [MPa] (pruned / kept) | status |",
              "|---|---|---|---|---|---|"]
    for a, k in zip(rows[0::2], rows[1::2]):
        for x, y in zip(a["runs"], k["runs"]):
            run = x["kind"] + (f" {x['conf'] / 1e6:g} MPa" if x["kind"] == "biaxial" else "")
            lines.append(f"| {a['batch']} | {run} | {x['phi']:.2f} | {x['steps']} / {y['steps']} | "
                         f"{x['peak_MPa']:.4f} / {y['peak_MPa']:.4f} | {x['status']} / {y['status']} |")
    open(os.path.join(HERE, "results", stem + ".md"), "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":  # the calibration's worker processes import this file: run only here
    sys.exit(main())
