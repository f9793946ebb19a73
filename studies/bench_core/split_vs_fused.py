"""The fast mode's two ways to compute the listed couples' forces, timed on the same scene.

Fused (`contact_forces`, one pass) or split (`screen_couples` then `touching_couples` over
the compacted list of overlapping couples): `Contact.launch` alone, replayed from a CUDA
graph, on bench_core's fractured scene at each size. The crossover sets
`warpfdem.contact.SPLIT_MIN_COUPLES`.

    python studies/bench_core/split_vs_fused.py 1e4,3e4,1e5 results/split.json

Results: `results/nvidia-h100-80gb-hbm3-2026-12-12-2b2ce40-split.json` (H100, 2b2ce40).
"""
import os
import sys

import warp as wp

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.dirname(HERE)]
import bench_core as bc  # noqa: E402
import benchtools as bt  # noqa: E402


def main(sizes, out):
    wp.config.quiet = True
    wp.init()
    dev = wp.get_device("cuda:0" if wp.is_cuda_available() else "cpu")
    rows = []
    for n in [float(x) for x in sizes.split(",")]:
        model, solver, state, info = bc.build(int(n), dev, "float32", True, "fractured")
        for _ in range(3):  # detection, arming
            solver.step(state)
        c = solver.contact
        saved = bt.snapshot((c.slip, c.joint_slip, state.f_contact, c.friction_work))
        row = dict(n_triangles=model.n_triangles, couples=c.bp.n_couples, lanes=c._lanes, chosen_split=c._split)
        for split in (False, True):
            c._split = split
            t, _, _ = bt.per_launch(lambda: c.launch(state, solver.dt), dev, 20, 0.3, 3)
            row["split_us" if split else "fused_us"] = round(t * 1e6, 2)
            bt.restore(saved)
        c._split = row["chosen_split"]
        rows.append(row)
        print(row, flush=True)
    bt.dump_rows(dev, rows, out)


if __name__ == "__main__":
    main(*sys.argv[1:3])
