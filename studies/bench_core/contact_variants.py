"""Compile options of the fast mode's contact kernels, each kernel timed alone on one scene.

Each kernel of `Contact.launch` (the split path's screen_couples and touching_couples, and
joint_contact) is recompiled from its Python function with the options of each variant
(default; fast math; at most 128 registers; both) and timed alone on bench_core's
fractured scene after 3 steps (CUDA graph, benchtools.contact_hooks). This is how the
fast-math choice of `warpfdem.contact.Contact` was made.

    python studies/bench_core/contact_variants.py 1e6 results/variants.json

Results: `results/nvidia-h100-80gb-hbm3-2026-12-12-b805198-variants.json` (H100, b805198;
the scene was 3 steps old, so its absolute times differ from bench_core's breakdown).
"""
import json
import os
import sys

import warp as wp

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.dirname(HERE)]
import bench_core as bc  # noqa: E402
import benchtools as bt  # noqa: E402

VARIANTS = [("default", {}), ("fastmath", dict(module_options={"fast_math": True})),
            ("maxreg128", dict(cuda_max_registers=128)),
            ("fastmath_maxreg128", dict(cuda_max_registers=128, module_options={"fast_math": True}))]
NAMES = ("screen_couples", "touching_couples", "joint_contact", "contact_forces")


def main(size, out):
    wp.config.quiet = True
    wp.init()
    dev = wp.get_device("cuda:0" if wp.is_cuda_available() else "cpu")
    model, solver, state, info = bc.build(int(float(size)), dev, "float32", True, "fractured")
    for _ in range(3):
        solver.step(state)
    wp.synchronize()
    c = solver.contact
    before, prologue = bt.contact_hooks(c, state, solver.dt)
    saved = (c.slip, c.joint_slip, state.f_contact, c.friction_work, c.touching, c.touch_count)
    doc = dict(bt.provenance(dev), n_triangles=model.n_triangles, couples=c.bp.n_couples, lanes=c._lanes,
               variants=[])
    for name, opts in VARIANTS:
        def replace(base, name=name, opts=opts):
            short = bt.kernel_name(base.key, NAMES)
            if name == "default" or short not in NAMES:
                return base
            return wp.kernel(enable_backward=False, module="unique", name=f"{short}_{name}", **opts)(base.func)
        breakdown = bt.kernel_breakdown(lambda: c.launch(state, solver.dt), dev, 10, 0.3, 3, saved, before, prologue, replace)
        row = dict(variant=name)
        row.update({bt.kernel_name(b["kernel"], NAMES) + "_us": round(b["us_per_launch"], 1) for b in breakdown
                    if bt.kernel_name(b["kernel"], NAMES) in NAMES})
        doc["variants"].append(row)
        print(row, flush=True)
    with open(out, "w") as f:
        json.dump(doc, f, indent=1)


if __name__ == "__main__":
    main(*sys.argv[1:3])
