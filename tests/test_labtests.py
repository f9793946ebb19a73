"""Laboratory-test drivers (spec section 6): BD elastic stage and splitting, UCS elastic constants and peak, biaxial."""
import dataclasses
import math

import numpy as np
import pytest

import warpfdem as wf
from warpfdem import calibrate, config, labtests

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
    return config.validate(data)


def test_bd_elastic_stage_centre_stress_and_splitting(device, tmp_path):
    """BD: centre stress within 5 % of sigma_x = 2P/(pi D) (tension), sigma_y = -6P/(pi D) in the elastic stage;
    the disc splits along the loaded diameter.

    The centre stress is the area-weighted mean of the triangles within 0.1 D of the
    centre (the analytical field varies by < 2 % there), taken when the platen force P
    is about half the peak; P is the mean of the two platens' reactions.
    """
    cfg = cfg_for("bd", device)
    scene = labtests.build_scene(cfg)
    model = scene.model
    sol = wf.Solver(model, contact=True)
    st = model.state()
    D = cfg["test"]["diameter"]
    P_target = 0.5 * (math.pi * D * 6e6 / 2)  # half the force that gives sigma_t = f_t
    while True:
        sol.run(st, 500, interval=500)
        row = labtests.measure(scene, sol, st)
        if row["platen_force"] > P_target:
            break
    P = row["platen_force"]
    stress, _ = sol.triangle_fields(st)
    c = model.host["X"][model.host["tri_nodes"]].mean(1)
    near = (np.hypot(c[:, 0], c[:, 1]) < 0.1 * D) & (model.host["tri_kind"] == 0)
    w = model.host["tri_area"][near]
    sx = (stress[near, 0] * w).sum() / w.sum()
    sy = (stress[near, 1] * w).sum() / w.sum()
    assert abs(sx / (2 * P / (math.pi * D)) - 1) < 0.05, f"sigma_x {sx:.4g} vs {2 * P / (math.pi * D):.4g}"
    assert abs(sy / (-6 * P / (math.pi * D)) - 1) < 0.05, f"sigma_y {sy:.4g} vs {-6 * P / (math.pi * D):.4g}"

    summary = labtests.run_test(cfg, out_dir=str(tmp_path))
    assert summary["status"] == "complete"
    assert summary["broken_joints"]["total"] > 0
    # splitting: the tensile strength is set by f_t (Hondros: sigma_t = 2P/(pi D) at the centre)
    assert 0.7 < summary["tensile_strength"] / cfg["material"]["tensile_strength"] < 1.5


def test_bd_fails_along_loaded_diameter(device):
    """Most broken joints lie in a band |x| < 0.15 D around the loaded (vertical) diameter."""
    cfg = cfg_for("bd", device)
    scene = labtests.build_scene(cfg)
    model = scene.model
    sol = wf.Solver(model, contact=True)
    st = model.state()
    peak = 0.0
    for _ in range(400):
        sol.run(st, 500, interval=500)
        row = labtests.measure(scene, sol, st)
        peak = max(peak, row["platen_force"])
        if row["broken"] > 0 and row["platen_force"] < 0.7 * peak:
            break
    js = st.joint_state.numpy()[: model.n_joints]
    jn = model.host["joint_nodes"]
    mid = 0.5 * (model.host["X"][jn[:, 0]] + model.host["X"][jn[:, 1]])
    broken = js > 0
    D = cfg["test"]["diameter"]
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
    summary = labtests.run_test(cfg, out_dir=str(tmp_path))
    # the linear static solve of the same specimen mesh between frictionless rigid platens
    _, _, E_pred, nu_pred = calibrate.linear_elastic_constants(
        dataclasses.asdict(cfg["material_obj"]), cfg["test"]["width"], cfg["test"]["height"],
        cfg["mesh"]["element_size"], cfg["mesh"]["seed"], cfg["solver"]["plane"])
    hist = np.genfromtxt(tmp_path / "history.csv", delimiter=",", names=True)
    s, e, lat = hist["axial_stress"], hist["axial_strain"], hist["lateral_strain"]
    k = int(np.argmax(s))
    E0 = labtests.window_slope(e, s, k, 0.1, 0.3)
    nu0 = labtests.window_slope(e, lat, k, 0.1, 0.3, ref=s)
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
    assert s[-1] < cfg["test"]["stop_after_peak"] * summary["peak_stress"]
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
        peaks.append(labtests.run_test(cfg, out_dir=str(tmp_path / f"p{p:g}"))["peak_stress"])
    assert peaks[1] > peaks[0] + 2 * 2e6 and peaks[2] > peaks[1] + 2 * 3e6, peaks


@pytest.mark.parametrize("example", ["ucs", "bd", "biaxial"])
def test_examples_start_cleanly(example):
    """Each shipped example config validates, builds and runs its first 400 steps finite (float32, CPU).

    (examples/biaxial.toml once produced NaN at step 32: a grazing platen contact in float32.)
    """
    import os

    path = os.path.join(os.path.dirname(__file__), "..", "examples", f"{example}.toml")
    cfg = config.load(path, ['solver.device="cpu"'])
    scene = labtests.build_scene(cfg)
    sol = wf.Solver(scene.model, contact=True)
    st = scene.model.state()
    sol.run(st, 400, interval=100)
    assert np.isfinite(st.u.numpy()).all()


def test_elastic_window_fit_quality_flags_a_ringing_curve():
    # a straight pre-peak curve of slope 20 GPa: slope recovered, R^2 = 1, no warning;
    # the same curve ringing by +-8 % of the peak stress: R^2 well below 0.98 and a warning
    # naming youngs_modulus (postprocess); R^2 cross-checked against numpy's correlation
    eps = np.linspace(0.0, 4e-3, 200)
    E, peak_at = 20e9, 150
    sig = np.where(np.arange(200) <= peak_at, E * eps, E * eps[peak_at] * (1 - 2 * (eps - eps[peak_at])))
    rows = [dict(axial_stress=s_, axial_strain=e_, lateral_strain=0.2 * e_) for s_, e_ in zip(sig, eps)]
    out = labtests.postprocess("ucs", rows, None, None, "stress")
    assert out["apparent_youngs_modulus"] == pytest.approx(E, rel=1e-9)
    assert out["apparent_poisson_ratio"] == pytest.approx(0.2, rel=1e-9)
    assert out["elastic_fit_r2"] == pytest.approx(1.0, abs=1e-12) and "warnings" not in out
    ring = sig + 0.08 * sig.max() * np.sin(np.arange(200) * 2.1)
    rows = [dict(axial_stress=s_, axial_strain=e_, lateral_strain=0.2 * e_) for s_, e_ in zip(ring, eps)]
    out = labtests.postprocess("ucs", rows, None, None, "stress")
    k = int(np.argmax(ring))
    sel = (ring[: k + 1] >= 0.4 * ring[k]) & (ring[: k + 1] <= 0.6 * ring[k])
    r = np.corrcoef(eps[: k + 1][sel], ring[: k + 1][sel])[0, 1]
    assert out["elastic_fit_r2"] == pytest.approx(r * r, rel=1e-9)
    assert out["elastic_fit_r2"] < labtests.ELASTIC_FIT_MIN_R2
    assert out["warnings"] and out["warnings"][0].startswith("youngs_modulus:")
