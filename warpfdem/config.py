"""Configuration machinery (TOML): value checks, `--set` overrides and section validation.

A schema is {section: {key: (default, check)}}: every key has a type, a default (or is
REQUIRED) and a range; an unknown key, a missing required key or a value out of range is a
ConfigError naming `section.key`. The lab-test schema is `warpfdem.lab.config`, the
calibration targets' `warpfdem.calibrate`.
"""
from __future__ import annotations

import copy
import math
import os

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib

from .errors import ConfigError

REQUIRED = object()


def number(lo=None, hi=None, lo_open=False, hi_open=False):
    """Check: a finite int or float (never a bool) in the given range; returns a float."""
    def check(key, v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{key} = {v!r}: must be a finite number")
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise ConfigError(f"{key} = {v!r}: must be {'>' if lo_open else '>='} {lo}")
        if hi is not None and (v >= hi if hi_open else v > hi):
            raise ConfigError(f"{key} = {v!r}: must be {'<' if hi_open else '<='} {hi}")
        return float(v)
    return check


def integer(lo=None):
    def check(key, v):
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"{key} = {v!r}: must be an integer")
        if lo is not None and v < lo:
            raise ConfigError(f"{key} = {v!r}: must be >= {lo}")
        return v
    return check


def choice(*options):
    def check(key, v):
        if v not in options:
            raise ConfigError(f"{key} = {v!r}: must be one of {', '.join(map(repr, options))}")
        return v
    return check


def string(key, v):
    if not isinstance(v, str):
        raise ConfigError(f"{key} = {v!r}: must be a string")
    return v


def bool_check(key, v):
    if not isinstance(v, bool):
        raise ConfigError(f"{key} = {v!r}: must be true or false")
    return v


def parse_value(text: str):
    """A --set value: a TOML literal (number, string in quotes, true/false) or a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(data: dict, overrides) -> dict:
    """data with "section.key=value" strings (the CLI's --set) applied in place; returns it."""
    for item in overrides:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"--set {item!r}: use section.key=value")
        dotted, text = item.split("=", 1)
        section, key = dotted.strip().split(".", 1)
        data.setdefault(section, {})[key] = parse_value(text.strip())
    return data


def read_toml(path: str, what: str) -> dict:
    """The tables of a TOML file; ConfigError naming `what` ("config file", ...) if missing or invalid."""
    if not path or not os.path.isfile(path):
        raise ConfigError(f"{what} {path!r} does not exist")
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} {path!r} is not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{what} {path!r} is not UTF-8 text: {exc.reason} at byte {exc.start}") from None


def validate_sections(data: dict, schema: dict) -> dict:
    """Check `data` against a {section: {key: (default, check)}} schema; fill defaults.

    Unknown sections and keys, missing required keys and failed checks raise one ConfigError
    naming every `section.key`, a line each. Shared by run configs and calibration targets.
    """
    out, errors = check_sections(data, schema)
    if errors:
        raise ConfigError("\n".join(errors))
    return out


def check_sections(data: dict, schema: dict) -> tuple[dict, list[str]]:
    """(the sections with defaults filled, the list of problems): validate_sections without raising,
    for callers that check more (e.g. the material) before reporting every problem at once."""
    errors = []
    for section in data:
        if section not in schema:
            errors.append(f"unknown section [{section}]{_did_you_mean(section, schema)} (known: {', '.join(schema)})")
        elif not isinstance(data[section], dict):
            errors.append(f"[{section}] must be a table")
    out = {}
    for section, keys in schema.items():
        given = data.get(section, {})
        if not isinstance(given, dict):
            continue
        for key in given:
            if key not in keys:
                errors.append(f"unknown key {section}.{key}{_did_you_mean(key, keys)} (known: {', '.join(keys)})")
        sec = {}
        for key, (default, check) in keys.items():
            name = f"{section}.{key}"
            try:
                if key in given:
                    sec[key] = check(name, given[key]) if check else given[key]
                elif default is REQUIRED:
                    raise ConfigError(f"missing required key {name}")
                else:
                    sec[key] = copy.deepcopy(default)
            except ConfigError as exc:
                errors.append(str(exc))
        out[section] = sec
    return out, errors


def closest(word, known) -> str | None:
    """The one name of `known` that `word` most likely misspells (difflib's closest match), or None:
    the did-you-mean of every config, CLI and sweep message."""
    import difflib

    close = difflib.get_close_matches(str(word), list(known), n=1)
    return close[0] if close else None


def _did_you_mean(word, known) -> str:
    close = closest(word, known)
    return f": did you mean {close!r}?" if close else ""
