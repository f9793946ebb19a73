"""Calibration (spec section 7, issue 6): targets validation and conflicts, the bounded root
finder, and each step recovering a known parameter on a tiny scene (20 x 40 mm UCS, 20 mm
BD, element size 4 mm, CPU float32)."""
import math

import pytest

from warpfdem import calibrate as cal
from warpfdem.errors import ConfigError

TINY = dict(
    targets=dict(density=2200.0, youngs_modulus=23e9, poisson_ratio=0.21, ucs=80e6, bd_tensile_strength=6e6),
    specimens=dict(ucs_width=0.02, ucs_height=0.04, bd_diameter=0.02),
    mesh=dict(element_size=0.004, seed=1),
    solver=dict(device="cpu", precision="float32"),
    calibration=dict(history_points=60, max_evaluations=6, verify_pictures=False),
)


def tiny(**sections):
    d = {k: dict(v) for k, v in TINY.items()}
    for k, v in sections.items():
        d.setdefault(k, {}).update(v)
    return d


# ------------------------------------------------------------------ root finder
@pytest.mark.parametrize("f, target, x0, bounds, increasing", [
    (lambda x: x ** 3, 8.0, 1.0, (0.0, 10.0), True),
    (lambda x: 2.0 * x + 0.3 * math.sin(x), 7.0, 9.0, (0.0, 10.0), True),
    (lambda x: 1.0 / (1.0 + x), 0.2, 1.0, (0.0, 20.0), False),
    (lambda x: math.sqrt(x), 3.0, 1.0, (0.0, 20.0), True),
])
def test_find_root_recovers_root_within_tolerance(f, target, x0, bounds, increasing):
    r = cal.find_root(f, target, x0, bounds, rtol=1e-3, max_evals=15, increasing=increasing)
    assert r.converged, r
    assert abs(f(r.x) - target) <= 1e-3 * abs(target)
    assert r.evaluations == len(r.history) <= 15


def test_find_root_bounded_and_reports_failure_to_bracket():
    calls = []

    def f(x):
        calls.append(x)
        return x

    r = cal.find_root(f, 20.0, 1.0, (0.0, 10.0), rtol=1e-3, max_evals=8)
    assert not r.converged and "cannot bracket" in r.message and "upper bound" in r.message
    assert r.x == 10.0 and len(calls) <= 8
    r = cal.find_root(lambda x: math.exp(x), 50.0, 0.5, (0.0, 10.0), rtol=1e-9, max_evals=5)
    assert not r.converged and r.evaluations == 5 and "5 evaluations" in r.message


# ------------------------------------------------------------------ targets
def test_targets_defaults_and_unknown_keys():
    tg = cal.validate_targets(tiny())
    assert tg["tolerances"]["ucs"] == 0.03 and tg["targets"]["biaxial"] == []
    with pytest.raises(ConfigError, match="targets.flexural"):
        cal.validate_targets(tiny(targets=dict(flexural=1.0)))
    d = tiny()
    del d["targets"]["ucs"]
    with pytest.raises(ConfigError, match="missing required key targets.ucs"):
        cal.validate_targets(d)


@pytest.mark.parametrize("change, names", [
    (dict(targets=dict(bd_tensile_strength=90e6)), ["targets.bd_tensile_strength", "targets.ucs"]),
    (dict(targets=dict(poisson_ratio=0.55)), ["targets.poisson_ratio"]),
    (dict(targets=dict(biaxial=[dict(confining_pressure=5e6, peak=103e6), dict(confining_pressure=10e6, peak=100e6)])),
     ["targets.biaxial[1].peak", "targets.biaxial[0].peak"]),
    (dict(targets=dict(biaxial=[dict(confining_pressure=5e6, peak=82e6)])), ["targets.biaxial[0].peak", "targets.ucs"]),
    (dict(bounds=dict(cohesion=[1e6, 2e6]), start=dict(cohesion=5e6)), ["start.cohesion", "bounds.cohesion"]),
])
def test_conflicting_targets_named(change, names):
    with pytest.raises(ConfigError) as exc:
        cal.validate_targets(tiny(**change))
    for n in names:
        assert n in str(exc.value)


def test_envelope_friction_from_targets():
    bi = [dict(confining_pressure=5e6, peak=103e6), dict(confining_pressure=10e6, peak=126e6)]
    k = cal.envelope_slope(80e6, bi)
    assert abs(k - 4.6) < 1e-9
    s = math.sin(math.radians(cal.friction_from_slope(k)))
    assert abs((1 + s) / (1 - s) - k) < 1e-9


# ------------------------------------------------------------------ steps on a tiny scene
def test_elastic_step_recovers_input_constants(tmp_path):
    """Targets = the linear E, nu of known inputs (E = 26 GPa, nu = 0.2); from the targets as start, the step
    recovers the inputs within its tolerance (the joints' compliance makes them differ from the targets)."""
    c = cal.Calibrator(cal.validate_targets(tiny()), str(tmp_path))
    m = c.material(youngs_modulus=26e9, poisson_ratio=0.2)
    E3, nu3, _, _ = cal.linear_elastic_constants(m, 0.02, 0.04, 0.004, 1)
    assert E3 < 26e9  # the joints lower E
    c.elastic_targets = [E3, nu3]
    c.p.update(youngs_modulus=E3, poisson_ratio=nu3)
    c.elastic_step()
    assert abs(c.p["youngs_modulus"] / 26e9 - 1) < 0.01
    assert abs(c.p["poisson_ratio"] / 0.2 - 1) < 0.01
    assert c.linear_solves < 30 and not c.sims


def test_tensile_step_recovers_ft(tmp_path):
    c = cal.Calibrator(cal.validate_targets(tiny()), str(tmp_path))
    target = c.simulate("probe", [("bd", c.material(tensile_strength=5e6), 0.0)])[0].bts
    c.tg["targets"]["bd_tensile_strength"] = target
    c.p["tensile_strength"] = 3e6
    r = c.tensile_step()
    assert r.converged
    assert abs(r.value / target - 1) <= c.tg["tolerances"]["bd_tensile_strength"] / 2
    assert abs(c.p["tensile_strength"] / 5e6 - 1) < 0.06, r.history


def test_compressive_step_recovers_cohesion(tmp_path):
    c = cal.Calibrator(cal.validate_targets(tiny()), str(tmp_path))
    c.p["internal_friction_deg"] = 35.0
    target = c.simulate("probe", [("ucs", c.material(cohesion=20e6), 0.0)])[0].peak_stress
    c.tg["targets"]["ucs"] = target
    c.p["cohesion"] = 14e6
    r = c._ucs_search()
    assert r.converged
    assert abs(r.value / target - 1) <= c.tg["tolerances"]["ucs"] / 2
    assert abs(c.p["cohesion"] / 20e6 - 1) < 0.06, r.history


def test_unreachable_target_ends_with_conflict_message(tmp_path):
    """A BD strength far above what f_t within its bounds can give ends the calibration with status conflict."""
    d = tiny(bounds=dict(tensile_strength=[1e6, 2e6]), start=dict(tensile_strength=1.5e6))
    res = cal.calibrate(None, str(tmp_path), data=d)
    assert res["status"] == "conflict"
    assert "targets.bd_tensile_strength" in res["message"] and "tensile_strength in [1e+06, 2e+06]" in res["message"]
    assert res["simulations"] <= 6
    assert (tmp_path / "report.md").exists() and (tmp_path / "calibrated.toml").exists()


def test_cli_conflicting_targets_exit_2(tmp_path, capsys):
    from warpfdem import cli

    p = tmp_path / "targets.toml"
    p.write_text("[targets]\ndensity = 2200.0\nyoungs_modulus = 23e9\npoisson_ratio = 0.21\nucs = 80e6\n"
                 "bd_tensile_strength = 85e6\n")
    assert cli.main(["calibrate", str(p), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "targets.bd_tensile_strength" in err and "targets.ucs" in err


def test_full_procedure_tiny_converges_and_writes_outputs(tmp_path):
    """Elastic -> tensile -> compressive -> verification on the tiny scene (no biaxial targets): every target
    within its tolerance, calibrated.toml loads as a run config, report.md links the final runs' pictures."""
    from warpfdem import lab

    d = tiny(targets=dict(ucs=60e6), calibration=dict(verify_pictures=True, max_rounds=2))
    res = cal.calibrate(None, str(tmp_path), data=d)
    assert res["status"] == "converged", res["message"]
    assert all(row["ok"] for row in res["verification"]["table"])
    assert res["simulations"] <= 16
    cfg = lab.load_config(str(tmp_path / "calibrated.toml"))
    assert abs(cfg.material.tensile_strength - res["material"]["tensile_strength"]) < 1e-6
    report = (tmp_path / "report.md").read_text()
    assert "| UCS [MPa] | 60.000 |" in report and "wall time" in report
    for s in res["verification"]["sims"]:
        assert (tmp_path / s["dir"] / "fracture.png").exists()
        assert (tmp_path / s["dir"] / "stress_strain.png").exists()


def test_compressive_step_recovers_internal_friction(tmp_path):
    """phi_i against the biaxial envelope: target peaks (UCS and 5 MPa confinement) made with phi_i = 28 deg;
    from 24 deg the step finds an envelope slope within its tolerance (half of tolerances.biaxial, 3.5 %)
    and phi_i within 1.5 deg of 28 (the slope rises about 0.08 per degree here).

    The scene: the tiny 20 x 40 mm specimen (h = 4 mm), platens at 0.5 m/s, confinement ramped over
    3 P-wave transits; the UCS and the biaxial run of each candidate are batched in one model. Below
    phi_i of about 30 deg the confined peak is the intact one and the slope is monotone and close to
    Mohr-Coulomb's (1 + sin phi) / (1 - sin phi) (2.09 at 26 deg, 2.33 at 29 deg against 2.56, 2.88);
    above it the confined specimen no longer fails before the broken, interlocked mesh carries the load
    (slope 13 at 32 deg, 25 at 35 deg), still monotone, so the bounds [20, 34] stay searchable.
    """
    d = tiny(test=dict(platen_velocity=0.5, confining_time=3.5e-5),
             targets=dict(biaxial=[dict(confining_pressure=5e6, peak=100e6)]),
             bounds=dict(internal_friction_deg=[20.0, 34.0]), calibration=dict(max_evaluations=10, batch=True))
    c = cal.Calibrator(cal.validate_targets(d), str(tmp_path))

    def mc_factor(phi):
        return math.cos(math.radians(phi)) / (1 - math.sin(math.radians(phi)))

    c.p.update(internal_friction_deg=24.0, cohesion=20e6 * mc_factor(28.0) / mc_factor(24.0))
    known = c.material(internal_friction_deg=28.0, cohesion=20e6)  # = the step's c_for(28)
    ucs, bi = c.simulate("probe", [("ucs", known, 0.0), ("biaxial", known, 5e6)])
    c.tg["targets"].update(ucs=ucs.peak_stress, biaxial=[dict(confining_pressure=5e6, peak=bi.peak_stress)])
    target = cal.envelope_slope(ucs.peak_stress, c.tg["targets"]["biaxial"])
    r = c._phi_search()
    assert r.converged, r.history
    assert abs(r.value / target - 1) <= c.tg["tolerances"]["biaxial"] / 2
    assert abs(c.p["internal_friction_deg"] - 28.0) <= 1.5, r.history
