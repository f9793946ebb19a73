"""The CPU's chunked split step against the one-thread-per-triangle split step.

split_step_chunked (what the solver runs on the CPU) evaluates triangle_update for 64
triangles per thread in SIMD, as if none had a prescribed node or a load, and sends
the triangles that do through split_triangle, split_step's own body. Both must give
the same numbers bit for bit; this checks them on one step of a scene that has every
kind of triangle and every term of the update.
"""
import numpy as np
import pytest

from warpfdem import Material, ModelBuilder, Solver
from warpfdem.kernels.step import STATUS_NO_STEP, STATUS_RUNAWAY, TRI_HAS_BC, TRI_HAS_LOAD
from warpfdem.mesh import structured_rectangle

W, H = 0.03, 0.02  # block [m]: 30 x 20 cells of 1 mm, 1 200 triangles (18 full chunks and a partial one)
OUTPUTS = ("u", "v", "reaction", "f_ext", "f_contact", "work", "status")


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_chunked_split_step_matches_split_step(precision):
    """One step of both forms from the same state: u, v, reactions, the cleared force
    buffers, the work slots and the blow-up status are identical.

    The scene has fixed nodes (bottom), nodes driven through a cosine ramp (top, mid-ramp),
    an edge traction (left), gravity, element viscosity (damping 0.3), nodal damping,
    contact forces on a third of the nodes, random joint forces on every joint side and
    random displacements and velocities; one interior triangle runs away (|v| dt > h/2),
    so that the status written by the SIMD path is compared too. Work accounting is on.
    """
    b = ModelBuilder(plane="strain", gravity=(0.0, -9.81))
    b.add_body(structured_rectangle(W, H, 30, 20), b.add_material(Material(damping=0.3)), breakable=True)
    ramp = b.add_program(0.0, 1e-6)
    b.fix(lambda X: X[:, 1] < 1e-9)
    b.prescribe_velocity(lambda X: X[:, 1] > H - 1e-9, (0.0, -0.5), "y", program=ramp)
    b.add_edge_traction(lambda X: X[:, 0] < 1e-9, (2e6, 0.0))
    model = b.finalize("cpu", precision)
    solver = Solver(model, nodal_damping=2e4)
    solver.force_hooks.append(lambda st: None)  # contact on: split_step reads and clears f_contact

    flags = model.layout.tri_flags
    simple = np.nonzero(flags == 0)[0]
    assert (flags & TRI_HAS_BC).astype(bool).sum() >= 50 and (flags & TRI_HAS_LOAD).astype(bool).sum() >= 20
    assert len(simple) > 0.8 * model.n_split

    rng = np.random.default_rng(5)
    n, nj = model.n_nodes, model.n_joints
    dtype = np.float32 if precision == "float32" else np.float64
    X = model.layout.X
    u = 1e-4 * X * [0.3, -1.0] + rng.normal(scale=1e-8, size=(n, 2))
    v = rng.normal(scale=0.05, size=(n, 2))
    runaway = simple[len(simple) // 2]
    v[3 * runaway + 1] = (1e6, -1e6)  # far above h / (2 dt)
    joint_force = rng.normal(scale=3e3, size=(2 * nj, 2))
    f_contact = rng.normal(scale=1e3, size=(n, 2)) * (rng.uniform(size=(n, 1)) < 0.33)
    f_ext = rng.normal(scale=1e3, size=(n, 2))

    results = []
    for chunked in (False, True):
        st = model.state()
        st.set_displacement(u)
        st.set_velocity(v)
        st.joint_force.assign(joint_force.astype(dtype))
        st.f_contact.assign(f_contact.astype(dtype))
        st.f_ext.assign(f_ext.astype(dtype))
        st.clock_time.fill_(0.3e-6)  # in the ramp of the driven nodes
        st.clock_step.fill_(7)
        solver._launch_split_step(st, chunked)
        results.append({name: getattr(st, name).numpy().copy() for name in OUTPUTS})
    per_triangle, chunked = results
    for name in OUTPUTS:
        np.testing.assert_array_equal(chunked[name], per_triangle[name], err_msg=name)
    # the step did its work: the runaway was caught, loads and contact were consumed
    assert tuple(per_triangle["status"][:3]) == (STATUS_RUNAWAY, 7, runaway)
    assert not np.any(per_triangle["f_contact"][: 3 * model.n_split])
    assert np.all(per_triangle["work"][:, :3] != 0.0) and np.any(per_triangle["work"][:, 3] != 0.0)
    assert per_triangle["status"][1] != STATUS_NO_STEP
