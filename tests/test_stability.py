"""Stable time step: the bound, the automatic choice on hard cases, refusal and blow-up detection."""
import numpy as np
import pytest

import warpfdem as wf
from warpfdem import linear, mesh
from warpfdem.timestep import DEFAULT_SAFETY

E, NU, RHO = 10e9, 0.25, 2500.0


def sliver_mesh():
    """Right triangles of aspect ratio ~50 (legs 25 mm x 0.5 mm)."""
    m = mesh.structured_rectangle(0.05, 0.004, 2, 8, pattern="right")
    q = mesh.mesh_quality(m)
    assert q.aspect_ratio.max() > 49
    return m


def build(m, pf_factor=10.0, damping=0.0, nu=NU, breakable=True, device="cpu", compress=0.0, H=None):
    mat = wf.Material(youngs_modulus=E, poisson_ratio=nu, density=RHO, fracture_penalty=pf_factor * E,
                      damping=damping, tensile_strength=1e9, cohesion=1e9)
    b = wf.ModelBuilder()
    b.add_body(m, b.add_material(mat), breakable=breakable)
    if compress:
        top = m.points[:, 1].max()
        b.fix(lambda X: X[:, 1] < 1e-12, "y")
        b.fix(lambda X: (X[:, 1] < 1e-12) & (X[:, 0] < 1e-12), "x")
        b.prescribe_velocity(lambda X: X[:, 1] > top - 1e-12, (0.0, -compress), "y", program=b.add_program(0, 1e-6))
    return b.finalize(device, "float64")


@pytest.mark.parametrize("case", ["gmsh", "sliver", "stiff_penalty", "nu049", "damped"])
def test_critical_step_bounds_the_exact_limit(case):
    """dt_crit (Gershgorin) <= 2/omega_max of the assembled system, and not below 0.3 of it.

    omega_max from scipy's Lanczos on M^-1/2 K M^-1/2 (warpfdem.linear): an independent
    computation of the exact linear stability limit of central differences.
    """
    m = {"gmsh": lambda: mesh.rectangle(0.01, 0.01, 0.002, seed=5), "sliver": sliver_mesh,
         "stiff_penalty": lambda: mesh.rectangle(0.01, 0.01, 0.002, seed=5),
         "nu049": lambda: mesh.rectangle(0.01, 0.01, 0.002, seed=5),
         "damped": lambda: mesh.rectangle(0.01, 0.01, 0.002, seed=5)}[case]()
    model = build(m, pf_factor=1000.0 if case == "stiff_penalty" else 10.0, nu=0.49 if case == "nu049" else NU)
    sol = wf.Solver(model)
    exact = 2.0 / linear.max_frequency(model)
    assert sol.dt_critical <= exact * (1 + 1e-9), f"bound {sol.dt_critical:.3e} above exact {exact:.3e}"
    assert sol.dt_critical >= 0.3 * exact, f"bound {sol.dt_critical:.3e} far below exact {exact:.3e}"


def test_viscous_damping_shortens_the_step():
    """Element viscous damping lowers the limit by 2/omega (sqrt(1 + xi^2) - xi)."""
    m = mesh.rectangle(0.01, 0.01, 0.002, seed=5)
    dt0 = wf.Solver(build(m)).dt_critical
    dt1 = wf.Solver(build(m, damping=1.0)).dt_critical
    assert dt1 < 0.8 * dt0


@pytest.mark.parametrize("case", ["sliver_stiff", "nu049"])
def test_hard_case_runs_at_automatic_step(device, case):
    """Penalty 1000 E with aspect-50 slivers, or nu = 0.49, compressed hard: stable and energy-consistent.

    The block is squeezed at 2 m/s; the default safety factor (DEFAULT_SAFETY of the
    Gershgorin limit) must keep the run finite with a closed energy balance (< 1 %).
    This is the test that fixes DEFAULT_SAFETY: at 1.0 the compressive stiffening of the
    sliver case is close to the limit (see test_safety_margin).
    """
    if case == "sliver_stiff":
        model = build(sliver_mesh(), pf_factor=1000.0, compress=2.0, device=device)
    else:
        model = build(mesh.rectangle(0.01, 0.01, 0.002, seed=5), nu=0.49, compress=2.0, device=device)
    sol = wf.Solver(model)
    st = model.state()
    sol.run(st, 3000, interval=1000)
    e = sol.energies(st)
    assert np.isfinite(st.u.numpy()).all()
    assert e["balance_error"] < 0.01, f"balance error {e['balance_error']:.3e}"
    assert e["external_work"] > 0


def test_requested_step_above_limit_is_refused():
    model = build(mesh.rectangle(0.01, 0.01, 0.002, seed=5))
    limit = wf.Solver(model).dt_critical
    with pytest.raises(wf.TimeStepError, match=f"{limit:.4g}"):
        wf.Solver(model, time_step=1.5 * limit)
    assert wf.Solver(model, time_step=0.5 * limit).dt == 0.5 * limit


def test_forced_unstable_step_stops_with_blowup_error(device):
    """3x the critical step (test-only override) ends in BlowUpError naming step and place, not NaN output."""
    model = build(mesh.rectangle(0.01, 0.01, 0.002, seed=5), compress=1.0, device=device)
    sol = wf.Solver(model, time_step=3.0 * wf.Solver(model).dt_critical, allow_unstable_time_step=True)
    st = model.state()
    with pytest.raises(wf.BlowUpError) as info:
        sol.run(st, 20000, interval=200)
    err = info.value
    assert err.step is not None and err.step < 20000
    assert "step" in str(err) and "stable limit" in str(err)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_node_is_reported_as_such(device, bad):
    """A NaN or infinite velocity on one node: the next step's check names a non-finite state (not a runaway)."""
    model = build(mesh.rectangle(0.01, 0.01, 0.002, seed=5), device=device)
    sol = wf.Solver(model)
    st = model.state()
    v = np.zeros((model.n_nodes, 2))
    v[model.n_nodes // 2, 1] = bad
    st.set_velocity(v)
    sol.step(st, 1)
    with pytest.raises(wf.BlowUpError, match="non-finite displacement or velocity"):
        sol.check(st)


def test_safety_margin(device):
    """The sliver case compressed to ~10 % strain stays stable at DEFAULT_SAFETY and at 1.0 x the bound.

    Records the margin that DEFAULT_SAFETY keeps: Gershgorin already over-estimates
    omega_max (test_critical_step_bounds_the_exact_limit), the remaining factor covers the
    stiffening of compressed elements (J < 1) and penalty overlap.
    """
    for safety in (DEFAULT_SAFETY, 1.0):
        model = build(sliver_mesh(), pf_factor=1000.0, compress=20.0, device=device)
        sol = wf.Solver(model, safety=safety)
        st = model.state()
        steps = int(0.1 * 0.004 / 20.0 / sol.dt)
        sol.run(st, steps, interval=steps)
        assert np.isfinite(st.u.numpy()).all()
