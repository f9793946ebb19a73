#!/usr/bin/env python3
"""What one re-detection after breakage costs in a lab-scale model, in its parts (issue 20/21).

A lab run re-detects the contact when a joint breaks and its triangles join the active set:
post-peak nearly every chunk, and in a batch of K specimens whenever any of them breaks. This
builds the model a batch of K UCS specimens makes (warpfdem.lab.LabRun, the configs of
studies/batch_eval at --element-size), steps it a little, then repeats: break --breaks random
intact joints, and time with a device synchronize around each part

  active   BroadPhase.update_active (the active set from the joint states),
  detect   Contact._redetect (slip history sorted, couples detected, history carried over),
  row      one history row's host read (warpfdem.lab.measure.read_host, through the run's
           HostMirror where the tree has one).

Medians over --events repeats. Results: results/redetect/<device>-<date>.{json,md} (runs of
other K or trees merged in).

    python studies/batch_eval/batch_eval.py --write-meshes --element-size 0.001   # once (gmsh)
    python studies/bench_contact/redetect_breakage.py --device cpu --ks 1,8
"""
import argparse
import datetime
import importlib.util
import os
import sys
import time
import types

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
import benchtools  # noqa: E402


def _batch_eval():
    path = os.path.join(os.path.dirname(HERE), "batch_eval", "batch_eval.py")
    spec = importlib.util.spec_from_file_location("batch_eval", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def bench(k, args, be):
    import warp as wp
    from warpfdem import lab
    from warpfdem.lab import measure

    cfg = types.SimpleNamespace(**vars(args), profile=False, breakage_chunks=1, max_steps=0)
    run = lab.LabRun(be.configs(k, cfg))
    solver, st, model = run.solver, run.state, run.model
    dev = model.device
    contact, bp = solver.contact, solver.contact.bp
    solver.step(st, 200)
    contact.refresh(st)
    mirror = getattr(run, "_mirror", None)
    rng = np.random.default_rng(args.seed)
    joints = np.concatenate([s.joints for s in run.specimens])
    times = {"active": [], "detect": [], "row": []}

    def timed(name, fn):
        wp.synchronize_device(dev)
        t0 = time.perf_counter()
        fn()
        wp.synchronize_device(dev)
        times[name].append(time.perf_counter() - t0)

    for _ in range(args.events + 1):  # the first is a warm-up (kernel loading)
        js = st.joint_state.numpy()
        intact = joints[js[joints] == 0]
        js[rng.choice(intact, args.breaks, replace=False)] = 1
        st.joint_state.assign(js)
        timed("active", lambda: bp.update_active(st))
        timed("detect", lambda: contact._redetect(st))
        timed("row", lambda: measure.read_host(st, mirror) if mirror is not None else measure.read_host(st))
    med = {n: float(np.median(v[1:])) for n, v in times.items()}
    return dict(k=k, triangles=model.n_triangles, joints=model.n_joints, nodes=model.n_nodes,
                n_active=bp.n_active, couples=bp.n_couples, events=args.events, breaks_per_event=args.breaks,
                median_ms={n: 1e3 * v for n, v in med.items()})


def markdown(doc):
    L = [f"# re-detection after breakage, {doc['device']} ({doc['date']})", "",
         ("; ".join(f"{k}: {v}" for k, v in doc["details"].items()) if isinstance(doc["details"], dict)
          else str(doc["details"])) + f"; {doc['precision']}, UCS specimens at h = {doc['element_size'] * 1e3:g} mm "
         f"(studies/batch_eval's), {doc['runs'][0]['breaks_per_event']} random joints broken per event, "
         "medians of the events, a synchronize around each part.", "",
         "| commit | K | triangles | active | couples | update_active [ms] | _redetect [ms] | row read [ms] |",
         "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in doc["runs"]:
        m = r["median_ms"]
        L.append(f"| {r['commit']} | {r['k']} | {r['triangles']} | {r['n_active']} | {r['couples']} | "
                 f"{m['active']:.2f} | {m['detect']:.2f} | {m['row']:.2f} |")
    return "\n".join(L) + "\n"


def main():
    be = _batch_eval()
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    be.specimen_arguments(ap, ks="1,8", element_size=0.001)
    ap.add_argument("--events", type=int, default=10)
    ap.add_argument("--breaks", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--commit", default=None, help="the tree's commit for the table (default: git's HEAD here)")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "redetect"))
    args = ap.parse_args()
    from warpfdem.device import resolve_device

    dev = resolve_device(args.device)
    name, details = benchtools.device_description(dev)
    commit = args.commit or benchtools.git_commit()
    runs = []
    for k in (int(x) for x in args.ks.split(",")):
        r = dict(bench(k, args, be), commit=commit)
        runs.append(r)
        print(f"{commit} K={k}: {r['triangles']} triangles, " + ", ".join(
            f"{n} {v:.2f} ms" for n, v in r["median_ms"].items()), flush=True)
    doc = dict(study="redetect_breakage", device=name, device_kind="cpu" if dev.is_cpu else "cuda", details=details,
               date=datetime.date.today().isoformat(), precision=args.precision, element_size=args.element_size,
               runs=runs, command=" ".join(sys.argv))

    def merge(old, new):  # the same run: the same tree and K
        done = {(x["commit"], x["k"]) for x in new["runs"]}
        new["runs"] = [r for r in old["runs"] if (r["commit"], r["k"]) not in done] + new["runs"]

    path, _ = benchtools.write_results(doc, args.out, merge, lambda r: (r["k"], r["commit"]), markdown)
    print(f"wrote {path} and its .md")


if __name__ == "__main__":
    main()
