"""Loads and constraints: gravity, follower pressure, point forces, edge tractions, rigid bodies."""
import numpy as np
import pytest

import warpfdem as wf
from warpfdem import linear, mesh

E, NU, RHO = 10e9, 0.25, 2500.0
MAT = wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO)


def _relax(model, steps_factor=1.0, alpha=2e5):
    sol = wf.Solver(model, nodal_damping=alpha)
    st = model.state()
    n = int(steps_factor * 6000)
    sol.run(st, n, interval=n)
    return sol, st


@pytest.mark.parametrize("breakable", [False, True])
def test_gravity_reaction_equals_weight(device, breakable):
    """Block on a fixed base under gravity: total base reaction = rho g W H within 0.1 % (after relaxation)."""
    W, H, g = 0.01, 0.01, 9.81
    b = wf.ModelBuilder(gravity=(0.0, -g))
    b.add_body(mesh.rectangle(W, H, 0.0025, seed=1), b.add_material(MAT), breakable=breakable)
    b.fix(lambda X: X[:, 1] < 1e-12)
    model = b.finalize(device, "float64")
    _, st = _relax(model)
    base = model.layout.X[:, 1] < 1e-12
    reaction = st.reaction.numpy()[base].sum(0)
    weight = RHO * g * W * H
    assert abs(reaction[1] / weight - 1) < 1e-3, f"reaction {reaction[1]:.6e} vs weight {weight:.6e}"
    assert abs(reaction[0]) < 1e-3 * weight


def test_follower_pressure_gives_hydrostatic_stress(device):
    """A free square under follower pressure p on all sides: sigma_xx = sigma_yy = -p, sigma_xy = 0 within 0.1 %.

    (finite strain: the law's stress under pressure p; with p = 1e-4 E the difference
    between Cauchy stress on the current and reference areas is ~1e-4, inside the tolerance)
    """
    p = 1e6
    b = wf.ModelBuilder()
    b.add_body(mesh.rectangle(0.01, 0.01, 0.0025, seed=4), b.add_material(MAT), breakable=False)
    b.add_edge_pressure(None, p, program=b.add_program(0.0, 2e-6))
    model = b.finalize(device, "float64")
    sol, st = _relax(model)
    stress, _ = sol.triangle_fields(st)
    assert np.abs(stress[:, 0] / -p - 1).max() < 1e-3
    assert np.abs(stress[:, 1] / -p - 1).max() < 1e-3
    assert np.abs(stress[:, 2]).max() < 1e-3 * p
    assert np.abs(st.v.numpy()).max() < 1e-3, "pressure on a closed boundary must not drive rigid motion"


def test_follower_pressure_follows_rotation(device):
    """Rotating the body rotates the pressure forces with it (the follower load), fixed tractions do not rotate."""
    p, theta = 1e6, 0.7
    R = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])

    def first_step_accel(rotate, kind):
        b = wf.ModelBuilder()
        b.add_body(mesh.structured_rectangle(0.01, 0.01, 2, 2), b.add_material(MAT), breakable=False)
        top = lambda P: P[:, 1] > 0.01 - 1e-12  # noqa: E731
        if kind == "pressure":
            b.add_edge_pressure(top, p)
        else:
            b.add_edge_traction(top, (0.0, -p))
        model = b.finalize(device, "float64")
        st = model.state()
        X = model.layout.X
        if rotate:
            st.set_displacement(X @ R.T - X)
        sol = wf.Solver(model)
        sol.step(st, 1)
        return st.v.numpy() / sol.dt * model.layout.mass[:, None]  # force on each node [N/m]

    f0 = first_step_accel(False, "pressure")
    f1 = first_step_accel(True, "pressure")
    assert np.allclose(f1, f0 @ R.T, rtol=0, atol=1e-9 * p * 0.01)
    t0 = first_step_accel(False, "traction")
    t1 = first_step_accel(True, "traction")
    assert np.allclose(t1, t0, rtol=0, atol=1e-9 * p * 0.01)
    assert abs(f0[:, 1].sum() + p * 0.01) < 1e-9 * p * 0.01


def test_point_force_and_traction_match_static_solve(device):
    """Jointed block, bottom fixed, a point force on a top corner plus a shear traction on the top edge.

    The explicit run relaxed under damping matches the linear static solve of the same
    discrete system (warpfdem.linear) within 0.5 % of the largest displacement.
    """
    W, H = 0.01, 0.02
    b = wf.ModelBuilder()
    b.add_body(mesh.rectangle(W, H, 0.0025, seed=9), b.add_material(wf.Material(
        youngs_modulus=E, poisson_ratio=NU, density=RHO, tensile_strength=1e9, cohesion=1e9)))
    b.fix(lambda X: X[:, 1] < 1e-12)
    b.add_point_force(lambda X: (X[:, 1] > H - 1e-12) & (X[:, 0] > W - 1e-12), (-2e3, 1e3),
                      program=b.add_program(0.0, 2e-5))
    b.add_edge_traction(lambda P: P[:, 1] > H - 1e-12, (2e5, 0.0), program=b.add_program(0.0, 2e-5))
    model = b.finalize(device, "float64")
    fixed = linear.fixed_dofs(model)
    u_lin = linear.static_solve(model, fixed, linear.edge_load_forces(model))
    _, st = _relax(model, steps_factor=4.0, alpha=1e5)
    u = st.u.numpy()
    err = np.abs(u - u_lin).max() / np.abs(u_lin).max()
    assert err < 5e-3, f"relative displacement difference {err:.2e}"
    total = linear.edge_load_forces(model).sum(0)
    assert np.allclose(total, [-2e3 + 2e5 * W, 1e3], rtol=1e-12)


def test_rigid_body_follows_its_programme(device):
    """A rigid body moves exactly as prescribed (smooth ramp, then constant velocity); its triangles carry no stress."""
    v, ramp = (0.3, -0.1), 1e-5
    b = wf.ModelBuilder()
    mid = b.add_material(MAT)
    b.add_body(mesh.structured_rectangle(0.01, 0.01, 2, 2), mid)
    prog = b.add_program(0.0, ramp)
    b.add_body(mesh.structured_rectangle(0.01, 0.002, 2, 1, origin=(0.0, 0.02)), mid, rigid=True, velocity=v, program=prog)
    model = b.finalize(device, "float64")
    sol = wf.Solver(model)
    st = model.state()
    n = int(3 * ramp / sol.dt)
    sol.run(st, n, interval=n)
    t = st.time
    # displacement of a cosine ramp then hold: v (t - ramp/2) for t >= ramp
    expect = np.array(v) * (t - ramp / 2)
    rigid = model.layout.node_bc == 3
    u = st.u.numpy()[rigid]
    assert np.allclose(u, expect, rtol=2e-3, atol=0), f"{u[0]} vs {expect}"
    stress, _ = sol.triangle_fields(st)
    assert np.abs(stress[model.layout.tri_kind == 2]).max() == 0.0
