"""Laboratory tests (spec section 6, warpfdem.lab): BD elastic stage and splitting, UCS elastic constants and
peak, biaxial; the run loop's stops, history spacing, snapshots and crack events; the ISRM measures."""
import dataclasses
import math

import numpy as np
import pytest

import warpfdem as wf
from warpfdem import calibrate, lab
from warpfdem.lab import measure

MORTAR = dict(density=2200.0, youngs_modulus=26e9, poisson_ratio=0.2, tensile_strength=6e6, cohesion=22e6,
              internal_friction_deg=35.0, fracture_friction_deg=30.0, mode1_energy=30.0, mode2_energy=150.0,
              damping=0.1)


def cfg_for(kind, device, **test):
    data = {
        "test": dict(kind=kind, width=0.02, height=0.04, diameter=0.04, platen_velocity=0.1, **test),
        "mesh": dict(element_size=0.002 if kind == "bd" else 0.0025, seed=1),
        "material": dict(MORTAR),
        "solver": dict(device=device, precision="float64"),
        "output": dict(pictures=False, progress=False, snapshots=0),
    }
    return lab.validate_config(data)


def row_of(spec, st):
    """The history row the run loop would take now (without step, time and energies)."""
    return measure.specimen_row(spec, measure.read_host(st), spec.model.layout.mass)


def test_bd_elastic_stage_centre_stress_and_splitting(device, tmp_path):
    """BD: centre stress within 5 % of sigma_x = 2P/(pi D) (tension), sigma_y = -6P/(pi D) in the elastic stage;
    the disc splits along the loaded diameter.

    The centre stress is the area-weighted mean of the triangles within 0.1 D of the
    centre (the analytical field varies by < 2 % there), taken when the platen force P
    is about half the peak; P is the mean of the two platens' reactions.
    """
    cfg = cfg_for("bd", device)
    spec = lab.build_specimen(cfg)
    model = spec.model
    sol = wf.Solver(model, contact=True)
    st = model.state()
    D = cfg.test.diameter
    P_target = 0.5 * (math.pi * D * 6e6 / 2)  # half the force that gives sigma_t = f_t
    while True:
        sol.run(st, 500, interval=500)
        row = row_of(spec, st)
        if row["platen_force"] > P_target:
            break
    P = row["platen_force"]
    stress, _ = sol.triangle_fields(st)
    c = model.layout.X[model.layout.tri_nodes].mean(1)
    near = (np.hypot(c[:, 0], c[:, 1]) < 0.1 * D) & (model.layout.tri_kind == 0)
    w = model.layout.tri_area[near]
    sx = (stress[near, 0] * w).sum() / w.sum()
    sy = (stress[near, 1] * w).sum() / w.sum()
    assert abs(sx / (2 * P / (math.pi * D)) - 1) < 0.05, f"sigma_x {sx:.4g} vs {2 * P / (math.pi * D):.4g}"
    assert abs(sy / (-6 * P / (math.pi * D)) - 1) < 0.05, f"sigma_y {sy:.4g} vs {-6 * P / (math.pi * D):.4g}"

    r = lab.run_lab(cfg, out_dir=str(tmp_path))
    assert r.status == "complete"
    assert r.broken_joints["total"] > 0
    # splitting: the tensile strength is set by f_t (Hondros: sigma_t = 2P/(pi D) at the centre)
    assert 0.7 < r.bts / cfg.material.tensile_strength < 1.5
    assert r.bts == pytest.approx(2 * r.peak_load_per_thickness / (math.pi * cfg.test.diameter), rel=1e-12)


def test_bd_fails_along_loaded_diameter(device):
    """Most broken joints lie in a band |x| < 0.15 D around the loaded (vertical) diameter."""
    cfg = cfg_for("bd", device)
    spec = lab.build_specimen(cfg)
    model = spec.model
    sol = wf.Solver(model, contact=True)
    st = model.state()
    peak = 0.0
    for _ in range(400):
        sol.run(st, 500, interval=500)
        row = row_of(spec, st)
        peak = max(peak, row["platen_force"])
        if row["broken"] > 0 and row["platen_force"] < 0.7 * peak:
            break
    js = st.joint_state.numpy()[: model.n_joints]
    jn = model.layout.joint_nodes
    mid = 0.5 * (model.layout.X[jn[:, 0]] + model.layout.X[jn[:, 1]])
    broken = js > 0
    D = cfg.test.diameter
    share = (np.abs(mid[broken, 0]) < 0.15 * D).mean()
    assert broken.sum() > 10
    assert share > 0.6, f"only {share:.0%} of {broken.sum()} broken joints near the loaded diameter"


def test_ucs_elastic_constants_peak_and_post_peak(device, tmp_path):
    """UCS: E', nu' of the elastic stage within 2 % of the engine's prediction; peak reached, drop detected.

    Prediction: the linear static solve of the same jointed mesh (warpfdem.linear), which
    uses every joint's initial stiffness p_f/h. The elastic stage is 10-30 % of the peak,
    where the joints are still on the linear part of their pre-peak branch. The reported
    E, nu (40-60 % of the peak, the laboratory convention) sit a little further off
    because the pre-peak branch 2x - x^2 softens the shear joints as they load (measured
    here: E -1.3 %, nu +2.2 %; the platen contact compliance adds 0.5 % to the strain);
    they are held to 4 %.
    """
    cfg = cfg_for("ucs", device, platen_friction_deg=0.0)
    r = lab.run_lab(cfg, out_dir=str(tmp_path))
    summary = r.to_json()
    # the linear static solve of the same specimen mesh between frictionless rigid platens
    _, _, E_pred, nu_pred = calibrate.linear_elastic_constants(
        dataclasses.asdict(cfg.material), cfg.test.width, cfg.test.height,
        cfg.mesh.element_size, cfg.mesh.seed, cfg.solver.plane)
    hist = np.genfromtxt(tmp_path / "history.csv", delimiter=",", names=True)
    s, e, lat = hist["axial_stress"], hist["axial_strain"], hist["lateral_strain"]
    k = int(np.argmax(s))
    E0 = measure.window_slope(e, s, k, 0.1, 0.3)
    nu0 = -measure.window_slope(e, lat, k, 0.1, 0.3, ref=s)  # lateral strain: compression positive
    assert abs(E0 / E_pred - 1) < 0.02, f"elastic-stage E' {E0:.4e} vs prediction {E_pred:.4e}"
    assert abs(nu0 / nu_pred - 1) < 0.02, f"elastic-stage nu' {nu0:.4f} vs prediction {nu_pred:.4f}"
    assert abs(summary["apparent_youngs_modulus"] / E_pred - 1) < 0.04
    assert abs(summary["apparent_poisson_ratio"] / nu_pred - 1) < 0.04
    # 3-D equivalents from the apparent plane-strain constants (spec section 6)
    nu_app = summary["apparent_poisson_ratio"]
    assert abs(summary["poisson_ratio"] - nu_app / (1 + nu_app)) < 1e-12
    assert abs(summary["youngs_modulus"] - summary["apparent_youngs_modulus"] * (1 - summary["poisson_ratio"] ** 2)) < 1e-3
    assert summary["status"] == "complete"
    assert summary["broken_joints"]["total"] > 0
    assert s[-1] < cfg.test.stop_after_peak * summary["peak_stress"]
    assert summary["ucs"] == summary["peak_stress"]
    for key in ("peak_stress", "youngs_modulus", "poisson_ratio", "broken_joints", "crack_length", "steps",
                "time_step", "simulated_time", "wall_seconds", "triangles", "joints", "device", "precision",
                "energy_balance_error", "confining_pressure"):
        assert key in summary


@pytest.mark.slow
def test_biaxial_peak_increases_with_confinement(device, tmp_path):
    """Peak axial stress rises with confining pressure: 0 < 2 < 5 MPa, each step by more than 2 sigma_3."""
    peaks = []
    for p in (0.0, 2e6, 5e6):
        kind = "ucs" if p == 0 else "biaxial"
        cfg = cfg_for(kind, device, confining_pressure=p)
        peaks.append(lab.run_lab(cfg, out_dir=str(tmp_path / f"p{p:g}")).peak_stress)
    assert peaks[1] > peaks[0] + 2 * 2e6 and peaks[2] > peaks[1] + 2 * 3e6, peaks


@pytest.mark.parametrize("example", ["ucs", "bd", "biaxial"])
def test_examples_start_cleanly(example):
    """Each shipped example config validates, builds and runs its first 400 steps finite (float32, CPU).

    (examples/biaxial.toml once produced NaN at step 32: a grazing platen contact in float32.)
    """
    import os

    path = os.path.join(os.path.dirname(__file__), "..", "examples", f"{example}.toml")
    spec = lab.build_specimen(lab.load_config(path, ['solver.device="cpu"']))
    sol = wf.Solver(spec.model, contact=True)
    st = spec.model.state()
    sol.run(st, 400, interval=100)
    assert np.isfinite(st.u.numpy()).all()


def test_specimen_row_reads_its_node_and_joint_ranges_as_the_gathers_did():
    """A row read through slices (a specimen's nodes and joints are one run each) equals the row read
    through the index arrays (a shuffled copy, which as_range keeps as a gather), and its kinetic energy
    is 0.5 sum m |v|^2 over the specimen's nodes, summed exactly (math.fsum)."""
    spec = lab.build_specimen(cfg_for("ucs", "cpu"))
    st = spec.model.state()
    rng = np.random.default_rng(7)
    st.v.assign(rng.standard_normal(st.v.shape))
    st.u.assign(1e-6 * rng.standard_normal(st.u.shape))
    js = st.joint_state.numpy()
    js[spec.joints[::5]] = 1 + rng.integers(0, 3, len(spec.joints[::5]))
    st.joint_state.assign(js)
    d = st.damage.numpy()
    d[:] = np.where(rng.random(d.shape) < 0.2, rng.random(d.shape), 0.0)  # either side's damage counts
    st.damage.assign(d)
    assert isinstance(measure.as_range(spec.specimen_nodes), slice) and isinstance(measure.as_range(spec.joints), slice)
    host, mass = measure.read_host(st), spec.model.layout.mass
    row = measure.specimen_row(spec, host, mass)
    shuffled = dataclasses.replace(spec, specimen_nodes=rng.permutation(spec.specimen_nodes),
                                   joints=rng.permutation(spec.joints))
    assert isinstance(measure.as_range(shuffled.specimen_nodes), np.ndarray)
    other = measure.specimen_row(shuffled, host, mass)
    assert set(row) == set(other)
    for k in row:
        assert row[k] == pytest.approx(other[k], rel=1e-13, abs=0.0), k
    v = host["v"]
    exact = 0.5 * math.fsum(float(mass[n]) * (float(v[n, 0]) ** 2 + float(v[n, 1]) ** 2) for n in spec.specimen_nodes)
    assert row["kinetic_specimen"] == pytest.approx(exact, rel=1e-12)
    assert row["broken"] == int((js[spec.joints] > 0).sum()) > 0
    assert row["softening"] == sum(1 for j in spec.joints if js[j] == 0 and max(d[j]) > 0) > 0
    assert measure.as_range(np.array([3, 4, 6])).tolist() == [3, 4, 6]  # a gap: kept as indices
    assert measure.as_range(np.array([5])) == slice(5, 6)


def test_host_mirror_reads_what_each_array_holds(device):
    """read_host through a HostMirror (pinned buffers and one wait on CUDA) gives the arrays that each
    array's own numpy() gives, after the state changed since the last read too; the joint arrays it
    returns are copies that the next read leaves alone."""
    from warpfdem.state import HostMirror

    spec = lab.build_specimen(cfg_for("ucs", device))
    st = spec.model.state()
    mirror = HostMirror(st, measure.HOST_ARRAYS)
    rng = np.random.default_rng(8)
    kept = None
    for _ in range(2):
        st.u.assign(1e-6 * rng.standard_normal(st.u.shape))
        st.v.assign(rng.standard_normal(st.v.shape))
        st.reaction.assign(rng.standard_normal(st.reaction.shape))
        st.joint_state.assign(rng.integers(0, 4, st.joint_state.shape).astype(np.int32))
        st.mode_ratio.assign(rng.random(st.mode_ratio.shape))
        st.damage.assign(rng.random((st.damage.shape[0], 3)))
        got, want = measure.read_host(st, mirror), measure.read_host(st)
        assert set(got) == set(want)
        for k in want:
            assert got[k].dtype == want[k].dtype and np.array_equal(got[k], want[k]), k
        if kept is None:
            kept = got["joint_state"], got["joint_state"].copy()
    assert np.array_equal(kept[0], kept[1])  # the first read's copy, after the second read


def test_elastic_window_fit_quality_flags_a_ringing_curve():
    # a straight pre-peak curve of slope 20 GPa: slope recovered, R^2 = 1, no warning;
    # the same curve ringing by +-8 % of the peak stress: R^2 well below 0.98 and a warning
    # naming youngs_modulus; R^2 cross-checked against numpy's correlation
    eps = np.linspace(0.0, 4e-3, 200)
    E, peak_at = 20e9, 150
    sig = np.where(np.arange(200) <= peak_at, E * eps, E * eps[peak_at] * (1 - 2 * (eps - eps[peak_at])))
    out = measure.elastic_moduli(eps, sig, -0.2 * eps, peak_at, "stress")
    assert out["apparent_youngs_modulus"] == pytest.approx(E, rel=1e-9)
    assert out["apparent_poisson_ratio"] == pytest.approx(0.2, rel=1e-9)
    assert out["elastic_fit_r2"] == pytest.approx(1.0, abs=1e-12) and measure.elastic_fit_warning(out) is None
    ring = sig + 0.08 * sig.max() * np.sin(np.arange(200) * 2.1)
    k = int(np.argmax(ring))
    out = measure.elastic_moduli(eps, ring, -0.2 * eps, k, "stress")
    sel = (ring[: k + 1] >= 0.4 * ring[k]) & (ring[: k + 1] <= 0.6 * ring[k])
    r = np.corrcoef(eps[: k + 1][sel], ring[: k + 1][sel])[0, 1]
    assert out["elastic_fit_r2"] == pytest.approx(r * r, rel=1e-9)
    assert out["elastic_fit_r2"] < measure.ELASTIC_FIT_MIN_R2
    assert measure.elastic_fit_warning(out).startswith("youngs_modulus:")


# ------------------------------------------------------------------ the run loop's stops (issue 16)
def test_unbreakable_ucs_stops_at_its_strain_limit_within_one_interval(tmp_path):
    """Strengths of 1e12 Pa: no peak can be reached. The history is spaced to the strain limit (not to the
    astronomically estimated peak), so the run stops at the first row past max_axial_strain, says so
    (not "complete") and the CLI exits non-zero."""
    import json
    import subprocess
    import sys

    data = dict(test=dict(kind="ucs", width=0.02, height=0.04, platen_velocity=0.1, max_axial_strain=0.001),
                mesh=dict(element_size=0.005, seed=1),
                material=dict(MORTAR, tensile_strength=1e12, cohesion=1e12),
                solver=dict(device="cpu", precision="float32"),
                output=dict(pictures=False, progress=False, snapshots=0, history_points=50))
    r = lab.run_lab(data, out_dir=str(tmp_path / "a"))
    assert r.status.startswith("strain limit") and not r.complete
    h = np.genfromtxt(tmp_path / "a" / "history.csv", delimiter=",", names=True)
    e = h["axial_strain"]
    assert e[-1] > 0.001 >= e[-2], "stopped at the first row past the strain limit"
    assert e[-1] - 0.001 <= e[-1] - e[-2]  # within one interval
    assert 40 <= len(e) <= 80  # history_points rows to the strain limit (the ramp adds a few)
    assert r.broken_joints["total"] == 0
    toml = "\n".join(f"[{k}]\n" + "\n".join(f"{kk} = {json.dumps(vv)}" for kk, vv in v.items()) for k, v in data.items())
    (tmp_path / "c.toml").write_text(toml)
    p = subprocess.run([sys.executable, "-m", "warpfdem.cli", "run", str(tmp_path / "c.toml"), "--out",
                        str(tmp_path / "b")], capture_output=True, text=True, timeout=300)
    assert p.returncode == 1, p.stderr
    assert json.loads(p.stdout)["status"].startswith("strain limit")


def test_a_confined_residual_plateau_ends_at_stop_past_peak_strain(tmp_path):
    """A biaxial specimen at 10 MPa (phi 33 deg) peaks at 130 MPa, carries 85-100 % of that on a residual
    plateau, re-hardens to a second, higher peak (133 MPa at 1.7x the first's strain) and only then falls
    below stop_after_peak x peak. With stop_past_peak_strain = 0.3 the run ends at the first row past
    1.3x the running peak's strain: the same rows up to there (the CPU in float64: to the bit), fewer
    steps, on the plateau, and the peak it reports is the largest of those rows, so the later, higher
    peak is not seen: what the option trades (it is off by default)."""
    mat = dict(density=2200.0, youngs_modulus=23e9, poisson_ratio=0.21, tensile_strength=6e6, cohesion=20e6,
               internal_friction_deg=33.0, mode1_energy=10.0, mode2_energy=50.0, damping=0.1)

    def run(stop, d):
        data = dict(test=dict(kind="biaxial", width=0.02, height=0.04, platen_velocity=0.5, platen_friction_deg=5.0,
                              confining_pressure=10e6, confining_time=3.5e-5, stop_past_peak_strain=stop),
                    mesh=dict(element_size=0.002, seed=1), material=mat, solver=dict(device="cpu", precision="float64"),
                    output=dict(pictures=False, progress=False, snapshots=0, history_points=60, checkpoint_every=0))
        return lab.run_lab(data, out_dir=str(tmp_path / d)), lab.read_history(str(tmp_path / d))

    full, hf = run(0.0, "full")
    cut, hc = run(0.3, "cut")
    assert full.status == cut.status == "complete"
    n = len(hc)
    assert list(hc["step"]) == list(hf["step"][:n]) and np.array_equal(hc["axial_stress"], hf["axial_stress"][:n])
    assert cut.steps < 0.9 * full.steps
    assert cut.peak_stress == hf["axial_stress"][:n].max()
    assert hc["axial_strain"].iloc[-1] > 1.3 * cut.peak_strain >= hc["axial_strain"].iloc[-2]  # the first row past
    assert hc["axial_stress"].iloc[-1] > 0.7 * cut.peak_stress  # on the plateau: the 70 % stop had not come
    assert full.peak_stress > 1.01 * cut.peak_stress and full.peak_strain > 1.3 * cut.peak_strain  # the later peak


def test_step_limit_is_reported_incomplete(tmp_path):
    cfg = cfg_for("ucs", "cpu")
    cfg = cfg.replace(**{"solver.max_steps": 3000})
    r = lab.run_lab(cfg, out_dir=str(tmp_path))
    assert r.status.startswith("incomplete: step limit") and r.steps == 3000 and not r.complete
    import json

    assert json.loads((tmp_path / "summary.json").read_text())["status"] == r.status


@pytest.mark.slow
def test_ucs_example_resolves_its_post_peak_branch(tmp_path):
    """examples/ucs.toml (CPU): >= 50 history rows between the peak and the stop, which lands within 5 % of
    stop_after_peak x peak; snapshots follow the cracking (no single jump holds most of it); the crack-event
    table has one row per broken joint, each Mode I one dissipating G_I x its length."""
    import os

    from warpfdem.io import read_run

    path = os.path.join(os.path.dirname(__file__), "..", "examples", "ucs.toml")
    r = lab.run_lab(path, {"solver.device": "cpu", "output.pictures": False, "output.progress": False},
                    out_dir=str(tmp_path))
    assert r.complete
    assert r.post_peak_rows >= 50, r.post_peak_rows
    h = np.genfromtxt(tmp_path / "history.csv", delimiter=",", names=True)
    s = h["axial_stress"]
    stop = r.config["test"]["stop_after_peak"] * r.peak_stress
    assert s[-1] < stop and abs(s[-1] / stop - 1) < 0.05, (s[-1], stop)
    run = read_run(tmp_path / "run.h5")
    broken = [int((run.snapshot(i)["joint_state"] > 0).sum()) for i in range(run.n_snapshots)]
    final = broken[-1]
    assert final == r.broken_joints["total"] > 0
    assert max(np.diff(broken)) < 0.5 * final, broken
    assert sum(0 < b < final for b in broken) >= 5, broken
    ev = np.genfromtxt(tmp_path / "crack_events.csv", delimiter=",", names=True)
    assert len(ev) == r.crack_events == final
    m1 = ev["mode"] == 1
    G1, G2 = r.config["material"]["mode1_energy"], r.config["material"]["mode2_energy"]
    np.testing.assert_allclose(ev["energy"][m1], G1 * ev["length"][m1], rtol=1e-12)
    np.testing.assert_allclose(ev["energy"][ev["mode"] == 2], G2 * ev["length"][ev["mode"] == 2], rtol=1e-12)
    assert r.crack_energy == pytest.approx(ev["energy"].sum(), rel=1e-12)
    import h5py

    with h5py.File(tmp_path / "run.h5", "r") as f:  # the same table in run.h5
        assert np.array_equal(f["crack_events"]["joint"][()], ev["joint"].astype(np.int64))
        np.testing.assert_array_equal(f["crack_events"]["energy"][()], ev["energy"])
    assert r.quasi_static["ok"], r.quasi_static


# ------------------------------------------------------------------ ISRM measures on curves made by hand
def test_isrm_moduli_thresholds_on_an_analytical_curve():
    """sigma = sigma_p (2x - x^2), x = eps/eps_p (a parabola to the peak): at 50 % of the peak
    x50 = 1 - 1/sqrt(2), so E_sec50 = 0.5 sigma_p / (x50 eps_p) and E_tan50 = sqrt(2) sigma_p / eps_p;
    E_avg is the least-squares slope over 40-60 %. Lateral strain -0.25 eps until 70 % of the peak,
    then dilating faster: the volumetric strain eps + lat reverses at 70 %: crack damage there;
    crack initiation at the first row with a broken joint."""
    sp, ep = 80e6, 4e-3
    eps = np.linspace(0, ep, 4001)
    x = eps / ep
    sig = sp * (2 * x - x * x)
    i70 = int(np.argmax(sig >= 0.7 * sp))
    lat = -0.25 * eps - np.where(np.arange(len(eps)) > i70, 2.0 * (eps - eps[i70]), 0.0)
    k = len(eps) - 1
    out = measure.elastic_moduli(eps, sig, lat, k, "stress")
    x50 = 1 - 1 / math.sqrt(2)
    assert out["E_sec50"] == pytest.approx(0.5 * sp / (x50 * ep), rel=1e-4)
    assert out["E_tan50"] == pytest.approx(math.sqrt(2) * sp / ep, rel=2e-3)
    sel = (sig >= 0.4 * sp) & (sig <= 0.6 * sp)
    assert out["E_avg"] == pytest.approx(np.polyfit(eps[sel], sig[sel], 1)[0], rel=1e-9)
    assert out["poisson_ratio"] == pytest.approx(0.25, rel=1e-9)
    # plane strain: 3-D constants from the apparent ones
    ps = measure.elastic_moduli(eps, sig, lat, k, "strain")
    assert ps["poisson_ratio"] == pytest.approx(0.25 / 1.25, rel=1e-9)
    assert ps["E_tan50"] == pytest.approx(out["E_tan50"] * (1 - 0.2 ** 2), rel=1e-9)
    broken = np.where(sig >= 0.45 * sp, 3, 0)
    th = measure.crack_thresholds(sig, broken, eps + lat, k)
    assert th["crack_initiation_stress"] == pytest.approx(0.45 * sp, rel=1e-3)
    assert th["crack_damage_stress"] == pytest.approx(0.7 * sp, rel=1e-3)
    # no reversal before the peak: no crack-damage threshold
    assert math.isnan(measure.crack_thresholds(sig, broken, eps - 0.25 * eps, k)["crack_damage_stress"])


def test_bd_crack_origin_classification_of_events():
    ev = lambda step, x, y, mode=1: dict(step=step, x=x, y=y, mode=mode)  # noqa: E731
    D = 0.05
    central = measure.bd_crack_origin([ev(5, 0.001, 0.002), ev(5, -0.002, 0.0), ev(9, 0.0, 0.02)], (0, 0), D)
    assert central["valid"] and central["distance"] < 0.1 and central["breaks"] == 2
    # a Mode II break near the platen first does not count; the first Mode I one is at the platen
    platen = measure.bd_crack_origin([ev(3, 0.0, 0.0249, mode=2), ev(4, 0.001, 0.024), ev(8, 0.0, 0.0)], (0, 0), D)
    assert not platen["valid"] and platen["distance"] == pytest.approx(math.hypot(0.001, 0.024) / D)
    assert platen["first_break_mode"] == 2 and platen["first_break_distance"] == pytest.approx(0.0249 / D)
    assert not measure.bd_crack_origin([], (0, 0), D)["found"]
    # the peak's step: the Mode I breaks up to it. A disc whose contact crushed first (Mode II under the
    # platen) and split only after its peak has a central origin and none before the peak
    assert measure.bd_crack_origin([ev(5, 0.001, 0.002), ev(5, -0.002, 0.0), ev(9, 0.0, 0.02)], (0, 0), D,
                                   peak_step=5)["mode1_before_peak"] == 2
    crushed = measure.bd_crack_origin([ev(3, 0.0, 0.0225, mode=2), ev(4, 0.001, -0.0226, mode=2), ev(8, 0.001, 0.0)],
                                      (0, 0), D, peak_step=6)
    assert crushed["valid"] and crushed["mode1_before_peak"] == 0 and crushed["first_break_mode"] == 2
    assert crushed["first_break_distance"] == pytest.approx(0.45)
    assert "mode1_before_peak" not in central


def _bd_with_weak_zone(cfg, where):
    """A BD Specimen whose triangles where(centroids, R) is true have f_t / 3 and G / 9 (a weak zone
    with the same characteristic length E G / f_t^2: lowering f_t alone makes the softening longer,
    and such a zone, held by its stronger surroundings, softens without breaking)."""
    from warpfdem.lab.specimen import Specimen

    spec = Specimen.from_config(cfg)
    c = spec.mesh.points[spec.mesh.triangles].mean(1)
    spec.mesh.material[:] = np.where(where(c, 0.5 * cfg.test.diameter), 1, 0)
    m = cfg.material
    spec.materials = {1: dataclasses.replace(m, tensile_strength=m.tensile_strength / 3, mode1_energy=m.mode1_energy / 9,
                                             mode2_energy=m.mode2_energy / 9)}
    return spec


@pytest.mark.slow
def test_bd_crack_origin_central_weak_zone_valid_platen_weak_zone_invalid(tmp_path):
    """A disc whose crack starts at its centre (a weak zone there) is a valid Brazilian test; the same disc
    with the weak zone under the top platen starts cracking there: invalid, with a warning naming it.

    (A plain disc at this resolution, D / h = 20, is not used: its first Mode I break lies anywhere along
    the loaded diameter, 0.18-0.48 D from the centre over four mesh seeds at h = D/20 and D/27, which is
    the mesh dependence the calibration's convergence check exists for.)
    """
    cfg = cfg_for("bd", "cpu").replace(**{"test.diameter": 0.04, "mesh.element_size": 0.002})
    R = 0.5 * cfg.test.diameter
    central = _bd_with_weak_zone(cfg, lambda c, R: np.hypot(c[:, 0], c[:, 1]) < 0.25 * R)
    good = lab.LabRun([cfg], specimens=[central], out_dirs=[str(tmp_path / "good")]).run()[0]
    o = good.bd_crack_origin
    assert o["found"] and o["valid"] and o["distance"] < 0.15 and o["mode1_before_peak"] > 0, o
    assert not any(w.startswith("bd_crack_origin:") for w in good.warnings)
    platen = _bd_with_weak_zone(cfg, lambda c, R: (np.abs(c[:, 0]) < 0.15 * R) & (c[:, 1] > 0.75 * R))
    bad = lab.LabRun([cfg], specimens=[platen], out_dirs=[str(tmp_path / "bad")]).run()[0]
    o = bad.bd_crack_origin
    assert o["found"] and not o["valid"] and o["y"] > 2 * measure.BD_ORIGIN_MAX * R, o
    assert any(w.startswith("bd_crack_origin:") for w in bad.warnings)


def test_dynamic_test_is_flagged_quasi_static_one_is_not(tmp_path):
    """No damping and fast platens (1 m/s): the quasi-static indicator fails and a warning names
    test.platen_velocity; the damped default at 0.1 m/s passes."""
    slow = lab.run_lab(cfg_for("ucs", "cpu"), out_dir=str(tmp_path / "slow"))
    assert slow.quasi_static["ok"], slow.quasi_static
    fast = lab.run_lab(cfg_for("ucs", "cpu").replace(**{"test.platen_velocity": 1.0, "material.damping": 0.0}),
                       out_dir=str(tmp_path / "fast"))
    assert not fast.quasi_static["ok"], fast.quasi_static
    assert any(w.startswith("quasi_static:") and "test.platen_velocity" in w for w in fast.warnings)


@pytest.mark.parametrize("over, words", [
    ({"test.width": 1e-4, "test.height": 2e-4, "mesh.element_size": 2e-5}, "spans 0.0002 m"),
    ({"mesh.element_size": 0.01}, "only 2.0 elements across"),
])
def test_geometry_sanity_warnings(over, words):
    """A specimen of the wrong scale (a file in mm, test.width = 1e-4) or with a handful of elements across
    is named in the result's warnings (checked on the Specimen, before any step)."""
    from warpfdem.lab.specimen import Specimen

    cfg = cfg_for("ucs", "cpu").replace(**over)
    assert any(words in w for w in Specimen.from_config(cfg).sanity_warnings())
    assert Specimen.from_config(cfg_for("ucs", "cpu").replace(**{"mesh.element_size": 0.001})).sanity_warnings() == []


def test_size_limit_is_checked_before_meshing(tmp_path):
    """element_size = 6e-5 on the 50 x 100 mm UCS: refused from the estimate (about 3e6 triangles) in well
    under a second, where gmsh once meshed for minutes at gigabytes before the count was checked."""
    import time

    from warpfdem.errors import ConfigError
    from warpfdem.lab.specimen import Specimen

    cfg = cfg_for("ucs", "cpu").replace(**{"test.width": 0.05, "test.height": 0.1, "mesh.element_size": 6e-5})
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match="mesh.element_size = 6e-05: about 3.2e\\+06 triangles"):
        Specimen.from_config(cfg)
    assert time.perf_counter() - t0 < 1.0
