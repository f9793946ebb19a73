#!/usr/bin/env python3
"""The fixed cost of one step on a tiny mesh (issue 20 item 4): Solver.step per step on
bench_core's scenes at 40-200 triangles (intact; fractured = every joint broken, contact on),
where the arithmetic is negligible and the time is the host's launch overhead.

    python studies/bench_core/tiny_step.py --sizes 50,200,2e4 --scene intact,fractured --repeats 5
    python studies/bench_core/tiny_step.py --sizes 100 --profile          # cProfile of the step loop

Prints one line per (scene, size): median and min us per step over the repeats, and the
solver's launches per step; --json writes them.
"""
import argparse
import cProfile
import json
import os
import pstats
import sys
import time

import numpy as np
import warp as wp

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
wp.config.log_level = wp.LOG_WARNING

import bench_core  # noqa: E402
from warpfdem.device import resolve_device  # noqa: E402


def launches_per_step(solver, state):
    """wp.launch calls of one Solver._launch_step (recorded, not run)."""
    calls = []
    real = wp.launch
    wp.launch = lambda *a, **k: calls.append(a[0])
    try:
        solver._launch_step(state)
    finally:
        wp.launch = real
    return len(calls)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", default="float32")
    p.add_argument("--scene", default="intact,fractured")
    p.add_argument("--sizes", default="50,200")
    p.add_argument("--steps", type=int, default=0, help="steps per repeat (default: ~0.5 s)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--profile", action="store_true")
    p.add_argument("--graphs", default="default", choices=("default", "on", "off"),
                   help="Solver.use_graphs: as the Solver chooses, True (CPU: Warp's replayed launches) or False")
    p.add_argument("--json", default=None)
    a = p.parse_args()
    device = resolve_device(a.device)
    rows = []
    for scene in a.scene.split(","):
        for size in a.sizes.split(","):
            model, solver, state, info = bench_core.build(float(size), device, a.precision, True, scene)
            if a.graphs != "default":
                solver.use_graphs = a.graphs == "on"
            solver.step(state, 2 * solver.graph_steps)  # compile, first detection, warm
            wp.synchronize_device(device)
            t0 = time.perf_counter()
            solver.step(state, solver.graph_steps)
            wp.synchronize_device(device)
            per = (time.perf_counter() - t0) / solver.graph_steps
            steps = a.steps or max(solver.graph_steps, int(0.5 / per) // solver.graph_steps * solver.graph_steps)
            samples = []
            for _ in range(a.repeats):
                wp.synchronize_device(device)
                t0 = time.perf_counter()
                solver.step(state, steps)
                wp.synchronize_device(device)
                samples.append((time.perf_counter() - t0) / steps)
            solver.check(state)
            row = dict(scene=scene, graphs=solver.use_graphs, triangles=model.n_triangles, joints=model.n_joints, steps=steps,
                       us_per_step=float(np.median(samples)) * 1e6, min_us_per_step=min(samples) * 1e6,
                       samples_us=[round(s * 1e6, 2) for s in samples],
                       launches_per_step=launches_per_step(solver, state))
            rows.append(row)
            print(f"{scene:9s} graphs={solver.use_graphs!s:5s} {model.n_triangles:7d} tri  {row['us_per_step']:9.1f} us/step "
                  f"(min {row['min_us_per_step']:.1f}, {steps} steps x {a.repeats})  "
                  f"{row['launches_per_step']} launches/step", flush=True)
            if a.profile:
                pr = cProfile.Profile()
                pr.enable()
                solver.step(state, steps)
                pr.disable()
                pstats.Stats(pr).sort_stats("tottime").print_stats(18)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(dict(device=str(device), precision=a.precision, rows=rows), f, indent=1)


if __name__ == "__main__":
    main()
