"""Contact through the solver: pair force, resting reaction, friction on an incline (spec sections 5, 8)."""
import numpy as np
import pytest

import warpfdem as wf
from warpfdem import mesh
from warpfdem.mesh import TriMesh

E, NU, RHO, G = 10e9, 0.25, 2500.0, 9.81


def material(phi_f=30.0, **kw):
    return wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO, fracture_friction_deg=phi_f, **kw)


def test_pressed_triangles_force_equals_integral(device):
    """A small triangle sunk inside one sub-triangle of a larger one: F = -p_n A_c 3 grad(lambda_k), sum zero.

    Target T = (0,0),(1,0),(0,1) mm; the contactor C (area A_c) lies where lambda_2 = y/1mm
    is the smallest barycentric coordinate, so phi_t = 3 y / 1 mm over C and phi_c is
    integrated over all of C: F_c = p_n (integral grad phi_c - integral grad phi_t)
    = p_n (0 - A_c (0, 3/1mm)). Measured through one solver step from rest:
    f = m dv/dt per node.
    """
    s = 1e-3
    target = TriMesh(np.array([[0, 0], [1, 0], [0, 1]]) * s, [[0, 1, 2]])
    contactor = TriMesh(np.array([[0.40, 0.05], [0.50, 0.05], [0.45, 0.12]]) * s, [[0, 1, 2]])
    b = wf.ModelBuilder()
    mid = b.add_material(material(contact_penalty=2e10))
    b.add_body(contactor, mid, breakable=False)
    b.add_body(target, mid, breakable=False)
    model = b.finalize(device, "float64")
    sol = wf.Solver(model, contact=True)
    st = model.state()
    sol.step(st, 1)
    f = st.v.numpy() / sol.dt * model.layout.mass[:, None]
    Ac = 0.5 * 0.1 * 0.07 * s * s
    Fc = f[:3].sum(0)
    expected = -2e10 * Ac * 3.0 / s
    assert abs(Fc[1] / expected - 1) < 1e-9, f"{Fc} vs (0, {expected})"
    assert abs(Fc[0]) < 1e-9 * abs(expected)
    assert np.abs(f.sum(0)).max() < 1e-9 * abs(expected)


@pytest.mark.parametrize("breakable", [False, True])
def test_block_resting_on_rigid_platen_reaction_equals_weight(device, breakable):
    """Elastic block on a rigid platen under gravity: platen reaction (load cell) = weight within 0.5 %."""
    W, H = 0.01, 0.01
    b = wf.ModelBuilder(gravity=(0.0, -G))
    mid = b.add_material(material(tensile_strength=50e6, cohesion=100e6))
    b.add_body(mesh.rectangle(W, H, 0.0025, seed=1), mid, breakable=breakable)
    b.add_body(mesh.structured_rectangle(0.02, 0.002, 8, 1, origin=(-0.005, -0.002)), mid, rigid=True, velocity=(0, 0))
    model = b.finalize(device, "float64")
    sol = wf.Solver(model, contact=True, nodal_damping=3e4)
    st = model.state()
    sol.run(st, 8000, interval=2000)
    platen = np.nonzero(model.layout.node_bc == 3)[0]
    R = sol.reaction(st, platen)
    weight = RHO * G * W * H
    assert abs(R[1] / weight - 1) < 5e-3, f"reaction {R[1]:.5g} vs weight {weight:.5g}"
    assert abs(R[0]) < 5e-3 * weight
    assert st.damage.numpy().max() == 0.0


def _incline(device, theta_deg, phi_deg, nodal_damping=0.0):
    """Elastic block on a rigid slope rising at theta; returns (model, solver, state, unit down-slope vector)."""
    th = np.radians(theta_deg)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    rot = lambda m: TriMesh(m.points @ R.T, m.triangles)  # noqa: E731
    b = wf.ModelBuilder(gravity=(0.0, -G))
    mid = b.add_material(material(phi_deg))
    b.add_body(rot(mesh.rectangle(0.01, 0.005, 0.0025, seed=1)), mid, breakable=False)
    b.add_body(rot(mesh.structured_rectangle(0.04, 0.003, 16, 1, origin=(-0.015, -0.003))), mid,
               rigid=True, velocity=(0, 0))
    model = b.finalize(device, "float64")
    sol = wf.Solver(model, contact=True, nodal_damping=nodal_damping)
    return model, sol, model.state(), -(R @ np.array([1.0, 0.0]))


def _mean_along(model, arr, direction):
    blk = model.layout.node_bc != 3
    m = model.layout.mass[blk]
    return float((m[:, None] * arr[blk]).sum(0) @ direction / m.sum())


def test_block_slides_down_incline_at_coulomb_acceleration(device):
    """tan(theta) > tan(phi_f): acceleration g (sin theta - tan phi_f cos theta) within 2 %."""
    theta, phi = 30.0, 15.0
    model, sol, st, down = _incline(device, theta, phi)
    t, v = [], []
    for _ in range(40):
        sol.step(st, 100)
        t.append(st.time)
        v.append(_mean_along(model, st.v.numpy(), down))
    t, v = np.array(t), np.array(v)
    a = np.polyfit(t[10:], v[10:], 1)[0]  # after the landing transient
    a_th = G * (np.sin(np.radians(theta)) - np.tan(np.radians(phi)) * np.cos(np.radians(theta)))
    assert abs(a / a_th - 1) < 0.02, f"a = {a:.4f} vs {a_th:.4f} m/s^2"
    assert sol.energies(st)["friction"] > 0


def test_block_sticks_on_incline_below_friction_angle(device):
    """tan(theta) < tan(phi_f): once settled the block does not slip.

    Sliding at the uncapped rate would move it a t^2/2 (~1e-6 m over this run). The
    landing (normal force building from zero while the block vibrates) lets it creep
    ~2e-10 m before the damping stills it; after that the displacement changes by less
    than the elastic penalty slip tan(phi_f) m g cos(theta) / p_t (~7e-12 m).
    """
    theta, phi = 20.0, 30.0
    model, sol, st, down = _incline(device, theta, phi, nodal_damping=3e4)
    sol.run(st, 10000, interval=10000)
    x1 = _mean_along(model, st.u.numpy(), down)
    sol.run(st, 10000, interval=10000)
    x2 = _mean_along(model, st.u.numpy(), down)
    mass = model.layout.mass[model.layout.node_bc != 3].sum()
    slip_el = np.tan(np.radians(phi)) * mass * G * np.cos(np.radians(theta)) / material(phi).contact_tangential_penalty
    assert abs(x2 - x1) < slip_el, f"slipped {x2 - x1:.3e} m after settling (elastic slip {slip_el:.3e} m)"
    slide = 0.5 * G * np.sin(np.radians(theta)) * st.time ** 2
    assert abs(x2) < 1e-3 * slide


def test_contact_launch_sizes():
    """The couple-force launch on CUDA: the count rounded up to a power of two, between 1024 and
    the capacity (the H100 cases: 6.5e6 couples in a list of 8.1e6, ~3000 in 191 400); the CPU
    walks the list with one thread. The split pass from SPLIT_MIN_COUPLES on CUDA only."""
    from warpfdem.contact import contact_lanes

    assert contact_lanes(6_483_904, 8_104_880, True) == 8_104_880
    assert contact_lanes(3_000, 191_400, True) == 4096
    assert contact_lanes(4096, 191_400, True) == 4096 and contact_lanes(4097, 191_400, True) == 8192
    assert contact_lanes(10, 191_400, True) == 1024 and contact_lanes(10, 500, True) == 500
    assert contact_lanes(0, 0, True) == 1
    assert contact_lanes(6_483_904, 8_104_880, False) == 1
    from warpfdem.contact import SPLIT_MIN_COUPLES, split_contact

    assert split_contact(6_483_904, True) and not split_contact(3_000, True)  # the 1e6 bench, the lab UCS
    assert split_contact(SPLIT_MIN_COUPLES, True) and not split_contact(SPLIT_MIN_COUPLES - 1, True)
    assert not split_contact(6_483_904, False)  # the CPU: always the fused pass


def fragment_pile(n: int, seed: int, intact_every: int = 0):
    """A broken-up square (n x n cells, float64, CPU) pressed together by 2e-4 strain with a jitter of
    2e-6 m: every joint broken (Mode II) but every intact_every-th from the second, if given."""
    b = wf.ModelBuilder()
    b.add_body(mesh.structured_rectangle(0.01, 0.01, n, n), b.add_material(material()), breakable=True)
    model = b.finalize("cpu", "float64")
    sol = wf.Solver(model, contact=True)
    st = model.state()
    js = np.full(model.n_joints, 2, np.int32)
    if intact_every:
        js[1::intact_every] = 0
    st.joint_state.assign(js)
    X = model.layout.X
    rng = np.random.default_rng(seed)
    st.set_displacement(np.stack([-2e-4 * X[:, 0], -2e-4 * X[:, 1]], 1) + rng.uniform(-2e-6, 2e-6, X.shape))
    return model, sol, st, rng


def test_screened_couples_strided_equal_one_lane():
    """The fast mode's split couple kernels (screen_couples lists the couples that need force
    integrals, touching_couples computes them; CUDA's choice for long lists) with several lanes
    striding through the list and appending concurrently give the forces, slips and friction
    work of the fused pass (contact_forces) walked in order by one lane: a fractured,
    compressed, jittered pile, float64, to 1e-12. One lane lists the same couples."""
    model, sol, st, _ = fragment_pile(8, 5)
    sol.step(st, 3)  # detection, and the vertex-only couples armed where apart
    c = sol.contact
    u0, slip0, work0 = st.u.numpy().copy(), c.slip.numpy().copy(), c.friction_work.numpy().copy()
    joint_slip0 = c.joint_slip.numpy().copy()
    runs = []
    for split, lanes in ((False, 1), (True, 7), (True, 1)):
        st.u.assign(u0)
        c.slip.assign(slip0)
        c.joint_slip.assign(joint_slip0)
        c.friction_work.assign(work0)
        st.f_contact.zero_()
        c._split, c._lanes = split, lanes
        c.launch(st, sol.dt)
        n_touch = int(c.touch_count.numpy()[0])
        runs.append((st.f_contact.numpy().copy(), c.slip.numpy().copy(), c.friction_dissipation(),
                     np.sort(c.touching.numpy()[:n_touch])))
    count = c.bp.n_couples
    (f1, s1, w1, _), (f7, s7, w7, t7), (_, _, _, t1) = runs
    assert 0 < len(t1) < count, f"{len(t1)} of {count} couples need integrals: the screen would not be exercised"
    assert np.array_equal(t1, t7) and len(np.unique(t7)) == len(t7), "the lanes listed other couples"
    scale = np.abs(f1).max()
    assert scale > 0.0 and w1 > work0.sum()
    np.testing.assert_allclose(f7, f1, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(s7[:count], s1[:count], rtol=1e-12, atol=0)
    assert w7 == pytest.approx(w1, rel=1e-12)


def test_one_pass_contact_launch_equals_the_three_launches():
    """contact_pass (CUDA's fast-mode step: the travel check, the listed couples and the broken
    joints' faces in one launch) against node_travel + contact_forces + joint_contact, on the CPU
    where threads run in order: the same forces, slips, joint slips, friction work and travel
    flags, bit for bit, with couples pressed and sliding, faces of broken joints in contact and a
    node past half the buffer; with 1 and with 5 couple lanes (strided as on CUDA)."""
    # a third of the joints intact: joint_contact's early exit, and couples with bonded corners
    model, sol, st, rng = fragment_pile(8, 6, intact_every=3)
    X = model.layout.X
    st.v.assign(rng.uniform(-0.05, 0.05, X.shape))
    sol.step(st, 3)
    c = sol.contact
    assert not c.one_pass and c.bp.travel_lanes > 0
    u = st.u.numpy().copy()
    u[c.bp.active_nodes.numpy()[0]] += c.bp.buffer  # one node past buffer / 2: the flag must rise
    saved = [(a, a.numpy().copy()) for a in (c.slip, c.joint_slip, c.friction_work, c.bp.max_travel,
                                             c.bp.max_speed, c.bp.redetect)]
    outs = []
    for one_pass, lanes in ((False, 1), (True, 1), (True, 5), (False, 5)):
        for a, v in saved:
            a.assign(v)
        st.u.assign(u)
        st.f_contact.zero_()
        c.one_pass, c._lanes = one_pass, lanes
        c.launch(st, sol.dt)
        outs.append([st.f_contact.numpy().copy()] + [a.numpy().copy() for a, _ in saved])
    ref, one, one5, ref5 = outs
    names = ("f_contact", "slip", "joint_slip", "friction_work", "max_travel", "max_speed", "redetect")
    assert np.abs(ref[0]).max() > 0 and ref[2].any() and ref[3].sum() > saved[2][1].sum() and ref[6][0] == 1
    for name, a, b_ in zip(names, ref, one):
        assert np.array_equal(a, b_), name
    for name, a, b_ in zip(names, ref5, one5):
        assert np.array_equal(a, b_), name


def test_one_pass_contact_step_equals_the_three_launches_over_a_run():
    """The Solver stepping with the one-pass contact launch (captured chunks, re-detections as the
    pile moves) ends where the three launches end, bit for bit, on the CPU."""
    ends = []
    for one_pass in (False, True):
        model, sol, st, rng = fragment_pile(6, 7, intact_every=3)
        sol.contact.one_pass = one_pass
        X = model.layout.X
        st.v.assign(rng.uniform(-0.5, 0.5, X.shape))
        sol.run(st, 600, interval=150)
        ends.append((st.u.numpy().copy(), st.v.numpy().copy(), sol.contact.friction_dissipation(),
                     sol.contact.bp.detections))
    (u0, v0, w0, d0), (u1, v1, w1, d1) = ends
    assert d0 > 1 and w0 > 0.0  # re-detected while moving, and slid
    assert np.array_equal(u0, u1) and np.array_equal(v0, v1) and w0 == w1 and d0 == d1
