"""The step loop is capturable: graph-replayed steps equal directly launched ones, bit for bit."""
import numpy as np

import warpfdem as wf
from warpfdem import lab


def test_captured_steps_equal_direct_launches(device):
    """A small UCS through its peak (contact, re-detections, breaking joints): u, v, damage and joint
    states after graph replay (chunks of graph_steps captured once) equal direct launches exactly.

    Capture records no host reads or allocations, so this is what CUDA replays; Warp 1.19
    also replays graphs on the CPU, which lets CI check it. Deterministic mode: on CUDA the fast
    mode's float atomics make two direct runs differ already (H100, 2026-12-25: this test without
    it failed on CUDA), so only fixed-order sums can tell a capture's fault; the CPU is the same in
    both modes.
    """
    cfg = lab.load_config(None, data={
        "test": dict(kind="ucs", width=0.02, height=0.04, platen_velocity=0.5),
        "mesh": dict(element_size=0.004, seed=1),
        "material": dict(youngs_modulus=26e9, poisson_ratio=0.2, tensile_strength=6e6, cohesion=22e6,
                         mode1_energy=30.0, mode2_energy=150.0, density=2200.0),
        "solver": dict(device=device, precision="float64"),
    })
    out = []
    for graphs in (False, True):
        scene = lab.build_specimen(cfg)
        sol = wf.Solver(scene.model, contact=True, use_graphs=graphs, deterministic=True)
        st = scene.model.state()
        sol.run(st, 9000, interval=1000)
        out.append([st.u.numpy(), st.v.numpy(), st.damage.numpy(), st.joint_state.numpy()])
        if graphs:
            replays = sol.counters["graph_replays"]
            assert replays > 50, f"only {replays} chunks replayed a graph"
    assert (out[1][3] > 0).sum() > 0, "the run must break joints"
    for a, b in zip(*out):
        assert np.array_equal(a, b)
