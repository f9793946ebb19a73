"""The fused split step (kernels/fused.py) against the Solver's joint_forces + split_step.

Both sides of a joint evaluate the same law on the same inputs (u^n and D^n from the
buffers of the step before), so the fused step must give the Solver's numbers bit for bit:
displacements, velocities, reactions, work, damage and breakage, over a run in which
joints soften and break (so that the damage buffers' stale flags, the in-place breakage
and an odd step count are all exercised).
"""
import numpy as np
import pytest

from warpfdem import ConfigError, Material, ModelBuilder, Solver
from warpfdem.fused import FusedStepper
from warpfdem.kernels.joints import JOINT_INTACT
from warpfdem.mesh import structured_rectangle

W, H = 0.02, 0.02  # block [m]: 20 x 20 cells of 1 mm, 800 triangles


def _scene(device, precision):
    """A block pulled apart fast from a pre-strain at 90 % of f_t / E: joints soften within a
    few tens of steps and a crack opens across the block."""
    mat = Material(damping=0.1)
    b = ModelBuilder(plane="strain")
    b.add_body(structured_rectangle(W, H, 20, 20), b.add_material(mat), breakable=True)
    b.fix(lambda X: X[:, 1] < 1e-9)
    b.prescribe_velocity(lambda X: X[:, 1] > H - 1e-9, (0.0, 10.0), "y")
    model = b.finalize(device, precision)
    solver = Solver(model, track_work=True, use_graphs=False)
    state = model.state()
    X = model.layout.X
    eps0 = 0.9 * mat.tensile_strength / mat.youngs_modulus
    state.set_displacement(np.stack([np.zeros(len(X)), eps0 * X[:, 1]], 1))
    state.set_velocity(np.stack([np.zeros(len(X)), 10.0 * X[:, 1] / H], 1))
    return model, solver, state


def _snapshot(state, damage):
    return dict(u=state.u.numpy(), v=state.v.numpy(), reaction=state.reaction.numpy(), work=state.work.numpy(),
                damage=damage, joint_state=state.joint_state.numpy(), mode_ratio=state.mode_ratio.numpy(),
                time=state.clock_time.numpy(), step=state.clock_step.numpy())


@pytest.mark.parametrize("precision", ["float32", "float64"])
@pytest.mark.parametrize("variant", ["fused_step", "fused_step_loop"])
def test_fused_step_matches_the_solver_bit_for_bit(device, precision, variant):
    steps = (40, 41, 120)  # the middle chunk is odd: the copy-back and the damage settle run
    model, solver, ref = _scene(device, precision)
    _, _, st = _scene(device, precision)
    fused = FusedStepper(solver, st, variant)
    for n in steps:
        solver.step(ref, n)
        fused.step(n)
    fused.settle()
    a, b = _snapshot(ref, ref.damage.numpy()), _snapshot(st, fused.damage())
    js = a["joint_state"][: model.n_joints]
    broken = int((js != JOINT_INTACT).sum())
    softening = int((a["damage"][: model.n_joints].max(axis=1) > 0).sum())
    assert broken >= 20 and softening > broken, (broken, softening)  # the run exercises damage and breakage
    for name in a:
        assert a[name].dtype == b[name].dtype and a[name].shape == b[name].shape, name
        same = np.array_equal(a[name].view(np.uint8), b[name].view(np.uint8))
        assert same, f"{name}: {np.abs(a[name].astype(float) - b[name].astype(float)).max()}"


def test_fused_step_refuses_what_it_does_not_cover():
    b = ModelBuilder(plane="strain")
    b.add_body(structured_rectangle(W, H, 4, 4), b.add_material(Material()), breakable=True)
    b.add_edge_traction(lambda X: X[:, 0] < 1e-9, (1e6, 0.0))
    model = b.finalize("cpu", "float32")
    solver = Solver(model)
    with pytest.raises(ConfigError, match="fused step"):
        FusedStepper(solver, model.state())
