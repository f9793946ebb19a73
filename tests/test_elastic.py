"""Elastic verification of the CST + joint system (spec sections 3 and 8).

Each test compares a measured number with an analytical or independently computed one.
"""
import numpy as np
import pytest

import warpfdem as wf
from warpfdem import linear, mesh

E, NU, RHO = 10e9, 0.25, 2500.0


def neo_hookean_stress(A, lam, mu):
    """Analytical Cauchy stress of the law for the uniform gradient F = I + A."""
    F = np.eye(2) + A
    J = np.linalg.det(F)
    B = F @ F.T
    return mu / J * (B - np.eye(2)) + 0.5 * lam * (J - 1.0 / J) * np.eye(2)


@pytest.mark.parametrize("plane", ["strain", "stress"])
def test_patch_uniform_strain_unstructured(device, plane):
    """Patch test on a gmsh mesh: a uniform strain is an exact equilibrium and gives the exact stress.

    Continuous (unbreakable) body: interior nodes are free, boundary nodes held at
    u = A X. Interior nodes start perturbed and relax (nodal damping) to equilibrium;
    the recovered strain must equal A to 1e-6 relative and every triangle's stress
    must equal the law's value for F = I + A (float64).
    """
    m = mesh.rectangle(0.01, 0.01, 0.0025, seed=3)
    mat = wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO)
    b = wf.ModelBuilder(plane=plane)
    b.add_body(m, b.add_material(mat), breakable=False)
    on_boundary = lambda X: (np.minimum(X[:, 0], 0.01 - X[:, 0]) < 1e-9) | (np.minimum(X[:, 1], 0.01 - X[:, 1]) < 1e-9)  # noqa: E731
    b.fix(on_boundary)
    model = b.finalize(device, "float64")
    X = model.layout.X
    A = np.array([[2e-4, -1e-4], [0.5e-4, -1.5e-4]])
    u_exact = X @ A.T
    interior = ~on_boundary(X)
    assert interior.sum() > 5
    rng = np.random.default_rng(0)
    u0 = u_exact.copy()
    u0[interior] += rng.normal(scale=1e-7, size=(interior.sum(), 2))
    st = model.state()
    st.set_displacement(u0)
    # near-critical mass damping of the lowest mode relaxes in a few thousand steps
    sol = wf.Solver(model, nodal_damping=2.0e5)
    sol.run(st, 6000, interval=2000)
    u = st.u.numpy()
    err = np.abs(u - u_exact).max() / np.abs(u_exact).max()
    assert err < 1e-6, f"relative displacement error {err:.2e}"
    lam, mu = mat.lame(plane)
    T = neo_hookean_stress(A, lam, mu)
    stress, _ = sol.triangle_fields(st)
    expect = np.array([T[0, 0], T[1, 1], T[0, 1]])
    rel = np.abs(stress - expect).max() / np.abs(expect).max()
    assert rel < 1e-6, f"relative stress error {rel:.2e}"


def test_rigid_rotation_90_degrees_no_stress(device):
    """A jointed body spun through 90 degrees: stresses stay below 1e-6 E, no joint damage.

    Free rotation at omega with initial velocity v = omega x r about the centroid. The
    centrifugal stress of a spinning square of side L is ~ rho omega^2 L^2 / 8, here
    ~2e-9 E, so any stress above 1e-6 E is a kinematic error (no objectivity) of the
    element or joint law, or integration drift of the rotating frame.
    """
    L = 0.004
    m = mesh.structured_rectangle(L, L, 3, 3, origin=(-L / 2, -L / 2))
    mat = wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO)
    b = wf.ModelBuilder()
    b.add_body(m, b.add_material(mat))
    model = b.finalize(device, "float64")
    X = model.layout.X
    omega = 400.0  # [rad/s]
    st = model.state()
    st.set_velocity(omega * np.stack([-X[:, 1], X[:, 0]], 1))
    sol = wf.Solver(model)
    steps = int(round(0.5 * np.pi / omega / sol.dt))
    sol.run(st, steps, interval=steps)
    x = st.positions()
    angle = np.arctan2(x[:, 1], x[:, 0]) - np.arctan2(X[:, 1], X[:, 0])
    angle = np.mean(np.mod(angle + np.pi, 2 * np.pi) - np.pi)
    assert abs(angle - 0.5 * np.pi) < 0.01, f"rotated {np.degrees(angle):.2f} deg"
    stress, _ = sol.triangle_fields(st)
    assert np.abs(stress).max() < 1e-6 * E, f"max |stress| = {np.abs(stress).max():.3e} Pa"
    assert st.damage.numpy().max() == 0.0


def test_p_wave_arrival_plane_strain(device):
    """Plane-strain P wave along a laterally confined bar arrives at x = L/2 at t = (L/2)/c_p within 2 %.

    c_p = sqrt((lambda + 2 mu)/rho). The left end is pushed with a velocity ramped over
    t_r (smooth step); top and bottom are rollers (uniaxial strain). Arrival is when the
    mean x velocity of the nodes at x = L/2 reaches half the imposed velocity; the ramp's
    half-amplitude point is at t_r/2, so the measured travel time is t_half - t_r/2.
    """
    Lb, Hb = 0.2, 0.005
    m = mesh.structured_rectangle(Lb, Hb, 160, 4)
    mat = wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO)
    lam, mu = mat.lame("strain")
    c_p = np.sqrt((lam + 2 * mu) / RHO)
    b = wf.ModelBuilder(plane="strain")
    b.add_body(m, b.add_material(mat), breakable=False)
    t_r = 2e-6
    b.fix(lambda X: (X[:, 1] < 1e-12) | (X[:, 1] > Hb - 1e-12), "y")
    v0 = 0.1
    b.prescribe_velocity(lambda X: X[:, 0] < 1e-12, (v0, 0.0), "x", program=b.add_program(0.0, t_r))
    model = b.finalize(device, "float64")
    X = model.layout.X
    probe = np.abs(X[:, 0] - Lb / 2) < 1e-9
    sol = wf.Solver(model)
    t_expect = (Lb / 2) / c_p
    chunk = 5
    times, vel = [], []
    st = model.state()
    while st.time < 1.5 * t_expect + t_r:
        sol.step(st, chunk)
        times.append(st.time)
        vel.append(st.v.numpy()[probe, 0].mean())
    times, vel = np.array(times), np.array(vel)
    k = np.argmax(vel >= 0.5 * v0)
    t_half = np.interp(0.5 * v0, vel[k - 1:k + 1], times[k - 1:k + 1])
    t_travel = t_half - t_r / 2
    assert abs(t_travel / t_expect - 1) < 0.02, f"travel {t_travel:.4e} s vs {t_expect:.4e} s"


def _stretch_scene(device, pf_factor, plane="strain", sigma=1e6):
    """Jointed block under a uniaxial fixed traction sigma on top; bottom on rollers, one pin."""
    W, H = 0.01, 0.02
    m = mesh.rectangle(W, H, 0.0025, seed=7)
    mat = wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO, fracture_penalty=pf_factor * E,
                      tensile_strength=50e6, cohesion=100e6)
    b = wf.ModelBuilder(plane=plane)
    b.add_body(m, b.add_material(mat))
    b.fix(lambda X: X[:, 1] < 1e-12, "y")
    b.fix(lambda X: (X[:, 1] < 1e-12) & (X[:, 0] < 1e-12), "x")
    ramp = 2e-5
    b.add_edge_traction(lambda P: P[:, 1] > H - 1e-12, (0.0, sigma), program=b.add_program(0.0, ramp))
    return b.finalize(device, "float64"), W, H, ramp


def _apparent_constants(X, u, W, H, sigma):
    """E' = sigma / eps_yy and nu' = -eps_xx / eps_yy from the boundary displacements."""
    top = X[:, 1] > H - 1e-12
    left = X[:, 0] < 1e-12
    right = X[:, 0] > W - 1e-12
    eps_y = u[top, 1].mean() / H
    eps_x = (u[right, 0].mean() - u[left, 0].mean()) / W
    return sigma / eps_y, -eps_x / eps_y


def test_jointed_block_stretch_matches_static_prediction(device):
    """Quasi-static stretch of an intact jointed block: E', nu' match the linear prediction within 0.5 %.

    Prediction: the linearised discrete system (CST stiffness + every joint at its initial
    penalty stiffness p_f/h, warpfdem.linear) solved statically for the same loads gives
    E'_pred, nu'_pred. With p_f = 10 E the joints lower E' by several per cent, so the
    test also checks that the compliance is there: E'_pred < E/(1-nu^2) by more than 2 %.
    The explicit run relaxes to equilibrium under nodal damping after the load ramp.
    """
    sigma = 1e6
    model, W, H, ramp = _stretch_scene(device, 10.0, sigma=sigma)
    X = model.layout.X
    fixed = linear.fixed_dofs(model)
    u_lin = linear.static_solve(model, fixed, linear.edge_load_forces(model))
    E_pred, nu_pred = _apparent_constants(X, u_lin, W, H, sigma)
    E_plane = E / (1 - NU ** 2)
    assert E_pred < 0.98 * E_plane, "joint compliance missing from the prediction"

    sol = wf.Solver(model, nodal_damping=1.5e5)
    st = model.state()
    steps = int(12 * ramp / sol.dt)
    sol.run(st, steps, interval=steps)
    E_sim, nu_sim = _apparent_constants(X, st.u.numpy(), W, H, sigma)
    assert abs(E_sim / E_pred - 1) < 0.005, f"E' sim {E_sim:.4e} vs prediction {E_pred:.4e}"
    assert abs(nu_sim / nu_pred - 1) < 0.005, f"nu' sim {nu_sim:.4f} vs prediction {nu_pred:.4f}"
    assert st.damage.numpy().max() == 0.0


def test_stiff_joints_recover_continuum_constants(device):
    """With p_f = 1000 E the jointed block behaves as the continuum: E' = E/(1-nu^2), nu' = nu/(1-nu) within 1 %.

    (linear static solve of the same jointed mesh; the explicit solver's agreement with
    that solve is the previous test). 3-D recovery: nu = nu'/(1+nu'), E = E'(1-nu^2).
    """
    model, W, H, _ = _stretch_scene(device, 1000.0)
    fixed = linear.fixed_dofs(model)
    u = linear.static_solve(model, fixed, linear.edge_load_forces(model))
    E_app, nu_app = _apparent_constants(model.layout.X, u, W, H, 1e6)
    nu3 = nu_app / (1 + nu_app)
    E3 = E_app * (1 - nu3 ** 2)
    assert abs(nu3 / NU - 1) < 0.01
    assert abs(E3 / E - 1) < 0.01
