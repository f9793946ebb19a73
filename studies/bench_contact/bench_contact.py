#!/usr/bin/env python3
"""Contact benchmark: broad + narrow phase cost per active triangle, for three scene sizes.

Scene "shattered" (default): a breakable rectangle meshed by
`warpfdem.mesh.structured_rectangle` (alternating diagonals, element size 1 mm, split
triangles with a joint on every interior edge) with every joint set broken
(state.joint_state = Mode II), so every triangle is active. Each triangle is then moved
rigidly by a seeded random vector of length <= JITTER x h, so neighbouring pieces overlap
or open by about 1 % of their size: the pieces are in contact (the table reports the
fraction of nodes that receive a contact force). Scene "soup": separate triangles (each
its own 3 points, shrunk by 1e-3 about its centroid so no points coincide), same jitter,
no joints.

For each size it measures, with a device synchronize before and after each repeat (median
of the repeats):
  (a) detection: `BroadPhase.detect` (triangle bounds, hash-grid build, couple query and
      the one counter read) and `Contact._redetect` (the Solver's re-detection: sort the
      couples' slip history by key, detect, carry the history over);
  (b) the per-step contact launch `Contact.launch` (Verlet travel check, one thread per
      listed couple in `contact_forces`, or on CUDA for long lists `screen_couples` and the
      overlapping ones' force integrals in `touching_couples`; one
      thread per broken joint in `joint_contact`), many
      launches per repeat (on CUDA replayed from one captured graph of GRAPH_LAUNCHES
      launches, as the Solver's step graph does), with each of its kernels also timed alone.
Results are reported per active triangle: constant time per triangle = linear growth.

Results go to --out as <device>-<date>.json and .md (runs of other precisions or scenes
already in the same files are kept).

    python studies/bench_contact/bench_contact.py                     # auto device, float64
    python studies/bench_contact/bench_contact.py --device cpu --sizes 1e3,4e3
    python studies/bench_contact/bench_contact.py --device cuda --precision float32,float64
"""

import argparse
import json
import math
import os
import sys
import time
import traceback

import numpy as np
import warp as wp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import benchtools  # noqa: E402
from benchtools import contact_hooks, device_description, kernel_breakdown, kernel_name, per_launch, sync, time_once  # noqa: E402,E501

wp.config.log_level = wp.LOG_WARNING
wp.config.quiet = True

import warpfdem as wf  # noqa: E402
from warpfdem import mesh as meshmod  # noqa: E402
from warpfdem.contact import Contact  # noqa: E402
from warpfdem.device import resolve_device  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_OUT = os.path.join(HERE, "results")
DEFAULT_SIZES = {"cuda": (1e4, 1e5, 1e6), "cpu": (1e3, 4e3, 1.6e4)}
DEFAULT_TARGET = {"cuda": 0.2, "cpu": 0.5}  # seconds per repeat of the launch timing
DEFAULT_REPEATS = {"cuda": 7, "cpu": 5}
H = 1e-3  # element size [m]
JITTER = 0.01  # rigid jitter of each piece, fraction of h
GRAPH_LAUNCHES = 10
CHECK_LIMIT = 2500  # brute-force couple check up to this many active triangles (--check)


# ------------------------------------------------------------------------------- scene


#: the time step [s] the contact forces are integrated with (Contact takes it per launch)
DT = 1e-8


def build(n_target, device, precision, scene, seed=0):
    nx = max(2, int(round(math.sqrt(n_target / 2.0))))
    ny = nx
    m = meshmod.structured_rectangle(nx * H, ny * H, nx, ny, pattern="alternating")
    if scene == "soup":
        P = m.points[m.triangles]
        P = P.mean(1, keepdims=True) + (1.0 - 1e-3) * (P - P.mean(1, keepdims=True))
        m = wf.TriMesh(P.reshape(-1, 2), np.arange(3 * len(P)).reshape(-1, 3))
    b = wf.ModelBuilder()
    b.add_body(m, b.add_material(wf.Material()), breakable=True)
    t0 = time.perf_counter()
    model = b.finalize(device, precision)
    t_build = time.perf_counter() - t0
    state = model.state()
    if model.n_joints:
        state.joint_state.assign(np.full(model.n_joints, 2, np.int32))  # every joint broken (Mode II)
    rng = np.random.default_rng([seed, model.n_triangles])
    r = JITTER * H * np.sqrt(rng.random(model.n_triangles))
    a = rng.random(model.n_triangles) * 2 * np.pi
    d = np.repeat(np.stack([r * np.cos(a), r * np.sin(a)], 1), 3, axis=0)  # split nodes 3t, 3t+1, 3t+2
    state.set_displacement(d)
    info = dict(nx=nx, ny=ny, n_triangles=model.n_triangles, n_nodes=model.n_nodes, n_joints=model.n_joints,
                build_seconds=round(t_build, 2))
    return model, state, info


# ------------------------------------------------------------------------------ timing






def timed(fn, device, repeats):
    samples = [time_once(fn, device) for _ in range(repeats)]
    return float(np.median(samples)), samples


#: the kernels of Contact.launch (matched by name within their keys; every key of the contact
#: factory contains "contact_forces", so that name comes last)
CONTACT_KERNELS = ("node_travel", "joint_contact", "screen_couples", "touching_couples", "contact_forces")


def bench_size(n_target, device, precision, scene, args):
    cuda = device.is_cuda
    model, state, info = build(n_target, device, precision, scene)
    contact = Contact(model)
    t0 = time.perf_counter()
    contact.refresh(state)  # active set + first detection (grows the couple list), compiles kernels
    contact.launch(state, DT)
    sync(device)
    warm = time.perf_counter() - t0
    bp = contact.bp
    n_act = bp.n_active
    n_couples = bp.n_couples
    f = state.f_contact.numpy()
    in_contact = float(np.mean(np.any(f != 0, axis=1)))
    broken = int((state.joint_state.numpy()[: model.n_joints] != 0).sum()) if model.n_joints else 0
    print(f"[{precision}, {scene}] {model.n_triangles} triangles ({n_act} active), {model.n_joints} joints, "
          f"{n_couples} couples, {100 * in_contact:.0f} % of nodes in contact (warm-up {warm:.1f} s)", flush=True)
    check = None
    if args.check and n_act <= CHECK_LIMIT:
        check = bool(np.array_equal(bp.couples(), bp.reference_couples(state)))
        print(f"  couples == brute force: {check}", flush=True)

    reps = args.repeats
    t_detect, s_detect = timed(lambda: bp.detect(state), device, reps)
    cap0 = bp.capacity
    t_redetect, s_redetect = timed(lambda: contact._redetect(state), device, reps)
    assert bp.capacity == cap0 and bp.n_couples == n_couples, "the scene must not change while timing"

    state.f_contact.zero_()
    t_launch, n_launch, s_launch = per_launch(lambda: contact.launch(state, DT), device, GRAPH_LAUNCHES,
                                              args.target_seconds, reps)
    before, prologue = contact_hooks(contact, state, DT)
    breakdown = kernel_breakdown(lambda: contact.launch(state, DT), device, GRAPH_LAUNCHES, args.target_seconds / 2, reps,
                                 (contact.slip, contact.joint_slip), before, prologue)
    for b in breakdown:
        b["kernel"] = kernel_name(b["kernel"], CONTACT_KERNELS)
    state.f_contact.zero_()
    finite = bool(np.isfinite(contact.slip.numpy()).all())

    per = lambda t: 1e9 * t / max(n_act, 1)  # noqa: E731  ns per active triangle
    return dict(
        precision=precision, scene=scene, n_target=int(n_target), **info, n_active=n_act, broken_joints=broken,
        couples=n_couples, couples_per_active=n_couples / max(n_act, 1), capacity=bp.capacity,
        nodes_in_contact=in_contact, buffer=bp.buffer, cell=bp.cell, warmup_seconds=round(warm, 2),
        brute_force_match=check,
        detect=dict(seconds=t_detect, ns_per_active=per(t_detect), samples_ms=[round(1e3 * s, 4) for s in s_detect]),
        redetect=dict(seconds=t_redetect, ns_per_active=per(t_redetect),
                      samples_ms=[round(1e3 * s, 4) for s in s_redetect]),
        launch=dict(seconds=t_launch, ns_per_active=per(t_launch), launches_per_repeat=n_launch,
                    graph=cuda, samples_us=[round(1e6 * s, 3) for s in s_launch]),
        breakdown=breakdown, finite=finite)


# ------------------------------------------------------------------------------ output








def markdown(doc):
    lines = [f"# bench_contact: broad + narrow phase per active triangle, {doc['device']}", "",
             f"- device: {doc['device']} ({doc['device_kind']}; {json.dumps(doc['device_info'])})",
             f"- Warp {doc['warp_version']}, warpfdem {doc['warpfdem_version']} (commit {doc['git_commit']}), "
             f"Python {doc['python']}, date {doc['date']}",
             "- scene `shattered`: breakable structured rectangle (alternating diagonals, h = 1 mm) with every "
             f"joint broken, each piece moved rigidly by <= {JITTER:g} h (seeded), so pieces overlap or open "
             "by ~1 % of h; `soup`: separate triangles, same jitter",
             "- detect = `BroadPhase.detect` (bounds, hash-grid build, query, counter read); redetect = "
             "`Contact._redetect` (history sort + detect + history restore); launch = `Contact.launch` "
             "(travel check; the couples in one pass, `contact_forces`, or on CUDA for long lists "
             "`screen_couples` over the list + `touching_couples` over the overlapping ones; "
             "`joint_contact` over the joints)"
             + (f", replayed from a CUDA graph of {GRAPH_LAUNCHES} launches" if doc["device_kind"] == "cuda" else ""),
             "- medians of the repeats with a device synchronize around each; ns/tri = time / active triangles "
             "(constant = linear growth); kernel columns: each of launch's kernels alone", "",
             "| precision | scene | active tri | joints | couples | couples/tri | in contact | detect [ms] | "
             "ns/tri | redetect [ms] | ns/tri | launch [us] | ns/tri | node_travel [us] | contact_forces [us] | "
             "screen_couples [us] | touching_couples [us] | joint_contact [us] |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in doc["runs"]:
        bd = {b["kernel"]: b for b in r["breakdown"]}

        def k(name):
            return f"{bd[name]['us_per_launch']:.3g}" if name in bd else "-"

        lines.append(
            f"| {r['precision']} | {r['scene']} | {r['n_active']} | {r['n_joints']} | {r['couples']} | "
            f"{r['couples_per_active']:.2f} | {100 * r['nodes_in_contact']:.0f}% | "
            f"{1e3 * r['detect']['seconds']:.3g} | {r['detect']['ns_per_active']:.3g} | "
            f"{1e3 * r['redetect']['seconds']:.3g} | {r['redetect']['ns_per_active']:.3g} | "
            f"{1e6 * r['launch']['seconds']:.4g} | {r['launch']['ns_per_active']:.3g} | "
            f"{k('node_travel')} | {k('contact_forces')} | {k('screen_couples')} | {k('touching_couples')} | "
            f"{k('joint_contact')} |")
    checks = [r for r in doc["runs"] if r.get("brute_force_match") is not None]
    if checks:
        lines += ["", "Couple lists checked against the O(N^2) brute force: " + ", ".join(
            f"{r['scene']} {r['precision']} {r['n_active']} tri: {'match' if r['brute_force_match'] else 'MISMATCH'}"
            for r in checks)]
    if doc.get("errors"):
        lines += ["", "Errors:", ""] + [f"- {e['precision']} {e['scene']}, {e['size']}: `{e['error']}`"
                                        for e in doc["errors"]]
    lines += ["", f"Command: `{doc['command']}` ({doc['wall_seconds']} s)"]
    return "\n".join(lines) + "\n"


def _merge(old, doc):
    new = {(r["precision"], r["scene"]) for r in doc["runs"]}
    doc["runs"] = [r for r in old.get("runs", []) if (r["precision"], r["scene"]) not in new] + doc["runs"]
    doc["command"] = "; ".join(c for c in (old.get("command"), doc["command"]) if c)
    doc["wall_seconds"] = round(old.get("wall_seconds", 0) + doc["wall_seconds"], 1)


def write_results(doc, out_dir):
    return benchtools.write_results(doc, out_dir, _merge, lambda r: (r["scene"], r["precision"], r["n_active"]),
                                    markdown)


# -------------------------------------------------------------------------------- main


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="auto", help="cpu | cuda | cuda:N | auto (CUDA if present)")
    p.add_argument("--precision", default="float64", help="float32, float64 or a comma list")
    p.add_argument("--scene", default="shattered", help="shattered, soup or a comma list")
    p.add_argument("--sizes", default=None, help="comma list of triangle counts (default: 3 per device)")
    p.add_argument("--target-seconds", type=float, default=None, help="time of one launch-timing repeat")
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--no-check", dest="check", action="store_false",
                   help=f"skip the brute-force couple check (done up to {CHECK_LIMIT} active triangles)")
    p.add_argument("--out", default=DEFAULT_OUT)
    args = p.parse_args(argv)

    device = resolve_device(None if args.device == "auto" else ("cuda:0" if args.device == "cuda" else args.device))
    kind = "cuda" if device.is_cuda else "cpu"
    wp.config.enable_graph_capture_module_load_by_default = False  # per_launch loads modules before capture
    sizes = [int(float(s)) for s in args.sizes.split(",")] if args.sizes else list(map(int, DEFAULT_SIZES[kind]))
    args.target_seconds = args.target_seconds or DEFAULT_TARGET[kind]
    args.repeats = args.repeats or DEFAULT_REPEATS[kind]
    precisions = [s.strip() for s in args.precision.split(",") if s.strip()]
    scenes = [s.strip() for s in args.scene.split(",") if s.strip()]
    name, _ = device_description(device)
    print(f"bench_contact on {name} ({device}), Warp {wp.config.version}, sizes {sizes}, {precisions}, {scenes}",
          flush=True)
    t_all = time.perf_counter()
    runs, errors = [], []
    for scene in scenes:
        for prec in precisions:
            for n in sizes:
                try:
                    runs.append(bench_size(n, device, prec, scene, args))
                except Exception as exc:  # report and go on with the other sizes
                    traceback.print_exc()
                    errors.append(dict(precision=prec, scene=scene, size=n, error=f"{type(exc).__name__}: {exc}"))
    doc = dict(benchtools.provenance(device, argv), wall_seconds=round(time.perf_counter() - t_all, 1),
               runs=runs, errors=errors)
    path, md = write_results(doc, args.out)
    print()
    print(md)
    print(f"wrote {path} (and .md); {doc['wall_seconds']} s")


if __name__ == "__main__":
    main()
