"""Run configuration: validation before any work, and the CLI's one-line errors."""
import subprocess
import sys

import pytest

from warpfdem.lab import config
from warpfdem.errors import ConfigError

BASE = """
[test]
kind = "ucs"
[mesh]
element_size = 0.01
[output]
pictures = false
progress = false
"""


def write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize("extra, words", [
    ("[material]\nyoungs_modulus = -1e9\n", "material.youngs_modulus"),
    ("[material]\npoisson_ratio = 0.5\n", "material.poisson_ratio"),
    ("[material]\nbogus = 1\n", "unknown key material.bogus"),
    ("[solver]\nprecision = 'float16'\n", "solver.precision"),
    ("[weird]\nx = 1\n", "unknown section [weird]"),
    ("[material]\ndensity = true\n", "material.density = True: must be a finite number"),
    ("[material]\npoisson_ratio = false\n", "material.poisson_ratio = False: must be a finite number"),
    ("[material]\ndamping = true\n", "material.damping = True: must be a finite number"),
    ("[solver]\ntime_step = true\n", "solver.time_step = True: must be a finite number"),
])
def test_bad_values_are_named(tmp_path, extra, words):
    with pytest.raises(ConfigError) as info:
        config.load(write(tmp_path, BASE + extra))
    assert words in str(info.value)


def test_missing_required_and_files(tmp_path):
    with pytest.raises(ConfigError, match="missing required key mesh.element_size"):
        config.load(write(tmp_path, "[test]\nkind = 'bd'\n"))
    with pytest.raises(ConfigError, match="mesh.file"):
        config.load(write(tmp_path, BASE.replace("element_size = 0.01", "element_size = 0.01\nfile = 'nope.msh'")))
    with pytest.raises(ConfigError, match="does not exist"):
        config.load(str(tmp_path / "absent.toml"))
    with pytest.raises(ConfigError, match="confining_pressure"):
        config.load(write(tmp_path, BASE.replace('"ucs"', '"biaxial"')))


def test_set_overrides_are_validated(tmp_path):
    cfg = config.load(write(tmp_path, BASE), ["material.damping=0.3", 'solver.precision="float64"'])
    assert cfg.material.damping == 0.3 and cfg.solver.precision == "float64"
    assert config.load(write(tmp_path, BASE)).material.damping == config.LAB_DAMPING  # the lab default
    with pytest.raises(ConfigError, match="material.damping"):
        config.load(write(tmp_path, BASE), ["material.damping=3"])
    with pytest.raises(ConfigError, match="section.key=value"):
        config.load(write(tmp_path, BASE), ["damping=3"])


@pytest.mark.parametrize("extra, words", [
    ("[material]\nbogus = 1\n", "unknown key material.bogus"),
    ("[material]\nyoungs_modulus = -5.0\n", "material.youngs_modulus"),
    ("[material]\npoisson_ratio = 0.5\n", "material.poisson_ratio"),
    ("", "mesh.file"),
])
def test_cli_bad_config_exits_nonzero_with_one_line(tmp_path, extra, words):
    text = BASE + extra
    if not extra:
        text = BASE.replace("element_size = 0.01", "element_size = 0.01\nfile = 'missing.msh'")
    r = subprocess.run([sys.executable, "-m", "warpfdem.cli", "run", write(tmp_path, text)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    lines = [l for l in r.stderr.splitlines() if l.startswith("warpfdem:")]
    assert len(lines) == 1 and words in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_non_utf8_config_is_a_named_error(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes(BASE.encode() + "# d\xe9formation\n".encode("latin-1"))
    with pytest.raises(ConfigError, match="not UTF-8"):
        config.load(str(p))


def test_config_round_trips_and_names_its_result_keys(tmp_path):
    cfg = config.load(write(tmp_path, BASE))
    assert config.validate(cfg.to_dict()) == cfg
    keys = cfg.result_keys()
    assert "material.tensile_strength" in keys and "test.platen_velocity" in keys
    assert "solver.device" not in keys and "output.dir" not in keys
    assert cfg.replace(**{"test.platen_velocity": 0.05}).test.platen_velocity == 0.05
    with pytest.raises(ConfigError, match="test.platen_velocity"):
        cfg.replace(**{"test.platen_velocity": -1.0})


def test_automatic_platen_velocity_is_quasi_static_and_capped(tmp_path):
    """test.platen_velocity = 0: the estimated peak is reached after QUASI_STATIC_TRANSITS P-wave transits
    (eps H / (2 v) = N H / c_p), never faster than MAX_AUTO_VELOCITY."""
    import math

    soft = config.load(write(tmp_path, BASE), ["material.youngs_modulus=5e9", "material.cohesion=5e6"])
    v = config.platen_velocity(soft)
    c_p = math.sqrt(soft.material.p_wave_modulus("strain") / soft.material.density)
    eps = config.estimated_peak_strain(soft)
    assert v < config.MAX_AUTO_VELOCITY
    assert eps * soft.test.height / (2 * v) == pytest.approx(config.QUASI_STATIC_TRANSITS["ucs"] * soft.test.height / c_p)
    disc = soft.replace(**{"test.kind": "bd"})
    c_d = math.sqrt(disc.material.p_wave_modulus("strain") / disc.material.density)
    v_d = config.platen_velocity(disc)
    assert config.estimated_peak_strain(disc) * disc.test.diameter / (2 * v_d) == pytest.approx(
        config.QUASI_STATIC_TRANSITS["bd"] * disc.test.diameter / c_d)
    stiff = config.load(write(tmp_path, BASE), ["material.youngs_modulus=80e9", "material.cohesion=80e6"])
    assert config.platen_velocity(stiff) == config.MAX_AUTO_VELOCITY
    assert config.platen_velocity(stiff.replace(**{"test.platen_velocity": 0.3})) == 0.3


def test_every_config_error_at_once_with_did_you_mean(tmp_path):
    """Three problems in one file: one ConfigError, one line each, a suggestion for the misspelt key."""
    text = BASE + "[material]\nyoungs_modulus = -1e9\npoisson_ratio = 0.7\n[solver]\nprecison = 'float64'\n"
    with pytest.raises(ConfigError) as info:
        config.load(write(tmp_path, text))
    lines = str(info.value).splitlines()
    assert len(lines) == 3, lines
    assert any("unknown key solver.precison: did you mean 'precision'?" in l for l in lines)
    assert any(l.startswith("material.youngs_modulus") for l in lines)
    assert any(l.startswith("material.poisson_ratio") for l in lines)
    r = subprocess.run([sys.executable, "-m", "warpfdem.cli", "run", write(tmp_path, text)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.count("warpfdem: error:") == 3 and "Traceback" not in r.stderr


def test_cli_version_and_subcommand_suggestion():
    r = subprocess.run([sys.executable, "-m", "warpfdem.cli", "--version"], capture_output=True, text=True,
                       timeout=60)
    import warpfdem

    assert r.returncode == 0 and r.stdout.strip() == f"warpfdem {warpfdem.__version__}"
    r = subprocess.run([sys.executable, "-m", "warpfdem.cli", "rnu"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "did you mean 'run'?" in r.stderr and r.stderr.count("\n") == 1, r.stderr
    r = subprocess.run([sys.executable, "-m", "warpfdem.cli", "run", "x.toml", "--device", "cpu"],
                       capture_output=True, text=True, timeout=60)
    assert "CUDA" not in r.stderr  # no driver warning on a machine without the driver
