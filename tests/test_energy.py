"""Energy accounting: conservation without damping, monotone decay with it, balance of work."""
import numpy as np

import warpfdem as wf
from warpfdem import mesh

E, NU, RHO = 10e9, 0.25, 2500.0


def _vibrating_block(device, damping=0.0, precision="float64"):
    """Free jointed block with a smooth initial velocity field (joints stay in the elastic branch)."""
    m = mesh.rectangle(0.01, 0.01, 0.002, seed=11)
    mat = wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO, damping=damping)
    b = wf.ModelBuilder()
    b.add_body(m, b.add_material(mat))
    model = b.finalize(device, precision)
    X = model.layout.X - 0.005
    st = model.state()
    # a shear-and-stretch mode with zero net momentum: v ~ 0.05 m/s gives strains ~1e-5
    st.set_velocity(0.05 * np.stack([np.sin(np.pi * X[:, 1] / 0.01), X[:, 0] / 0.005], 1))
    return model, st


def total_mechanical(e):
    return e["kinetic"] + e["elastic"] + e["joint_elastic"]


def test_undamped_vibration_conserves_energy(device):
    """No damping: kinetic + elastic + joint energy drifts < 0.5 % over 10^4 steps; work balance closes."""
    model, st = _vibrating_block(device)
    sol = wf.Solver(model)
    samples = []
    sol.run(st, 10_000, interval=500, callback=lambda s: samples.append(total_mechanical(sol.energies(s))))
    e0 = st.initial_energy
    drift = np.abs(np.array(samples) - e0).max() / e0
    assert drift < 0.005, f"energy drift {drift:.3e}"
    e = sol.energies(st)
    assert e["balance_error"] < 0.005
    assert st.damage.numpy().max() == 0.0, "joints must stay undamaged in this test"


def test_damped_vibration_never_gains_energy(device):
    """Element viscous damping (beta = 0.5): total energy is non-increasing and the dissipated share is accounted."""
    model, st = _vibrating_block(device, damping=0.5)
    sol = wf.Solver(model)
    samples = []
    sol.run(st, 5000, interval=100, callback=lambda s: samples.append(total_mechanical(sol.energies(s))))
    s = np.array([st.initial_energy] + samples)
    rises = np.diff(s)
    assert rises.max() <= 1e-9 * s[0], f"energy rose by {rises.max() / s[0]:.2e} of E0"
    assert s[-1] < 0.9 * s[0], "damping should have removed energy"
    e = sol.energies(st)
    assert e["damping"] > 0
    assert e["balance_error"] < 0.005, f"balance error {e['balance_error']:.3e}"


def test_nodal_damping_dissipation_accounted(device):
    """Mass-proportional nodal damping: the dissipated energy closes the balance to 0.5 %."""
    model, st = _vibrating_block(device)
    sol = wf.Solver(model, nodal_damping=2e4)
    sol.run(st, 4000, interval=4000)
    e = sol.energies(st)
    assert e["damping"] > 0.3 * st.initial_energy
    assert e["balance_error"] < 0.005, f"balance error {e['balance_error']:.3e}"


def test_balance_counts_energy_stored_in_joints_at_the_start(device):
    """A run that starts with a pre-compressed joint: the initial joint energy is counted once (balance < 0.5 %).

    Counted twice the error would be ~100 % of the initial energy (it was 38 % before the
    fix). Two triangles ring in their highest mode, where the half-step energy measure is
    off by O((omega dt)^2): 2.7 % at the default step, 0.03 % at a quarter of it (used here).
    """
    b = wf.ModelBuilder()
    b.add_body(mesh.structured_rectangle(2e-3, 2e-3, 1, 1, pattern="right"), b.add_material(
        wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO)))
    model = b.finalize(device, "float64")
    st = model.state()
    u = np.zeros((model.n_nodes, 2))
    u[:3] = (-0.7e-7, 0.7e-7)  # the first triangle pushed 1e-7 m into the second, across the diagonal
    st.set_displacement(u)
    sol = wf.Solver(model, safety=0.2)
    sol.run(st, 8000, interval=2000)
    e = sol.energies(st)
    assert st.initial_joint_energy > 0.1 * st.initial_energy
    assert e["balance_error"] < 5e-3, f"balance error {e['balance_error']:.3e}"


def test_work_sums_over_many_thread_blocks(device):
    """A block of 960 split triangles (on CUDA, 3.75 thread blocks of split_step: the last one
    part padding) pulled at the top in float32: the external work, summed per block, closes
    the energy balance to 0.2 %; a block sum that lost lanes, or counted padding lanes, would not."""
    b = wf.ModelBuilder()
    W, H = 0.024, 0.02
    b.add_body(mesh.structured_rectangle(W, H, 24, 20, pattern="right"), b.add_material(
        wf.Material(youngs_modulus=E, poisson_ratio=NU, density=RHO, damping=0.1)))
    b.fix(lambda X: X[:, 1] < 1e-9)
    b.prescribe_velocity(lambda X: X[:, 1] > H - 1e-9, (0.0, 0.02), components="y")
    model = b.finalize(device, "float32")
    assert model.n_split == 960
    st = model.state()
    sol = wf.Solver(model)
    sol.run(st, 3000, interval=1000)
    e = sol.energies(st)
    assert e["external_work"] > 0 and e["elastic"] > 0.3 * e["external_work"]
    assert e["balance_error"] < 2e-3, f"balance error {e['balance_error']:.3e}"
