"""The step's launch wrappers: argument structs filled by name; captured steps replayed by default."""
import numpy as np
import pytest
import warp as wp

import warpfdem as wf
from warpfdem import mesh
from warpfdem.kernels import kernels_for
from warpfdem.kernels.structs import fill


def test_fill_refuses_a_missing_or_unknown_field():
    """An argument group is filled by field name, every field and nothing else."""
    Clock = kernels_for(wp.float32).step.Clock
    t = wp.zeros(1, dtype=wp.float64, device="cpu")
    n = wp.zeros(1, dtype=wp.int32, device="cpu")
    assert fill(Clock, time=t, step=n).step.ptr == n.ptr
    with pytest.raises(TypeError, match="missing fields \\['step'\\]"):
        fill(Clock, time=t)
    with pytest.raises(TypeError, match="unknown \\['steps'\\]"):
        fill(Clock, time=t, step=n, steps=n)


def test_steps_replay_captured_graphs_by_default(device):
    """Solver(use_graphs=None) captures and replays on CUDA and, for a small model, on the CPU
    (Warp's replay without argument packing: the tiny-mesh fixed cost), with the bits of
    direct launches."""
    out = []
    for graphs in (None, False):
        b = wf.ModelBuilder()
        b.add_body(mesh.structured_rectangle(0.01, 0.01, 4, 4), b.add_material(wf.Material()), breakable=True)
        b.fix(lambda X: X[:, 1] < 1e-9)
        b.prescribe_velocity(lambda X: X[:, 1] > 0.01 - 1e-9, (0.0, 0.01))
        model = b.finalize(device, "float32")
        sol = wf.Solver(model, use_graphs=graphs, graph_steps=16)
        st = model.state()
        sol.run(st, 100, interval=50)
        assert sol.use_graphs == (graphs is None)
        assert (sol.counters["graph_replays"] > 0) == (graphs is None)
        out.append([st.u.numpy(), st.v.numpy(), st.work.numpy(), st.reaction.numpy(), st.damage.numpy()])
    for a, b in zip(*out):
        assert np.array_equal(a, b)
