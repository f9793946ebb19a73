"""float32 against float64 on the same run: differences measured and bounded."""
import numpy as np

import warpfdem as wf
from warpfdem import mesh

E = 20e9


def _run(device, precision):
    """A jointed block at mm scale, offset to x ~ 5 cm, stretched at 0.02 m/s.

    The offset puts coordinates at ~5e-2 m while joint openings are ~1e-8 m: the case
    that motivates storing u relative to X.
    """
    m = mesh.rectangle(0.005, 0.01, 0.0015, seed=2, origin=(0.05, 0.05))
    mat = wf.Material(youngs_modulus=E, poisson_ratio=0.2, density=2400, tensile_strength=5e6,
                      cohesion=15e6, mode1_energy=20, mode2_energy=100)
    b = wf.ModelBuilder()
    b.add_body(m, b.add_material(mat))
    b.fix(lambda X: X[:, 1] < 0.05 + 1e-12, "y")
    b.fix(lambda X: (X[:, 1] < 0.05 + 1e-12) & (X[:, 0] < 0.05 + 1e-12), "x")
    b.prescribe_velocity(lambda X: X[:, 1] > 0.06 - 1e-12, (0.0, 0.02), "y", program=b.add_program(0, 2e-6))
    model = b.finalize(device, precision)
    sol = wf.Solver(model, time_step=wf.Solver(b.finalize("cpu", "float64")).dt)
    st = model.state()
    sol.run(st, 3000, interval=3000)
    stress, _ = sol.triangle_fields(st)
    return st.u.numpy().astype(np.float64), stress, sol.energies(st), st.damage.numpy().astype(np.float64)


def test_float32_matches_float64(device):
    """Same run, same dt, both precisions: bounded relative differences (to the field maximum).

    Measured on the CPU: displacement 2e-6, stress 1e-5, elastic energy 2e-6. The bounds
    (1e-4, 1e-3, 1e-3) leave room for other devices' rounding but would catch positions
    stored as x in float32 (differences ~1e-9 m in 1e-6 m displacements: 1e-3).
    """
    u64, s64, e64, d64 = _run(device, "float64")
    u32, s32, e32, d32 = _run(device, "float32")
    du = np.abs(u32 - u64).max() / np.abs(u64).max()
    ds = np.abs(s32 - s64).max() / np.abs(s64).max()
    de = abs(e32["elastic"] - e64["elastic"]) / e64["elastic"]
    print(f"float32 vs float64: displacement {du:.2e}, stress {ds:.2e}, elastic energy {de:.2e}")
    assert du < 1e-4
    assert ds < 1e-3
    assert de < 1e-3
    assert np.abs(d32 - d64).max() < 1e-3
