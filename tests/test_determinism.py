"""Deterministic mode (Solver(deterministic=True), config solver.deterministic): bit-identical reruns.

Scene: a weak-jointed breakable block (structured 5 x 5 cells, 50 split triangles, 65
joints) thrown at 30 m/s against a rigid wall with phi_f = 30 deg, so joints break,
fragments collide and slide (couple contact, broken-joint face contact and friction all
active). References:
- two deterministic runs give bit-identical u, v, damage, joint states, slip histories and
  friction work (the point of the mode), on every device;
- on the CPU the fast mode gives the very same bits (every launch is sequential there and
  the fixed-order sums add in the atomics' order), so the mode costs no accuracy;
- with the couple list sorted by key (what the mode does on CUDA) the CPU run differs
  only by the reordering of float sums: |du| <= 1e-6 max|u| (float64; measured 1.6e-12
  relative after 3000 steps);
- the scene is contact-heavy: >= 50 % of the joints break and friction dissipates >= 5 %
  of the initial kinetic energy (measured 100 % and 0.52 KE0, float32).
On CUDA the fast mode's run-to-run difference is printed, not asserted (float atomics may or
may not reorder on a given run).
"""
import numpy as np
import pytest
import warp as wp

import warpfdem as wf
from warpfdem import mesh

wp.config.quiet = True

STEPS = 2000
WEAK = dict(tensile_strength=1e5, cohesion=2e5, mode1_energy=0.1, mode2_energy=0.5)


def _run(device, deterministic, precision="float32", sort_couples=None, steps=STEPS):
    blk = mesh.structured_rectangle(0.01, 0.01, 5, 5, origin=(-0.0101, -0.005))
    wall = mesh.structured_rectangle(0.004, 0.03, 2, 6, origin=(0.0, -0.015))
    mat = wf.Material(youngs_modulus=10e9, poisson_ratio=0.25, density=2500.0, fracture_friction_deg=30.0, **WEAK)
    b = wf.ModelBuilder()
    mid = b.add_material(mat)
    b.add_body(blk, mid, breakable=True)
    b.add_body(wall, mid, rigid=True, velocity=(0.0, 0.0))
    model = b.finalize(device, precision)
    st = model.state()
    v = np.zeros((model.n_nodes, 2))
    v[: 3 * model.n_split, 0] = 30.0
    st.set_velocity(v)
    ke0 = 0.5 * float((model.layout.mass * (v ** 2).sum(1)).sum())
    contact = True if sort_couples is None else dict(sort_couples=sort_couples)
    sol = wf.Solver(model, contact=contact, deterministic=deterministic)
    sol.run(st, steps, interval=500)
    c = sol.contact
    n = c.bp.n_couples
    return dict(u=st.u.numpy(), v=st.v.numpy(), damage=st.damage.numpy(), joint_state=st.joint_state.numpy(),
                joint_slip=c.joint_slip.numpy(), slip=c.slip.numpy()[:n], couples=c.bp.couple_list.numpy()[:n],
                friction=c.friction_dissipation(), ke0=ke0, n_triangles=model.n_triangles)


FIELDS = ("u", "v", "damage", "joint_state", "joint_slip", "slip", "couples")


def _identical(a, b):
    return all(np.array_equal(a[k], b[k]) for k in FIELDS) and a["friction"] == b["friction"]


def test_deterministic_reruns_are_bit_identical(device):
    a = _run(device, True)
    b = _run(device, True)
    broken = float((a["joint_state"] != 0).mean())
    assert broken >= 0.5, f"only {broken:.0%} of the joints broke: not the contact-heavy scene"
    assert a["friction"] >= 0.05 * a["ke0"], f"friction took only {a['friction'] / a['ke0']:.3f} KE0"
    for k in FIELDS:
        assert np.array_equal(a[k], b[k]), f"deterministic reruns differ in {k}"
    assert a["friction"] == b["friction"]
    if wp.get_device(device).is_cpu:
        fast = _run(device, False)
        for k in FIELDS:
            assert np.array_equal(a[k], fast[k]), f"on the CPU the fast mode differs in {k}"
        # the same terms, grouped differently: the fast mode adds each lane's (each joint's)
        # friction work into a slot, the deterministic mode sums the couples one by one
        assert a["friction"] == pytest.approx(fast["friction"], rel=1e-12, abs=0.0)
    else:
        f1, f2 = _run(device, False), _run(device, False)
        du = float(np.abs(f1["u"] - f2["u"]).max())
        print(f"\n{device}: fast-mode reruns {'identical' if _identical(f1, f2) else 'differ'} "
              f"(max |du| = {du:.3e} m); deterministic vs fast max |du| = {np.abs(a['u'] - f1['u']).max():.3e} m")


def test_sorted_couple_list_changes_only_the_summation_order(device):
    if not wp.get_device(device).is_cpu:
        pytest.skip("the CPU reference: on CUDA the list is always sorted in deterministic mode")
    plain = _run(device, True, precision="float64", sort_couples=False, steps=1500)
    srt = _run(device, True, precision="float64", sort_couples=True, steps=1500)
    keys = srt["couples"][:, 0].astype(np.int64) * srt["n_triangles"] + srt["couples"][:, 1]
    assert len(keys) > 0 and np.all(np.diff(keys) > 0), "the sorted list must be strictly ascending by key"
    assert len(keys) == len(plain["couples"]) and set(map(tuple, plain["couples"])) == set(map(tuple, srt["couples"]))
    scale = float(np.abs(plain["u"]).max())
    assert np.abs(plain["u"] - srt["u"]).max() <= 1e-6 * scale
    assert np.array_equal(plain["joint_state"] != 0, srt["joint_state"] != 0)
