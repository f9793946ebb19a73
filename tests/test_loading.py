"""The platen speed programme (test.loading, warpfdem.lab.loading): fewer steps, the same peak and E."""
import json
import subprocess
import sys

import pytest

from warpfdem import lab
from warpfdem.errors import ConfigError

MORTAR = dict(density=2200.0, youngs_modulus=26e9, poisson_ratio=0.2, tensile_strength=6e6, cohesion=22e6,
              internal_friction_deg=35.0, fracture_friction_deg=30.0, mode1_energy=30.0, mode2_energy=150.0,
              damping=0.1)


def tiny_ucs(**test):
    """A 20 x 40 mm UCS, h 4 mm (158 triangles with the platens; a quick specimen that cracks like the example)."""
    return dict(test=dict(kind="ucs", width=0.02, height=0.04, platen_velocity=0.1, **test),
                mesh=dict(element_size=0.004, seed=1), material=dict(MORTAR),
                solver=dict(device="cpu", precision="float64"),
                output=dict(pictures=False, progress=False, snapshots=0, event_snapshots=0, checkpoint_every=0))


def test_two_speed_takes_fewer_steps_to_the_same_peak_and_modulus(tmp_path):
    """The programme at its defaults (4x through the elastic stage, quasi-static from 0.7 x the estimated peak
    strain) against the constant speed on the same tiny UCS: at most STEPS of the steps, the peak within
    PEAK, E_avg and nu within MODULI; the slow-down began at the planned strain and the platens end at the
    quasi-static speed. Measured (CPU, float64): 0.485x the steps (9119 / 18794), peak +0.018 %, E +0.009 %,
    nu -0.009 %."""
    STEPS, PEAK, MODULI = 0.55, 0.005, 0.01
    a = lab.run_lab(tiny_ucs(), out_dir=str(tmp_path / "a"))
    b = lab.run_lab(tiny_ucs(loading="two_speed"), out_dir=str(tmp_path / "b"))
    assert a.complete and b.complete
    assert b.steps <= STEPS * a.steps, (b.steps, a.steps)
    assert abs(b.peak_stress / a.peak_stress - 1) < PEAK, (b.peak_stress, a.peak_stress)
    assert abs(b.youngs_modulus / a.youngs_modulus - 1) < MODULI, (b.youngs_modulus, a.youngs_modulus)
    assert abs(b.poisson_ratio / a.poisson_ratio - 1) < MODULI, (b.poisson_ratio, a.poisson_ratio)
    ld = b.loading
    assert ld["loading"] == "two_speed" and ld["fast_velocity"] == pytest.approx(0.4)
    assert ld["switch_reason"] == "strain" and ld["switch_strain"] >= ld["planned_switch_strain"]
    assert a.loading == dict(loading="constant", quasi_static_velocity=0.1)
    assert b.quasi_static["ok"]


def test_programme_speed_profile_is_smooth_and_ends_at_the_quasi_static_speed():
    """The cosine slow-down: fast before the trigger, monotone to the quasi-static speed over the ramp, then it;
    the estimated time to a strain is shorter than at constant speed and continuous at the switch."""
    spec = lab.build_specimen(lab.validate_config(tiny_ucs(loading="two_speed", fast_factor=3.0)))
    p = spec.programme
    assert p.initial_velocity == pytest.approx(0.3) and p.slow == pytest.approx(0.1)
    assert p.update(dict(broken=0, softening=0, axial_strain=0.5 * p.switch_strain, time=1e-5), 1000) is None
    v0 = p.update(dict(broken=0, softening=0, axial_strain=p.switch_strain, time=1e-4), 1000)
    assert v0 == pytest.approx(0.3) or v0 is None
    vs = [p.velocity_at(1e-4 + x * p.ramp) for x in (0.0, 0.25, 0.5, 0.75, 1.0, 2.0)]
    assert vs[0] == pytest.approx(0.3) and vs[-2] == vs[-1] == pytest.approx(0.1)
    assert all(x >= y for x, y in zip(vs, vs[1:]))
    assert p.max_interval_time() == pytest.approx(p.ramp / 20)
    s = p.switch_strain
    assert p.time_to_strain(s * (1 - 1e-9)) == pytest.approx(p.time_to_strain(s * (1 + 1e-9)), rel=1e-6)
    const = lab.build_specimen(lab.validate_config(tiny_ucs())).programme
    assert const.switch_strain == float("inf") and const.initial_velocity == const.slow == pytest.approx(0.1)


def test_two_speed_slows_at_the_first_cracking_when_the_estimate_is_late():
    """A specimen that cracks before the planned strain is slowed by its damage (1 % of its joints softening)."""
    spec = lab.build_specimen(lab.validate_config(tiny_ucs(loading="two_speed")))
    p = spec.programme
    p.update(dict(broken=0, softening=10, axial_strain=0.1 * p.switch_strain, time=1e-5), 1000)
    assert p.switch_reason == "damage" and p.switch_time == 1e-5
    assert p.update(dict(broken=0, softening=10, axial_strain=0.2 * p.switch_strain, time=1e-5 + 0.5 * p.ramp),
                    1000) == pytest.approx(0.5 * (p.fast + p.slow))


@pytest.mark.parametrize("key, value, words", [
    ("loading", "fast", "test.loading = 'fast': must be one of 'constant', 'two_speed'"),
    ("fast_factor", 0.5, "test.fast_factor"),
    ("quasi_static_from", 1.0, "test.quasi_static_from"),
])
def test_bad_programme_keys_exit_2_naming_the_key(tmp_path, key, value, words):
    data = tiny_ucs(**{key: value})
    with pytest.raises(ConfigError, match=words.replace("(", r"\(")):
        lab.validate_config(data)
    toml = "\n".join(f"[{k}]\n" + "\n".join(f"{kk} = {json.dumps(vv)}" for kk, vv in v.items()) for k, v in data.items())
    (tmp_path / "c.toml").write_text(toml)
    r = subprocess.run([sys.executable, "-m", "warpfdem.cli", "run", str(tmp_path / "c.toml"), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_two_speed_run_killed_in_its_slow_down_resumes_to_the_uninterrupted_result(tmp_path):
    """A run stopped (step limit) in the middle of the slow-down ramp resumes from its checkpoint to the
    uninterrupted run's history, bit for bit on the CPU: the checkpoint holds the programme's state and the
    Control's platen speeds."""
    data = tiny_ucs(loading="two_speed")
    data["output"]["checkpoint_every"] = 2
    ref = lab.run_lab(data, out_dir=str(tmp_path / "ref"))
    ld = ref.loading
    stop = int((ld["switch_time"] + 0.5 * ld["slow_down_ramp"]) / ref.time_step)  # half-way down the ramp
    data["solver"]["max_steps"] = stop
    cut = lab.run_lab(data, out_dir=str(tmp_path / "run"))
    assert cut.status.startswith("incomplete") and cut.loading["switch_time"] == ld["switch_time"]
    data["solver"]["max_steps"] = 5_000_000
    out = lab.run_lab(data, out_dir=str(tmp_path / "run"), resume=True)
    assert out.complete and out.resumed_at_steps and out.resumed_at_steps[0] > ld["switch_time"] / ref.time_step
    assert (tmp_path / "run" / "history.csv").read_text() == (tmp_path / "ref" / "history.csv").read_text()
    assert out.peak_stress == ref.peak_stress and out.loading == ld
