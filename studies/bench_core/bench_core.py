#!/usr/bin/env python3
"""Core-engine benchmark: triangle-steps per second of the elastic + joint step.

Scene: an intact, breakable (split-topology, a cohesive joint on every interior edge)
1 m x 1 m rectangle meshed by `warpfdem.mesh.structured_rectangle`, bottom edge fixed,
top edge pulled upward at a small prescribed velocity, started from a uniform
pre-strain eps0 = 0.25 f_t / E in y (so every CST and every joint carries non-zero,
sub-critical stress from the first step; no joint should break during the run).

For each mesh size and precision it measures
  * the full step (`Solver.step`: joint_forces + split_step + advance_clock per step,
    CUDA-graph captured on CUDA), timed over N steps with a device synchronize before
    and after (median of several repeats);
  * a CST-only reference kernel written here: per triangle, read X, u, v of its own 3
    nodes, compute the CST force (`make_cst(S).element_forces`), integrate, write u, v
    back. It does the least memory traffic an explicit CST step can do, so
    ratio = full step time / reference time says how far the step is from that floor;
  * the per-kernel breakdown: every kernel the solver launches per step (recorded from
    one `Solver._launch_step` call, so it follows solver.py), timed alone over many
    launches (one CUDA graph of many launches on CUDA).

Results go to --out as <device>-<date>.json and .md (runs of other precisions already
in the same files are kept, so two invocations with --precision float32 / float64
give one table).

    python studies/bench_core/bench_core.py                      # auto device, float32
    python studies/bench_core/bench_core.py --device cuda --precision float32,float64
    python studies/bench_core/bench_core.py --sizes 1e4,1e5 --repeats 3
"""

import argparse
import functools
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
from benchtools import device_description, kernel_name, measure, per_launch, step_breakdown, sync, time_once  # noqa: E402

wp.config.log_level = wp.LOG_WARNING  # no banner, no per-module load lines

import warpfdem as wf
from warpfdem import mesh as meshmod
from warpfdem.device import resolve_device, scalar_type
from warpfdem.kernels.cst import make_cst
from warpfdem.kernels.step import SPLIT_BLOCK

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_OUT = os.path.join(HERE, "results")
DEFAULT_SIZES = {"cuda": (1e4, 1e5, 1e6), "cpu": (2e3, 2e4, 2e5)}
# per-repeat target time [s] and number of repeats (median reported)
DEFAULT_TARGET = {"cuda": 0.2, "cpu": 0.5}
DEFAULT_REPEATS = {"cuda": 5, "cpu": 5}
#: the total number of steps one size may run; the top velocity is chosen so that even
#: this many steps add less than STRETCH_FRACTION * f_t / E of strain
STEP_CAP = 200_000
STRETCH_FRACTION = 0.15
PRESTRAIN_FRACTION = 0.25
MAX_TOP_VELOCITY = 0.05  # [m/s]
WIDTH = HEIGHT = 1.0  # [m]


# ----------------------------------------------------------------------------- kernels


# every kernel key of the contact factory contains "contact_forces": that name comes last
CONTACT_KERNELS = ("node_travel", "joint_contact", "screen_couples", "touching_couples", "contact_forces")
STEP_KERNELS = ("joint_forces", "split_step", "advance_clock") + CONTACT_KERNELS
SCENES = ("intact", "fractured")
SHAPES = ("square", "disc")


@functools.lru_cache(maxsize=None)
def reference_kernel(scalar):
    """CST-only step over split triangles: the memory-bandwidth reference."""
    S = scalar
    V = wp.types.vector(2, S)
    cst = make_cst(S)

    @wp.kernel(enable_backward=False, module="unique")
    def cst_reference(X: wp.array(dtype=V), u: wp.array(dtype=V), v: wp.array(dtype=V),
                      lam: S, mu: S, rho: S, dt: S):
        t = wp.tid()
        n0 = 3 * t
        n1 = n0 + 1
        n2 = n0 + 2
        X0 = X[n0]
        u0 = u[n0]
        u1 = u[n1]
        u2 = u[n2]
        v0 = v[n0]
        v1 = v[n1]
        v2 = v[n2]
        fe0, fe1, fe2, fv0, fv1, fv2, A0, h = cst.element_forces(
            X[n1] - X0, X[n2] - X0, u1 - u0, u2 - u0, v1 - v0, v2 - v0, lam, mu, S(0.0))
        k = dt * S(3.0) / (rho * A0)
        vn0 = v0 + fe0 * k
        vn1 = v1 + fe1 * k
        vn2 = v2 + fe2 * k
        v[n0] = vn0
        v[n1] = vn1
        v[n2] = vn2
        u[n0] = u0 + vn0 * dt
        u[n1] = u1 + vn1 * dt
        u[n2] = u2 + vn2 * dt

    return cst_reference


def reference_inputs(model, solver, state, scalar):
    """The reference kernel's inputs for the bench scene: copies of X, u, v (it advances them)
    and the default material's lambda, mu, density, with the solver's dt."""
    S = scalar
    mat = wf.Material()
    lam, mu = mat.lame("strain")
    return [wp.clone(model.X), wp.clone(state.u), wp.clone(state.v), S(lam), S(mu), S(mat.density), S(solver.dt)]


# ------------------------------------------------------------------------------- scene


def build(n_target, device, precision, track_work, scene="intact", shape="square"):
    """The benchmark scene: "intact" (stretched, every joint intact) or "fractured".

    "fractured": the same mesh with every joint broken (Mode II) and contact on, so every
    triangle is a free fragment in the broad phase and every broken joint's faces are
    in compression (the block is pre-compressed and the top pushed down): the most
    contact work a scene of this size can ask for.
    shape: "square" (1 m x 1 m, the UCS-like specimen: structured_rectangle) or "disc"
    (1 m diameter Brazilian disc: warpfdem.mesh.ring_disc), loaded on caps of 2 % of D.
    """
    if shape == "disc":
        n_rings = max(2, int(round(math.sqrt(n_target / 6.0))))
        m = meshmod.ring_disc(WIDTH, n_rings, center=(0.5 * WIDTH, 0.5 * HEIGHT))
        mesh_kind, nx, ny = f"warpfdem.mesh.ring_disc({n_rings} rings)", n_rings, n_rings
        tol = 0.02 * HEIGHT
    else:
        nx = max(2, int(round(math.sqrt(n_target / 2.0))))
        ny = nx
        m = meshmod.structured_rectangle(WIDTH, HEIGHT, nx, ny)
        mesh_kind = "warpfdem.mesh.structured_rectangle(alternating)"
        tol = 1e-6 * HEIGHT
    mat = wf.Material()  # granite-like defaults: E 30 GPa, f_t 5 MPa, no damping
    b = wf.ModelBuilder(plane="strain")
    b.add_body(m, b.add_material(mat), breakable=True)
    b.fix(lambda X: X[:, 1] < tol)
    sign = 1.0 if scene == "intact" else -1.0  # fractured: compressed, the pieces stay pressed together
    b.prescribe_velocity(lambda X: X[:, 1] > HEIGHT - tol, (0.0, sign))  # scaled below
    t0 = time.perf_counter()
    model = b.finalize(device, precision)
    t_build = time.perf_counter() - t0
    solver = wf.Solver(model, track_work=track_work, contact=(scene == "fractured"))
    # top velocity: small enough that STEP_CAP steps stay well below the tensile strength
    eps_t = mat.tensile_strength / mat.youngs_modulus
    v_top = min(MAX_TOP_VELOCITY, STRETCH_FRACTION * eps_t * HEIGHT / (solver.dt * STEP_CAP))
    vel = solver.control.node_bc_vel  # the prescribed velocities were unit vectors: scale them in place
    vel.assign(vel.numpy() * v_top)
    state = model.state()
    if scene == "fractured":
        state.joint_state.assign(np.full(model.n_joints, 2, np.int32))  # every joint broken (Mode II)
    X = model.layout.X
    eps0 = sign * PRESTRAIN_FRACTION * eps_t
    state.set_displacement(np.stack([np.zeros(len(X)), eps0 * X[:, 1]], 1))
    state.set_velocity(np.stack([np.zeros(len(X)), sign * v_top * X[:, 1] / HEIGHT], 1))
    # the benchmark does not check the energy balance: skip the initial-energy kernels
    state.initial_energy = 0.0
    info = dict(scene=scene, shape=shape, nx=nx, ny=ny, mesh=mesh_kind, n_triangles=model.n_triangles, n_nodes=model.n_nodes,
                n_joints=model.n_joints, dt=solver.dt, v_top=v_top, prestrain=eps0,
                build_seconds=round(t_build, 3))
    return model, solver, state, info


# ----------------------------------------------------------------------------- timing






def bench_size(n_target, device, precision, args, scene="intact", shape="square"):
    t_start = time.perf_counter()
    S = scalar_type(precision)
    model, solver, state, info = build(n_target, device, precision, args.track_work, scene, shape)
    if getattr(args, "graphs", "auto") != "auto":
        solver.use_graphs = args.graphs == "on"
    nt = model.n_triangles
    cuda = device.is_cuda
    unit = solver.graph_steps if solver.use_graphs else 1
    target, repeats = args.target_seconds, args.repeats
    print(f"[{precision}, {scene}, {shape}] {nt} triangles, {model.n_joints} joints, dt = {solver.dt:.3g} s "
          f"(model built in {info['build_seconds']:.1f} s)", flush=True)

    # warm-up: compile, capture the graph, a few steps
    t0 = time.perf_counter()
    if solver.use_graphs:
        # one step outside capture loads the step's modules, so the capture need not
        # force-load every module (main() turns that off: fewer compiles on a fresh GPU)
        solver.use_graphs = False
        solver.step(state, 1)
        solver.use_graphs = True
        sync(device)
    solver.step(state, unit)
    sync(device)
    solver.step(state, unit)
    sync(device)
    warm = time.perf_counter() - t0
    steps_done = 2 * unit + (1 if solver.use_graphs else 0)

    # full step
    max_units = max(1, (STEP_CAP // 2 - steps_done) // (unit * (repeats + 1)))
    if args.steps:
        k_fixed = max(1, args.steps // unit)
        samples = [time_once(lambda: solver.step(state, k_fixed * unit), device) / (k_fixed * unit)
                   for _ in range(repeats)]
        t_step, n_steps = float(np.median(samples)), k_fixed * unit
    else:
        t_step, n_steps, samples = measure(lambda k: solver.step(state, k * unit), unit, device,
                                           target, repeats, max_units)
    steps_done += n_steps * repeats
    blowup = None
    try:
        solver.check(state)  # raises BlowUpError on a non-finite or runaway node
    except wf.BlowUpError as exc:
        blowup = str(exc)
        print("  BLOW-UP:", blowup, flush=True)
    js = state.joint_state.numpy()[: model.n_joints]
    broken = int((js != 0).sum())
    full = dict(seconds_per_step=t_step, min_seconds_per_step=float(min(samples)),
                spread=float((max(samples) - min(samples)) / t_step), steps_per_repeat=n_steps, repeats=repeats,
                samples_us=[round(s * 1e6, 3) for s in samples],
                tri_steps_per_s=nt / t_step, ns_per_tri_step=1e9 * t_step / nt)

    breakdown = step_breakdown(solver, state, device, unit, target / 2, repeats)

    # CST-only reference on a copy of the current (non-zero) state
    ref = reference_kernel(S)
    n_split = model.n_split
    ref_inputs = reference_inputs(model, solver, state, S)
    u_r, v_r = ref_inputs[1], ref_inputs[2]

    def ref_launch():
        wp.launch(ref, dim=n_split, inputs=ref_inputs, device=device)

    t_ref, n_ref, ref_samples = per_launch(ref_launch, device, unit, target, repeats)
    ref_finite = bool(np.isfinite(u_r.numpy()).all() and np.isfinite(v_r.numpy()).all())
    reference = dict(seconds_per_step=t_ref, steps_per_repeat=n_ref,
                     samples_us=[round(s * 1e6, 3) for s in ref_samples],
                     tri_steps_per_s=n_split / t_ref, ns_per_tri_step=1e9 * t_ref / n_split,
                     finite=ref_finite)

    # modelled minimum bytes per step (each array element touched once)
    sb = 4 if precision == "float32" else 8
    nj = model.n_joints
    ref_bytes = n_split * 30 * sb  # X read, u and v read + write, 3 nodes
    # split_step: X, u rw, v rw, tri_edge_joint, material + flags per triangle, work rw
    # (float64 vec4) per block of SPLIT_BLOCK triangles on CUDA, per triangle on the CPU; the
    # joint forces (2 per joint) read once. f_ext is touched only on loaded
    # triangles (none here, since 628d0af); prescribed-velocity data and reactions only on the
    # few BC triangles.
    split_bytes = n_split * (3 * (2 + 4 + 4) * sb + 3 * 4 + 8 + (64 / (SPLIT_BLOCK if cuda else 1) if args.track_work else 0)) \
        + nj * 2 * 2 * sb
    # joint_forces: state, the 2 edge ends (i0, i2), prop; reference edge, u of 4 nodes, damage
    # read (written only where it grows), 2 forces written
    joint_bytes = nj * ((2 + 8 + 3 + 4) * sb + 16)
    model_bytes = dict(reference=ref_bytes, split_step=split_bytes, joint_forces=joint_bytes)
    for b in breakdown:
        nbytes = model_bytes.get(kernel_name(b["kernel"], STEP_KERNELS))
        if nbytes:
            b["modelled_bytes"] = nbytes
            b["modelled_GB_per_s"] = nbytes / (b["us_per_launch"] * 1e-6) / 1e9
    reference["modelled_bytes"] = ref_bytes
    reference["modelled_GB_per_s"] = ref_bytes / t_ref / 1e9

    result = dict(precision=precision, **info, wall_seconds=round(time.perf_counter() - t_start, 1), warmup_seconds=round(warm, 2), track_work=args.track_work,
                  graph_steps=unit if solver.use_graphs else 0, full_step=full, reference=reference,
                  ratio=t_step / t_ref, breakdown=breakdown, broken_joints=broken,
                  total_steps=steps_done, blowup=blowup)
    if solver.contact is not None:
        bp = solver.contact.bp
        result["contact"] = dict(active_triangles=bp.n_active, couples=bp.n_couples, capacity=bp.capacity,
                                 buffer=bp.buffer, detections=getattr(bp, "detections", None))
    return result




# ----------------------------------------------------------------------------- output








def fmt_rate(x):
    return f"{x:.3g}"


def markdown(doc):
    lines = [f"# bench_core: elastic + joint step, {doc['device']}", "",
             f"- device: {doc['device']} ({doc['device_kind']}; {json.dumps(doc['device_info'])})",
             f"- Warp {doc['warp_version']}, warpfdem {doc['warpfdem_version']} (commit {doc['git_commit']}), "
             f"Python {doc['python']}, date {doc['date']}",
             "- scene: intact breakable 1 m x 1 m structured rectangle (split triangles, a joint on every "
             "interior edge), bottom fixed, top pulled at v_top, pre-strain 0.25 f_t/E; "
             "`Solver.step` (replayed graphs of 50 steps where graphs are on: graph_steps in the JSON), track_work as listed",
             "- step = joint_forces + split_step + advance_clock; ref = CST-only kernel (read X,u,v of 3 own "
             "nodes, CST force, integrate, write u,v); ratio = step time / ref time",
             "- times are medians of the repeats (spread = (max - min) / median of the step repeats), with a "
             "device synchronize around each repeat; breakdown: each kernel alone over many launches "
             "(one CUDA graph of 50 launches, replayed, on CUDA)", "",
             "- scene fractured: the same mesh with every joint broken and contact on (every triangle a "
             "free fragment in the broad phase), pre-compressed and the top pushed down; the step time "
             "includes the re-detections between chunks; contact = node_travel + screen_couples + touching_couples + joint_contact",
             "",
             "| precision | scene, shape | triangles | joints | steps timed | step [us] | spread | tri-steps/s | ns/tri-step | "
             "ref [us] | ref tri-steps/s | ratio | joint_forces [us] | split_step [us] | contact [us] | couples | broken |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in doc["runs"]:
        bd = {kernel_name(b["kernel"], STEP_KERNELS): b for b in r["breakdown"]}

        def k(name):
            return f"{bd[name]['us_per_launch']:.3g}" if name in bd else "-"

        f, ref = r["full_step"], r["reference"]
        contact_us = sum(bd[n]["us_per_launch"] for n in CONTACT_KERNELS if n in bd)
        couples = r.get("contact", {}).get("couples", "-")
        lines.append(
            f"| {r['precision']} | {r.get('scene', 'intact')}, {r.get('shape', 'square')} | {r['n_triangles']} | {r['n_joints']} | {f['steps_per_repeat']} | "
            f"{f['seconds_per_step'] * 1e6:.4g} | {100 * f['spread']:.0f}% | {fmt_rate(f['tri_steps_per_s'])} | {f['ns_per_tri_step']:.3g} | "
            f"{ref['seconds_per_step'] * 1e6:.4g} | {fmt_rate(ref['tri_steps_per_s'])} | {r['ratio']:.2f} | "
            f"{k('joint_forces')} | {k('split_step')} | {contact_us:.3g} | {couples} | {r['broken_joints']} |")
    lines += ["", "Modelled minimum traffic (each array element touched once) over the measured time:", "",
              "| precision | scene, shape | triangles | ref GB/s | split_step GB/s | joint_forces GB/s | track_work |",
              "|---|---|---:|---:|---:|---:|---|"]
    for r in doc["runs"]:
        bd = {kernel_name(b["kernel"], STEP_KERNELS): b for b in r["breakdown"]}

        def g(name):
            return f"{bd[name]['modelled_GB_per_s']:.3g}" if name in bd and "modelled_GB_per_s" in bd[name] else "-"

        lines.append(f"| {r['precision']} | {r.get('scene', 'intact')}, {r.get('shape', 'square')} | "
                     f"{r['n_triangles']} | {r['reference']['modelled_GB_per_s']:.3g} | "
                     f"{g('split_step')} | {g('joint_forces')} | {r['track_work']} |")
    regs = [f"{r['precision']} {r.get('scene', 'intact')} {r['n_triangles']}: " + ", ".join(
                f"{kernel_name(b['kernel'], STEP_KERNELS)} {b['registers']} ({b.get('local_bytes', 0)} B local)"
                for b in r["breakdown"] if "registers" in b)
            for r in doc["runs"] if any("registers" in b for b in r["breakdown"])]
    if regs:
        lines += ["", "Registers per thread (local = spill bytes per thread; split_step above 128 leaves one "
                      "256-thread block per SM):", ""] + [f"- {x}" for x in regs]
    if doc.get("errors"):
        lines += ["", "Errors:", ""] + [f"- {e['precision']}, {e.get('scene', 'intact')}, {e.get('shape', 'square')}, "
                                        f"{e['size']} triangles: `{e['error']}`"
                                        for e in doc["errors"]]
    lines += ["", f"Command: `{doc['command']}` ({doc['wall_seconds']} s)"]
    return "\n".join(lines) + "\n"


def _merge(old, doc):
    def kind(r):
        return r["precision"], r.get("scene", "intact"), r.get("shape", "square")

    new_kinds = {kind(r) for r in doc["runs"]} | {kind(e) for e in doc["errors"]}
    doc["runs"] = [r for r in old.get("runs", []) if kind(r) not in new_kinds] + doc["runs"]
    doc["errors"] = [e for e in old.get("errors", []) if kind(e) not in new_kinds] + doc["errors"]
    cmds = []
    for r in doc["runs"]:  # the commands that produced the runs kept
        if r.get("command") and r["command"] not in cmds:
            cmds.append(r["command"])
    doc["command"] = "; ".join(cmds) or doc["command"]
    doc["wall_seconds"] = round(sum(r.get("wall_seconds", 0) for r in doc["runs"]), 1)


def write_results(doc, out_dir):
    return benchtools.write_results(doc, out_dir, _merge, lambda r: (r.get("shape", "square"), r["precision"], r.get("scene", "intact"), r["n_triangles"]), markdown)


# ------------------------------------------------------------------------------- main


def parse_sizes(text):
    return [int(float(s)) for s in text.split(",") if s.strip()]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="auto", help="cpu | cuda | cuda:N | auto (CUDA if present)")
    p.add_argument("--precision", default="float32", help="float32, float64 or a comma list")
    p.add_argument("--scene", default="intact", help="intact, fractured or a comma list")
    p.add_argument("--shape", default="square", help="square (UCS-like), disc (BD) or a comma list")
    p.add_argument("--sizes", default=None, help="comma list of triangle counts (default: 3 sizes per device)")
    p.add_argument("--steps", type=int, default=0, help="fixed steps per repeat (default: adaptive)")
    p.add_argument("--target-seconds", type=float, default=None, help="time of one repeat (adaptive steps)")
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--no-track-work", dest="track_work", action="store_false",
                   help="turn off the per-step work accounting (Solver default: on)")
    p.add_argument("--graphs", default="auto", choices=("auto", "on", "off"),
                   help="Solver.use_graphs: the Solver's default (auto), or forced on / off")
    p.add_argument("--out", default=DEFAULT_OUT)
    args = p.parse_args(argv)

    device = resolve_device(None if args.device == "auto" else ("cuda:0" if args.device == "cuda" else args.device))
    kind = "cuda" if device.is_cuda else "cpu"
    wp.config.enable_graph_capture_module_load_by_default = False  # see bench_size's warm-up
    sizes = parse_sizes(args.sizes) if args.sizes else list(map(int, DEFAULT_SIZES[kind]))
    args.target_seconds = args.target_seconds or DEFAULT_TARGET[kind]
    args.repeats = args.repeats or DEFAULT_REPEATS[kind]
    precisions = [s.strip() for s in args.precision.split(",") if s.strip()]
    name, _ = device_description(device)
    print(f"bench_core on {name} ({device}), Warp {wp.config.version}, sizes {sizes}, {precisions}", flush=True)

    t_all = time.perf_counter()
    runs = []
    errors = []
    scenes = [s.strip() for s in args.scene.split(",") if s.strip()]
    for scene in scenes:
        if scene not in SCENES:
            p.error(f"--scene {scene!r}: expected one of {', '.join(SCENES)}")
    shapes = [s.strip() for s in args.shape.split(",") if s.strip()]
    for shape in shapes:
        if shape not in SHAPES:
            p.error(f"--shape {shape!r}: expected one of {', '.join(SHAPES)}")
    def save():
        """Write the results so far (a killed run keeps every finished case)."""
        doc = dict(benchtools.provenance(device, argv), wall_seconds=round(time.perf_counter() - t_all, 1),
                   runs=runs, errors=errors)
        for r in runs:
            r["command"] = doc["command"]
        return doc, write_results(doc, args.out)

    for shape in shapes:
        for scene in scenes:
            for prec in precisions:
                for n in sizes:
                    try:
                        runs.append(bench_size(n, device, prec, args, scene, shape))
                    except Exception as exc:  # report and go on with the other sizes
                        traceback.print_exc()
                        errors.append(dict(precision=prec, scene=scene, shape=shape, size=n,
                                           error=f"{type(exc).__name__}: {exc}"))
                    save()
    doc, (path, md) = save()
    print()
    print(md)
    print(f"wrote {path} (and .md); {doc['wall_seconds']} s")


if __name__ == "__main__":
    main()
