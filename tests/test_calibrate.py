"""Calibration (spec section 7, issue 6): targets validation and conflicts, the bounded root
finder, and each step recovering a known parameter on a tiny scene (20 x 40 mm UCS, 20 mm
BD, element size 4 mm, CPU float32)."""
import dataclasses
import json
import math
import os

import numpy as np
import pytest

from warpfdem import calibrate as cal, lab
from warpfdem.errors import ConfigError

TINY = dict(
    targets=dict(density=2200.0, youngs_modulus=23e9, poisson_ratio=0.21, ucs=80e6, bd_tensile_strength=6e6),
    specimens=dict(ucs_width=0.02, ucs_height=0.04, bd_diameter=0.02),
    mesh=dict(element_size=0.004, seed=1),
    solver=dict(device="cpu", precision="float32"),
    calibration=dict(history_points=60, max_evaluations=6, verify_pictures=False, convergence=False),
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


@pytest.mark.parametrize("kind, param, true, start, target_key, measured, search, fixed", [
    ("bd", "tensile_strength", 5e6, 3e6, "bd_tensile_strength", "bts", "tensile_step", {}),
    ("ucs", "cohesion", 20e6, 14e6, "ucs", "peak_stress", "_ucs_search", {"internal_friction_deg": 35.0}),
])
def test_search_step_recovers_its_parameter(tmp_path, kind, param, true, start, target_key, measured, search, fixed):
    """The tensile step recovers f_t from the BD strength it gives, the compressive step the cohesion
    from the UCS (at a fixed friction angle): within half the target's tolerance, the parameter within 6 %."""
    c = cal.Calibrator(cal.validate_targets(tiny()), str(tmp_path))
    c.p.update(fixed)
    target = getattr(c.simulate("probe", [(kind, c.material(**{param: true}), 0.0)])[0], measured)
    c.tg["targets"][target_key] = target
    c.p[param] = start
    r = getattr(c, search)()
    assert r.converged
    assert abs(r.value / target - 1) <= c.tg["tolerances"][target_key] / 2
    assert abs(c.p[param] / true - 1) < 0.06, r.history


def test_seeds_calibrate_the_mean_of_the_realisations(tmp_path, monkeypatch):
    """mesh.seeds = 3: every simulation runs on seeds 1, 2, 3 and reads their mean (the same numbers as
    three single runs of those seeds, to the bit: the mean of the same floats); the tensile step then
    meets the BD target with the mean, from the per-seed runs in the cache; each realisation's run has its
    own directory and the verification checks each one's BD crack origin."""
    d = tiny(test=dict(platen_velocity=1.0), mesh=dict(element_size=0.005, seeds=3))
    c = cal.Calibrator(cal.validate_targets(d), str(tmp_path / "cal"))
    mat = c.material(tensile_strength=5e6)
    singles = [cal._run_one(c.config_data("bd", mat, 0.0, seed=s), str(tmp_path / f"s{s}"), keep=False)
               for s in (1, 2, 3)]
    mean = c.simulate("probe", [("bd", mat, 0.0)])[0]
    assert mean.bts == float(np.mean([r.bts for r in singles])) and mean.bts != singles[0].bts
    assert c.runs_done == 3 and [x["seed"] for x in c.sims[-1]["seeds"]] == [1, 2, 3]
    assert len({x["dir"] for x in c.sims[-1]["seeds"]}) == 3
    c.tg["targets"]["bd_tensile_strength"] = mean.bts
    c.p["tensile_strength"] = 3e6
    r = c.tensile_step()
    assert r.converged and abs(r.value / mean.bts - 1) <= c.tg["tolerances"]["bd_tensile_strength"] / 2
    assert c.step_stats["tensile"]["runs"] + c.step_stats["tensile"]["cached"] == 3 * len(r.history)
    plan1 = cal.plan(cal.validate_targets(dict(d, mesh=dict(element_size=0.005))), "cpu")
    plan3 = cal.plan(cal.validate_targets(d), "cpu")
    assert plan3["simulations_one_pass"] == 3 * plan1["simulations_one_pass"]
    # the verification: the targets' values are the means; every realisation's BD origin is checked (seed 3's
    # is made to start at a platen: a later realisation than the first, whose origin the mean carries)
    real = cal.bd_origin

    def seed3_at_the_platen(result):
        o = real(result)
        return dict(o, found=True, valid=False, distance=0.45) if result.config["mesh"]["seed"] == 3 else o

    monkeypatch.setattr(cal, "bd_origin", seed3_at_the_platen)
    ver = c.verify(0, final_pictures=False)
    ucs_sim, bd_sim = c.sims[-2], c.sims[-1]
    row = {r["key"]: r for r in ver["table"]}
    assert row["ucs"]["simulated"] == float(np.mean([x["result"].peak_stress for x in ucs_sim["seeds"]]))
    assert row["bd_tensile_strength"]["simulated"] == float(np.mean([x["result"].bts for x in bd_sim["seeds"]]))
    invalid = [x["dir"] for x in bd_sim["seeds"] if not cal.bd_origin(x["result"])["valid"]]
    named = [x["dir"] for x in bd_sim["seeds"] if any(f"{x['dir']} " in ln for ln in ver["dissimilar"])]
    assert bd_sim["seeds"][2]["dir"] in invalid and named == invalid and len(ver["dissimilar"]) == len(invalid)
    assert "mean of 3 mesh realisations" in cal.seed_scatter_line(c, ver["sims"])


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
    # at D / h = 5 the BD crack may start anywhere on the loaded diameter: then the targets are met but the
    # test is not the laboratory's (status "not similar", naming the BD run)
    assert res["status"] in ("converged", "not similar"), res["message"]
    if res["status"] == "not similar":
        assert "BD crack" in res["message"] and "verify_bd" in res["message"]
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


def test_phi_search_censors_ductile_candidates_and_lands_where_it_would(tmp_path):
    """The phi_i search from 33 deg with 4 candidates a round reaches the ductile end of the tiny scene's
    bounds (slope 9.3 at 33 deg, 11.6 at 34 against a target of 2.3). With calibration.censor_factor = 3
    those biaxial runs stop once their stress passes targets.ucs + 3 x target slope x sigma_3: their
    slopes are lower bounds still above the target, the search takes the same rounds to the same phi_i,
    and the biaxial runs take fewer steps. With the factor 0 nothing is censored."""
    found = {}
    for f in (3.0, 0.0):
        d = tiny(test=dict(platen_velocity=0.5, confining_time=3.5e-5),
                 targets=dict(biaxial=[dict(confining_pressure=5e6, peak=100e6)]),
                 bounds=dict(internal_friction_deg=[20.0, 34.0]),
                 calibration=dict(max_evaluations=10, batch=True, censor_factor=f, candidates=4))
        c = cal.Calibrator(cal.validate_targets(d), str(tmp_path / f"f{f:g}"))

        def mc_factor(phi):
            return math.cos(math.radians(phi)) / (1 - math.sin(math.radians(phi)))

        c.p.update(internal_friction_deg=33.0, cohesion=20e6 * mc_factor(28.0) / mc_factor(33.0))
        known = c.material(internal_friction_deg=28.0, cohesion=20e6)
        ucs, bi = c.simulate("probe", [("ucs", known, 0.0), ("biaxial", known, 5e6)])
        c.tg["targets"].update(ucs=ucs.peak_stress, biaxial=[dict(confining_pressure=5e6, peak=bi.peak_stress)])
        target = cal.envelope_slope(ucs.peak_stress, c.tg["targets"]["biaxial"])
        r = c._phi_search()
        assert r.converged, r.history
        sims = (tmp_path / f"f{f:g}" / "sims").glob("*biaxial*/summary.json")
        steps = sum(json.loads(p.read_text())["steps"] for p in sims)
        found[f] = (c.p["internal_friction_deg"], r.rounds, steps, c.history["compressive"])
    censored = [h for h in found[3.0][3] if h["censored"]]
    assert censored and all(h["slope_sim"] > target for h in censored)
    assert not any(h["censored"] for h in found[0.0][3])
    assert found[3.0][:2] == found[0.0][:2]
    assert found[3.0][2] < 0.9 * found[0.0][2]


def test_a_censored_candidate_below_the_target_slope_ends_the_search_by_name(tmp_path, monkeypatch):
    """A censored peak is a lower bound: a candidate whose censored slope is not above the target (its
    UCS far above the target's) cannot be placed, so the search ends naming the key to change."""
    from warpfdem.lab import LabResult

    d = tiny(targets=dict(biaxial=[dict(confining_pressure=5e6, peak=100e6)]), calibration=dict(censor_factor=3.0))
    c = cal.Calibrator(cal.validate_targets(d), str(tmp_path))

    def fake(step, jobs, **kw):
        cap = jobs[1][4]["stop_above_stress"]  # the biaxial job carries its cap
        return [LabResult(test="ucs", status="complete", peak_stress=cap - 1e6)] + [
            LabResult(test="biaxial", status="censored: axial stress above the cap", peak_stress=cap)]

    monkeypatch.setattr(c, "simulate", fake)
    with pytest.raises(cal.CalibrationError, match="calibration.censor_factor"):
        c._phi_search()


def test_batch_size_splits_a_round_into_batches_each_cached_as_it_ends(tmp_path, monkeypatch):
    """calibration.batch_size = 2: a round of three runs goes as batches of 2 and 1, the runs expected
    to end first together, and the first batch's runs are in the cache before the second starts (a call
    cut mid-round keeps them); the results come back in the order asked; the dry run's round estimate is
    the sum of its batches', grouped the same way."""
    from warpfdem import lab

    d = tiny(calibration=dict(batch=True, batch_size=2))
    c = cal.Calibrator(cal.validate_targets(d), str(tmp_path))
    real, sizes = lab.run_batch, []

    def spy(configs, **kw):
        cache = tmp_path / cal.CACHE_DIR
        sizes.append((sorted(x["material"]["cohesion"] for x in configs),
                      len(os.listdir(cache)) if cache.exists() else 0))
        return real(configs, **kw)

    monkeypatch.setattr(lab, "run_batch", spy)
    mats = [c.material(cohesion=x) for x in (25e6, 15e6, 20e6)]
    res = c.simulate("probe", [("ucs", m, 0.0) for m in mats])
    assert sizes == [([15e6, 20e6], 0), ([25e6], 2)]  # the two weaker (shorter) runs share the first batch
    assert res[1].peak_stress < res[2].peak_stress < res[0].peak_stress
    assert res[1].steps < res[2].steps < res[0].steps  # what the grouping expected
    r = dict(rate=1e9, floor=0.0, overheads=dict(row=(2e-3, 1e-8), detect=(5e-3, 1e-7)))
    one = dict(kind="ucs", triangles=10_000, steps=100_000, rows=500, graph_steps=50, breakage_chunks=1)
    assert cal.round_seconds([one] * 24, r, True, batch_size=8) == pytest.approx(
        3 * cal.round_seconds([one] * 8, r, True), rel=1e-12)
    long = dict(one, steps=400_000)
    assert cal.round_seconds([one, long] * 4, r, True, batch_size=4) == pytest.approx(
        cal.round_seconds([one] * 4, r, True) + cal.round_seconds([long] * 4, r, True), rel=1e-12)
    assert "(batched, at most 2 runs a batch)" in cal.format_plan(cal.plan(cal.validate_targets(d), "cuda"))


def test_run_length_orders_runs_by_what_they_load_to(tmp_path):
    """run_length (the batches' order): BD, UCS, then biaxial by confinement; within one, the stronger
    material (a cohesion search's higher c; a friction search's steeper candidate, whose c is lowered to
    keep the Mohr-Coulomb UCS) is longer; batch_groups cut in that order gives the least summed longest
    run of the partitions into batches of the size."""
    import itertools

    c = cal.Calibrator(cal.validate_targets(tiny()), str(tmp_path))
    L = lambda kind, conf=0.0, **m: cal.run_length(c.config_data(kind, c.material(**m), conf))  # noqa: E731
    assert L("bd") < L("ucs") < L("biaxial", 5e6) < L("biaxial", 10e6)
    assert L("ucs", cohesion=10e6) < L("ucs", cohesion=20e6)
    assert L("bd", tensile_strength=2e6) < L("bd", tensile_strength=3e6)
    mc = lambda phi: math.cos(math.radians(phi)) / (1.0 - math.sin(math.radians(phi)))  # noqa: E731
    steep = dict(internal_friction_deg=45.0, cohesion=20e6 * mc(30.0) / mc(45.0))  # the same MC UCS as (20 MPa, 30)
    assert L("ucs", **steep) == pytest.approx(L("ucs", cohesion=20e6, internal_friction_deg=30.0), rel=1e-12)
    assert L("biaxial", 5e6, cohesion=20e6, internal_friction_deg=30.0) < L("biaxial", 5e6, **steep)
    steps = [5, 1, 9, 3, 7, 2]
    best = min(sum(max(steps[i] for i in p[k:k + 2]) for k in (0, 2, 4))
               for p in itertools.permutations(range(6)))
    assert sum(max(g) for g in cal.batch_groups(steps, 2, key=lambda x: x)) == best == 2 + 5 + 9


# ------------------------------------------------------------------ issue 21: robust to interruption and users
@pytest.mark.parametrize("change, key", [
    (dict(bounds=dict(poisson_ratio=[0.1, 0.7])), "bounds.poisson_ratio"),
    (dict(bounds=dict(poisson_ratio=[-0.1, 0.3])), "bounds.poisson_ratio"),
    (dict(bounds=dict(cohesion=[-1e6, 5e6])), "bounds.cohesion"),
    (dict(bounds=dict(tensile_strength=[5e6, 1e6])), "bounds.tensile_strength"),
    (dict(bounds=dict(youngs_modulus=[0.0, 5e10])), "bounds.youngs_modulus"),
    (dict(bounds=dict(internal_friction_deg=[20.0, 95.0])), "bounds.internal_friction_deg"),
    (dict(start=dict(poisson_ratio=0.5)), "start.poisson_ratio"),
    (dict(start=dict(cohesion=-2e6)), "start.cohesion"),
    (dict(start=dict(mode1_energy=0.0)), "start.mode1_energy"),
    (dict(bounds=dict(cohesion=[1e6, 2e6]), start=dict(cohesion=5e6)), "start.cohesion"),
    (dict(calibration=dict(convergence_sizes=[0.004])), "calibration.convergence_sizes"),
    (dict(targets=dict(patterns=dict(ucs_shear_share=0.3))), "targets.patterns.ucs_shear_share"),
])
def test_bad_bounds_and_starts_named_one_line(change, key):
    with pytest.raises(ConfigError) as exc:
        cal.validate_targets(tiny(**change))
    msg = str(exc.value)
    assert key in msg and "\n" not in msg
    # admissible ones pass: nu in [0, 0.5), positive strengths, start inside
    cal.validate_targets(tiny(bounds=dict(poisson_ratio=[0.0, 0.49], cohesion=[1e6, 5e7]), start=dict(cohesion=2e7)))


def _toml_value(v):
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return json.dumps(v)


def _toml(d):
    lines = []
    for sec, tab in d.items():
        lines.append(f"[{sec}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in tab.items()]
    return "\n".join(lines) + "\n"


def test_cli_bad_bound_exit_2_one_line(tmp_path, capsys):
    from warpfdem import cli

    p = tmp_path / "targets.toml"
    p.write_text(_toml(tiny(bounds=dict(poisson_ratio=[0.1, 0.7]))))
    assert cli.main(["calibrate", str(p), "--out", str(tmp_path / "out")]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warpfdem:")]
    assert len(err) == 1 and "bounds.poisson_ratio" in err[0] and "0.5" in err[0]
    assert not (tmp_path / "out").exists()


def test_sim_key_follows_result_affecting_config_only():
    c = cal.Calibrator(cal.validate_targets(tiny()), "", dry_run=True)
    d = c.config_data("bd", c.material(), 0.0)
    k = cal.sim_key(d)
    assert cal.sim_key(json.loads(json.dumps(d))) == k  # canonical: the same config, the same key
    neutral = json.loads(json.dumps(d))
    neutral["solver"]["device"] = "cuda:3"
    neutral["output"].update(pictures=True, progress=True)
    assert cal.sim_key(neutral) == k
    for section, key, value in (("mesh", "seed", 2), ("material", "cohesion", 1.01 * d["material"]["cohesion"]),
                                ("mesh", "element_size", 0.003), ("test", "platen_velocity", 0.2)):
        other = json.loads(json.dumps(d))
        other[section][key] = value
        assert cal.sim_key(other) != k, (section, key)


def test_a_cache_from_before_later_keys_keeps_its_keys():
    """A key added to the config after results were cached counts only away from its default
    (lab.config LATER_KEYS), so the caches a calibration left keep serving it: here the runs of the
    1 mm mortar's GPU cache (ba1a540, before test.stop_past_peak_strain and test.stop_above_stress,
    which had invalidated every entry). A new package version changes every key on purpose: then
    this test is due for a cache of that version."""
    import glob

    from warpfdem import __version__

    if __version__ != "0.1.0":
        pytest.skip("the committed cache is of version 0.1.0")
    entries = [json.load(open(f)) for f in sorted(glob.glob(os.path.join(
        os.path.dirname(__file__), "..", "studies", "calibration_lab", "results",
        "nvidia-h200-2026-12-25-68e8f27-ba1a540-mortar-partial", "cache", "[0-9a-f]*.json")))]
    assert len(entries) >= 30
    assert [e["key"] for e in entries] == [cal.sim_key(e["result"]["config"]) for e in entries]


def test_dry_run_lists_plan_runs_nothing(tmp_path, capsys, monkeypatch):
    from warpfdem import cli, lab

    def boom(*a, **k):
        raise AssertionError("a dry run ran a simulation")

    monkeypatch.setattr(cal, "_run_one", boom)
    monkeypatch.setattr(lab, "run_batch", boom)
    d = tiny(targets=dict(biaxial=[dict(confining_pressure=5e6, peak=103e6)]), calibration=dict(convergence=True))
    p = tmp_path / "targets.toml"
    p.write_text(_toml(d))
    out = tmp_path / "out"
    assert cli.main(["calibrate", str(p), "--out", str(out), "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert not out.exists()
    for word in ("tensile", "compressive", "verify", "convergence", "estimate", "h=2.67 mm", "<= 6"):
        assert word in text, word
    # the plan's numbers: one pass = the rounds' runs at their bounds; a finer mesh costs more; a GPU batch less
    tg = cal.validate_targets(d)
    pl = cal.plan(tg, "cpu")
    assert pl["simulations_one_pass"] == sum(len(r["runs"]) * r["rounds"] for r in pl["rounds"])
    assert pl["simulations_max"] > pl["simulations_one_pass"]
    fine = cal.plan(cal.validate_targets(tiny(mesh=dict(element_size=0.002), calibration=dict(convergence=True))), "cpu")
    coarse = cal.plan(cal.validate_targets(tiny(calibration=dict(convergence=True))), "cpu")
    assert fine["seconds_one_pass"] > 1.8 * coarse["seconds_one_pass"]  # twice the steps (the floor per step here)
    gpu = cal.plan(tg, "cuda")
    assert gpu["batched"] and gpu["candidates"] == 8
    # a GPU batch is the faster where the steps outweigh the host's work per row and re-detection: at the
    # 500-triangle mesh (at the 134-triangle one the two depend on the measured host costs, RUN_OVERHEADS)
    fine_gpu = cal.plan(cal.validate_targets(tiny(mesh=dict(element_size=0.002), calibration=dict(convergence=True))),
                        "cuda")
    assert fine_gpu["batched"] and fine_gpu["seconds_one_pass"] < 0.9 * fine["seconds_one_pass"]


def test_line_fit_recovers_a_line_and_keeps_both_terms_nonnegative():
    x = np.array([100.0, 2000.0, 12000.0])
    assert np.allclose(cal._line_fit(x, 3e-4 + 2.5e-7 * x), (3e-4, 2.5e-7), rtol=1e-9)
    off, slope = cal._line_fit(x, -1e-3 + 1e-6 * x)  # a negative offset: through 0 instead
    assert off == 0.0 and slope == pytest.approx(np.dot(x, -1e-3 + 1e-6 * x) / np.dot(x, x))
    assert cal._line_fit(x, np.array([3.0, 2.0, 1.0])) == (2.0, 0.0)  # falling: the mean, flat
    assert cal._line_fit(np.array([50.0]), np.array([1e-4])) == (0.0, 2e-6)  # one size: proportional


def test_round_seconds_spreads_runs_over_the_worker_processes():
    r = dict(rate=1e6, floor=0.0)  # 1 s = 1e6 triangle-steps
    runs = [dict(triangles=1000, steps=s) for s in (2000, 3000, 2000)]  # 2, 3 and 2 s
    assert cal.round_seconds(runs, r, False, 1) == pytest.approx(7.0)
    assert cal.round_seconds(runs, r, False, 2) == pytest.approx(4.0)  # 3 | 2 + 2
    assert cal.round_seconds(runs, r, False, 8) == pytest.approx(3.0)
    assert cal.round_seconds(runs, r, True, 2) == pytest.approx(9.0)  # one model: 3000 steps of 3000 triangles
    d = tiny(calibration=dict(workers=2))
    two, one = cal.plan(cal.validate_targets(d), "cpu"), cal.plan(cal.validate_targets(tiny()), "cpu")
    assert two["seconds_one_pass"] < one["seconds_one_pass"]


def test_overhead_seconds_counts_rows_and_the_re_detections_of_any_run_side_by_side():
    """A run's time besides its steps: rows x row cost + chunks x (share of chunks that re-detect) x detection
    cost; K runs in one model re-detect when any of them does (1 - (1 - p)^K), at the summed triangles;
    contact_breakage_chunks N takes N chunks' breaks in one."""
    r = dict(rate=1e9, floor=0.0, overheads=dict(row=(2e-3, 1e-8), detect=(5e-3, 1e-7)))
    p = cal.DETECT_SHARE["ucs"]
    one = dict(kind="ucs", triangles=10_000, steps=100_000, rows=500, graph_steps=50, breakage_chunks=1)
    chunks = 100_000 / 50 + cal.CHUNKS_PER_ROW * 500
    want = 500 * (2e-3 + 1e-4) + chunks * p * (5e-3 + 1e-3)
    assert cal.overhead_seconds([one], r) == pytest.approx(want, rel=1e-12)
    k = 8
    want8 = 8 * 500 * (2e-3 + 8e-4) + (2000 + cal.CHUNKS_PER_ROW * 8 * 500) * (1 - (1 - p) ** k) * (5e-3 + 8e-3)
    assert cal.overhead_seconds([one] * k, r) == pytest.approx(want8, rel=1e-12)
    assert cal.overhead_seconds([one] * k, r) > k * cal.overhead_seconds([one], r)  # a batch re-detects for all
    lazy = dict(one, breakage_chunks=4)
    assert cal.overhead_seconds([lazy], r) == pytest.approx(500 * 2.1e-3 + chunks * p / 4 * 6e-3, rel=1e-12)
    assert cal.overhead_seconds([one], dict(rate=1e9, floor=0.0)) == 0.0  # a rate entry without overheads
    # the plan adds it to every round: a GPU batch of 8 UCS candidates costs more than its steps alone
    tg = cal.validate_targets(tiny())
    pl = cal.plan(tg, "cuda")
    row = next(x for x in pl["rounds"] if x["step"] == "compressive")
    runs = row["runs"]
    steps_only = cal.run_seconds(sum(x["triangles"] for x in runs), max(x["steps"] for x in runs), pl["rate"])
    assert row["seconds_per_round"] == pytest.approx(steps_only + cal.overhead_seconds(runs, pl["rate"]), rel=1e-12)
    assert row["seconds_per_round"] > 1.5 * steps_only


def test_dry_run_measure_times_the_planned_meshes_on_this_device(tmp_path, capsys):
    """--dry-run --measure: the plan's times come from the planned meshes sampled on the device (their
    real triangle counts, every size of the convergence ladder), not from the committed rates."""
    from warpfdem import cli
    from warpfdem.lab import validate_config
    from warpfdem.lab.specimen import Specimen

    d = tiny(calibration=dict(convergence=True))
    tg = cal.validate_targets(d)
    r = cal.measure_rate(tg, "cpu", steps=20)
    c = cal.Calibrator(tg, "", dry_run=True)
    assert [(x["kind"], x["element_size"]) for x in r["samples"]] == [
        (k, h) for h in [c.h] + c.finer_sizes() for k in ("ucs", "bd")]
    for x in r["samples"]:
        spec = Specimen.from_config(validate_config(c.config_data(x["kind"], c.material(), 0.0, h=x["element_size"])))
        assert x["triangles"] == len(spec.mesh.triangles)
        assert x["step_seconds"] > 0.0 and x["setup_seconds"] > 0.0
    assert r["rate"] > 0.0 and r["offset"] >= 0.0 and min(r["setup"]) >= 0.0
    pl = cal.plan(tg, "cpu", r)
    assert pl["rate"] is r
    assert all(x["redetect_seconds"] > 0.0 for x in r["samples"]) and r["overheads"]["detect"] != (0.0, 0.0)
    for row in pl["rounds"]:  # one run at a time on the CPU: each run set up, stepped, its rows and re-detections
        want = sum(r["setup"][0] + r["setup"][1] * x["triangles"]
                   + x["steps"] * (r["offset"] + x["triangles"] / r["rate"]) + cal.overhead_seconds([x], r)
                   for x in row["runs"])
        assert row["seconds_per_round"] == pytest.approx(want, rel=1e-12)
        assert all(cal.overhead_seconds([x], r) > 0.0 for x in row["runs"])
    p = tmp_path / "targets.toml"
    p.write_text(_toml(d))
    assert cli.main(["calibrate", str(p), "--dry-run", "--measure", "12"]) == 0
    assert "sampled step times: ucs h=4 mm" in capsys.readouterr().out
    for argv, key in ((["--dry-run", "--measure", "5"], "--measure = 5"), (["--measure", "50"], "--dry-run")):
        assert cli.main(["calibrate", str(p), "--out", str(tmp_path / "o"), *argv]) == 2
        assert key in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_estimate_run_close_to_a_tiny_run_steps():
    """The dry run's steps estimate against the tiny scene's runs (UCS 17 220 steps, BD 9 330 at f9456d9,
    CPU float32): within 25 %; the triangles within 15 % of the mesh's."""
    from warpfdem.lab import validate_config
    from warpfdem.lab.specimen import Specimen

    c = cal.Calibrator(cal.validate_targets(tiny()), "", dry_run=True)
    for kind, steps in (("ucs", 17220), ("bd", 9330)):
        d = c.config_data(kind, c.material(), 0.0)
        e = cal.estimate_run(d)
        assert abs(e["steps"] / steps - 1) < 0.25, (kind, e)
        n = len(Specimen.from_config(validate_config(d)).mesh.triangles)
        assert abs(e["triangles"] / n - 1) < 0.15, (kind, e, n)


def test_killed_calibration_resumes_from_its_cache(tmp_path, monkeypatch):
    """Killed (Ctrl-C) as its second simulation starts, the rerun of the same calibration into the same directory
    runs only the simulations that had not finished; a third rerun runs none and gives the same result."""
    d = tiny(bounds=dict(tensile_strength=[1e6, 2e6]), start=dict(tensile_strength=1.5e6), test=dict(platen_velocity=1.0))
    real = cal._run_one
    calls = []

    def killed_at_second(*a, **k):
        if len(calls) == 1:
            raise KeyboardInterrupt
        calls.append(a[1])
        return real(*a, **k)

    monkeypatch.setattr(cal, "_run_one", killed_at_second)
    with pytest.raises(KeyboardInterrupt):
        cal.calibrate(None, str(tmp_path), data=d)
    assert len(calls) == 1 and len([p for p in (tmp_path / "cache").glob("*.json") if not p.name.startswith("linear-")]) == 1

    def counting(*a, **k):
        calls.append(a[1])
        return real(*a, **k)

    monkeypatch.setattr(cal, "_run_one", counting)
    calls.clear()
    res = cal.calibrate(None, str(tmp_path), data=d)
    assert res["status"] == "conflict" and res["simulations"] >= 2
    assert res["simulations_cached"] == 1 and len(calls) == res["simulations_run"] == res["simulations"] - 1
    calls.clear()
    again = cal.calibrate(None, str(tmp_path), data=d)
    assert calls == [] and again["simulations_cached"] == again["simulations"] == res["simulations"]
    assert again["linear_solves_cached"] == again["linear_solves"] == res["linear_solves"] > 0
    assert again["message"] == res["message"] and again["material"] == res["material"]
    report = (tmp_path / "report.md").read_text()
    assert "| tensile |" in report and f"{res['simulations']} from the cache" in report
    # a changed result-affecting config (another mesh realisation) runs again
    calls.clear()
    c = cal.Calibrator(cal.validate_targets(dict(d, mesh=dict(element_size=0.004, seed=2))), str(tmp_path))
    c.simulate("probe", [("bd", c.material(), 0.0)])
    assert len(calls) == 1 and c.runs_done == 1 and c.runs_cached == 0


def test_a_calibration_run_killed_after_its_checkpoint_continues_from_it(tmp_path):
    """A calibration simulation stopped after a checkpoint (here by a step limit, result-neutral: what a kill
    leaves) is continued from that checkpoint when the calibrator runs it again, to the uninterrupted run's
    history bit for bit on the CPU; a checkpoint of another config in the directory is not resumed."""
    c = cal.Calibrator(cal.validate_targets(tiny(test=dict(platen_velocity=1.0))), str(tmp_path))
    data = c.config_data("ucs", c.material(), 0.0)
    data["output"]["checkpoint_every"] = 5
    ref = cal._run_one(data, str(tmp_path / "ref"), keep=True)
    assert ref.complete and ref.resumed_at_steps == []
    cut = dict(data, solver=dict(data["solver"], max_steps=ref.steps // 2))
    assert lab.run_lab(cut, out_dir=str(tmp_path / "run")).status.startswith("incomplete")
    out = cal._run_one(data, str(tmp_path / "run"), keep=True)
    assert out.complete and len(out.resumed_at_steps) == 1 and 0 < out.resumed_at_steps[0] <= ref.steps // 2
    assert (tmp_path / "run" / "history.csv").read_text() == (tmp_path / "ref" / "history.csv").read_text()
    assert out.peak_stress == ref.peak_stress and out.steps == ref.steps
    other = dict(cut, mesh=dict(cut["mesh"], seed=2))
    lab.run_lab(other, out_dir=str(tmp_path / "seed2"))
    fresh = cal._run_one(data, str(tmp_path / "seed2"), keep=True)
    assert fresh.resumed_at_steps == [] and fresh.peak_stress == ref.peak_stress
    # a checkpoint whose run.h5 was removed (a GPU round's tidy-up did: the resume ended in a traceback)
    lab.run_lab(cut, out_dir=str(tmp_path / "bare"))
    (tmp_path / "bare" / "run.h5").unlink()
    assert (tmp_path / "bare" / "checkpoint.npz").exists()
    again = cal._run_one(data, str(tmp_path / "bare"), keep=True)
    assert again.resumed_at_steps == [] and again.peak_stress == ref.peak_stress and again.steps == ref.steps


# ------------------------------------------------------------------ issue 21: mesh-aware calibration
def test_convergence_step_flags_a_coarse_mesh(tmp_path):
    """h = 5 mm (4 elements across the 20 mm disc and the 20 mm wide UCS specimen; platens at 1 m/s) against
    h / 2: the strengths change by more than the 5 % tolerance; the step says mesh-dependent with the change
    it measured. The same runs (from the cache) with a tolerance above that change pass."""
    d = tiny(mesh=dict(element_size=0.005), test=dict(platen_velocity=1.0),
             calibration=dict(convergence=True, convergence_ratio=2.0))
    c = cal.Calibrator(cal.validate_targets(d), str(tmp_path))
    conv = c.convergence_step()
    assert c.runs_done == 4
    coarse = {s["kind"]: s["result"] for s in c.sims if s["element_size"] == 0.005}
    fine = {s["kind"]: s["result"] for s in c.sims if s["element_size"] == 0.0025}
    ucs_change = 1 - coarse["ucs"].peak_stress / fine["ucs"].peak_stress  # from h to the finer size, of the finer
    bd_change = 1 - coarse["bd"].bts / fine["bd"].bts
    assert conv["ucs_change"] == pytest.approx(ucs_change) and conv["bd_change"] == pytest.approx(bd_change)
    assert max(abs(ucs_change), abs(bd_change)) > 0.05
    assert conv["mesh_dependent"] and "mesh-dependent at h = 5 mm" in conv["message"] and "2.5 mm" in conv["message"]
    # one realisation a size: no standard errors, no scatter verdict
    assert conv["realisations"] == 1 and conv["scatter_message"] == "" and math.isnan(conv["ladder"][0]["bd_se"])
    text = "\n".join(cal.convergence_lines(conv, c.h))
    assert f"| {conv['bd_change'] * 100:+.2f} % |" in text and "+-" not in text and "does not measure" in text
    loose = max(abs(ucs_change), abs(bd_change)) * 1.1
    if loose < 1:
        d["calibration"]["convergence_tolerance"] = loose
        c2 = cal.Calibrator(cal.validate_targets(d), str(tmp_path))
        conv2 = c2.convergence_step()
        assert c2.runs_done == 0 and c2.runs_cached == 4
        assert not conv2["mesh_dependent"] and conv2["message"] == ""


def test_convergence_step_measures_the_realisations_scatter(tmp_path):
    """mesh.seeds = 2: each size's strengths are the means of two realisations, each with its standard error
    (the std, n - 1, over sqrt n: |x1 - x2| / 2 for two) from the per-realisation runs, and each change
    a / b - 1 with two standard errors (first order: (se_a / b)^2 + (a se_b / b^2)^2); where those exceed
    the tolerance the step says it cannot resolve it."""
    d = tiny(mesh=dict(element_size=0.005, seeds=2), test=dict(platen_velocity=1.0),
             calibration=dict(convergence=True, convergence_ratio=2.0))
    c = cal.Calibrator(cal.validate_targets(d), str(tmp_path))
    conv = c.convergence_step()
    assert c.runs_done == 8 and conv["realisations"] == 2
    for row in conv["ladder"]:
        for key, kind, field_ in (("ucs", "ucs", "peak_stress"), ("bd", "bd", "bts")):
            xs = [getattr(x["result"], field_) for s in c.sims if s["kind"] == kind and s["element_size"] == row["h"]
                  for x in s["seeds"]]
            assert len(xs) == 2 and xs[0] != xs[1] and row[key] == pytest.approx(np.mean(xs), rel=1e-12)
            assert row[key + "_se"] == pytest.approx(abs(xs[0] - xs[1]) / 2, rel=1e-9)
    a, b = conv["ladder"]
    for key in ("ucs", "bd"):
        var = (a[key + "_se"] / b[key]) ** 2 + (a[key] * b[key + "_se"] / b[key] ** 2) ** 2
        assert a[key + "_change_2se"] == pytest.approx(2 * math.sqrt(var), rel=1e-12)
    tol = c.tg["calibration"]["convergence_tolerance"]
    span = [(abs(a[k + "_change"]) - a[k + "_change_2se"], abs(a[k + "_change"]) + a[k + "_change_2se"])
            for k in ("ucs", "bd")]
    decided = any(lo > tol for lo, _ in span) or all(hi <= tol for _, hi in span)
    assert a["resolved"] == decided and bool(conv["scatter_message"]) == (not decided)
    # the same realisations judged against a tolerance inside the BD change's +- band: undecided, and said
    c.tg["calibration"]["convergence_tolerance"] = abs(a["bd_change"])
    conv2 = c.convergence_step()
    assert c.runs_done == 8 and not conv2["ladder"][0]["resolved"]  # (from the cache)
    assert "within the scatter of its 2 mesh realisations" in conv2["scatter_message"]
    assert f"BD {a['bd_change'] * 100:+.1f} +- {a['bd_change_2se'] * 100:.1f} %" in conv2["scatter_message"]
    text = "\n".join(cal.convergence_lines(conv2, c.h))  # report.md: the +- in the table, the warning under it
    assert f"| {a['bd_change'] * 100:+.2f} +- {a['bd_change_2se'] * 100:.1f} % |" in text
    assert "means over 2 mesh realisations" in text and conv2["scatter_message"] in text


def _strength_law(h):
    """A mesh dependence with a known answer: the UCS and BD strengths of a mesh of element size h [m] grow
    as 1 + 40 h (the change from 5 to 3.3 mm is 6.0 %, from 3.3 to 2.5 mm 2.9 %, 2.5 to 2 mm 1.9 %)."""
    return lab.LabResult(test="ucs", peak_stress=80e6 * (1 + 40 * h), bts=6e6 * (1 + 40 * h))


@pytest.mark.parametrize("tolerance, visited, status", [
    (0.05, [0.005, 0.0033], "converged"),  # 5 mm fails; 3.3 mm is the coarsest within 5 % of its finer one
    (0.01, [0.005, 0.0033, 0.0025, 0.002], "mesh-dependent"),  # none within 1 %: down to the last checkable size
])
def test_pick_element_size_calibrates_again_down_the_ladder(tmp_path, monkeypatch, tolerance, visited, status):
    """calibration.pick_element_size: mesh-dependent at h, the procedure calibrates again at the coarsest size
    of the ladder within the tolerance of its next finer one (else the next finer size), until a size passes
    or none is left with a finer one to check it against; calibrated.toml and report.md name the size it
    ended at. The searches are replaced by a known mesh dependence (_strength_law); the judgement, the
    convergence step and the loop are the procedure's own."""
    d = tiny(mesh=dict(element_size=0.005),
             calibration=dict(convergence=True, convergence_sizes=[0.0033, 0.0025, 0.002, 0.0015],
                              convergence_tolerance=tolerance, pick_element_size=True))
    c = cal.Calibrator(cal.validate_targets(d), str(tmp_path))
    searched = []

    def search_and_verify():
        searched.append(c.h)
        ver = dict(ucs=_strength_law(c.h), bd=_strength_law(c.h), biaxial=[], table=[], dissimilar=[], patterns=[],
                   central_share=1.0, pattern_ok=True, sims=[], bd_origin=dict(max_distance=0.25, found=False))
        return "converged", "", ver

    monkeypatch.setattr(c, "_search_and_verify", search_and_verify)
    monkeypatch.setattr(c, "simulate", lambda step, jobs, **k: [_strength_law(j[3]) for j in jobs])
    res = c.run()
    assert searched == visited and res["status"] == status and res["element_size"] == visited[-1]
    assert [p["h"] for p in res["element_size_picks"]] == visited[:-1]
    assert [p["next"] for p in res["element_size_picks"]] == visited[1:]
    for p in res["element_size_picks"]:
        assert abs(p["ucs_change"]) > tolerance
    final = res["convergence"]
    assert final["ladder"][0]["h"] == visited[-1] and [r["h"] for r in final["ladder"][1:]] == [
        x for x in d["calibration"]["convergence_sizes"] if x < visited[-1]]
    assert final["mesh_dependent"] == (status == "mesh-dependent")
    assert lab.load_config(str(tmp_path / "calibrated.toml")).mesh.element_size == visited[-1]
    report = (tmp_path / "report.md").read_text()
    assert "## Element size picked" in report and f"| {visited[-2] * 1e3:g} |" in report


def test_pick_element_size_needs_a_ladder():
    for calib in (dict(pick_element_size=True, convergence=True), dict(
            pick_element_size=True, convergence=True, convergence_sizes=[0.002]), dict(
            pick_element_size=True, convergence=False, convergence_sizes=[0.003, 0.002])):
        with pytest.raises(ConfigError, match="calibration.pick_element_size"):
            cal.validate_targets(tiny(calibration=calib))


def test_calibrated_toml_stores_element_size_and_run_warns_at_another(tmp_path):
    from warpfdem import lab
    from warpfdem.lab.specimen import Specimen

    c = cal.Calibrator(cal.validate_targets(tiny()), str(tmp_path))
    path = str(tmp_path / "calibrated.toml")
    cal.write_calibrated_toml(path, c)
    cfg = lab.load_config(path)
    assert cfg.calibrated_element_size == 0.004 and cfg.mesh.element_size == 0.004
    assert cfg.to_dict()["material"]["calibrated_element_size"] == 0.004
    assert "material.calibrated_element_size" not in cfg.result_keys()
    same = Specimen.from_config(cfg).sanity_warnings()
    assert not any("calibrated_element_size" in w for w in same)
    other = Specimen.from_config(cfg.replace(**{"mesh.element_size": 0.003})).sanity_warnings()
    hits = [w for w in other if w.startswith("material.calibrated_element_size")]
    assert len(hits) == 1 and "0.003" in hits[0] and "0.004" in hits[0]


# ------------------------------------------------------------------ issue 21: fracture similitude
def test_verification_rejects_a_platen_initiated_bd_crack(tmp_path, monkeypatch):
    """The verification's BD disc made to crack under its top platen (a weak zone there, as in
    tests/test_lab.py): the BD origin check of the procedure reports the test as not similar, naming the run."""
    from warpfdem.lab.specimen import Specimen

    orig = Specimen.from_config.__func__

    def weak_under_platen(cls, cfg):
        spec = orig(cls, cfg)
        if cfg.test.kind == "bd":
            R = 0.5 * cfg.test.diameter
            cen = spec.mesh.points[spec.mesh.triangles].mean(1)
            spec.mesh.material[:] = np.where((np.abs(cen[:, 0]) < 0.15 * R) & (cen[:, 1] > 0.6 * R), 1, 0)
            m = cfg.material
            spec.materials = {1: dataclasses.replace(m, tensile_strength=m.tensile_strength / 3,
                                                     mode1_energy=m.mode1_energy / 9, mode2_energy=m.mode2_energy / 9)}
        return spec

    monkeypatch.setattr(Specimen, "from_config", classmethod(weak_under_platen))
    d = tiny(mesh=dict(element_size=0.002), test=dict(platen_velocity=0.3), calibration=dict(cache=False))
    c = cal.Calibrator(cal.validate_targets(d), str(tmp_path))
    bd = c.simulate("verify", [("bd", c.material(), 0.0)])[0]  # the verification's BD run (its UCS: not needed)
    o = cal.bd_origin(bd)
    assert o["found"] and not o["valid"] and o["distance"] > cal.BD_ORIGIN_MAX, o
    lines = cal.dissimilarities(o, c.sims[0]["dir"], [])
    assert len(lines) == 1 and "BD crack" in lines[0] and c.sims[0]["dir"] in lines[0] and "not central" in lines[0]
    # and the status the procedure gives such a verification (targets met, crack at a platen): "not similar"
    assert cal.dissimilarities(dict(found=True, valid=True, distance=0.1, max_distance=0.25), "x", []) == []


def test_pattern_targets_compared_with_tolerance():
    from warpfdem.lab import LabResult

    pat = dict(broken=10, mode1_share=0.6, mode2_share=0.3, mixed_share=0.1,
               orientation_bins_deg=[0, 15, 30, 45, 60, 75, 90], orientation_counts=[5, 2, 1, 1, 1, 0])
    u = LabResult(test="ucs", patterns=pat)
    assert cal.pattern_share(pat, "axial_share") == pytest.approx(0.5)
    rows = cal.pattern_rows(dict(ucs_mode1_share=0.65, ucs_axial_share=0.2), 0.1, u, [])
    ok = {r["key"]: r["ok"] for r in rows}
    assert ok == dict(ucs_mode1_share=True, ucs_axial_share=False)
    tg = cal.validate_targets(tiny(targets=dict(patterns=dict(biaxial_mode2_share=0.5))))
    assert tg["targets"]["patterns"] == dict(biaxial_mode2_share=0.5) and tg["tolerances"]["patterns"] == 0.1


# ------------------------------------------------------------------ issue 21: K candidates per round
@pytest.mark.parametrize("f, target, x0, bounds, increasing", [
    (lambda x: x ** 3, 8.0, 1.0, (0.0, 10.0), True),
    (lambda x: 2.0 * x + 0.3 * math.sin(x), 7.0, 9.0, (0.0, 10.0), True),
    (lambda x: 1.0 / (1.0 + x), 0.2, 1.0, (0.0, 20.0), False),
    (lambda x: 0.8 * x ** 1.2, 5.0, 3.0, (0.3, 30.0), True),  # a strength about proportional to its parameter
    (lambda x: x ** 3, 300.0, 1.0, (0.0, 10.0), True),  # the root far outside the first round's spread
])
def test_k_candidate_search_recovers_root_in_fewer_rounds(f, target, x0, bounds, increasing):
    one = cal.find_root(f, target, x0, bounds, rtol=1e-3, max_evals=30, increasing=increasing)
    batches = []

    def fb(xs):
        batches.append(list(xs))
        return [f(x) for x in xs]

    r = cal.find_root_k(fb, target, x0, bounds, 8, rtol=1e-3, max_rounds=30, increasing=increasing)
    assert r.converged and abs(f(r.x) - target) <= 1e-3 * abs(target)
    assert r.rounds == len(batches) < one.evaluations
    assert all(1 <= len(b) <= 8 for b in batches) and r.evaluations == sum(map(len, batches))
    assert all(bounds[0] <= x <= bounds[1] for b in batches for x in b)
    # K = 1 is the one-at-a-time search
    r1 = cal.find_root_k(fb, target, x0, bounds, 1, rtol=1e-3, max_rounds=30, increasing=increasing)
    assert r1.x == one.x and r1.rounds == one.evaluations


def test_k_candidate_search_reports_unreachable_target():
    r = cal.find_root_k(lambda xs: list(xs), 20.0, 1.0, (0.0, 10.0), 4, rtol=1e-3, max_rounds=6)
    assert not r.converged and "cannot bracket" in r.message and "upper bound" in r.message and r.x == 10.0
    assert r.rounds <= 3


# ------------------------------------------------------------------ issue 21: the status the procedure gives
def _fake_verification(c, origin_valid: bool):
    from warpfdem.lab import LabResult

    t = c.tg["targets"]
    pat = dict(broken=10, mode1_share=0.8, mode2_share=0.1, mixed_share=0.1, central_share=0.9,
               orientation_bins_deg=[0, 45, 90], orientation_counts=[8, 2])
    u = LabResult(test="ucs", peak_stress=t["ucs"], youngs_modulus=t["youngs_modulus"],
                  poisson_ratio=t["poisson_ratio"], patterns=pat)
    bd = LabResult(test="bd", bts=t["bd_tensile_strength"], peak_stress=1.0, patterns=pat,
                   bd_crack_origin=dict(found=True, valid=origin_valid, distance=0.1 if origin_valid else 0.4,
                                        max_distance=cal.BD_ORIGIN_MAX))
    sims = [dict(dir="sims/000_verify_ucs_r0", kind="ucs", wall=1.0, confinement=0.0),
            dict(dir="sims/001_verify_bd_r0", kind="bd", wall=1.0, confinement=0.0)]
    tol = c.tg["tolerances"]
    table = [dict(key=k, label=k, target=v, simulated=v, error=0.0, unit=1.0, tolerance=tol[k], ok=True)
             for k, v in (("ucs", t["ucs"]), ("bd_tensile_strength", t["bd_tensile_strength"]))]
    o = cal.bd_origin(bd)
    return dict(table=table, ucs=u, bd=bd, biaxial=[], sims=sims, pattern_ok=True, central_share=0.9, bd_origin=o,
                patterns=[], dissimilar=cal.dissimilarities(o, sims[1]["dir"], []))


@pytest.mark.parametrize("origin_valid, change, status", [
    (True, 0.01, "converged"),
    (True, 0.12, "mesh-dependent"),
    (False, 0.01, "not similar"),
    (False, 0.12, "mesh-dependent"),
])
def test_procedure_status_needs_similar_fracture_and_converged_mesh(tmp_path, monkeypatch, origin_valid, change,
                                                                    status):
    """Targets met is "converged" only with a central BD crack and a converged mesh; else the status says which,
    the message and report.md say why (the steps stubbed: no simulation runs)."""
    c = cal.Calibrator(cal.validate_targets(tiny(calibration=dict(convergence=True, max_rounds=1))), str(tmp_path))
    for step in ("elastic_step", "tensile_step", "compressive_step"):
        monkeypatch.setattr(c, step, lambda: None)
    monkeypatch.setattr(c, "verify", lambda rnd, final_pictures: _fake_verification(c, origin_valid))
    t = c.tg["targets"]

    def fake_convergence(ver):  # the real step, its two runs at h / 1.5 stubbed: UCS `change` below h's
        from warpfdem.lab import LabResult

        fine = [LabResult(test="ucs", peak_stress=t["ucs"] / (1 + change)), LabResult(test="bd", bts=t["bd_tensile_strength"])]
        monkeypatch.setattr(c, "simulate", lambda step, jobs, **k: fine)
        return cal.Calibrator.convergence_step(c, ver)

    monkeypatch.setattr(c, "convergence_step", fake_convergence)
    res = c.run()
    assert res["status"] == status, res["message"]
    report = (tmp_path / "report.md").read_text()
    assert "## Mesh convergence" in report and f"Status: **{status}**" in report
    if change > 0.05:
        # the finer mesh's UCS is below h's: the change from h to it is negative
        assert "mesh-dependent at h = 4 mm" in res["message"] and f"{-change * 100:+.1f} %" in res["message"]
    if not origin_valid:
        assert "001_verify_bd_r0" in res["message"] and "not central" in res["message"] and "(not similar)" in report
    else:
        assert "not similar" not in res["message"]


def test_progress_plain_lines_off_a_terminal_and_a_bar_on_one():
    import io

    plain = io.StringIO()
    p = cal.Progress(3, stream=plain)
    assert not p.live
    p.log("  [  1] tensile bd -> peak 1 MPa")
    p.advance("tensile", cached=False)
    p.close()
    assert plain.getvalue() == "  [  1] tensile bd -> peak 1 MPa\n"
    term = io.StringIO()
    p = cal.Progress(2, stream=term, live=True)
    p.log("a line")
    p.advance("verify", cached=True)
    p.close()
    assert "a line" in term.getvalue() and p.done == 1


def test_k_candidate_tensile_step_on_a_small_scene_takes_fewer_rounds(tmp_path):
    """The tensile step on the tiny disc (h = 5 mm, platens at 1 m/s): the BD strength of f_t = 5 MPa as
    the target, from 3 MPa. K = 3 candidates a round recovers f_t within 6 % in fewer rounds than the
    one-at-a-time search (the runs both searches share come from the cache)."""
    out = {}
    for k in (1, 3):
        dk = tiny(test=dict(platen_velocity=1.0), mesh=dict(element_size=0.005),
                  calibration=dict(search_rounds=4, candidates=k))
        c = cal.Calibrator(cal.validate_targets(dk), str(tmp_path))
        if "target" not in out:
            out["target"] = c.simulate("probe", [("bd", c.material(tensile_strength=5e6), 0.0)])[0].bts
        c.tg["targets"]["bd_tensile_strength"] = out["target"]
        c.p["tensile_strength"] = 3e6
        r = c.tensile_step()
        assert r.converged, r.history
        assert abs(r.value / out["target"] - 1) <= c.tg["tolerances"]["bd_tensile_strength"] / 2
        assert abs(c.p["tensile_strength"] / 5e6 - 1) < 0.06, r.history
        assert c.step_stats["tensile"]["rounds"] == r.rounds
        out[k] = r
    assert out[3].rounds < out[1].rounds, (out[1].history, out[3].history)


def test_lab_loading_geometry_and_programme_reach_the_runs():
    """[test] bd_loading (+ its jaw / cushion keys) goes to the BD runs only, the speed programme to every run;
    each run config is a valid lab config, its cache key follows the geometry, and a bad value names its key."""
    from warpfdem.lab import validate_config

    flat = cal.Calibrator(cal.validate_targets(tiny()), "", dry_run=True)
    c = cal.Calibrator(cal.validate_targets(tiny(test=dict(bd_loading="cushion", cushion_youngs_modulus=2e9,
                                                          loading="two_speed"))), "", dry_run=True)
    bd, ucs = c.config_data("bd", c.material(), 0.0), c.config_data("ucs", c.material(), 0.0)
    assert bd["test"]["bd_loading"] == "cushion" and bd["test"]["cushion_youngs_modulus"] == 2e9
    assert "bd_loading" not in ucs["test"] and ucs["test"]["loading"] == bd["test"]["loading"] == "two_speed"
    t = validate_config(bd).test
    assert (t.bd_loading, t.cushion_youngs_modulus, t.loading) == ("cushion", 2e9, "two_speed")
    validate_config(ucs)
    bd_flat = flat.config_data("bd", flat.material(), 0.0)
    assert cal.sim_key(bd) != cal.sim_key(bd_flat)
    # the cushion strips' compression is in the steps estimate (the platens travel farther to the peak)
    assert cal.estimate_run(bd)["steps"] > 1.02 * cal.estimate_run(dict(bd_flat, test=dict(
        bd_flat["test"], loading="two_speed")))["steps"]
    with pytest.raises(ConfigError, match="test.bd_loading"):
        cal.validate_targets(tiny(test=dict(bd_loading="vise")))
