"""Run configuration (TOML): the schema, `--set` overrides and validation before any work.

Every key has a type, a default (or is required) and a range; an unknown key, a missing
required key or a value out of range is a ConfigError naming `section.key`.
"""
from __future__ import annotations

import copy
import math
import os
from dataclasses import fields

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib

from .errors import ConfigError
from .materials import Material

REQUIRED = object()
TEST_KINDS = ("ucs", "bd", "biaxial")


def _num(lo=None, hi=None, lo_open=False, hi_open=False):
    def check(key, v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{key} = {v!r}: must be a finite number")
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise ConfigError(f"{key} = {v!r}: must be {'>' if lo_open else '>='} {lo}")
        if hi is not None and (v >= hi if hi_open else v > hi):
            raise ConfigError(f"{key} = {v!r}: must be {'<' if hi_open else '<='} {hi}")
        return float(v)
    return check


def _int(lo=None):
    def check(key, v):
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"{key} = {v!r}: must be an integer")
        if lo is not None and v < lo:
            raise ConfigError(f"{key} = {v!r}: must be >= {lo}")
        return v
    return check


def _choice(*options):
    def check(key, v):
        if v not in options:
            raise ConfigError(f"{key} = {v!r}: must be one of {', '.join(map(repr, options))}")
        return v
    return check


def _str(key, v):
    if not isinstance(v, str):
        raise ConfigError(f"{key} = {v!r}: must be a string")
    return v


def _bool(key, v):
    if not isinstance(v, bool):
        raise ConfigError(f"{key} = {v!r}: must be true or false")
    return v


_MATERIAL_DEFAULTS = {f.name: f.default for f in fields(Material)}

#: section -> key -> (default, check). Units SI.
SCHEMA = {
    "test": {
        "kind": (REQUIRED, _choice(*TEST_KINDS)),
        "width": (0.05, _num(0, lo_open=True)),  # [m] UCS / biaxial specimen
        "height": (0.1, _num(0, lo_open=True)),  # [m]
        "diameter": (0.05, _num(0, lo_open=True)),  # [m] BD disc
        "platen_velocity": (0.1, _num(0, lo_open=True)),  # [m/s] speed of each platen
        "platen_friction_deg": (0.0, _num(0, 90, hi_open=True)),  # [deg]
        "confining_pressure": (0.0, _num(0)),  # [Pa] biaxial
        "stop_after_peak": (0.7, _num(0, 1, hi_open=True)),  # stop when stress < this x peak, after the peak
        "max_axial_strain": (0.02, _num(0, 1, lo_open=True)),
        "ramp_time": (0.0, _num(0)),  # [s] platen velocity ramp; 0 = 5 P-wave transit times
        "confining_time": (0.0, _num(0)),  # [s] confinement ramp (and as long a hold); 0 = automatic
    },
    "mesh": {
        "element_size": (REQUIRED, _num(0, lo_open=True)),  # [m]
        "seed": (0, _int(0)),
        "file": ("", _str),  # a user mesh (any format meshio reads); physical groups -> materials
    },
    "material": {k: (v, None) for k, v in _MATERIAL_DEFAULTS.items()},
    "solver": {
        "device": ("auto", _str),
        "precision": ("float32", _choice("float32", "float64")),
        "plane": ("strain", _choice("strain", "stress")),
        "time_step": (0.0, _num(0)),  # [s] 0 = automatic
        "time_step_safety": (0.8, _num(0, 1, lo_open=True)),
        "nodal_damping": (0.0, _num(0)),  # [1/s]
        "graph_steps": (50, _int(1)),
        "max_steps": (5_000_000, _int(1)),
        "deterministic": (False, _bool),  # bit-identical reruns on CUDA (fixed-order contact sums; slower)
        "profile": (False, _bool),  # wait for the device after each phase: summary.phase_seconds attributes device time
    },
    "output": {
        "dir": ("", _str),  # "" = runs/<kind>
        "snapshots": (20, _int(0)),
        "history_points": (400, _int(10)),  # samples of the curves before the peak (about)
        "pictures": (True, _bool),
        "progress": (True, _bool),
        "checkpoint_every": (50, _int(0)),  # intervals (history rows) between checkpoints; 0 = none
    },
}


def _parse_value(text: str):
    """A --set value: a TOML literal (number, string in quotes, true/false) or a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def read_toml(path: str, what: str) -> dict:
    """The tables of a TOML file; ConfigError naming `what` ("config file", ...) if missing or invalid."""
    if not path or not os.path.isfile(path):
        raise ConfigError(f"{what} {path!r} does not exist")
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} {path!r} is not valid TOML: {exc}") from None


def load(path: str | None = None, overrides=(), data: dict | None = None) -> dict:
    """Read, override and validate a configuration; returns {section: {key: value}} with defaults filled.

    overrides: "section.key=value" strings (the CLI's --set).
    """
    if data is None:
        if path is None:
            raise ConfigError("no configuration given")
        data = read_toml(path, "config file")
    data = copy.deepcopy(data)
    for item in overrides:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"--set {item!r}: use section.key=value")
        dotted, text = item.split("=", 1)
        section, key = dotted.strip().split(".", 1)
        data.setdefault(section, {})[key] = _parse_value(text.strip())
    return validate(data)


def validate_sections(data: dict, schema: dict) -> dict:
    """Check `data` against a {section: {key: (default, check)}} schema; fill defaults.

    Unknown sections and keys, missing required keys and failed checks raise ConfigError
    naming `section.key`. Shared by run configs and calibration targets.
    """
    for section in data:
        if section not in schema:
            raise ConfigError(f"unknown section [{section}] (known: {', '.join(schema)})")
        if not isinstance(data[section], dict):
            raise ConfigError(f"[{section}] must be a table")
    out = {}
    for section, keys in schema.items():
        given = data.get(section, {})
        for key in given:
            if key not in keys:
                raise ConfigError(f"unknown key {section}.{key} (known: {', '.join(keys)})")
        sec = {}
        for key, (default, check) in keys.items():
            name = f"{section}.{key}"
            if key in given:
                sec[key] = check(name, given[key]) if check else given[key]
            elif default is REQUIRED:
                raise ConfigError(f"missing required key {name}")
            else:
                sec[key] = copy.deepcopy(default)
        out[section] = sec
    return out


def validate(data: dict) -> dict:
    out = validate_sections(data, SCHEMA)
    try:
        out["material_obj"] = Material(**out["material"])
    except ConfigError as exc:
        raise ConfigError(str(exc)) from None
    except TypeError as exc:
        raise ConfigError(f"[material]: {exc}") from None
    t = out["test"]
    if t["kind"] == "biaxial" and t["confining_pressure"] <= 0:
        raise ConfigError("test.confining_pressure must be > 0 [Pa] for a biaxial test")
    if out["mesh"]["file"] and not os.path.isfile(out["mesh"]["file"]):
        raise ConfigError(f"mesh.file = {out['mesh']['file']!r}: file not found")
    if not out["output"]["dir"]:
        out["output"]["dir"] = os.path.join("runs", t["kind"])
    return out
