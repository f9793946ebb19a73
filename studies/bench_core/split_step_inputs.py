"""split_step alone, on bench_core's fractured and intact scenes, with its uniform inputs varied.

Each row times the step's split_step launch (replayed from a CUDA graph; one launch at a time
on the CPU) as Solver._launch_step makes it, then with has_contact and/or track_work set to
0 (the same compiled kernel: only the path each lane takes changes). On the H100 at
53e41c5 (split_step as at 8e8d483), 1e6 triangles, it showed that the fractured scene's 3x
was the f_contact path: fractured 301.0 us as run, 102.7 with has_contact = 0, 290.8 with
track_work = 0, 89.5 with both off; intact 103.1 / 103.1 / 89.6 / 89.6 (printed rows of a
one-off call, not kept as a file). 58eba5e fixed it by moving the stores behind the loads.

    python studies/bench_core/split_step_inputs.py 1e6 results/split_step_inputs.json
"""
import os
import sys

import warp as wp

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.dirname(HERE)]
import bench_core as bc  # noqa: E402
import benchtools as bt  # noqa: E402

VARIANTS = ({}, {"has_contact": 0}, {"track_work": 0}, {"has_contact": 0, "track_work": 0})


def main(size, out):
    wp.config.quiet = True
    wp.init()
    dev = wp.get_device("cuda:0" if wp.is_cuda_available() else "cpu")
    unit = 50 if dev.is_cuda else 1
    rows = []
    for scene in ("fractured", "intact"):
        model, solver, state, info = bc.build(int(float(size)), dev, "float32", True, scene)
        solver.step(state, 100)
        call = [c for c in bt.record_launches(lambda: solver._launch_step(state)) if "split_step" in c["kernel"].key][0]
        names = [a.label for a in call["kernel"].adj.args]
        saved = bt.snapshot((state.u, state.v))
        base = call["inputs"][names.index("p")]  # the StepParams struct
        for over in VARIANTS:
            inputs = list(call["inputs"])
            p = solver.k.step.step_params(solver.dt, model.gravity, solver.nodal_damping,
                                          over.get("track_work", base.track_work), over.get("has_contact", base.has_contact))
            inputs[names.index("p")] = p
            # alone, split_step integrates against frozen forces: zero them (bounded motion)
            state.joint_force.zero_()
            state.f_contact.zero_()

            def launch(inputs=inputs):
                wp.launch(call["kernel"], dim=call["dim"], inputs=inputs, device=dev, block_dim=call["block_dim"])
            t, _, _ = bt.per_launch(launch, dev, unit, 0.5, 3)
            bt.restore(saved)
            row = dict(scene=scene, n_triangles=model.n_triangles, **{k: over.get(k, "as run") for k in
                       ("has_contact", "track_work")}, split_step_us=round(t * 1e6, 2))
            rows.append(row)
            print(row, flush=True)
    bt.dump_rows(dev, rows, out)


if __name__ == "__main__":
    main(*sys.argv[1:3])
