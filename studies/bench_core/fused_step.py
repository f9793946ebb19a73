#!/usr/bin/env python3
"""The fused split step (kernels/fused.py) against the Solver's two-kernel step (issue 20, target 2).

On bench_core's intact scene (the same build()), for each size: the Solver's step
(joint_forces + split_step + clock, graph-captured on CUDA) and each fused variant
(fused_step [+ _loop] [+ _unbounded], + clock; pairs of steps in one graph on CUDA), timed
over the same number of steps from copies of the same state, then the displacements,
velocities and damage compared bit for bit after those steps (the fused step must give
the Solver's numbers). Registers and spill bytes of each kernel on CUDA (benchtools).

    python3 studies/bench_core/fused_step.py --device cuda --sizes 5e4,1e6 --out DIR
"""

import argparse
import json
import os
import sys
import time

import numpy as np
import warp as wp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import bench_core  # noqa: E402
from benchtools import cuda_resources, device_description, time_once  # noqa: E402

from warpfdem.device import resolve_device  # noqa: E402
from warpfdem.fused import FusedStepper  # noqa: E402
from warpfdem.kernels.fused import make_fused  # noqa: E402
from warpfdem.kernels.step import SPLIT_BLOCK  # noqa: E402

wp.config.log_level = wp.LOG_WARNING
GRAPH_PAIRS = 25  # step pairs per captured graph (the Solver captures 50 steps)


DYNAMIC = ("u", "v", "damage", "joint_state", "mode_ratio", "clock_time", "clock_step", "work", "reaction")


def _assign_state(dst, src):
    """Copy src's dynamic arrays (clock, u, v, damage, joint state, work, reactions) into dst."""
    for name in DYNAMIC:
        wp.copy(getattr(dst, name), getattr(src, name))
    dst.initial_energy = src.initial_energy


def _copy_state(model, state):
    """A second State with the same dynamic arrays."""
    s = model.state()
    _assign_state(s, state)
    return s


def _bits(arr):
    a = arr.numpy()
    return a.view(np.uint8)


def bench(n_target, device, precision, variants, steps, repeats):
    model, solver, state, info = bench_core.build(n_target, device, precision, True)
    unit = solver.graph_steps if solver.use_graphs else 1
    steps = max(unit, steps // unit * unit)
    if solver.use_graphs:  # one step outside capture loads the step's modules (as bench_core)
        solver.use_graphs = False
        solver.step(state, 1)
        solver.use_graphs = True
    solver.step(state, unit)  # warm-up: compiles, captures
    start = _copy_state(model, state)
    rows = []
    ref = _copy_state(model, start)
    t_solver = [time_once(lambda: solver.step(ref, steps), device) / steps for _ in range(repeats)]
    n_ref = repeats * steps
    rows.append(dict(variant="solver (joint_forces + split_step)", us_per_step=1e6 * float(np.median(t_solver)),
                     samples_us=[round(1e6 * t, 3) for t in t_solver]))
    fused_k = make_fused(model.scalar)
    for v in variants:
        st = _copy_state(model, start)
        f = FusedStepper(solver, st, v)
        pairs = GRAPH_PAIRS if device.is_cuda else 0
        f.step(2 * (pairs + 1), graph_pairs=pairs)  # compile (one pair outside capture), capture, replay once
        _assign_state(st, start)
        wp.copy(f.damage_other, start.damage)  # both damage buffers back to the start
        f.stale.zero_()
        samples = [time_once(lambda: f.step(steps, graph_pairs=pairs), device) / steps for _ in range(repeats)]
        f.settle()
        same = dict(u=bool(np.array_equal(_bits(st.u), _bits(ref.u))), v=bool(np.array_equal(_bits(st.v), _bits(ref.v))),
                    damage=bool(np.array_equal(f.damage().view(np.uint8), _bits(ref.damage))),
                    max_abs_du=float(np.abs(st.u.numpy().astype(float) - ref.u.numpy().astype(float)).max()))
        res = cuda_resources(fused_k.variants[v], device, SPLIT_BLOCK) if device.is_cuda else {}
        rows.append(dict(variant=v, us_per_step=1e6 * float(np.median(samples)),
                         samples_us=[round(1e6 * t, 3) for t in samples], same_as_solver=same, **res))
        print(f"  {v}: {rows[-1]['us_per_step']:.2f} us/step, same as the solver: {same}", flush=True)
    nt = model.n_triangles
    for r in rows:
        r["tri_steps_per_s"] = nt / (r["us_per_step"] * 1e-6)
    print(f"  solver: {rows[0]['us_per_step']:.2f} us/step ({rows[0]['tri_steps_per_s']:.3g} triangle-steps/s)",
          flush=True)
    return dict(precision=precision, **info, steps_per_repeat=steps, repeats=repeats, solver_steps=n_ref, rows=rows)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default=None)
    p.add_argument("--precision", default="float32")
    p.add_argument("--sizes", default="5e4,1e6")
    p.add_argument("--variants", default="fused_step,fused_step_loop,fused_step_unbounded,fused_step_loop_unbounded")
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))
    args = p.parse_args(argv)
    device = resolve_device(args.device)
    wp.init()
    wp.config.enable_graph_capture_module_load_by_default = False  # captures load only what they launch
    doc = dict(study="fused_step", device=device_description(device), warp=wp.config.version,
               commit=os.environ.get("BENCH_GIT_COMMIT", ""), date=time.strftime("%Y-%m-%d"), runs=[])
    os.makedirs(args.out, exist_ok=True)
    name = "".join(c if c.isalnum() else "-" for c in doc["device"][0].lower()).strip("-")[:40]
    path = os.path.join(args.out, f"{name}-{doc['date']}-{doc['commit'] or 'local'}-fused-step.json")
    for size in args.sizes.split(","):
        print(f"[{args.precision}] {float(size):.0e} triangles", flush=True)
        doc["runs"].append(bench(int(float(size)), device, args.precision, args.variants.split(","), args.steps,
                                 args.repeats))
        with open(path, "w") as fh:  # after each size: a killed run keeps what it measured
            json.dump(doc, fh, indent=1)
    print("wrote", path)


if __name__ == "__main__":
    main()
