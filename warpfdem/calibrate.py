"""Calibration of the material parameters against laboratory targets (spec section 7,
after Tatone & Grasselli 2015): `warpfdem calibrate TARGETS.toml --out DIR`.

The steps, in the paper's order:

0. element size, mesh realisations and loading rate are inputs of the targets file ([mesh],
   [test]; mesh.seeds = N > 1 runs every test on N realisations and reads their seed_mean; [test] also
   takes the lab driver's test.loading programme and the BD loading geometry, test.bd_loading
   with its jaw / cushion keys, so the simulated BD test is the one the laboratory ran). The mesh
   convergence is checked after the search (calibration.convergence, default on): the final
   material's UCS and BD strengths at h and at h / convergence_ratio (or a ladder,
   convergence_sizes); a change above convergence_tolerance (5 %) makes the status
   "mesh-dependent" at that h, by how much in the message; with calibration.pick_element_size
   the procedure then calibrates again down the ladder, at its coarsest size within the
   tolerance of the next finer one (Calibrator.next_element_size), from the material found,
   until a size passes or the ladder has no size left to check. calibrated.toml records h as
   material.calibrated_element_size; `warpfdem run` warns at another element size. The
   quasi-static check is optional (calibration.quasi_static_check runs the final UCS again at
   half the platen velocity and reports the change of the peak).
1. penalties relative to E: p_f = p_n = penalty_factor * E (default 10, spec section 7.2),
   p_t = p_n; they follow the input E during the search.
2. elastic: the input E and nu such that the simulated E and nu (3-D equivalents of the
   apparent plane-strain constants, spec section 6) of the UCS specimen match. Evaluated
   with the linear static solve of the jointed UCS mesh (warpfdem.linear: CSTs + intact
   joints at p_f / h, frictionless rigid platens). This is exact for the linear stage of
   the explicit model (tests/test_labtests.py holds them within 2 %), costs a sparse
   solve instead of a run, and ignores the slight softening of the pre-peak joint branch
   between 40 % and 60 % of the peak; the dynamic UCS runs of the later steps measure the
   laboratory E, nu and, if they drifted beyond the tolerance, the elastic step is redone
   with its linear targets corrected by the measured dynamic / linear ratio.
   nu_sim depends on the input nu only (p_f scales with E, so the stiffness is E times a
   function of nu); E_sim is proportional to the input E at fixed nu: the step alternates a
   1-D search on nu with one on E (bounded rounds).
3. tensile: f_t against the BD strength (BD runs). G_I follows f_t with Hillerborg's
   characteristic length l_ch = E G_I / f_t^2 held fixed (default l_ch from the start
   material, or 0.4 D), so every candidate is equally brittle and the BD strength is
   monotone (about proportional) in f_t. G_II = mode2_ratio * G_I (default 5).
4. compressive: the cohesion c against the UCS (monotone), then phi_i against the slope
   of the biaxial envelope (least squares of the peak against sigma_3 over the UCS and the
   biaxial targets; monotone in phi_i), re-checking the UCS (c again) in bounded rounds.
   phi_f = phi_i unless the targets fix it ([start] fracture_friction_deg).
5. verification: every test once more with pictures, the fracture-pattern measures
   (BD: share of the broken joints within |x| < 0.15 D of the loaded diameter; UCS/biaxial:
   mode I / mode II / mixed shares and a histogram of the broken joints' orientations).
   Targets that drifted beyond their tolerance send the calibration back to their step,
   at most calibration.max_rounds times. Fracture similitude is part of the result: a BD
   crack whose first Mode I break lies beyond lab.measure.BD_ORIGIN_MAX D from the centre
   (started at a platen: an invalid Brazilian test) or a missed [targets.patterns] share
   makes the status "not similar", naming the run.

Every search is bounded (calibration.max_evaluations per 1-D search, max_rounds for the
loops). Targets that cannot be met together are detected up front where the laboratory
values contradict each other (ConfigError naming them), and otherwise end the search with
status "conflict" and a message naming the target and the parameter bound that stopped it.

Searches: with calibration.candidates = K > 1 (auto: 8 when batched on CUDA) a 1-D search
evaluates K candidates per round (find_root_k, parallel bracketing / K-section), the round
one batch; K = 1 is find_root, one Illinois step per run.

Interruption: every finished simulation is cached in DIR/cache/<sim_key>.json (a hash of its
result-affecting config and the package version); a rerun reads them back, so a killed
calibration resumes where it stopped. `plan` / --dry-run lists the planned rounds with an
estimated time (DEVICE_RATES); Progress is the live display.

Candidate evaluation: the independent runs of a step (the UCS and biaxial confinements of
one phi_i candidate, the verification runs) go side by side into one model
(warpfdem.lab.LabRun: one GPU run for all of them) with calibration.batch = true, the default
("auto") on CUDA; otherwise to separate processes with calibration.workers > 1
(ProcessPoolExecutor, spawn), else one after the other. With calibration.executor = "dask"
they go to a Dask cluster instead, as the sweeps' tasks do (warpfdem.sweep.cluster): the
targets file's [cluster] and [jobqueue] tables say which (a LocalCluster by default, an
address, or Slurm / PBS / LSF jobs), and a step's batch (calibration.batch) is one task.
Runs with pictures (the final verification) are single runs: a batch writes no per-specimen
run.h5.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field, fields

import numpy as np

from . import config as configmod
from .lab.config import SCHEMA as LAB_SCHEMA
from .errors import ConfigError, WarpFDEMError
from .materials import Material
from .lab.measure import BD_ORIGIN_MAX
from .lab.result import CENSORED
from .sweep import cluster as clustermod

REQUIRED = configmod.REQUIRED
#: [test] keys passed through to every lab run (the speed programme) and to the BD runs (how the disc is loaded)
LOADING_KEYS = ("loading", "fast_factor", "quasi_static_from")
BD_LOADING_KEYS = ("bd_loading", "jaw_radius", "cushion_thickness", "cushion_width", "cushion_youngs_modulus")
_num = configmod.number
_int = configmod.integer
_bool = configmod.bool_check
_str = configmod.string

MATERIAL_KEYS = tuple(f.name for f in fields(Material))


def _batch_option(key, v):
    if v not in (True, False, "auto"):
        raise ConfigError(f"{key} = {v!r}: must be true, false or \"auto\" (batch on CUDA, processes on the CPU)")
    return v


def _candidates_option(key, v):
    if v == "auto":
        return v
    return _int(1)(key, v)


def _sizes_option(key, v):
    if not isinstance(v, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0 for x in v):
        raise ConfigError(f"{key} = {v!r}: must be a list of element sizes [m] > 0 (finer than mesh.element_size)")
    return sorted((float(x) for x in v), reverse=True)


#: [targets.patterns] keys: <test>_<measure> for test ucs / biaxial and these measures (shares of the
#: broken joints, 0-1): mode1 / mode2 / mixed (lab.measure.fracture_patterns) and axial (broken joints
#: within AXIAL_DEG of the loading axis: axial splitting; a shear band lies at 45 - phi/2 from it)
PATTERN_TESTS = ("ucs", "biaxial")
PATTERN_MEASURES = ("mode1_share", "mode2_share", "mixed_share", "axial_share")
AXIAL_DEG = 15.0


def _patterns_option(key, v):
    if not isinstance(v, dict):
        raise ConfigError(f"{key} must be a table of <test>_<measure> = share (e.g. ucs_mode1_share = 0.4)")
    known = [f"{t}_{m}" for t in PATTERN_TESTS for m in PATTERN_MEASURES]
    out = {}
    for k, x in v.items():
        if k not in known:
            raise ConfigError(f"unknown key {key}.{k}{configmod._did_you_mean(k, known)} (known: {', '.join(known)})")
        out[k] = _num(0, 1)(f"{key}.{k}", x)
    return out

#: section -> key -> (default, check) of a targets file. Units SI. None default = optional.
TARGETS_SCHEMA = {
    "targets": {
        "density": (REQUIRED, _num(0, lo_open=True)),  # [kg/m^3]
        "youngs_modulus": (REQUIRED, _num(0, lo_open=True)),  # [Pa] laboratory (3-D) E
        "poisson_ratio": (REQUIRED, _num()),  # [-] laboratory nu (checked below)
        "ucs": (REQUIRED, _num(0, lo_open=True)),  # [Pa]
        "bd_tensile_strength": (REQUIRED, _num(0, lo_open=True)),  # [Pa] 2 P_max / (pi D)
        "biaxial": ([], None),  # [{confining_pressure = Pa, peak = Pa}, ...]
        "bd_central_share": (0.6, _num(0, 1)),  # expected: >= this share of broken joints in |x| < 0.15 D
        "patterns": ({}, _patterns_option),  # optional fracture-pattern targets (PATTERN_MEASURES)
    },
    "tolerances": {
        "youngs_modulus": (0.03, _num(0, 1, lo_open=True)),  # relative
        "poisson_ratio": (0.03, _num(0, 1, lo_open=True)),
        "ucs": (0.03, _num(0, 1, lo_open=True)),
        "bd_tensile_strength": (0.03, _num(0, 1, lo_open=True)),
        "biaxial": (0.07, _num(0, 1, lo_open=True)),
        "patterns": (0.1, _num(0, 1, lo_open=True)),  # absolute, on the shares of [targets.patterns]
    },
    "specimens": {
        "ucs_width": (0.05, _num(0, lo_open=True)),  # [m]
        "ucs_height": (0.1, _num(0, lo_open=True)),
        "bd_diameter": (0.05, _num(0, lo_open=True)),
    },
    "test": {
        "platen_velocity": (0.1, _num(0, lo_open=True)),
        "platen_velocity_bd": (0.0, _num(0)),  # 0 = platen_velocity
        "platen_friction_deg": (5.0, _num(0, 90, hi_open=True)),
        "stop_after_peak": (0.7, _num(0, 1, hi_open=True)),
        "max_axial_strain": (0.02, _num(0, 1, lo_open=True)),
        # > 0: the biaxial runs also end once their strain is (1 + this) x the running peak's (a confined
        # residual plateau; a later, higher peak is then not seen: lab.config, tests/test_lab.py)
        "stop_past_peak_strain": (0.0, _num(0)),
        "confining_time": (0.0, _num(0)),  # [s] biaxial confinement ramp (and hold); 0 = automatic
        # the lab driver's speed programme (every test) and BD loading geometry (the BD runs), as in a run file
        **{k: LAB_SCHEMA["test"][k] for k in LOADING_KEYS + BD_LOADING_KEYS},
    },
    "mesh": {
        "element_size": (0.0, _num(0)),  # [m] 0 = min(W, D) / 20
        "seed": (1, _int(0)),
        # every simulation runs on the realisations seed, seed + 1, ..., seed + seeds - 1 and the calibration
        # reads the mean of their strengths and moduli (one realisation's UCS scatters by 5-7 %:
        # studies/seed_scatter)
        "seeds": (1, _int(1)),
    },
    "solver": dict(LAB_SCHEMA["solver"]),
    "start": {k: (None, None) for k in MATERIAL_KEYS},  # optional starting material values
    "bounds": {k: (None, None) for k in ("youngs_modulus", "poisson_ratio", "tensile_strength", "cohesion",
                                         "internal_friction_deg")},  # [lo, hi]
    "calibration": {
        "penalty_factor": (10.0, _num(1, 1000)),  # p_f = p_n = factor * E
        "mode2_ratio": (5.0, _num(0, lo_open=True)),  # G_II / G_I
        "characteristic_length": (0.0, _num(0)),  # [m] l_ch = E G_I / f_t^2; 0 = from start or 0.4 D
        "max_evaluations": (8, _int(2)),  # per 1-D search
        "max_rounds": (3, _int(1)),  # re-check loops
        "workers": (1, _int(1)),  # processes for independent runs
        "executor": ("local", configmod.choice("local", "dask")),  # dask: [cluster] / [jobqueue] run them
        "batch": ("auto", _batch_option),  # independent runs side by side in one model (warpfdem.lab.LabRun)
        # at most this many runs in one batched model (0: a whole round), one after the other, each cached as it ends
        "batch_size": (0, _int(0)),
        "quasi_static_check": (False, _bool),
        "history_points": (200, _int(10)),
        "verify_pictures": (True, _bool),
        "candidates": ("auto", _candidates_option),  # K per search round; auto: 8 batched on CUDA, else 1
        "search_rounds": (4, _int(1)),  # rounds of a K-candidate search (K > 1)
        # the phi_i search ends a biaxial run once its stress passes targets.ucs + this x the target envelope
        # slope x sigma_3 (0 = off): its candidate's slope is then above the target for certain
        # (Calibrator._phi_search), without running a ductile candidate to max_axial_strain
        "censor_factor": (3.0, _num(0)),
        "convergence": (True, _bool),  # the mesh-convergence step (UCS and BD at finer element sizes)
        "convergence_ratio": (1.5, _num(1, lo_open=True)),  # the finer size is h / ratio ...
        "convergence_sizes": ([], _sizes_option),  # ... or this ladder of finer sizes [m]
        "convergence_tolerance": (0.05, _num(0, 1, lo_open=True)),  # relative change above: mesh-dependent
        # mesh-dependent at h: calibrate again down the convergence_sizes ladder (Calibrator.next_element_size)
        "pick_element_size": (False, _bool),
        "cache": (True, _bool),  # reuse finished simulations (DIR/cache, keyed by their config's hash)
    },
    "cluster": dict(clustermod.CLUSTER_SCHEMA),  # calibration.executor = "dask": where the runs go
    "jobqueue": dict(clustermod.JOBQUEUE_SCHEMA),
}

#: Dask retries of a calibration run whose task raised outside the run (or lost its worker)
DASK_RETRIES = 3


class CalibrationError(WarpFDEMError):
    """A calibration that cannot go on (conflicting targets found while searching)."""


# ------------------------------------------------------------------ targets file
def load_targets(path: str | None = None, data: dict | None = None) -> dict:
    """Read and validate a targets file; returns the filled tables (SI units)."""
    if data is None:
        data = configmod.read_toml(path, "targets file")
    return validate_targets(data)


def validate_targets(data: dict) -> dict:
    out = configmod.validate_sections(copy.deepcopy(data), TARGETS_SCHEMA)
    if out["calibration"]["executor"] == "dask":
        errors = clustermod.check(out["cluster"], out["jobqueue"], data.get("jobqueue"))
        if errors:
            raise ConfigError("\n".join(errors))
    t = out["targets"]
    # biaxial list
    bi = []
    if not isinstance(t["biaxial"], list):
        raise ConfigError("targets.biaxial must be an array of tables {confining_pressure, peak}")
    for i, item in enumerate(t["biaxial"]):
        name = f"targets.biaxial[{i}]"
        if not isinstance(item, dict) or set(item) != {"confining_pressure", "peak"}:
            raise ConfigError(f"{name} must be a table with exactly confining_pressure and peak [Pa]")
        p = _num(0, lo_open=True)(f"{name}.confining_pressure", item["confining_pressure"])
        q = _num(0, lo_open=True)(f"{name}.peak", item["peak"])
        bi.append(dict(confining_pressure=p, peak=q))
    bi.sort(key=lambda d: d["confining_pressure"])
    t["biaxial"] = bi
    # start / bounds
    for key, v in out["start"].items():
        if v is not None and key != "softening":
            out["start"][key] = _num()(f"start.{key}", v)
            _check_range(f"start.{key}", key, out["start"][key])
    for key, v in out["bounds"].items():
        if v is None:
            continue
        if (not isinstance(v, list) or len(v) != 2 or
                not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
            raise ConfigError(f"bounds.{key} = {v!r}: must be [lo, hi], two numbers")
        if not v[0] < v[1]:
            raise ConfigError(f"bounds.{key} = {v!r}: lower bound must be below the upper one (lo < hi)")
        for x in v:
            _check_range(f"bounds.{key}", key, float(x), shown=v)
        out["bounds"][key] = [float(v[0]), float(v[1])]
    _check_conflicts(out)
    return out


#: the admissible range of a searched / started parameter: (lo, hi, lo_open, hi_open, why)
PARAMETER_RANGES = {
    # spec section 6: the plane-strain apparent nu' = nu / (1 - nu) and its inverse (lab.measure.to_3d)
    # hold for 0 <= nu < 0.5; Material takes -1 < nu < 0.5, the 2-D / 3-D conversion needs nu >= 0
    "poisson_ratio": (0.0, 0.5, False, True, "0 <= nu < 0.5 (the plane-strain 2-D / 3-D conversion, spec section 6)"),
    "internal_friction_deg": (0.0, 90.0, True, True, "0 < phi < 90 deg"),
    "fracture_friction_deg": (0.0, 90.0, False, True, "0 <= phi_f < 90 deg"),
}
#: parameters that must be > 0 (moduli, strengths, energies, penalties, density)
POSITIVE = ("youngs_modulus", "tensile_strength", "cohesion", "mode1_energy", "mode2_energy", "density",
            "fracture_penalty", "contact_penalty")


def _check_range(name: str, key: str, x: float, shown=None):
    """One line naming `name` when x is outside the admissible range of parameter `key`."""
    v = shown if shown is not None else x
    if key in PARAMETER_RANGES:
        lo, hi, lo_open, hi_open, why = PARAMETER_RANGES[key]
        if (x <= lo if lo_open else x < lo) or (x >= hi if hi_open else x > hi):
            raise ConfigError(f"{name} = {v!r}: outside {why}")
    elif key in POSITIVE and not x > 0:
        raise ConfigError(f"{name} = {v!r}: must be > 0")


def _check_conflicts(tg: dict):
    """Laboratory values that no parameter set can match together -> ConfigError naming them."""
    t = tg["targets"]
    nu = t["poisson_ratio"]
    if not 0.0 < nu < 0.5:
        raise ConfigError(f"targets.poisson_ratio = {nu}: must satisfy 0 < nu < 0.5")
    if t["bd_tensile_strength"] >= t["ucs"]:
        raise ConfigError(f"conflicting targets: targets.bd_tensile_strength = {t['bd_tensile_strength']:g} Pa "
                          f">= targets.ucs = {t['ucs']:g} Pa (a brittle material is weaker in tension)")
    bi = t["biaxial"]
    ps = [b["confining_pressure"] for b in bi]
    if len(set(ps)) != len(ps):
        raise ConfigError(f"conflicting targets: targets.biaxial has a confining pressure twice ({ps})")
    prev_p, prev_q, prev_name = 0.0, t["ucs"], "targets.ucs"
    for i, b in enumerate(bi):
        name = f"targets.biaxial[{i}].peak"
        if b["peak"] <= prev_q:
            raise ConfigError(f"conflicting targets: {name} = {b['peak']:g} Pa at {b['confining_pressure']:g} Pa "
                              f"confinement is not above {prev_name} = {prev_q:g} Pa (peaks must increase with "
                              "confinement)")
        # Mohr-Coulomb: d sigma_1 / d sigma_3 = (1 + sin phi) / (1 - sin phi) >= 1
        if b["peak"] - prev_q < b["confining_pressure"] - prev_p:
            raise ConfigError(f"conflicting targets: {name} rises by less than the confinement from {prev_name} "
                              f"(envelope slope {(b['peak'] - prev_q) / (b['confining_pressure'] - prev_p):.3f} < 1 "
                              "means a negative friction angle)")
        prev_p, prev_q, prev_name = b["confining_pressure"], b["peak"], name
    for key, (lo, hi) in ((k, v) for k, v in tg["bounds"].items() if v is not None):
        s = tg["start"].get(key)
        if s is not None and not lo <= s <= hi:
            raise ConfigError(f"start.{key} = {s:g} is outside bounds.{key} = [{lo:g}, {hi:g}]")
    sp = tg["specimens"]
    h = tg["mesh"]["element_size"] or min(sp["ucs_width"], sp["bd_diameter"]) / 20.0
    if h > 0.25 * min(sp["ucs_width"], sp["bd_diameter"]):
        raise ConfigError(f"mesh.element_size = {h:g} m: larger than a quarter of the smallest specimen")
    for x in tg["calibration"]["convergence_sizes"]:
        if not x < h:
            raise ConfigError(f"calibration.convergence_sizes: {x:g} m is not finer than mesh.element_size = {h:g} m")
    c = tg["calibration"]
    if c["pick_element_size"] and (not c["convergence"] or len(c["convergence_sizes"]) < 2):
        raise ConfigError("calibration.pick_element_size = true needs calibration.convergence = true and "
                          "calibration.convergence_sizes with at least two finer sizes (it calibrates at one and "
                          f"checks it against the next; given {list(c['convergence_sizes'])})")


def envelope_slope(ucs: float, biaxial: list[dict]) -> float:
    """Least-squares slope d sigma_1 / d sigma_3 through (0, UCS) and the biaxial (sigma_3, peak) points."""
    p = np.array([0.0] + [b["confining_pressure"] for b in biaxial])
    q = np.array([ucs] + [b["peak"] for b in biaxial])
    if len(p) < 2:
        return float("nan")
    return float(np.polyfit(p, q, 1)[0])


def friction_from_slope(k: float) -> float:
    """phi [deg] of the Mohr-Coulomb envelope slope k = (1 + sin phi) / (1 - sin phi)."""
    return math.degrees(math.asin(max(0.0, min(0.95, (k - 1.0) / (k + 1.0)))))


# ------------------------------------------------------------------ 1-D root finder
@dataclass
class RootResult:
    x: float
    value: float
    converged: bool
    evaluations: int
    history: list = field(default_factory=list)  # (x, f(x)) in evaluation order
    message: str = ""


def find_root(f, target: float, x0: float, bounds: tuple[float, float], rtol: float = 0.02,
              max_evals: int = 10, increasing: bool = True, proportional: bool = True) -> RootResult:
    """x in bounds with f(x) = target for a monotone f, in at most max_evals evaluations.

    Converged when |f(x) - target| <= rtol |target|. The first step is a proportional
    guess x1 = x0 target / f(x0) (responses that scale with their parameter) or, with
    proportional=False, a step of 20 % of the bound interval; then bracketing (a step that
    doubles while the sign of f - target stays) and inside the bracket secant steps
    (Illinois-modified regula falsi), with bisection where the secant falls near an end.
    Not bracketed within the bounds: converged=False and a message naming the bound.
    Returns the best point seen and the whole history.
    """
    lo, hi = float(bounds[0]), float(bounds[1])
    if not lo < hi:
        raise ValueError("bounds must satisfy lo < hi")
    sgn = 1.0 if increasing else -1.0
    hist = []
    scale = abs(target) if target != 0 else 1.0

    def ev(x):
        y = float(f(x))
        hist.append((float(x), y))
        return sgn * (y - target) / scale  # > 0: x too large

    def best(msg, conv=False):
        good = [(x, y) for x, y in hist if math.isfinite(y)]
        if not good:
            return RootResult(float("nan"), float("nan"), False, len(hist), hist, msg or "no finite response")
        x, y = min(good, key=lambda p: abs(p[1] - target))
        conv = conv or abs(y - target) <= rtol * scale
        return RootResult(x, y, conv, len(hist), hist, "" if conv else msg)

    def step_to(x):
        """(ev(x), None), or (None, the result) where x ends the search (non-finite, or converged)."""
        r_ = ev(x)
        if not math.isfinite(r_):
            return None, best(f"non-finite response at x = {x:g}")
        if abs(r_) <= rtol:
            return None, best("", True)
        return r_, None

    x = min(max(x0, lo), hi)
    r = ev(x)
    if abs(r) <= rtol:
        return best("", True)
    a = b = None  # bracket: (x, r) with r < 0 and r > 0
    (a, b) = ((x, r), None) if r < 0 else (None, (x, r))
    step = 0.2 * (hi - lo)
    last_side = None
    while len(hist) < max_evals:
        if a is not None and b is not None:
            (xa, ra), (xb, rb) = a, b
            xn = xa - ra * (xb - xa) / (rb - ra)
            w = abs(xb - xa)
            if not (min(xa, xb) + 0.05 * w < xn < max(xa, xb) - 0.05 * w):
                xn = 0.5 * (xa + xb)
            rn, done = step_to(xn)
            if done:
                return done
            if rn < 0:
                if last_side == "a":
                    b = (b[0], 0.5 * b[1])  # Illinois: halve the stagnant end
                a, last_side = (xn, rn), "a"
            else:
                if last_side == "b":
                    a = (a[0], 0.5 * a[1])
                b, last_side = (xn, rn), "b"
            if abs(a[0] - b[0]) <= 1e-9 * max(abs(a[0]), abs(b[0]), 1e-30):
                return best("bracket collapsed")
            continue
        # not bracketed yet: move towards the root
        xc, rc = a if a is not None else b
        need_up = rc < 0  # f too small (increasing): larger x
        pts = [(x_, sgn * (y_ - target) / scale) for x_, y_ in hist if math.isfinite(y_)]
        if proportional and len(hist) == 1 and hist[0][1] > 0 and xc > 0:
            xn = xc * target / hist[0][1] if increasing else xc * hist[0][1] / target
            if not math.isfinite(xn) or xn <= 0:
                xn = xc + (step if need_up else -step)
        elif len(pts) >= 2 and pts[-1][0] != pts[-2][0] and (pts[-1][1] - pts[-2][1]) / (pts[-1][0] - pts[-2][0]) > 0:
            (x1, r1), (x2, r2) = pts[-2], pts[-1]
            xn = x2 - r2 * (x2 - x1) / (r2 - r1)  # secant extrapolation, at most 4 previous steps long
            lim = 4.0 * abs(x2 - x1)
            xn = min(max(xn, xc - lim), xc + lim)
        else:
            xn = xc + (step if need_up else -step)
            step *= 2.0
        if need_up and xn <= xc:
            xn = xc + step
        if not need_up and xn >= xc:
            xn = xc - step
        if (need_up and xc >= hi) or (not need_up and xc <= lo):
            edge = "upper" if need_up else "lower"
            return best(f"cannot bracket the target {target:g}: f = {hist[-1][1]:g} at the {edge} bound "
                        f"x = {xc:g}")
        xn = min(max(xn, lo), hi)
        rn, done = step_to(xn)
        if done:
            return done
        if rn < 0:
            a = (xn, rn)
        else:
            b = (xn, rn)
    return best(f"not converged in {max_evals} evaluations")


def find_root_k(f_batch, target: float, x0: float, bounds: tuple[float, float], k: int, rtol: float = 0.02,
                max_rounds: int = 4, increasing: bool = True, proportional: bool = True) -> RootResult:
    """find_root with K candidates per round: f_batch(list of x) -> list of f(x), one batch per round.

    For a monotone f. Round 1 evaluates x0 and K - 1 points spread around it, out to a factor 2
    either side for a proportional response (else +-30 % of the bound interval), within the bounds.
    Not bracketed: the next round steps from the outermost point towards the side of the root, K
    points geometrically wider up to the bound (which is among them). Bracketed by (a, b): the
    next round puts one candidate at the interpolated root (a power law through the bracket's
    ends for a proportional response, else regula falsi; inverse quadratic through three points
    when that falls inside) and K - 1 around it, closer to it than to the bracket's ends (K-section
    with the cells smallest where the root is expected), so a round shrinks the bracket by
    about K + 1 or more. Converged when |f(x) - target| <= rtol |target|; at most max_rounds
    rounds (K max_rounds evaluations). RootResult.evaluations counts the evaluations; the
    rounds are in RootResult.message's companion attribute `rounds` (set on the result).
    K = 1 is find_root (one Illinois step per evaluation).
    """
    lo, hi = float(bounds[0]), float(bounds[1])
    if not lo < hi:
        raise ValueError("bounds must satisfy lo < hi")
    if k <= 1:
        rounds = [0]

        def one(x):
            rounds[0] += 1
            return f_batch([x])[0]

        res = find_root(one, target, x0, bounds, rtol=rtol, max_evals=max_rounds, increasing=increasing,
                        proportional=proportional)
        res.rounds = rounds[0]
        return res
    sgn = 1.0 if increasing else -1.0
    scale = abs(target) if target != 0 else 1.0
    hist = []
    nrounds = 0

    def residual(y):
        return sgn * (y - target) / scale

    def done(msg, conv=False):
        good = [(x, y) for x, y in hist if math.isfinite(y)]
        if not good:
            res = RootResult(float("nan"), float("nan"), False, len(hist), hist, msg or "no finite response")
        else:
            x, y = min(good, key=lambda p: abs(p[1] - target))
            conv = conv or abs(y - target) <= rtol * scale
            res = RootResult(x, y, conv, len(hist), hist, "" if conv else msg)
        res.rounds = nrounds
        return res

    def clip(x):
        return min(max(x, lo), hi)

    x0 = clip(x0)
    if proportional and x0 > 0:
        xs = [float(v) for v in np.geomspace(max(lo, x0 / 2.0), min(hi, x0 * 2.0), k)]
    else:
        w = 0.3 * (hi - lo)
        xs = [float(v) for v in np.linspace(clip(x0 - w), clip(x0 + w), k)]
    xs[int(np.argmin([abs(v - x0) for v in xs]))] = x0  # the spread's ends and x0 itself
    while nrounds < max_rounds:
        xs = sorted({clip(x) for x in xs} - {x for x, _ in hist})
        if not xs:
            return done("bracket collapsed")
        ys = [float(y) for y in f_batch(xs)]
        nrounds += 1
        hist.extend(zip(xs, ys))
        pts = sorted((x, residual(y)) for x, y in hist if math.isfinite(y))
        if not pts:
            return done("no finite response")
        if any(abs(r) <= rtol for _, r in pts):
            return done("", True)
        below = [p for p in pts if p[1] < 0]
        above = [p for p in pts if p[1] > 0]
        if below and above:
            # the bracket: the largest x with r < 0 and the smallest x with r > 0 (monotone f: adjacent)
            a = max(below)
            b = min(above)
            if a[0] > b[0]:  # noise: the order of the signs is not monotone; use the pair nearest the root
                a, b = min(below, key=lambda p: -p[1]), min(above, key=lambda p: p[1])
            (xa, ra), (xb, rb) = a, b
            xm = xa - ra * (xb - xa) / (rb - ra)
            ya, yb = (target + sgn * r * scale for r in (ra, rb))
            if proportional and min(xa, xb, ya, yb, target) > 0 and ya != yb:
                # a response about proportional to its parameter: interpolate the power law through a and b
                expo = math.log(yb / ya) / math.log(xb / xa)
                xm = xa * (target / ya) ** (1.0 / expo)
            if len(pts) >= 3:  # inverse quadratic through the bracket and its nearest third point
                third = min((p for p in pts if p not in (a, b)), key=lambda p: abs(p[1]))
                (x1, r1), (x2, r2), (x3, r3) = a, b, third
                if len({r1, r2, r3}) == 3:
                    xq = (x1 * r2 * r3 / ((r1 - r2) * (r1 - r3)) + x2 * r1 * r3 / ((r2 - r1) * (r2 - r3))
                          + x3 * r1 * r2 / ((r3 - r1) * (r3 - r2)))
                    if min(xa, xb) < xq < max(xa, xb):
                        xm = xq
            left, right = min(xa, xb), max(xa, xb)
            w = right - left
            xm = min(max(xm, left + 0.02 * w), right - 0.02 * w)
            m_left = (k - 1) // 2 + ((k - 1) % 2 if xm - left > right - xm else 0)
            m_right = k - 1 - m_left
            xs = [xm]
            for m, side, sign in ((m_left, xm - left, -1.0), (m_right, right - xm, 1.0)):
                for i in range(m):  # offsets side * 2^-(m - i) ... side / 2: cells smallest at xm
                    xs.append(xm + sign * side * 0.5 ** (m - i) * (0.6 if m == 1 else 1.0))
            continue
        # not bracketed: step from the outermost point towards the root, up to the bound
        need_up = not above  # every r < 0: larger x
        xe = pts[-1][0] if need_up else pts[0][0]
        edge = hi if need_up else lo
        if xe == edge:
            return done(f"cannot bracket the target {target:g}: f = {dict(hist)[xe]:g} at the "
                        f"{'upper' if need_up else 'lower'} bound x = {xe:g}")
        if proportional and xe > 0 and edge > 0:
            xs = [float(v) for v in np.geomspace(xe, edge, k + 1)[1:]]
            ye = dict(hist)[xe]
            if ye > 0:  # the proportional guess first, then the geometric steps to the bound
                guess = xe * target / ye if increasing else xe * ye / target
                if min(xe, edge) < guess < max(xe, edge):
                    xs = [guess] + xs[1:]
        else:
            xs = [float(v) for v in np.linspace(xe, edge, k + 1)[1:]]
    return done(f"not converged in {max_rounds} rounds of {k} candidates")


# ------------------------------------------------------------------ evaluations
def _run_batch(datas: list, out_dirs: list, keep: bool):
    """A step's independent runs side by side in one model (a Dask task); their LabResults."""
    from .lab import BATCH_RESPACE, run_batch

    results = run_batch(datas, out_dirs=out_dirs, respace=BATCH_RESPACE)
    if not keep:
        for d in out_dirs:
            _drop_bulk(d)
    return results


def _drop_bulk(run_dir):
    """A search run keeps summary.json, history.csv and crack_events.csv; the field output is dropped (disk)."""
    import shutil

    for name in ("run.h5", "run.xdmf"):
        p = os.path.join(run_dir, name)
        if os.path.exists(p):
            os.remove(p)
    shutil.rmtree(os.path.join(run_dir, "run_xdmf"), ignore_errors=True)


def _run_one(data: dict, out_dir: str, keep: bool, pin_gpu: bool = False):
    """One lab test from a raw config table (picklable: runs in a worker process too); its LabResult.
    A run killed after a checkpoint (its directory holds one of this config) continues from it, to the
    result of a run never interrupted. pin_gpu: on a Dask worker that shares its host's GPUs (no dask-cuda),
    the GPU of its index."""
    from .lab import run_lab, validate_config
    from .lab.run import resumable

    device = None
    if pin_gpu:
        from .sweep.tasks import _pinned_device, _worker

        device = _pinned_device(data.get("solver", {}).get("device", "auto"), _worker()[1])
    cfg = validate_config(copy.deepcopy(data))
    r = run_lab(cfg, out_dir=out_dir, device=device, resume=resumable(out_dir, cfg))
    if not keep:
        _drop_bulk(out_dir)
    return r


# ------------------------------------------------------------------ the simulation cache
CACHE_DIR = "cache"


def sim_key(data: dict) -> str:
    """The cache key of one lab test: a hash of the canonical JSON of its result-affecting config
    (lab.config result_keys(): every key but RESULT_NEUTRAL_KEYS, defaults filled) and the
    package version (a new version may compute another result)."""
    from . import __version__
    from .lab import validate_config

    cfg = validate_config(copy.deepcopy(data))
    blob = json.dumps(dict(version=__version__, config=cfg.result_keys()), sort_keys=True, separators=(",", ":"),
                      default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def cache_write(cache_dir: str, key: str, result, run_dir: str):
    """Store a finished simulation's LabResult under its key (atomically: a killed write leaves no entry)."""
    os.makedirs(cache_dir, exist_ok=True)
    path = os.path.join(cache_dir, f"{key}.json")
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(dict(key=key, dir=run_dir, result=_json_safe(dataclasses.asdict(result), strict=False)), f)
    os.replace(tmp, path)


def cache_read(cache_dir: str, key: str):
    """(LabResult, run dir) of a cached simulation, or None (absent or unreadable: it runs again)."""
    from .lab import LabResult

    path = os.path.join(cache_dir, f"{key}.json")
    try:
        with open(path) as f:
            entry = json.load(f)
        names = {f_.name for f_ in fields(LabResult)}
        return LabResult(**{k: v for k, v in entry["result"].items() if k in names}), entry.get("dir", "")
    except (OSError, ValueError, KeyError, TypeError):
        return None


def linear_elastic_constants(material: dict, width: float, height: float, h: float, seed: int = 1,
                             plane: str = "strain") -> tuple[float, float, float, float]:
    """(E, nu, E', nu') of the jointed UCS mesh from one linear static solve.

    Specimen between frictionless rigid platens: the bottom nodes held in y (one pinned in
    x), the top nodes displaced uniformly in y; E' = (reaction / W) / (delta / H), nu' from
    the lateral gauge the lab tests read (lab.specimen.node_band); E, nu the 3-D
    equivalents (lab.measure.to_3d).
    """
    from . import linear, mesh
    from .lab.measure import to_3d
    from .lab.specimen import node_band
    from .model import ModelBuilder

    b = ModelBuilder(plane=plane)
    m = mesh.rectangle(width, height, h, seed=seed)
    b.add_body(m, b.add_material(Material(**material)))
    model = b.finalize("cpu", "float64")
    X = model.layout.X
    ymin, ymax = X[:, 1].min(), X[:, 1].max()
    xmin, xmax = X[:, 0].min(), X[:, 0].max()
    W, H = xmax - xmin, ymax - ymin
    eps = 1e-9 * max(W, H)
    delta = -1e-6 * H
    fixed = {}
    bottom = np.nonzero(X[:, 1] < ymin + eps)[0]
    for n in bottom:
        fixed[2 * n + 1] = 0.0
    fixed[2 * int(bottom[np.argmin(X[bottom, 0])])] = 0.0
    top = np.nonzero(X[:, 1] > ymax - eps)[0]
    for n in top:
        fixed[2 * n + 1] = delta
    u = linear.static_solve(model, fixed)
    K = linear.stiffness(model)
    f = (K @ u.reshape(-1)).reshape(-1, 2)
    sigma = -f[top, 1].sum() / W
    strain = -delta / H
    left, right = node_band(X, model.layout.origin[:, 0], 0, ymin, H, xmin, xmax, eps)
    widening = (u[right, 0].mean() - u[left, 0].mean()) / W
    E_app, nu_app = sigma / strain, widening / strain
    return (*to_3d(E_app, nu_app, plane), E_app, nu_app)


def pattern_share(patterns: dict, measure: str) -> float:
    """A fracture-pattern share of a LabResult.patterns (PATTERN_MEASURES): a mode share, or axial_share,
    the broken joints within AXIAL_DEG of the loading axis (axial splitting)."""
    if measure == "axial_share":
        n = patterns.get("broken", 0)
        if not n:
            return float("nan")
        edges, counts = patterns["orientation_bins_deg"], patterns["orientation_counts"]
        return float(sum(c for c, e in zip(counts, edges[1:]) if e <= AXIAL_DEG + 1e-9) / n)
    v = patterns.get(measure)
    return float(v) if v is not None else float("nan")


def pattern_rows(targets: dict, tol: float, ucs, biaxial: list) -> list[dict]:
    """[targets.patterns] against the verification runs: one row per target (each biaxial run for biaxial_*)."""
    rows = []
    for key, target in targets.items():
        test, measure = key.split("_", 1)
        runs = [("UCS", ucs)] if test == "ucs" else [(f"biaxial {r.confining_pressure / 1e6:g} MPa", r) for r in biaxial]
        for label, r in runs:
            sim = pattern_share(r.patterns, measure)
            rows.append(dict(key=key, label=f"{label} {measure}", target=target, simulated=sim, tolerance=tol,
                             ok=bool(math.isfinite(sim) and abs(sim - target) <= tol)))
    return rows


def bd_origin(bd_result) -> dict:
    """The BD crack origin of a LabResult (lab.measure.bd_crack_origin; not found when it has none)."""
    return dict(bd_result.bd_crack_origin or dict(found=False, valid=False, distance=float("nan"),
                                                  max_distance=BD_ORIGIN_MAX))


def dissimilarities(origin: dict, bd_dir: str, patterns: list[dict]) -> list[str]:
    """Fracture similitude of the verification, a line per failure: the BD crack must start in the central
    region (its first Mode I break within BD_ORIGIN_MAX D of the centre, ISRM), and each [targets.patterns]
    share within its tolerance."""
    out = []
    if not origin.get("valid"):
        where = (f"its first Mode I break lies {origin['distance']:.2f} D from the centre (> "
                 f"{origin['max_distance']:.2f} D: started near a platen)" if origin.get("found") else "no Mode I break")
        out.append(f"the BD crack of {bd_dir} is not central: {where}, an invalid Brazilian test")
    for row in patterns:
        if not row["ok"]:
            out.append(f"targets.patterns.{row['key']} = {row['target']:.2f}: {row['label']} simulated "
                       f"{row['simulated']:.2f} (tolerance +-{row['tolerance']:.2f})")
    return out


def _rel(sim, target):
    return (sim - target) / target if (sim is not None and math.isfinite(sim)) else float("nan")


#: the LabResult numbers a calibration reads (targets, convergence, [targets.patterns]): averaged over the
#: mesh.seeds realisations of a test
SEED_MEAN_FIELDS = ("peak_stress", "peak_strain", "ucs", "bts", "peak_load_per_thickness", "youngs_modulus",
                    "poisson_ratio", "apparent_youngs_modulus", "apparent_poisson_ratio", "E_avg", "E_tan50",
                    "E_sec50")


def seed_mean(results: list):
    """One test on several mesh realisations as one LabResult: the mean of SEED_MEAN_FIELDS and of the
    patterns' shares; the rest (the BD crack origin, the run's bookkeeping) is the first realisation's,
    the wall time their sum, the status the first one that is not complete (else complete)."""
    if len(results) == 1:
        return results[0]
    first = results[0]
    over = {}
    for f in SEED_MEAN_FIELDS:
        xs = [getattr(r, f) for r in results]
        if all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs):
            over[f] = float(np.mean(xs))
    pat = dict(first.patterns)
    for k, v in first.patterns.items():
        xs = [r.patterns.get(k) for r in results]
        if isinstance(v, float) and all(isinstance(x, float) for x in xs):
            pat[k] = float(np.mean(xs))
    status = next((r.status for r in results if not r.complete), first.status)
    return dataclasses.replace(first, **over, patterns=pat, status=status,
                               wall_seconds=float(sum(r.wall_seconds for r in results)))


class Calibrator:
    """The calibration procedure on a validated targets table; `run()` returns the result dict."""

    def __init__(self, tg: dict, out_dir: str, device: str | None = None, log=None, progress=None,
                 dry_run: bool = False):
        self.tg = tg
        self.out = out_dir
        self.log = log or (lambda msg: None)
        self.progress = progress  # a Progress (advance(step, cached)) or None
        self.is_cuda = None  # the device is CUDA (resolved on first use; a dry run may set it)
        if not dry_run:
            os.makedirs(out_dir, exist_ok=True)
        t, st, cal, sp = tg["targets"], tg["start"], tg["calibration"], tg["specimens"]
        self.solver = dict(tg["solver"])
        if device:
            self.solver["device"] = device
        self.h = tg["mesh"]["element_size"] or min(sp["ucs_width"], sp["bd_diameter"]) / 20.0
        self.seed = tg["mesh"]["seed"]
        slope = envelope_slope(t["ucs"], t["biaxial"]) if t["biaxial"] else float("nan")
        phi = st["internal_friction_deg"] if st["internal_friction_deg"] is not None else (
            friction_from_slope(slope) if math.isfinite(slope) else 35.0)
        s = math.sin(math.radians(phi))
        c_mc = t["ucs"] * (1.0 - s) / (2.0 * math.cos(math.radians(phi)))
        E = st["youngs_modulus"] or t["youngs_modulus"]
        ft = st["tensile_strength"] or t["bd_tensile_strength"]
        if cal["characteristic_length"] > 0:
            self.l_ch = cal["characteristic_length"]
        elif st["mode1_energy"]:
            self.l_ch = E * st["mode1_energy"] / ft ** 2
        else:
            self.l_ch = 0.4 * sp["bd_diameter"]
        self.p = dict(
            density=t["density"], youngs_modulus=E,
            poisson_ratio=st["poisson_ratio"] if st["poisson_ratio"] is not None else t["poisson_ratio"],
            tensile_strength=ft, cohesion=st["cohesion"] or c_mc, internal_friction_deg=phi,
            damping=st["damping"] if st["damping"] is not None else 0.1,
        )
        self.fixed_phi_f = st["fracture_friction_deg"]
        self.bounds = dict(
            youngs_modulus=[0.3 * t["youngs_modulus"], 3.0 * t["youngs_modulus"]],
            poisson_ratio=[0.01, 0.49],
            tensile_strength=[0.1 * t["bd_tensile_strength"], 10.0 * t["bd_tensile_strength"]],
            cohesion=[0.02 * t["ucs"], 2.0 * t["ucs"]],
            internal_friction_deg=[5.0, 60.0],
        )
        for k, v in tg["bounds"].items():
            if v is not None:
                self.bounds[k] = list(v)
        self.elastic_targets = [t["youngs_modulus"], t["poisson_ratio"]]  # linear-solve targets (corrected)
        self.sims = []  # every simulation: dict(step, kind, params, result, dir, wall)
        self.linear_solves = 0
        self.linear_cached = 0  # of which read back from the cache
        self.runs_done = 0  # simulations that ran in this process
        self.runs_cached = 0  # simulations read back from the cache
        self.step_stats = {}  # step -> dict(rounds, runs, cached, wall [s])
        self.history = {}  # step -> list of rows
        self.last = {}  # latest simulated value per target key
        self.t0 = time.perf_counter()
        self._dask = None  # (ExitStack, client, info) once the first run goes to Dask

    # -- the material of the current parameters
    def material(self, **over) -> dict:
        p = dict(self.p, **over)
        cal = self.tg["calibration"]
        E, ft = p["youngs_modulus"], p["tensile_strength"]
        g1 = ft ** 2 * self.l_ch / E
        st = self.tg["start"]
        m = dict(density=p["density"], youngs_modulus=E, poisson_ratio=p["poisson_ratio"], tensile_strength=ft,
                 cohesion=p["cohesion"], internal_friction_deg=p["internal_friction_deg"],
                 fracture_friction_deg=self.fixed_phi_f if self.fixed_phi_f is not None else p["internal_friction_deg"],
                 mode1_energy=g1, mode2_energy=cal["mode2_ratio"] * g1,
                 fracture_penalty=cal["penalty_factor"] * E, contact_penalty=cal["penalty_factor"] * E,
                 tangential_penalty=0.0, damping=p["damping"])
        if st["softening"] is not None:
            m["softening"] = st["softening"]
        return m

    def config_data(self, kind: str, material: dict, confinement: float = 0.0, pictures: bool = False,
                    velocity_factor: float = 1.0, h: float | None = None, seed: int | None = None,
                    test_keys: dict | None = None) -> dict:
        """A lab config of the targets' specimens and test; test_keys: more [test] keys (a search's own)."""
        sp, te = self.tg["specimens"], self.tg["test"]
        v = te["platen_velocity_bd"] if (kind == "bd" and te["platen_velocity_bd"] > 0) else te["platen_velocity"]
        test = dict(kind=kind, width=sp["ucs_width"], height=sp["ucs_height"], diameter=sp["bd_diameter"],
                    platen_velocity=v * velocity_factor, platen_friction_deg=te["platen_friction_deg"],
                    stop_after_peak=te["stop_after_peak"], max_axial_strain=te["max_axial_strain"])
        test.update({k: te[k] for k in LOADING_KEYS})
        if kind == "biaxial" and te["stop_past_peak_strain"] > 0:  # (only then: the other runs' cache keys stay)
            test["stop_past_peak_strain"] = te["stop_past_peak_strain"]
        if kind == "bd":
            test.update({k: te[k] for k in BD_LOADING_KEYS})
        if kind == "biaxial":
            test.update(confining_pressure=confinement, confining_time=te["confining_time"])
        test.update(test_keys or {})
        return dict(test=test, mesh=dict(element_size=h or self.h, seed=self.seed if seed is None else seed),
                    material=dict(material),
                    solver=dict(self.solver),
                    output=dict(pictures=pictures, progress=False, snapshots=10 if pictures else 0,
                                history_points=self.tg["calibration"]["history_points"]))

    # -- simulations
    def simulate(self, step: str, jobs: list[tuple], keep=False, pictures=False, tag="",
                 velocity_factor=1.0) -> list:
        """Run lab tests [(kind, material, confinement[, element size[, more [test] keys]])], one round,
        each on the mesh.seeds realisations (the result of a test is their seed_mean): the cached runs
        (calibration.cache: DIR/cache/<sim_key>.json) are read back, the others run batched (self.batched()), in worker
        processes (calibration.workers > 1), on Dask or one after the other, each stored in the cache as
        soon as it (its batch) finishes."""
        t_round = time.perf_counter()
        items = []
        n_seeds = self.tg["mesh"]["seeds"]
        for g, job in enumerate(jobs):
            kind, mat, conf = job[:3]
            h = job[3] if len(job) > 3 else self.h
            test_keys = job[4] if len(job) > 4 else None
            name = (f"{len(self.sims) + g:03d}_{step}_{kind}" + (f"_{conf / 1e6:g}MPa" if kind == "biaxial" else "")
                    + (f"_h{h * 1e3:g}mm" if h != self.h else "") + tag)
            for seed in range(self.seed, self.seed + n_seeds):
                d = os.path.join(self.out, "sims", name + (f"_seed{seed}" if n_seeds > 1 else ""))
                data = self.config_data(kind, mat, conf, pictures, velocity_factor, h=h, seed=seed,
                                        test_keys=test_keys)
                items.append(dict(kind=kind, mat=mat, conf=conf, h=h, seed=seed, dir=d, data=data,
                                  key=sim_key(data)))
        use_cache = self.tg["calibration"]["cache"]
        cache_dir = os.path.join(self.out, CACHE_DIR)
        results = [None] * len(items)
        for i, it in enumerate(items):
            hit = cache_read(cache_dir, it["key"]) if use_cache else None
            if hit is not None and (not pictures or os.path.isfile(os.path.join(self.out, hit[1], "fracture.png"))):
                results[i], it["dir"], it["cached"] = hit[0], os.path.join(self.out, hit[1]), True
        todo = [it for it, r in zip(items, results) if r is None]

        fresh = []
        if todo:
            workers = min(self.tg["calibration"]["workers"], len(todo))
            batched = len(todo) > 1 and not pictures and self.batched()
            if self.tg["calibration"]["executor"] == "dask":
                fresh = self._on_dask([(it["kind"], it["mat"], it["conf"], it["dir"], it["data"]) for it in todo],
                                      keep, batched=batched)
            elif batched:  # in batches of at most calibration.batch_size, each cached as it ends
                from .lab import BATCH_RESPACE, run_batch

                done = {}
                for group in batch_groups(todo, self.tg["calibration"]["batch_size"],
                                          key=lambda it: run_length(it["data"])):
                    done.update((id(it), self._finished(step, it, r)) for it, r in zip(group, run_batch(
                        [it["data"] for it in group], out_dirs=[it["dir"] for it in group], respace=BATCH_RESPACE)))
                fresh = [done[id(it)] for it in todo]
                todo = []
            elif workers > 1:
                import multiprocessing as mp
                from concurrent.futures import ProcessPoolExecutor

                with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
                    fresh = list(ex.map(_run_one, [it["data"] for it in todo], [it["dir"] for it in todo],
                                        [keep] * len(todo)))
            else:  # one after the other: each cached as it ends (a kill loses one run at most)
                fresh = [self._finished(step, it, _run_one(it["data"], it["dir"], keep)) for it in todo]
                todo = []
            for it, r in zip(todo, fresh):
                self._finished(step, it, r)
        it_fresh = iter(fresh)
        for i, it in enumerate(items):
            if results[i] is None:
                results[i] = next(it_fresh)
            else:
                self.runs_cached += 1
                self._progress(step, it, results[i], cached=True)
        means = []
        for g in range(len(jobs)):
            grp, rs = items[g * n_seeds:(g + 1) * n_seeds], results[g * n_seeds:(g + 1) * n_seeds]
            it, r = grp[0], seed_mean(rs)
            means.append(r)
            sim = dict(step=step, kind=it["kind"], confinement=it["conf"], element_size=it["h"],
                       dir=os.path.relpath(it["dir"], self.out), material=it["mat"], result=r,
                       wall=sum(x.wall_seconds for x in rs), cached=all(x.get("cached") for x in grp), key=it["key"])
            if n_seeds > 1:
                sim["seeds"] = [dict(seed=x["seed"], dir=os.path.relpath(x["dir"], self.out), result=y)
                                for x, y in zip(grp, rs)]
            self.sims.append(sim)
        st = self.step_stats.setdefault(step, dict(rounds=0, runs=0, cached=0, wall=0.0))
        st["rounds"] += 1
        n_cached = sum(1 for it in items if it.get("cached"))
        st["runs"] += len(items) - n_cached
        st["cached"] += n_cached
        st["wall"] += time.perf_counter() - t_round
        return means

    def _finished(self, step, it, r):
        """A simulation that ran: into the cache (once its test ended), counted, shown; returns r."""
        if self.tg["calibration"]["cache"] and r.test_ended:
            cache_write(os.path.join(self.out, CACHE_DIR), it["key"], r, os.path.relpath(it["dir"], self.out))
        self.runs_done += 1
        self._progress(step, it, r, cached=False)
        return r

    def _progress(self, step, it, r, cached: bool):
        """One line per finished (or cached) simulation; the progress display advances."""
        msg = (f"  [{self.runs_done + self.runs_cached:3d}] {step:<11s} {it['kind']:<7s}"
               + (f" p={it['conf'] / 1e6:g} MPa" if it["kind"] == "biaxial" else "")
               + (f" h={it['h'] * 1e3:g} mm" if it["h"] != self.h else "")
               + f"  -> peak {r.peak_stress / 1e6:.3f} MPa"
               + (f", BD {r.bts / 1e6:.3f} MPa" if it["kind"] == "bd" and r.bts is not None else "")
               + ("  (cached)" if cached else f"  ({r.wall_seconds:.0f} s)"))
        self.log(msg)
        if self.progress is not None:
            self.progress.advance(step, cached)

    def _on_dask(self, items, keep: bool, batched: bool) -> list:
        """The runs as Dask tasks (one per run, or one per batch) on the [cluster] of the targets file."""
        if self._dask is None:
            import contextlib

            stack = contextlib.ExitStack()
            want_gpu = self.solver.get("device", "auto") != "cpu"
            client, info = stack.enter_context(clustermod.client(self.tg["cluster"], self.tg["jobqueue"],
                                                                 want_gpu=want_gpu, log=self.log,
                                                                 allowed_failures=DASK_RETRIES))
            self.log(f"calibration runs go to {info['description']}")
            self._dask = (stack, client, info)
        _, client, info = self._dask
        if batched:  # one task per batch of at most calibration.batch_size: batches run side by side
            groups = batch_groups(items, self.tg["calibration"]["batch_size"], key=lambda it: run_length(it[4]))
            futs = [client.submit(_run_batch, [it[4] for it in g], [it[3] for it in g], keep, retries=DASK_RETRIES,
                                  pure=False) for g in groups]
            done = {id(it): r for g, rs in zip(groups, client.gather(futs)) for it, r in zip(g, rs)}
            return [done[id(it)] for it in items]
        futs = [client.submit(_run_one, it[4], it[3], keep, info["pin_gpu"], retries=DASK_RETRIES, pure=False)
                for it in items]
        return client.gather(futs)

    def close(self):
        """Stop the Dask cluster this calibration started (if any)."""
        if self._dask is not None:
            stack, self._dask = self._dask[0], None
            stack.close()

    def batched(self) -> bool:
        """Independent runs go into one batched model (calibration.batch; "auto": on CUDA only)."""
        opt = self.tg["calibration"]["batch"]
        if opt != "auto":
            return bool(opt)
        return self._on_cuda()

    def _record(self, step, row):
        self.history.setdefault(step, []).append(row)

    # -- step 2: elastic
    def elastic_step(self):
        t_step, solves0 = time.perf_counter(), self.linear_solves
        try:
            self._elastic_step()
        finally:
            st = self.step_stats.setdefault("elastic", dict(rounds=0, runs=0, cached=0, wall=0.0))
            st["rounds"] += self.linear_solves - solves0  # linear static solves, no dynamic runs
            st["wall"] += time.perf_counter() - t_step

    def _elastic_step(self):
        cal, tol = self.tg["calibration"], self.tg["tolerances"]
        E_t, nu_t = self.elastic_targets
        sp = self.tg["specimens"]

        def lin(E, nu):
            self.linear_solves += 1
            m = self.material(youngs_modulus=E, poisson_ratio=nu)
            args = (m, sp["ucs_width"], sp["ucs_height"], self.h, self.seed, self.solver["plane"])
            E3, nu3 = self._cached_linear(args)
            self._record("elastic", dict(youngs_modulus_in=E, poisson_ratio_in=nu, E_sim=E3, nu_sim=nu3))
            return E3, nu3

        for _ in range(2 * cal["max_rounds"]):
            E, nu = self.p["youngs_modulus"], self.p["poisson_ratio"]
            r = find_root(lambda x: lin(E, x)[1], nu_t, nu, self.bounds["poisson_ratio"],
                          rtol=tol["poisson_ratio"] / 4, max_evals=cal["max_evaluations"])
            self._fail_if_unbracketed(r, "targets.poisson_ratio", "poisson_ratio")
            self.p["poisson_ratio"] = r.x
            r = find_root(lambda x: lin(x, self.p["poisson_ratio"])[0], E_t, E, self.bounds["youngs_modulus"],
                          rtol=tol["youngs_modulus"] / 4, max_evals=cal["max_evaluations"])
            self._fail_if_unbracketed(r, "targets.youngs_modulus", "youngs_modulus")
            self.p["youngs_modulus"] = r.x
            E3, nu3 = lin(self.p["youngs_modulus"], self.p["poisson_ratio"])
            if abs(E3 / E_t - 1) <= tol["youngs_modulus"] / 4 and abs(nu3 / nu_t - 1) <= tol["poisson_ratio"] / 4:
                break
        self.log(f"elastic: input E {self.p['youngs_modulus'] / 1e9:.3f} GPa, nu {self.p['poisson_ratio']:.4f}"
                 f" -> linear E {E3 / 1e9:.3f} GPa, nu {nu3:.4f}")

    def _cached_linear(self, args: tuple) -> tuple[float, float]:
        """linear_elastic_constants(*args)[:2], read back from DIR/cache/linear-<hash>.json when solved before
        (a resumed calibration repeats its elastic step without the sparse solves)."""
        from . import __version__

        use = self.tg["calibration"]["cache"]
        blob = json.dumps(dict(version=__version__, args=list(args)), sort_keys=True, default=str)
        path = os.path.join(self.out, CACHE_DIR, f"linear-{hashlib.sha256(blob.encode()).hexdigest()[:20]}.json")
        if use and os.path.isfile(path):
            try:
                with open(path) as f:
                    E3, nu3 = json.load(f)
                self.linear_cached += 1
                return float(E3), float(nu3)
            except (OSError, ValueError, TypeError):
                pass
        E3, nu3 = linear_elastic_constants(*args)[:2]
        if use:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(f"{path}.tmp", "w") as f:
                json.dump([E3, nu3], f)
            os.replace(f"{path}.tmp", path)
        return E3, nu3

    def _fail_if_unbracketed(self, r: RootResult, target: str, param: str):
        if not r.converged and r.message.startswith("cannot bracket"):
            lo, hi = self.bounds[param]
            raise CalibrationError(f"{target} cannot be reached with {param} in [{lo:g}, {hi:g}] "
                                   f"(best {r.value:g} at {param} = {r.x:g}; {r.message})")

    # -- the 1-D searches: one candidate per run (find_root) or K per round (find_root_k)
    def candidates(self) -> int:
        """K, the candidates of a search round (calibration.candidates; auto: 8 when batched on CUDA, where
        K specimens share one launch, else 1: on the CPU a batch costs what its runs cost one by one)."""
        k = self.tg["calibration"]["candidates"]
        if k != "auto":
            return int(k)
        return 8 if self.batched() and self._on_cuda() else 1

    def _on_cuda(self) -> bool:
        if self.is_cuda is None:
            from .device import resolve_device

            self.is_cuda = bool(resolve_device(self.solver["device"]).is_cuda)
        return self.is_cuda

    def search(self, f_batch, target, x0, bounds, rtol, max_evals, proportional=True) -> RootResult:
        """The monotone 1-D search of a step: K = 1 find_root (max_evals runs), else find_root_k
        (calibration.search_rounds rounds of K candidates, each round one simulate() call)."""
        k = self.candidates()
        if k == 1:
            r = find_root(lambda x: f_batch([x])[0], target, x0, bounds, rtol=rtol, max_evals=max_evals,
                          proportional=proportional)
            r.rounds = r.evaluations
            return r
        return find_root_k(f_batch, target, x0, bounds, k, rtol=rtol, max_rounds=self.tg["calibration"]["search_rounds"],
                           proportional=proportional)

    # -- step 3: tensile
    def tensile_step(self):
        cal, tol, t = self.tg["calibration"], self.tg["tolerances"], self.tg["targets"]

        def bd(fts):
            res = self.simulate("tensile", [("bd", self.material(tensile_strength=ft), 0.0) for ft in fts])
            for ft, r in zip(fts, res):
                self._record("tensile", dict(tensile_strength=ft, mode1_energy=self.material(tensile_strength=ft)[
                    "mode1_energy"], bd_sim=r.bts))
            return [r.bts for r in res]

        r = self.search(bd, t["bd_tensile_strength"], self.p["tensile_strength"], self.bounds["tensile_strength"],
                        rtol=tol["bd_tensile_strength"] / 2, max_evals=cal["max_evaluations"])
        self._fail_if_unbracketed(r, "targets.bd_tensile_strength", "tensile_strength")
        self.p["tensile_strength"] = r.x
        self.last["bd_tensile_strength"] = r.value
        self.log(f"tensile: f_t {r.x / 1e6:.3f} MPa -> BD {r.value / 1e6:.3f} MPa ({r.evaluations} runs, "
                 f"{r.rounds} rounds)")
        return r

    # -- step 4: compressive
    def _ucs_search(self):
        cal, tol, t = self.tg["calibration"], self.tg["tolerances"], self.tg["targets"]

        def ucs(cs):
            res = self.simulate("compressive", [("ucs", self.material(cohesion=c), 0.0) for c in cs])
            for c, r in zip(cs, res):
                self._record("compressive", dict(cohesion=c, internal_friction_deg=self.p["internal_friction_deg"],
                                                 ucs_sim=r.peak_stress, E_sim=r.youngs_modulus,
                                                 nu_sim=r.poisson_ratio))
            return [r.peak_stress for r in res]

        r = self.search(ucs, t["ucs"], self.p["cohesion"], self.bounds["cohesion"], rtol=tol["ucs"] / 2,
                        max_evals=cal["max_evaluations"])
        self._fail_if_unbracketed(r, "targets.ucs", "cohesion")
        self.p["cohesion"] = r.x
        # the summaries of the best point
        for row in self.history["compressive"][::-1]:
            if row.get("cohesion") == r.x and "ucs_sim" in row:
                self.last.update(ucs=row["ucs_sim"], youngs_modulus=row["E_sim"], poisson_ratio=row["nu_sim"])
                break
        self.log(f"compressive: c {r.x / 1e6:.3f} MPa -> UCS {r.value / 1e6:.3f} MPa ({r.evaluations} runs, "
                 f"{r.rounds} rounds)")
        return r

    def _phi_search(self):
        cal, tol, t = self.tg["calibration"], self.tg["tolerances"], self.tg["targets"]
        target_slope = envelope_slope(t["ucs"], t["biaxial"])
        phi0, c0 = self.p["internal_friction_deg"], self.p["cohesion"]

        def mc_factor(phi):
            s = math.radians(phi)
            return math.cos(s) / (1.0 - math.sin(s))

        def c_for(phi):  # keeps the Mohr-Coulomb UCS = 2 c cos(phi) / (1 - sin(phi)) of (c0, phi0)
            return c0 * mc_factor(phi0) / mc_factor(phi)

        def censor(p):  # a stress above this proves the slope above the target (unless the UCS is far off)
            f = cal["censor_factor"]
            return {"stop_above_stress": t["ucs"] + f * target_slope * p} if f > 0 else None

        def slopes(phis):
            n = 1 + len(t["biaxial"])
            jobs = []
            for phi in phis:  # the UCS and every confinement of every candidate: one round
                mat = self.material(internal_friction_deg=phi, cohesion=c_for(phi))
                jobs += [("ucs", mat, 0.0)] + [("biaxial", mat, b["confining_pressure"], self.h,
                                                censor(b["confining_pressure"])) for b in t["biaxial"]]
            res = self.simulate("compressive", jobs)
            out = []
            for i, phi in enumerate(phis):
                rs = res[i * n:(i + 1) * n]
                peaks = [dict(confining_pressure=b["confining_pressure"], peak=r.peak_stress)
                         for b, r in zip(t["biaxial"], rs[1:])]
                k = envelope_slope(rs[0].peak_stress, peaks)
                censored = any(r.status.startswith(CENSORED) for r in rs[1:])
                self._record("compressive", dict(cohesion=c_for(phi), internal_friction_deg=phi,
                                                 ucs_sim=rs[0].peak_stress, biaxial_sim=[p["peak"] for p in peaks],
                                                 slope_sim=k, slope_target=target_slope, censored=censored))
                if censored and k <= target_slope:
                    # a censored peak is a lower bound: only a slope above the target says where the root is
                    raise CalibrationError(
                        f"phi_i = {phi:.2f} deg: a biaxial run stopped at its stress cap and its slope {k:.3f} is not "
                        f"above the target's {target_slope:.3f} (its UCS {rs[0].peak_stress / 1e6:.1f} MPa is far from "
                        f"the target's): raise calibration.censor_factor (now {cal['censor_factor']:g}) or set it 0")
                out.append(k)
            return out

        r = self.search(slopes, target_slope, phi0, self.bounds["internal_friction_deg"], rtol=tol["biaxial"] / 2,
                        max_evals=max(3, cal["max_evaluations"] // 2), proportional=False)
        self._fail_if_unbracketed(r, "the slope of the targets.biaxial envelope", "internal_friction_deg")
        self.p["internal_friction_deg"] = r.x
        self.p["cohesion"] = c_for(r.x)
        self.log(f"compressive: phi_i {r.x:.2f} deg -> envelope slope {r.value:.3f} (target {target_slope:.3f}; "
                 f"{r.evaluations} candidates, {r.rounds} rounds)")
        return r

    def compressive_step(self):
        self._ucs_search()
        if self.tg["targets"]["biaxial"]:
            tol = self.tg["tolerances"]["ucs"]
            for _ in range(self.tg["calibration"]["max_rounds"]):
                self._phi_search()
                r = self._ucs_search()
                if abs(r.value / self.tg["targets"]["ucs"] - 1) <= tol and r.rounds <= 1:
                    break

    # -- step 5: verification
    def verify(self, round_no: int, final_pictures: bool) -> dict:
        t = self.tg["targets"]
        mat = self.material()
        jobs = [("ucs", mat, 0.0), ("bd", mat, 0.0)] + [("biaxial", mat, b["confining_pressure"])
                                                         for b in t["biaxial"]]
        res = self.simulate("verify", jobs, keep=True, pictures=final_pictures, tag=f"_r{round_no}")
        sims = self.sims[-len(jobs):]
        u, bdr = res[0], res[1]
        rows = [("youngs_modulus", "E [GPa]", t["youngs_modulus"], u.youngs_modulus, 1e9),
                ("poisson_ratio", "nu [-]", t["poisson_ratio"], u.poisson_ratio, 1.0),
                ("ucs", "UCS [MPa]", t["ucs"], u.peak_stress, 1e6),
                ("bd_tensile_strength", "BD tensile strength [MPa]", t["bd_tensile_strength"],
                 bdr.bts, 1e6)]
        for b, r in zip(t["biaxial"], res[2:]):
            rows.append(("biaxial", f"biaxial peak at {b['confining_pressure'] / 1e6:g} MPa [MPa]", b["peak"],
                         r.peak_stress, 1e6))
        tol = self.tg["tolerances"]
        table = []
        for key, label, target, sim, unit in rows:
            err = _rel(sim, target)
            table.append(dict(key=key, label=label, target=target, simulated=sim, error=err, unit=unit,
                              tolerance=tol[key], ok=bool(math.isfinite(err) and abs(err) <= tol[key])))
        share = bdr.patterns.get("central_share", float("nan"))
        pattern_ok = bool(math.isfinite(share) and share >= t["bd_central_share"])
        origin = bd_origin(bdr)
        patterns = pattern_rows(t["patterns"], tol["patterns"], u, res[2:])
        dissimilar = dissimilarities(origin, sims[1]["dir"], patterns)
        for x in sims[1].get("seeds", [])[1:]:  # every realisation's BD must be a valid Brazilian test
            dissimilar += dissimilarities(bd_origin(x["result"]), x["dir"], [])
        return dict(table=table, ucs=u, bd=bdr, biaxial=res[2:], sims=sims, pattern_ok=pattern_ok,
                    central_share=share, bd_origin=origin, patterns=patterns, dissimilar=dissimilar)

    # -- step 0 (checked after the search): mesh convergence
    def finer_sizes(self) -> list[float]:
        """[m] the convergence step's finer element sizes: those of calibration.convergence_sizes below h (all of
        them until pick_element_size moves h down the ladder), or h / convergence_ratio."""
        cal = self.tg["calibration"]
        if cal["convergence_sizes"]:
            return [x for x in cal["convergence_sizes"] if x < self.h]
        return [self.h / cal["convergence_ratio"]]

    def convergence_step(self, ver: dict | None = None) -> dict:
        """The UCS and BD strengths at the calibration's h and at finer sizes (calibration.convergence_sizes,
        or h / convergence_ratio), the relative change of each from h to the next finer size, and
        whether it exceeds calibration.convergence_tolerance (mesh_dependent). The runs at h are the
        verification's (ver) when given. The coarsest size within the tolerance of its next finer one
        is named (`coarsest_converged`) when the ladder has one."""
        cal = self.tg["calibration"]
        sizes = self.finer_sizes()
        mat = self.material()
        if ver is not None:
            base, sims = [ver["ucs"], ver["bd"]], ver["sims"][:2]
        else:
            recorded = len(self.sims)
            base = self.simulate("convergence", [("ucs", mat, 0.0), ("bd", mat, 0.0)])
            sims = self.sims[recorded:]
        recorded = len(self.sims)
        res = self.simulate("convergence", [(kind, mat, 0.0, hh) for hh in sizes for kind in ("ucs", "bd")])
        sims = sims + self.sims[recorded:]  # each test's record, with its realisations' results
        ladder = [dict(h=self.h, ucs=base[0].peak_stress, bd=base[1].bts)]
        for i, hh in enumerate(sizes):
            ladder.append(dict(h=hh, ucs=res[2 * i].peak_stress, bd=res[2 * i + 1].bts))
        for i, row in enumerate(ladder):  # [Pa] the standard error of each mean over the mesh realisations
            for j, key in enumerate(("ucs", "bd")):
                xs = seed_values(sims[2 * i + j]) if len(sims) == 2 * len(ladder) else []
                row[key + "_se"] = float(np.std(xs, ddof=1) / math.sqrt(len(xs))) if len(xs) > 1 else float("nan")
        tol = cal["convergence_tolerance"]
        for a, b in zip(ladder, ladder[1:]):  # the change from a to the next finer b, (b - a) / b: + = b higher
            a["ucs_change"] = -_rel(a["ucs"], b["ucs"])
            a["bd_change"] = -_rel(a["bd"], b["bd"])
            a["within"] = bool(all(math.isfinite(a[k]) and abs(a[k]) <= tol for k in ("ucs_change", "bd_change")))
            for k in ("ucs", "bd"):  # two standard errors of the change a / b - 1 (first order, independent means)
                a[k + "_change_2se"] = 2.0 * math.hypot(a[k + "_se"], a[k] / b[k] * b[k + "_se"]) / abs(b[k])
            # the verdict holds beyond the realisations' scatter: a change above the tolerance by more than its
            # two standard errors, or every change within it by as much
            u = {k: (abs(a[k + "_change"]), a[k + "_change_2se"]) for k in ("ucs", "bd")}
            a["resolved"] = bool(any(c - e > tol for c, e in u.values()) or all(c + e <= tol for c, e in u.values()))
        first = ladder[0]
        coarsest = next((row["h"] for row in ladder[:-1] if row["within"]), None)
        out = dict(tolerance=tol, ladder=ladder, mesh_dependent=not first["within"], ucs_change=first["ucs_change"],
                   bd_change=first["bd_change"], finer=sizes[0], coarsest_converged=coarsest)
        worst = max(("ucs_change", "bd_change"), key=lambda k: abs(first[k]) if math.isfinite(first[k]) else math.inf)
        out["message"] = (f"mesh-dependent at h = {self.h * 1e3:g} mm: the {'UCS' if worst == 'ucs_change' else 'BD strength'} "
                          f"changes by {first[worst] * 100:+.1f} % from it to h = {sizes[0] * 1e3:g} mm (tolerance "
                          f"{tol * 100:g} %; UCS {first['ucs_change'] * 100:+.1f} %, BD {first['bd_change'] * 100:+.1f} %)"
                          if out["mesh_dependent"] else "")
        n = self.tg["mesh"]["seeds"]
        out["realisations"] = n
        out["scatter_message"] = (
            f"the convergence verdict at h = {self.h * 1e3:g} mm is within the scatter of its {n} mesh realisations: "
            f"UCS {first['ucs_change'] * 100:+.1f} +- {first['ucs_change_2se'] * 100:.1f} %, BD "
            f"{first['bd_change'] * 100:+.1f} +- {first['bd_change_2se'] * 100:.1f} % (two standard errors) against "
            f"the {tol * 100:g} % tolerance; more mesh.seeds narrow them" if n > 1 and not first["resolved"] else "")
        self.log(f"convergence: UCS {first['ucs_change'] * 100:+.2f} %, BD {first['bd_change'] * 100:+.2f} % from "
                 f"h = {self.h * 1e3:g} to {sizes[0] * 1e3:g} mm (tolerance {tol * 100:g} %)")
        return out

    def _calibrate_at_h(self) -> tuple:
        """The steps at the element size self.h, from the current material, and their judgement: (status,
        message, warnings, verification, convergence)."""
        return self._judge(*self._search_and_verify())

    def _search_and_verify(self) -> tuple:
        """Steps 2-5 at self.h: (status "converged" | "not converged" | "conflict", message, verification)."""
        cal = self.tg["calibration"]
        status, message, ver = "not converged", "", None
        try:
            self.elastic_step()
            self.tensile_step()
            self.compressive_step()
            for rnd in range(cal["max_rounds"]):
                ver = self.verify(rnd, final_pictures=cal["verify_pictures"])
                bad = {row["key"] for row in ver["table"] if not row["ok"]}
                self._record("verify", dict(round=rnd, **{row["label"]: row["simulated"] for row in ver["table"]}))
                if not bad:
                    status = "converged"
                    if not ver["pattern_ok"]:
                        message = (f"BD fracture pattern: {ver['central_share']:.0%} of the broken joints within "
                                   f"|x| < 0.15 D (expected >= {self.tg['targets']['bd_central_share']:.0%})")
                    break
                if rnd == cal["max_rounds"] - 1:
                    message = (f"targets out of tolerance after {cal['max_rounds']} rounds: {', '.join(sorted(bad))}"
                               " (they may conflict with each other at this element size)")
                    break
                self.log(f"verification round {rnd}: out of tolerance: {', '.join(sorted(bad))}; looping")
                if bad & {"youngs_modulus", "poisson_ratio"}:
                    # the dynamic E, nu (40-60 % of the peak) differ slightly from the linear ones:
                    # correct the linear targets by the measured ratio and solve again
                    self.elastic_targets[0] *= self.tg["targets"]["youngs_modulus"] / ver["ucs"].youngs_modulus
                    self.elastic_targets[1] *= self.tg["targets"]["poisson_ratio"] / ver["ucs"].poisson_ratio
                    self.elastic_step()
                if "bd_tensile_strength" in bad or bad & {"youngs_modulus", "poisson_ratio"}:
                    self.tensile_step()
                if bad & {"ucs", "biaxial", "youngs_modulus", "poisson_ratio"}:
                    self.compressive_step()
        except CalibrationError as exc:
            status, message = "conflict", str(exc)
        return status, message, ver

    def _judge(self, status: str, message: str, ver: dict | None) -> tuple:
        """Fracture similitude and mesh convergence of a search's verification: (status, message, warnings,
        verification, convergence); a converged search becomes "mesh-dependent" or "not similar"."""
        cal = self.tg["calibration"]
        warnings, conv = [], None
        if ver is not None and status != "conflict":
            # fracture similitude: a BD crack started at a platen (or a pattern target missed) is not the test
            # the laboratory ran; the targets met by it do not make a calibration
            for line in ver["dissimilar"]:
                warnings.append(f"not similar: {line}")
            if cal["convergence"]:
                conv = self.convergence_step(ver)
                if conv["mesh_dependent"]:
                    warnings.append(conv["message"])
                if conv["scatter_message"]:
                    warnings.append(conv["scatter_message"])
            if status == "converged":
                if conv is not None and conv["mesh_dependent"]:
                    status = "mesh-dependent"
                elif ver["dissimilar"]:
                    status = "not similar"
            if warnings:
                message = "; ".join(([message] if message else []) + warnings)
        return status, message, warnings, ver, conv

    def next_element_size(self, conv: dict) -> float | None:
        """[m] where calibration.pick_element_size calibrates next after a mesh-dependent result at self.h:
        the coarsest size of the ladder within the tolerance of its next finer one (measured with this
        material), else the next finer size; only a size with a finer one left to check it against
        (None when the ladder has none)."""
        checkable = [row["h"] for row in conv["ladder"][1:] if "within" in row]
        if not checkable:
            return None
        c = conv["coarsest_converged"]
        return c if c in checkable else checkable[0]

    # -- the procedure
    def run(self) -> dict:
        cal = self.tg["calibration"]
        picks = []  # calibration.pick_element_size: the sizes left, and why
        while True:
            status, message, warnings, ver, conv = self._calibrate_at_h()
            nxt = self.next_element_size(conv) if cal["pick_element_size"] and status == "mesh-dependent" else None
            if nxt is None:
                break
            picks.append(dict(h=self.h, ucs_change=conv["ucs_change"], bd_change=conv["bd_change"],
                              finer=conv["finer"], next=nxt))
            self.log(f"pick_element_size: mesh-dependent at h = {self.h * 1e3:g} mm; calibrating again at "
                     f"h = {nxt * 1e3:g} mm from the material found here")
            self.h = nxt
        if cal["quasi_static_check"] and ver is not None:
            half = self.simulate("verify", [("ucs", self.material(), 0.0)], tag="_halfrate", velocity_factor=0.5)[0]
            qs = _rel(half.peak_stress, ver["ucs"].peak_stress)
            ver["quasi_static_change"] = qs
        wall = time.perf_counter() - self.t0
        result = dict(status=status, message=message, warnings=warnings, material=self.material(), verification=ver,
                      convergence=conv, simulations=len(self.sims), simulations_run=self.runs_done,
                      simulations_cached=self.runs_cached, linear_solves=self.linear_solves,
                      linear_solves_cached=self.linear_cached, wall_seconds=wall,
                      steps=self.step_stats, candidates=self.candidates(),
                      history=self.history, element_size=self.h, element_size_picks=picks,
                      characteristic_length=self.l_ch)
        write_calibrated_toml(os.path.join(self.out, "calibrated.toml"), self)
        write_report(os.path.join(self.out, "report.md"), self, result)
        with open(os.path.join(self.out, "calibration.json"), "w") as f:
            json.dump(_json_safe(dict(result, sims=[{k: v for k, v in s.items()} for s in self.sims])), f, indent=1)
        return result


def _json_safe(x, strict: bool = True):
    from .lab.result import json_safe

    return json_safe(x, strict)


# ------------------------------------------------------------------ outputs
def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    return json.dumps(str(v))


def write_calibrated_toml(path: str, cal: Calibrator):
    """A configuration for `warpfdem run` (the UCS test) with the calibrated material."""
    data = cal.config_data("ucs", cal.material(), pictures=True)
    data["output"] = dict(snapshots=20)
    # the mesh the parameters hold for: `warpfdem run` warns when the material runs at another element size
    data["material"]["calibrated_element_size"] = cal.h
    lines = ["# Calibrated by `warpfdem calibrate` (see report.md). Switch test.kind to \"bd\" or \"biaxial\"",
             "# (with test.confining_pressure) for the other laboratory tests.",
             f"# Calibrated at mesh.element_size = {cal.h:g} m (gmsh, mesh.seed = {cal.seed}; "
             "material.calibrated_element_size): the",
             "# strengths are mesh-dependent, so another element size needs its own calibration (see report.md)."]
    n = cal.tg["mesh"]["seeds"]
    if n > 1:
        lines.append(f"# The targets were met by the mean of {n} mesh realisations (mesh.seed = {cal.seed} to "
                     f"{cal.seed + n - 1}); one realisation's strengths scatter about it (report.md).")
    write_config_toml(path, data, lines)


def write_config_toml(path: str, data: dict, comments: list[str] = ()):
    """A lab config (config_data's tables) as a TOML file for `warpfdem run` / a sweep base, after the
    comment lines given; checked to load."""
    lines = list(comments)
    for section in ("test", "mesh", "material", "solver", "output"):
        lines.append(f"\n[{section}]")
        for k, v in data[section].items():
            lines.append(f"{k} = {_toml_value(v)}")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    from .lab import load_config

    load_config(path)  # what we wrote must load


def convergence_lines(conv: dict, h: float) -> list[str]:
    """report.md's mesh-convergence section of a convergence_step result at element size h [m]."""
    n = conv.get("realisations", 1)
    pm = lambda row, k: f" +- {row[k + '_change_2se'] * 100:.1f}" if n > 1 else ""  # noqa: E731
    L = ["## Mesh convergence", "",
         f"UCS and BD strengths of the final material at the calibration's element size and finer; the change "
         f"is to the next finer size, relative to it; tolerance {conv['tolerance'] * 100:g} %.", "",
         "| h [mm] | UCS [MPa] | BD [MPa] | UCS change | BD change | within tolerance |", "|---|---|---|---|---|---|"]
    for row in conv["ladder"]:
        ch = (f"{row['ucs_change'] * 100:+.2f}{pm(row, 'ucs')} % | {row['bd_change'] * 100:+.2f}{pm(row, 'bd')} % | "
              f"{'yes' if row['within'] else 'NO'}") if "within" in row else " | | "
        L.append(f"| {row['h'] * 1e3:g} | {row['ucs'] / 1e6:.3f} | {row['bd'] / 1e6:.3f} | {ch} |")
    L.append("")
    L.append(conv["message"] + "." if conv["mesh_dependent"] else
             f"Converged at h = {h * 1e3:g} mm within {conv['tolerance'] * 100:g} %.")
    if n > 1:
        L.append(f" Strengths are means over {n} mesh realisations; +- is two standard errors of the change.")
        if conv.get("scatter_message"):
            L.append(" But " + conv["scatter_message"] + ".")
    else:
        L.append(" One mesh realisation a size: a change includes that realisation's scatter, which this check "
                 "does not measure (`mesh.seeds` >= 2 does: a mean and its standard error per size).")
    if conv["coarsest_converged"] is not None and len(conv["ladder"]) > 2:
        L.append(f" The coarsest size within the tolerance of the next finer one: {conv['coarsest_converged'] * 1e3:g} mm.")
    L.append("")
    return L


def write_report(path: str, cal: Calibrator, res: dict):
    L = ["# Calibration report", ""]
    L.append(f"Status: **{res['status']}**" + (f" - {res['message']}" if res["message"] else ""))
    L.append("")
    L.append(f"Simulations: {res['simulations']} dynamic runs ({res['simulations_run']} ran, "
             f"{res['simulations_cached']} from the cache) + {res['linear_solves']} linear static solves "
             f"({res['linear_solves_cached']} from the cache); "
             f"total wall time {res['wall_seconds']:.0f} s; element size {cal.h * 1e3:g} mm; "
             f"device {cal.solver['device']}, {cal.solver['precision']}, plane {cal.solver['plane']}; "
             f"{res['candidates']} candidate(s) per search round.")
    L.append("")
    for w in res["warnings"]:
        L.append(f"- **Warning:** {w}")
    if res["warnings"]:
        L.append("")
    L += ["## Steps", "", "| step | rounds | runs | cached | wall [s] |", "|---|---|---|---|---|"]
    for step, st in res["steps"].items():
        what = f"{st['rounds']} linear solves" if step == "elastic" else str(st["rounds"])
        L.append(f"| {step} | {what} | {st['runs']} | {st['cached']} | {st['wall']:.1f} |")
    L += ["", "A round is one batch of simulations (the K candidates of a search step and their tests, or a "
          "step's fixed runs); cached runs were read back from `cache/` (a rerun of a killed calibration).", ""]
    picks = res.get("element_size_picks") or []
    if picks:
        L += ["## Element size picked (calibration.pick_element_size)", "",
              "| calibrated at h [mm] | UCS change | BD change | at the next finer h [mm] | calibrated again at h [mm] |",
              "|---|---|---|---|---|"]
        for p in picks:
            L.append(f"| {p['h'] * 1e3:g} | {p['ucs_change'] * 100:+.2f} % | {p['bd_change'] * 100:+.2f} % | "
                     f"{p['finer'] * 1e3:g} | {p['next'] * 1e3:g} |")
        L += ["", f"Each size was mesh-dependent beyond the tolerance with the material calibrated there; the "
              f"calibration below is the one at h = {cal.h * 1e3:g} mm, started from the material of the previous "
              "size.", ""]
    if res.get("convergence"):
        L += convergence_lines(res["convergence"], cal.h)
    ver = res["verification"]
    if ver:
        L += ["## Targets (final verification runs)", "",
              "| target | laboratory | simulated | error | tolerance | ok |", "|---|---|---|---|---|---|"]
        for row in ver["table"]:
            u = row["unit"]
            fmt = "{:.4f}" if u == 1.0 else "{:.3f}"
            L.append(f"| {row['label']} | {fmt.format(row['target'] / u)} | {fmt.format(row['simulated'] / u)} | "
                     f"{row['error'] * 100:+.2f} % | {row['tolerance'] * 100:g} % | {'yes' if row['ok'] else 'NO'} |")
        L.append(f"| BD central share of broken joints (abs(x) < 0.15 D) | >= {cal.tg['targets']['bd_central_share']:.2f} | "
                 f"{ver['central_share']:.2f} | | | {'yes' if ver['pattern_ok'] else 'NO'} |")
        o = ver["bd_origin"]
        L.append(f"| BD crack origin (first Mode I break) from the centre [D] | <= {o['max_distance']:.2f} | "
                 + (f"{o['distance']:.2f}" if o.get("found") else "none") + f" | | | {'yes' if o.get('valid') else 'NO'} |")
        for row in ver["patterns"]:
            L.append(f"| pattern: {row['label']} | {row['target']:.2f} | {row['simulated']:.2f} | "
                     f"{row['simulated'] - row['target']:+.2f} | +-{row['tolerance']:.2f} | {'yes' if row['ok'] else 'NO'} |")
        if cal.tg["mesh"]["seeds"] > 1:
            L += ["", seed_scatter_line(cal, ver["sims"])]
        L += ["", "Fracture similitude: " + ("; ".join(ver["dissimilar"]) + " (not similar)." if ver["dissimilar"] else
              "the BD crack starts in the central region" + (" and the pattern targets are met." if ver["patterns"]
                                                             else ".")), ""]
        if "quasi_static_change" in ver:
            L.append(f"\nQuasi-static check: halving the platen velocity changes the UCS by "
                     f"{ver['quasi_static_change'] * 100:+.2f} %.")
        L += ["", "## Fracture patterns", ""]
        for name, r in [("UCS", ver["ucs"]), ("BD", ver["bd"])] + [
                (f"biaxial {b['confining_pressure'] / 1e6:g} MPa", r)
                for b, r in zip(cal.tg["targets"]["biaxial"], ver["biaxial"])]:
            p = r.patterns
            if "broken" not in p:
                continue
            bins = p["orientation_bins_deg"]
            hist = ", ".join(f"{bins[i]:g}-{bins[i + 1]:g} deg: {c}" for i, c in enumerate(p["orientation_counts"]))
            extra = f", central share {p['central_share']:.2f}" if "central_share" in p else ""
            L.append(f"- {name}: {p['broken']} broken joints; mode I {p['mode1_share']:.2f}, mode II "
                     f"{p['mode2_share']:.2f}, mixed {p['mixed_share']:.2f}{extra}; orientation from the loading "
                     f"axis: {hist}")
        L += ["", "## Final runs", ""]
        for s in ver["sims"]:
            d = s["dir"]
            L.append(f"- {s['kind']}" + (f" {s['confinement'] / 1e6:g} MPa" if s["kind"] == "biaxial" else "")
                     + f" (`{d}`, {s['wall']:.0f} s): ![stress-strain]({d}/stress_strain.png) "
                       f"![fracture]({d}/fracture.png)")
    L += ["", "## Calibrated material", "", "| parameter | value |", "|---|---|"]
    for k, v in res["material"].items():
        L.append(f"| {k} | {v:.6g} |" if isinstance(v, float) else f"| {k} | {v} |")
    L += ["", f"Rules: p_f = p_n = {cal.tg['calibration']['penalty_factor']:g} E, p_t = p_n; G_I = f_t^2 l_ch / E with "
          f"l_ch = {cal.l_ch * 1e3:.2f} mm held fixed; G_II = {cal.tg['calibration']['mode2_ratio']:g} G_I; "
          "phi_f = phi_i unless given. The elastic step uses linear static solves of the jointed UCS mesh.", ""]
    L += ["## Parameter history", ""]
    for step, rows in res["history"].items():
        L += [f"### {step} ({len(rows)} evaluations)", ""]
        keys = list(dict.fromkeys(k for r in rows for k in r))
        L.append("| # | " + " | ".join(keys) + " |")
        L.append("|---" * (len(keys) + 1) + "|")
        for i, r in enumerate(rows):
            L.append(f"| {i} | " + " | ".join(_fmt(r.get(k)) for k in keys) + " |")
        L.append("")
    L += ["## Simulations", "", "| # | step | test | h [mm] | wall [s] | cached | peak [MPa] | dir |",
          "|---|---|---|---|---|---|---|---|"]
    for i, s in enumerate(cal.sims):
        L.append(f"| {i} | {s['step']} | {s['kind']}" + (f" {s['confinement'] / 1e6:g} MPa" if s['kind'] == 'biaxial' else "")
                 + f" | {s['element_size'] * 1e3:g} | {s['wall']:.1f} | {'yes' if s['cached'] else ''} | "
                   f"{s['result'].peak_stress / 1e6:.3f} | `{s['dir']}` |")
    with open(path, "w") as f:
        f.write("\n".join(L) + "\n")


def seed_values(sim: dict) -> list:
    """A simulation's strength (UCS, biaxial: the peak stress; BD: the BD strength) [Pa] on each of its mesh
    realisations (one value without mesh.seeds)."""
    field_ = "bts" if sim["kind"] == "bd" else "peak_stress"
    return [getattr(x["result"], field_) for x in sim.get("seeds", [])] or [getattr(sim["result"], field_)]


def seed_scatter_line(cal: Calibrator, sims: list) -> str:
    """report.md: what a mean over mesh.seeds realisations is and how much the realisations scatter (the
    standard deviation, n - 1, of each target's simulated value)."""
    n = cal.tg["mesh"]["seeds"]
    parts = []
    for sim in sims:
        label = {"ucs": "UCS", "bd": "BD", "biaxial": f"biaxial {sim['confinement'] / 1e6:g} MPa"}[sim["kind"]]
        xs = seed_values(sim)
        if len(xs) > 1 and all(isinstance(x, float) for x in xs):
            sd = float(np.std(xs, ddof=1))
            parts.append(f"{label} {sd / 1e6:.3f} MPa ({sd / abs(np.mean(xs)) * 100:.1f} %)")
        if sim["kind"] == "ucs" and sim.get("seeds"):
            es = [x["result"].youngs_modulus for x in sim["seeds"]]
            parts.append(f"E {float(np.std(es, ddof=1)) / 1e9:.3f} GPa")
    return (f"Simulated values: the mean of {n} mesh realisations (mesh.seed = {cal.seed} to {cal.seed + n - 1}, "
            "`mesh.seeds`); the realisations' standard deviation: " + ", ".join(parts) + ". Every realisation's BD "
            "crack must start in the central region.")


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, list):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, float):
        return f"{v:.5g}"
    return str(v)


# ------------------------------------------------------------------ dry run: the plan and its time
#: what a run costs besides its steps, per device kind [s]: a history row's callback and a contact
#: re-detection, each (offset, per triangle of the model); measured (--measure) re-detections replace these
RUN_OVERHEADS = {
    "cuda": dict(row=(1e-3, 1e-8), detect=(1.5e-3, 1.5e-8),
                 source="NVIDIA H200, 2026-12-25 (68e8f27, the active set on the device, pinned row reads): a "
                        "re-detection 1.5 ms at 12 088 triangles, 1.7 ms at 8 x 12 088, a row's read 0.25 / 0.91 ms "
                        "(studies/bench_contact redetect); fitted to the 1 mm mortar's rounds (studies/calibration_lab: "
                        "8 BD candidates 21-25 s, estimated 23; 8 UCS 27-46 s, estimated 26)"),
    "cpu": dict(row=(1e-3, 1.1e-7), detect=(5e-4, 1e-7),
                source="2-core AMD EPYC, 2026-12-25: a lab-scale row 5-6 ms, a re-detection after breakage 5.4 ms "
                       "at 47 850 triangles"),
}
#: throughput of a whole lab run (steps, checks, rows) per device kind [triangle-steps/s], and the least
#: time of one step [s] (small scenes are latency / loop bound), from the committed measurements:
DEVICE_RATES = {
    "cuda": dict(rate=1.31e9, floor=3.3e-5,
                 source="studies/lab_ucs/README.md, NVIDIA H100: the lab-scale step 35.6-36.5 us at 47 850 "
                        "triangles (4196ba3, e9720b7); the dry runs' sampled steps 32-35 us at 4 680-26 636",
                 overheads=RUN_OVERHEADS["cuda"]),
    "cpu": dict(rate=1.07e7, offset=1.96e-4, floor=0.0,
                source="studies/calibration_lab/README.md, 2-core AMD EPYC, 2026-12-25: 34 whole runs (wall / steps) "
                       "of the 2.5 mm mortar calibration and the 1 mm convergence pre-check, 899-26 996 triangles, "
                       "two at a time on the two cores, fitted as 196 us + triangles / 1.07e7 (within 42 %)",
                overheads=RUN_OVERHEADS["cpu"]),
}
#: the share of a run's chunks in which breakage re-detects the model (post-peak nearly every chunk), by test;
#: K runs side by side re-detect when any of them does: 1 - prod(1 - share). NVIDIA H100, 2026-12-25: the
#: lab-scale UCS 724 of 13 269 chunks; 8 BD candidates of the 1 mm mortar 1 250 of 6 720 (= 1 - (1 - 0.026)^8)
DETECT_SHARE = {"ucs": 0.055, "biaxial": 0.055, "bd": 0.026}
#: history rows of a run per output.history_points (the lab-scale UCS 667-891 at 400, the UCS example 591)
ROWS_PER_POINT = 1.7
#: chunks a history row adds to a run's steps / graph_steps: a row's interval is rarely whole graphs, and the
#: remainder runs as power-of-two chunks, each a round trip that may re-detect. NVIDIA H100, 2026-12-25: the
#: lab-scale two_speed UCS 8 529 chunks = 6 985 + 1.7 x 877 rows; 8 UCS candidates side by side 8 363 chunks
#: = 3 771 + 2.7 x 2 093 callbacks (the batch's one callback serves every specimen, at the least interval)
CHUNKS_PER_ROW = 2.0
#: gmsh's triangles of a specimen: about TRI_PER_AREA A / h^2 + TRI_PER_PERIMETER P / h (measured: the
#: 20 x 40 mm rectangle and the 20 mm disc at h = 1-4 mm: 134-1914 and 58-771 triangles, within 10 %)
TRI_PER_AREA, TRI_PER_PERIMETER = 2.3, 0.6
#: the automatic time step: about DT_PER_H h / c_p at penalty_factor 10 (measured 0.039 UCS, 0.037 BD), and
#: proportional to 1 / sqrt(penalty_factor) (the joint springs dominate the stiffest node)
DT_PER_H = 0.038
#: a run's simulated time against the estimate to the peak (lab.config.estimated_peak_strain): the tiny
#: scenes ran to their post-peak stop in 0.85 (UCS) and 1.8 (BD) times it
STEPS_FACTOR = {"ucs": 0.85, "biaxial": 0.85, "bd": 1.8}


def estimate_run(data: dict) -> dict:
    """(triangles, steps) of one lab test from its config table, without meshing or running it."""
    from .lab import validate_config
    from .lab.config import estimated_peak_strain, loaded_height, platen_velocity

    cfg = validate_config(copy.deepcopy(data))
    t, h, mat = cfg.test, cfg.mesh.element_size, cfg.material
    if t.kind == "bd":
        area, perimeter = math.pi * t.diameter ** 2 / 4.0, math.pi * t.diameter
    else:
        area, perimeter = t.width * t.height, 2.0 * (t.width + t.height)
    tri = TRI_PER_AREA * area / h ** 2 + TRI_PER_PERIMETER * perimeter / h
    c_p = math.sqrt(mat.p_wave_modulus(cfg.solver.plane) / mat.density)
    H = loaded_height(cfg)
    transit = H / c_p
    pf = mat.fracture_penalty / mat.youngs_modulus if mat.fracture_penalty else 10.0
    dt = cfg.solver.time_step or DT_PER_H * h / c_p * math.sqrt(10.0 / max(pf, 1e-9))
    t_end = (t.ramp_time or 5.0 * transit) + min(estimated_peak_strain(cfg), t.max_axial_strain) * H / (
        2.0 * platen_velocity(cfg))
    if t.kind == "biaxial":
        t_end += 2.0 * (t.confining_time or 10.0 * transit)
    return dict(triangles=int(round(tri)), steps=int(round(STEPS_FACTOR[t.kind] * t_end / dt)), kind=t.kind,
                rows=ROWS_PER_POINT * cfg.output.history_points, graph_steps=cfg.solver.graph_steps,
                breakage_chunks=cfg.solver.contact_breakage_chunks)


def step_seconds(triangles: float, r: dict) -> float:
    """[s] of one step of a model of `triangles` at a rate entry (DEVICE_RATES, or measure_rate's):
    offset + triangles / rate, at least floor."""
    return max(r.get("offset", 0.0) + triangles / r["rate"], r["floor"])


def run_seconds(triangles: float, steps: float, r: dict) -> float:
    """[s] of one model of `triangles` run `steps` steps at rate entry r: its setup (meshing, assembly:
    measure_rate's setup = (offset [s], per triangle [s]); none in DEVICE_RATES) and its steps."""
    a, b = r.get("setup", (0.0, 0.0))
    return a + b * triangles + steps * step_seconds(triangles, r)


def overhead_seconds(runs: list[dict], r: dict) -> float:
    """[s] a model of `runs` side by side (one run: a list of one) spends besides its steps, at rate
    entry r's "overheads" (none: 0): every run's history rows (each a callback of the model) and the
    contact re-detections after breakage, in the chunks (graph_steps steps each, plus CHUNKS_PER_ROW a
    row) where any of its runs breaks (DETECT_SHARE; contact_breakage_chunks N takes N chunks' breaks
    in one)."""
    o = r.get("overheads")
    if not o or not runs:
        return 0.0
    tri = sum(x["triangles"] for x in runs)
    rows = sum(x.get("rows", 0.0) for x in runs)
    chunks = max(x["steps"] for x in runs) / runs[0].get("graph_steps", 50) + CHUNKS_PER_ROW * rows
    quiet = math.prod(1.0 - DETECT_SHARE.get(x.get("kind"), 0.0) / x.get("breakage_chunks", 1) for x in runs)
    return rows * (o["row"][0] + o["row"][1] * tri) + chunks * (1.0 - quiet) * (o["detect"][0] + o["detect"][1] * tri)


def batch_groups(items: list, size: int, key=None) -> list[list]:
    """items in batches of at most `size` (calibration.batch_size; 0: one batch), consecutive in the order
    of key(item) where given. A batch runs as long as its longest run (a stopped specimen waits, fixed, for
    the rest), so ordering by the expected length (run_length) puts runs of like length together: sorted
    by the true lengths, then cut, is the grouping of fixed size with the least summed longest run.
    run_length is a proxy; measured on phi_i rounds (studies/calibration_lab/README.md, batch order):
    1 mm on the H200, where a batch step costs the same however many specimens still run and the
    10 MPa biaxials run 3-10x the UCS, 0.65x and 0.83x the batch-steps of the search's own order (the
    true lengths: 0.65x, 0.71x); 2.5 mm on the CPU, where the runs differ less, 1.03x (0.90x)."""
    size = size or max(1, len(items))
    order = sorted(items, key=key) if key is not None else list(items)
    return [order[i:i + size] for i in range(0, len(order), size)]


def run_length(data: dict) -> tuple[int, float, float]:
    """A lab run's expected length, to order runs into batches (batch_groups): by test (BD, UCS, biaxial
    by its confinement sigma_3 [Pa]), then by the peak its material is expected to load to [Pa]: f_t for
    the BD, the Mohr-Coulomb 2 c sqrt(N) + sigma_3 N, N = (1 + sin phi_i) / (1 - sin phi_i), for UCS and
    biaxial. Not estimate_run's steps: its 4 c + sigma_3 ignores phi_i, and a friction search's
    candidates trade c for phi_i at a fixed UCS, so it would order their biaxial runs backwards (a
    steeper candidate loads higher, and longer, at each sigma_3)."""
    mat, test = data["material"], data["test"]
    if test["kind"] == "bd":
        return (0, 0.0, mat.get("tensile_strength", Material.tensile_strength))
    s = math.sin(math.radians(mat.get("internal_friction_deg", Material.internal_friction_deg)))
    n = (1.0 + s) / (1.0 - s)
    p = test.get("confining_pressure", 0.0) if test["kind"] == "biaxial" else 0.0
    return (1 if test["kind"] == "ucs" else 2, p, 2.0 * mat.get("cohesion", Material.cohesion) * math.sqrt(n) + p * n)


def round_seconds(runs: list[dict], r: dict, batched: bool, workers: int = 1, batch_size: int = 0) -> float:
    """[s] of one round of runs [{triangles, steps, ...}] at rate entry r: side by side in models of at
    most batch_size runs, one after the other (each the longest run's steps at the summed triangles),
    or each run by itself, spread over `workers` processes (calibration.workers; the longest first, each
    to the process free first); each model's rows and re-detections on top (overhead_seconds)."""
    if batched and len(runs) > 1:
        return sum(run_seconds(sum(x["triangles"] for x in g), max(x["steps"] for x in g), r)
                   + overhead_seconds(g, r) for g in batch_groups(runs, batch_size, key=lambda x: x["steps"]))
    loads = [0.0] * max(1, min(workers, len(runs)))
    for t in sorted((run_seconds(x["triangles"], x["steps"], r) + overhead_seconds([x], r) for x in runs),
                    reverse=True):
        loads[loads.index(min(loads))] += t
    return max(loads)


def _line_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(offset, slope) of y = offset + slope x, least squares with both >= 0 (through 0 where the
    offset would come out negative; a flat line where the slope would)."""
    if len(set(x.tolist())) > 1:
        slope, offset = np.polyfit(x, y, 1)
        if offset >= 0.0 and slope > 0.0:
            return float(offset), float(slope)
        if slope <= 0.0:
            return float(np.mean(y)), 0.0
    return 0.0, float(np.dot(x, y) / np.dot(x, x))


def _planned_device(c: Calibrator) -> tuple[str, bool]:
    """(device, is CUDA) a calibration plans for: a CUDA name is taken as given (a dry run may plan for a
    GPU this host does not have), anything else resolved here."""
    from .device import resolve_device

    name = str(c.solver["device"])
    if name.startswith("cuda"):
        return name, True
    dev = resolve_device(name)
    return str(dev), bool(dev.is_cuda)


def measure_rate(tg: dict, device: str | None = None, steps: int = 200) -> dict:
    """A rate entry for the dry run measured on this host's device instead of DEVICE_RATES' (measured on
    other machines): the step time of every mesh the plan runs (UCS and BD, at the element size and the
    convergence ladder's), `steps` steps each after a warm-up of two graph launches, fitted as
    offset + triangles / rate, and the time to set each up (mesh, model, solver) fitted the same way
    (_line_fit).

    The sample is the intact specimen at the start of its loading with no output: the history rows, the
    checks and the contact work after fracture of a whole run are not in it, so it reads low by what they
    cost (README.md, calibrate: 10 % of a 12 000-triangle UCS run on the CPU, a third of a 134-triangle one)."""
    import warp as wp

    from .lab import validate_config
    from .lab.run import LabRun

    if steps < 10:
        raise ConfigError(f"--measure = {steps}: sample at least 10 steps a mesh")
    c = Calibrator(tg, "", device=device, dry_run=True)
    name, _ = _planned_device(c)
    sizes = [c.h] + (c.finer_sizes() if tg["calibration"]["convergence"] else [])
    LabRun(validate_config(c.config_data("bd", c.material(), 0.0, h=sizes[0])), device=name, out_dirs=[])  # loads
    # the kernels, which the first timed setup would otherwise count
    samples = []
    for h in sizes:
        for kind in ("ucs", "bd"):
            d = c.config_data(kind, c.material(), 0.0, h=h)
            d["solver"]["device"] = name
            t0 = time.perf_counter()
            lr = LabRun(validate_config(d), device=name, out_dirs=[])
            setup = time.perf_counter() - t0
            solver, state = lr.solver, lr.state
            solver.step(state, 2 * solver.graph_steps)  # compiles, captures the graphs
            wp.synchronize_device(lr.model.device)
            t0 = time.perf_counter()
            solver.step(state, steps)
            wp.synchronize_device(lr.model.device)
            step_s = (time.perf_counter() - t0) / steps
            redetect = []  # what a breakage that grows the active set costs between chunks
            for _ in range(3):
                t0 = time.perf_counter()
                solver.contact.rebuild(state)
                wp.synchronize_device(lr.model.device)
                redetect.append(time.perf_counter() - t0)
            # the specimen's triangles (what estimate_run counts; the platens' ride along in the time)
            samples.append(dict(kind=kind, element_size=h, triangles=len(lr.specimens[0].mesh.triangles),
                                step_seconds=step_s, setup_seconds=setup, redetect_seconds=float(np.median(redetect))))
    tri = np.array([x["triangles"] for x in samples], float)
    offset, slope = _line_fit(tri, np.array([x["step_seconds"] for x in samples]))
    setup = _line_fit(tri, np.array([x["setup_seconds"] for x in samples]))
    detect = _line_fit(tri, np.array([x["redetect_seconds"] for x in samples]))
    kind = "cuda" if name.startswith("cuda") else "cpu"
    return dict(rate=1.0 / slope if slope > 0.0 else math.inf, floor=0.0, offset=offset, setup=setup,
                measured=True, samples=samples, overheads=dict(RUN_OVERHEADS[kind], detect=detect),
                source=f"measured here on {name}: {steps} steps and 3 re-detections of each of {len(samples)} meshes, "
                       f"intact, no output; the history rows' cost from {RUN_OVERHEADS[kind]['source']}")


def plan(tg: dict, device: str | None = None, rate: dict | None = None) -> dict:
    """The simulations a calibration plans, without running any: a list of rounds (step, its tests, the
    largest number of rounds the step may take, whether that number is fixed), each with its estimated
    time on the device (at rate: measure_rate's entry, default DEVICE_RATES of the device kind), and the
    totals of one pass and of the most the procedure may run."""
    c = Calibrator(tg, "", device=device, dry_run=True)
    dev, c.is_cuda = _planned_device(c)
    dev_name = "cuda" if c.is_cuda else "cpu"
    rate = rate or DEVICE_RATES[dev_name]
    batched, K = c.batched(), c.candidates()
    cal, t = tg["calibration"], tg["targets"]
    mat = c.material()

    def run(kind, conf=0.0, h=None):
        e = estimate_run(c.config_data(kind, mat, conf, h=h))
        return dict(e, kind=kind, confinement=conf, element_size=h or c.h)

    search_rounds = cal["max_evaluations"] if K == 1 else cal["search_rounds"]
    phi_rounds = max(3, cal["max_evaluations"] // 2) if K == 1 else cal["search_rounds"]
    rows = []

    def add(step, what, runs, rounds, fixed, loop=True, batch=True):
        runs = [x for x in runs for _ in range(tg["mesh"]["seeds"])]  # each test on every realisation
        rows.append(dict(step=step, what=what, runs=runs, rounds=rounds, fixed=fixed, loop=loop,
                         seconds_per_round=round_seconds(runs, rate, batched and batch, cal["workers"],
                                                          cal["batch_size"])))

    bi = [b["confining_pressure"] for b in t["biaxial"]]
    add("tensile", f"search f_t: {K} BD candidate(s) a round", [run("bd")] * K, search_rounds, False)
    ucs_rounds = search_rounds * (1 + (cal["max_rounds"] if bi else 0))
    add("compressive", f"search c: {K} UCS candidate(s) a round", [run("ucs")] * K, ucs_rounds, False)
    if bi:
        add("compressive", f"search phi_i: {K} candidate(s) x (UCS + {len(bi)} biaxial) a round",
            ([run("ucs")] + [run("biaxial", p) for p in bi]) * K, phi_rounds * cal["max_rounds"], False)
    add("verify", "every target once" + (", one by one (pictures)" if cal["verify_pictures"] else ""),
        [run("ucs"), run("bd")] + [run("biaxial", p) for p in bi], 1, True, batch=not cal["verify_pictures"])
    if cal["convergence"]:
        sizes = c.finer_sizes()
        add("convergence", "UCS and BD at " + ", ".join(f"h = {x * 1e3:.3g} mm" for x in sizes),
            [run(k, h=x) for x in sizes for k in ("ucs", "bd")], 1, True, loop=False)
    if cal["quasi_static_check"]:
        add("verify", "UCS at half the platen velocity", [run("ucs")], 1, True, loop=False)
    one = sum(len(r["runs"]) * r["rounds"] for r in rows)
    one_s = sum(r["seconds_per_round"] * r["rounds"] for r in rows)
    loops = cal["max_rounds"]
    most = sum(len(r["runs"]) * r["rounds"] * (loops if r["loop"] else 1) for r in rows)
    most_s = sum(r["seconds_per_round"] * r["rounds"] * (loops if r["loop"] else 1) for r in rows)
    n_lin = 2 * cal["max_rounds"] * (2 * cal["max_evaluations"] + 1)
    picks = []  # pick_element_size: one more pass at each size it may move to (each with a finer one)
    if cal["pick_element_size"]:
        for x in c.finer_sizes()[:-1]:
            sub = copy.deepcopy(tg)
            sub["mesh"]["element_size"] = x
            sub["calibration"].update(pick_element_size=False,
                                      convergence_sizes=[y for y in cal["convergence_sizes"] if y < x])
            q = plan(sub, device, rate)
            picks.append(dict(element_size=x, simulations=q["simulations_one_pass"], seconds=q["seconds_one_pass"]))
    return dict(device=str(dev), device_kind=dev_name, batched=batched, workers=cal["workers"], candidates=K,
                batch_size=cal["batch_size"], element_size=c.h, rounds=rows,
                simulations_one_pass=one, seconds_one_pass=one_s, simulations_max=most, seconds_max=most_s,
                verification_loops=loops, linear_solves_max=n_lin, rate=rate, picks=picks)


def format_plan(p: dict) -> str:
    """The dry run's listing (warpfdem calibrate --dry-run)."""
    how = (("batched" + (f", at most {p['batch_size']} runs a batch" if p.get("batch_size") else "")) if p["batched"]
           else (f"runs in {p['workers']} processes" if p["workers"] > 1 else "one run at a time"))
    L = [f"dry run: nothing runs. Device {p['device']} ({how}), "
         f"{p['candidates']} candidate(s) per search round, element size {p['element_size'] * 1e3:g} mm.",
         f"{'step':<12s} {'rounds':<12s} {'runs/round':>10s}  {'est. s/round':>12s}  tests",
         f"{'elastic':<12s} {'<= ' + str(p['linear_solves_max']):<12s} {'-':>10s}  {'-':>12s}  "
         "linear static solves of the UCS mesh (not estimated: seconds on the CPU)"]
    for r in p["rounds"]:
        tests = {}
        for x in r["runs"]:
            name = x["kind"] + (f" {x['confinement'] / 1e6:g} MPa" if x["kind"] == "biaxial" else "") + (
                f" h={x['element_size'] * 1e3:.3g} mm" if x["element_size"] != p["element_size"] else "")
            tests[name] = x
        desc = ", ".join(f"{k} (~{x['triangles']} triangles, ~{x['steps']} steps)" for k, x in tests.items())
        rounds = f"{r['rounds']} (fixed)" if r["fixed"] else f"<= {r['rounds']}"
        L.append(f"{r['step']:<12s} {rounds:<12s} {len(r['runs']):>10d}  {r['seconds_per_round']:>12.1f}  "
                 f"{r['what']}: {desc}")
    L.append(f"one pass: at most {p['simulations_one_pass']} simulations, estimated {p['seconds_one_pass']:.0f} s; with "
             f"{p['verification_loops']} verification rounds (calibration.max_rounds) at most {p['simulations_max']} "
             f"simulations, estimated {p['seconds_max']:.0f} s.")
    if p["picks"]:
        L.append("calibration.pick_element_size: where mesh-dependent, one more pass at "
                 + ", ".join(f"h = {x['element_size'] * 1e3:.3g} mm ({x['simulations']} simulations, estimated "
                             f"{x['seconds']:.0f} s)" for x in p["picks"])
                 + f"; all of them: {sum(x['seconds'] for x in p['picks']):.0f} s more.")
    r = p["rate"]
    if r.get("measured"):
        L.append("sampled step times: " + ", ".join(
            f"{x['kind']} h={x['element_size'] * 1e3:.3g} mm ({x['triangles']} triangles) {x['step_seconds'] * 1e3:.3g} ms "
            f"(setup {x['setup_seconds']:.2g} s, a re-detection {x['redetect_seconds'] * 1e3:.3g} ms)"
            for x in r["samples"]))
        L.append(f"These times are an estimate from that sample: each model {r['setup'][0]:.2g} s + "
                 f"{r['setup'][1] * 1e6:.3g} us a triangle to set up, then steps x ({r['offset'] * 1e6:.0f} us + "
                 f"triangles / {r['rate']:.3g} triangle-steps/s) ({r['source']}); cached simulations (DIR/cache) "
                 "take none.")
    o = r.get("overheads")
    if o:
        L.append(f"On top of the steps: {ROWS_PER_POINT:g} x calibration.history_points history rows a run at "
                 f"{o['row'][0] * 1e3:.2g} ms + {o['row'][1] * 1e9:.3g} ns a triangle each, and re-detections after "
                 f"breakage at {o['detect'][0] * 1e3:.2g} ms + {o['detect'][1] * 1e9:.3g} ns a triangle each, in "
                 + ", ".join(f"{100 * v:g} %" + f" ({k})" for k, v in DETECT_SHARE.items())
                 + " of a run's chunks, in any run's chunks for runs side by side (one model re-detects for all; "
                 f"solver.contact_breakage_chunks N takes N chunks' breaks in one); rows: {o['source']}.")
    if not r.get("measured"):
        L.append(f"These times are an estimate, not a measurement: triangles x steps / {r['rate']:.3g} "
                 f"triangle-steps/s, at least {r['floor'] * 1e6:.0f} us a step, on {p['device_kind']} "
                 f"({r['source']}); cached simulations (DIR/cache) take none (--measure samples this host's "
                 "device instead).")
    return "\n".join(L)


class Progress:
    """The calibration's live display: a rich progress bar (simulations done against the planned most,
    the step, the elapsed time) on a terminal, with the log lines above it; plain lines otherwise."""

    def __init__(self, total: int, stream=None, live: bool | None = None):
        self.stream = stream or sys.stderr
        self.live = bool(getattr(self.stream, "isatty", lambda: False)()) if live is None else live
        self.total, self.done = max(1, int(total)), 0
        if self.live:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn, \
                TimeElapsedColumn

            self._bar = RichProgress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                     TimeElapsedColumn(), console=Console(file=self.stream))
            self._task = self._bar.add_task("calibrating", total=self.total)
            self._bar.start()

    def log(self, msg: str):
        if self.live:
            self._bar.console.print(msg, markup=False, highlight=False)
        else:
            print(msg, file=self.stream, flush=True)

    def advance(self, step: str, cached: bool):
        self.done += 1
        if self.live:
            self._bar.update(self._task, advance=1, total=max(self.total, self.done),
                             description=f"{step}{' (cached)' if cached else ''}")

    def close(self):
        if self.live:
            self._bar.stop()


MEASURE_WITHOUT_DRY_RUN = "--measure samples the step time for a dry run: give it with --dry-run"


def calibrate(targets_path: str, out_dir: str, device: str | None = None, log=None, data: dict | None = None,
              dry_run: bool = False, progress: Progress | None = None, measure: int | None = None) -> dict:
    """`warpfdem calibrate`: read the targets, run the procedure, write calibrated.toml and report.md.

    A rerun into the same out_dir reads every simulation it finished back from out_dir/cache
    (calibration.cache), so a killed calibration resumes where it stopped. dry_run: the plan
    (`plan`), nothing runs and nothing is written; measure = N: its times from N steps of each mesh on the
    device (`measure_rate`) instead of the committed rates."""
    tg = load_targets(targets_path, data)
    if dry_run:
        return plan(tg, device, measure_rate(tg, device, measure) if measure is not None else None)
    if measure is not None:
        raise ConfigError(MEASURE_WITHOUT_DRY_RUN)
    cal = Calibrator(tg, out_dir, device=device, log=log, progress=progress)
    try:
        return cal.run()
    finally:
        cal.close()
