"""Batched lab tests (warpfdem.lab.LabRun with K > 1): K specimens side by side in one model give, per
specimen, what the single runs of the same candidates give; spacing and shared-solver checks."""
import numpy as np
import pytest

from warpfdem import lab
from warpfdem.errors import ConfigError
from warpfdem.kernels.step import TRI_HAS_BC

MAT = dict(density=2200.0, youngs_modulus=23e9, poisson_ratio=0.21, tensile_strength=6e6, cohesion=20e6,
           internal_friction_deg=32.0, mode1_energy=10.0, mode2_energy=50.0, damping=0.1)


def cfg_for(kind, device, precision="float64", time_step=0.0, **material):
    data = dict(
        test=dict(kind=kind, width=0.02, height=0.04, diameter=0.02, platen_velocity=0.2, platen_friction_deg=5.0),
        mesh=dict(element_size=0.004, seed=1), material=dict(MAT, **material),
        solver=dict(device=device, precision=precision, time_step=time_step),
        output=dict(pictures=False, progress=False, snapshots=0, history_points=60, checkpoint_every=0))
    return lab.validate_config(data)


def test_batch_matches_single_runs(device, tmp_path):
    """Three candidates (two UCS materials and a BD) in one model: per specimen, peak, peak strain, E and the
    broken-joint count of the single run of the same candidate with the batch's time step and interval.

    In float64 on the CPU the kernels are per triangle and per joint, so the only difference is the
    order of the contact sums: the peaks agree to 1e-9 there (on CUDA, float32 atomics: 1e-4 of the
    peak). The batch's step is the minimum over its candidates (the stiffest one's), which the single
    runs are given explicitly. Both use one fixed history interval.
    """
    cands = [("ucs", dict(cohesion=14e6)), ("ucs", dict(cohesion=20e6, youngs_modulus=30e9)),
             ("bd", dict(tensile_strength=5e6))]
    cfgs = [cfg_for(kind, device, **m) for kind, m in cands]
    interval = 100
    res = lab.run_batch(cfgs, interval=interval, out_dirs=[str(tmp_path / f"b{i}") for i in range(3)])
    dt = res[0].time_step
    assert all(r.batch["size"] == 3 and r.time_step == dt and r.batch["interval"] == interval for r in res)
    rtol = 1e-9 if device == "cpu" else 1e-4
    for (kind, m), r in zip(cands, res):
        single = lab.run_lab(cfg_for(kind, device, time_step=dt, **m), out_dir=str(tmp_path / kind),
                             interval=interval)
        assert r.status == single.status == "complete"
        assert r.steps == single.steps and r.triangles == single.triangles and r.joints == single.joints
        for key in ("peak_stress", "peak_strain", "youngs_modulus"):
            if np.isfinite(getattr(single, key)):
                assert getattr(r, key) == pytest.approx(getattr(single, key), rel=rtol), key
        assert r.broken_joints["total"] == single.broken_joints["total"] == r.crack_events
    # the candidates differ: each specimen answered for its own material
    assert res[0].peak_stress < 0.9 * res[1].peak_stress
    for name in ("summary.json", "history.csv", "crack_events.csv"):
        assert (tmp_path / "b2" / name).exists()


def test_batch_refuses_touching_specimens_and_mixed_solvers(caplog):
    cfgs = [cfg_for("ucs", "cpu"), cfg_for("ucs", "cpu")]
    with pytest.raises(lab.BatchError, match="increase the gap"):
        lab.run_batch(cfgs, gap=0.0)
    # respace: the batch runs again with a wider gap (and says so) instead of ending on it
    res = lab.run_batch(cfgs, gap=0.0, respace=1)
    assert [r.status for r in res] == ["complete"] * 2 and res[0].batch["gap"] > 0.02
    assert "running the batch again with a gap of" in caplog.text
    mixed = [cfg_for("ucs", "cpu"), cfg_for("ucs", "cpu", precision="float32")]
    with pytest.raises(ConfigError, match="solver.precision"):
        lab.LabRun(mixed)


def test_a_stopped_batch_specimen_is_held_where_it_stands():
    """A weak and a strong UCS in one batch: when the weak one's test ends it is fixed (Control.fix), so
    while the strong one runs on its nodes stay exactly where they stood, its joints do not change, and
    the batch's energy balance holds (its kinetic energy left as reaction work). Without the fix the
    halted specimen rings on (velocities of order its platen speed) and its crack keeps growing. The
    weak specimen's triangles read prescribed velocities only from then on (the CPU's chunked step
    takes a slower path for such triangles: flagging a whole batch from the start cost 37 %)."""
    cfgs = [cfg_for("ucs", "cpu", cohesion=8e6), cfg_for("ucs", "cpu", cohesion=30e6)]
    run = lab.LabRun(cfgs, interval=100)
    weak, strong = run.run()
    assert weak.status == strong.status == "complete" and weak.steps < 0.8 * strong.steps
    nodes = run._slot_nodes[0]
    st = run.state
    assert np.all(st.v.numpy()[nodes] == 0.0)
    tr = run.tracks[0]
    js_end = st.joint_state.numpy()[run.specimens[0].joints]
    assert np.array_equal(js_end, tr.final_js)
    assert abs(strong.energy_balance_error) < 1e-4
    # the Control, not the Model, changed: the stopped specimens' split triangles (both, once the strong one
    # ended too) read prescribed velocities; the Model's flags are as built (none: a UCS's split triangles
    # touch no platen node)
    ctl, model = run.solver.control, run.model
    flagged = np.nonzero(ctl.tri_info.numpy() & TRI_HAS_BC)[0]
    stopped = np.concatenate(run._slot_nodes)
    assert np.array_equal(flagged, np.unique(stopped[stopped < 3 * model.n_split] // 3))
    assert np.array_equal(model.tri_info.numpy() & TRI_HAS_BC, model.layout.tri_flags & TRI_HAS_BC)
    assert not (model.layout.tri_flags & TRI_HAS_BC).any()


def test_adaptive_batch_keeps_each_specimens_own_rows(tmp_path):
    """With adaptive history intervals a batch stops at the nearest next row of its specimens and
    measures only those due, so each specimen gets the rows (steps) of its own single run: the same
    row count, row steps and peak (float64 CPU: the contact sums' order aside, 1e-9). Measuring every
    specimen at every batch row gave the weak one the strong one's near-peak rows as well."""
    cands = [dict(cohesion=8e6), dict(cohesion=30e6)]
    cfgs = [cfg_for("ucs", "cpu", **m) for m in cands]
    run = lab.LabRun(cfgs)
    res = run.run()
    dt = res[0].time_step
    for i, (m, r) in enumerate(zip(cands, res)):
        single = lab.LabRun([cfg_for("ucs", "cpu", time_step=dt, **m)], out_dirs=[str(tmp_path / f"s{i}")])
        s = single.run()[0]
        assert r.status == s.status == "complete" and r.history_rows == s.history_rows
        assert [row["step"] for row in run.tracks[i].rows] == [row["step"] for row in single.tracks[0].rows]
        assert r.peak_stress == pytest.approx(s.peak_stress, rel=1e-9)
