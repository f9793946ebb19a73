"""Calibration of the material parameters against laboratory targets (spec section 7,
after Tatone & Grasselli 2015): `warpfdem calibrate TARGETS.toml --out DIR`.

The steps, in the paper's order:

0. element size and loading rate are inputs of the targets file ([mesh], [test]); the
   convergence and quasi-static checks are optional (calibration.quasi_static_check runs
   the final UCS again at half the platen velocity and reports the change of the peak;
   the element-size convergence is a study of its own, studies/loading_rate shows how).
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
   at most calibration.max_rounds times.

Every search is bounded (calibration.max_evaluations per 1-D search, max_rounds for the
loops). Targets that cannot be met together are detected up front where the laboratory
values contradict each other (ConfigError naming them), and otherwise end the search with
status "conflict" and a message naming the target and the parameter bound that stopped it.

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
import json
import math
import os
import time
from dataclasses import dataclass, field, fields

import numpy as np

from . import config as configmod
from .lab.config import SCHEMA as LAB_SCHEMA
from .errors import ConfigError, WarpFDEMError
from .materials import Material
from .sweep import cluster as clustermod

REQUIRED = configmod.REQUIRED
_num = configmod.number
_int = configmod.integer
_bool = configmod.bool_check
_str = configmod.string

MATERIAL_KEYS = tuple(f.name for f in fields(Material))


def _batch_option(key, v):
    if v not in (True, False, "auto"):
        raise ConfigError(f"{key} = {v!r}: must be true, false or \"auto\" (batch on CUDA, processes on the CPU)")
    return v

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
    },
    "tolerances": {
        "youngs_modulus": (0.03, _num(0, 1, lo_open=True)),  # relative
        "poisson_ratio": (0.03, _num(0, 1, lo_open=True)),
        "ucs": (0.03, _num(0, 1, lo_open=True)),
        "bd_tensile_strength": (0.03, _num(0, 1, lo_open=True)),
        "biaxial": (0.07, _num(0, 1, lo_open=True)),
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
        "confining_time": (0.0, _num(0)),  # [s] biaxial confinement ramp (and hold); 0 = automatic
    },
    "mesh": {
        "element_size": (0.0, _num(0)),  # [m] 0 = min(W, D) / 20
        "seed": (1, _int(0)),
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
        "quasi_static_check": (False, _bool),
        "history_points": (200, _int(10)),
        "verify_pictures": (True, _bool),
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
    for key, v in out["bounds"].items():
        if v is None:
            continue
        if (not isinstance(v, list) or len(v) != 2 or
                not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v) or not v[0] < v[1]):
            raise ConfigError(f"bounds.{key} = {v!r}: must be [lo, hi] with lo < hi")
        out["bounds"][key] = [float(v[0]), float(v[1])]
    _check_conflicts(out)
    return out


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
            rn = ev(xn)
            if not math.isfinite(rn):
                return best(f"non-finite response at x = {xn:g}")
            if abs(rn) <= rtol:
                return best("", True)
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
        rn = ev(xn)
        if not math.isfinite(rn):
            return best(f"non-finite response at x = {xn:g}")
        if abs(rn) <= rtol:
            return best("", True)
        if rn < 0:
            a = (xn, rn)
        else:
            b = (xn, rn)
    return best(f"not converged in {max_evals} evaluations")


# ------------------------------------------------------------------ evaluations
def _run_batch(datas: list, out_dirs: list, keep: bool):
    """A step's independent runs side by side in one model (a Dask task); their LabResults."""
    from .lab import run_batch

    results = run_batch(datas, out_dirs=out_dirs)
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
    pin_gpu: on a Dask worker that shares its host's GPUs (no dask-cuda), the GPU of its index."""
    from .lab import run_lab

    device = None
    if pin_gpu:
        from .sweep.tasks import _pinned_device, _worker

        device = _pinned_device(data.get("solver", {}).get("device", "auto"), _worker()[1])
    r = run_lab(data, out_dir=out_dir, device=device)
    if not keep:
        _drop_bulk(out_dir)
    return r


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


def _rel(sim, target):
    return (sim - target) / target if (sim is not None and math.isfinite(sim)) else float("nan")


class Calibrator:
    """The calibration procedure on a validated targets table; `run()` returns the result dict."""

    def __init__(self, tg: dict, out_dir: str, device: str | None = None, log=None):
        self.tg = tg
        self.out = out_dir
        self.log = log or (lambda msg: None)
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
                    velocity_factor: float = 1.0) -> dict:
        sp, te = self.tg["specimens"], self.tg["test"]
        v = te["platen_velocity_bd"] if (kind == "bd" and te["platen_velocity_bd"] > 0) else te["platen_velocity"]
        test = dict(kind=kind, width=sp["ucs_width"], height=sp["ucs_height"], diameter=sp["bd_diameter"],
                    platen_velocity=v * velocity_factor, platen_friction_deg=te["platen_friction_deg"],
                    stop_after_peak=te["stop_after_peak"], max_axial_strain=te["max_axial_strain"])
        if kind == "biaxial":
            test.update(confining_pressure=confinement, confining_time=te["confining_time"])
        return dict(test=test, mesh=dict(element_size=self.h, seed=self.seed), material=dict(material),
                    solver=dict(self.solver),
                    output=dict(pictures=pictures, progress=False, snapshots=10 if pictures else 0,
                                history_points=self.tg["calibration"]["history_points"]))

    # -- simulations
    def simulate(self, step: str, jobs: list[tuple[str, dict, float]], keep=False, pictures=False, tag="",
                 velocity_factor=1.0) -> list[dict]:
        """Run lab tests [(kind, material, confinement)]: batched (self.batched()), in worker processes
        (calibration.workers > 1) or one after the other."""
        items = []
        for kind, mat, conf in jobs:
            n = len(self.sims) + len(items)
            name = f"{n:03d}_{step}_{kind}" + (f"_{conf / 1e6:g}MPa" if kind == "biaxial" else "") + tag
            d = os.path.join(self.out, "sims", name)
            items.append((kind, mat, conf, d, self.config_data(kind, mat, conf, pictures, velocity_factor)))
        workers = min(self.tg["calibration"]["workers"], len(items))
        if self.tg["calibration"]["executor"] == "dask":
            results = self._on_dask(items, keep, batched=len(items) > 1 and not pictures and self.batched())
        elif len(items) > 1 and not pictures and self.batched():
            from .lab import run_batch

            results = run_batch([it[4] for it in items], out_dirs=[it[3] for it in items])
        elif workers > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
                results = list(ex.map(_run_one, [it[4] for it in items], [it[3] for it in items],
                                      [keep] * len(items)))
        else:
            results = [_run_one(it[4], it[3], keep) for it in items]
        for (kind, mat, conf, d, _), r in zip(items, results):
            self.sims.append(dict(step=step, kind=kind, confinement=conf, dir=os.path.relpath(d, self.out),
                                  material=mat, result=r, wall=r.wall_seconds))
            self.log(f"  [{len(self.sims):3d}] {step:<11s} {kind:<7s}"
                     + (f" p={conf / 1e6:g} MPa" if kind == "biaxial" else "")
                     + f"  -> peak {r.peak_stress / 1e6:.3f} MPa"
                     + (f", BD {r.bts / 1e6:.3f} MPa" if kind == "bd" else "")
                     + f"  ({r.wall_seconds:.0f} s)")
        return results

    def _on_dask(self, items, keep: bool, batched: bool) -> list:
        """The runs as Dask tasks (one per run, or one for the batch) on the [cluster] of the targets file."""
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
        if batched:
            fut = client.submit(_run_batch, [it[4] for it in items], [it[3] for it in items], keep,
                                retries=DASK_RETRIES, pure=False)
            return fut.result()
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
        from .device import resolve_device

        return resolve_device(self.solver["device"]).is_cuda

    def _record(self, step, row):
        self.history.setdefault(step, []).append(row)

    # -- step 2: elastic
    def elastic_step(self):
        cal, tol = self.tg["calibration"], self.tg["tolerances"]
        E_t, nu_t = self.elastic_targets
        sp = self.tg["specimens"]

        def lin(E, nu):
            self.linear_solves += 1
            m = self.material(youngs_modulus=E, poisson_ratio=nu)
            E3, nu3, _, _ = linear_elastic_constants(m, sp["ucs_width"], sp["ucs_height"], self.h, self.seed,
                                                     self.solver["plane"])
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
        self.last_linear = (E3, nu3)
        self.log(f"elastic: input E {self.p['youngs_modulus'] / 1e9:.3f} GPa, nu {self.p['poisson_ratio']:.4f}"
                 f" -> linear E {E3 / 1e9:.3f} GPa, nu {nu3:.4f}")

    def _fail_if_unbracketed(self, r: RootResult, target: str, param: str):
        if not r.converged and r.message.startswith("cannot bracket"):
            lo, hi = self.bounds[param]
            raise CalibrationError(f"{target} cannot be reached with {param} in [{lo:g}, {hi:g}] "
                                   f"(best {r.value:g} at {param} = {r.x:g}; {r.message})")

    # -- step 3: tensile
    def tensile_step(self):
        cal, tol, t = self.tg["calibration"], self.tg["tolerances"], self.tg["targets"]

        def bd(ft):
            r = self.simulate("tensile", [("bd", self.material(tensile_strength=ft), 0.0)])[0]
            self._record("tensile", dict(tensile_strength=ft, mode1_energy=self.material(tensile_strength=ft)[
                "mode1_energy"], bd_sim=r.bts))
            self.last["bd_tensile_strength"] = r.bts
            return r.bts

        r = find_root(bd, t["bd_tensile_strength"], self.p["tensile_strength"], self.bounds["tensile_strength"],
                      rtol=tol["bd_tensile_strength"] / 2, max_evals=cal["max_evaluations"])
        self._fail_if_unbracketed(r, "targets.bd_tensile_strength", "tensile_strength")
        self.p["tensile_strength"] = r.x
        self.last["bd_tensile_strength"] = r.value
        self.log(f"tensile: f_t {r.x / 1e6:.3f} MPa -> BD {r.value / 1e6:.3f} MPa ({r.evaluations} runs)")
        return r

    # -- step 4: compressive
    def _ucs_search(self):
        cal, tol, t = self.tg["calibration"], self.tg["tolerances"], self.tg["targets"]

        def ucs(c):
            r = self.simulate("compressive", [("ucs", self.material(cohesion=c), 0.0)])[0]
            self._record("compressive", dict(cohesion=c, internal_friction_deg=self.p["internal_friction_deg"],
                                             ucs_sim=r.peak_stress, E_sim=r.youngs_modulus,
                                             nu_sim=r.poisson_ratio))
            self.last.update(ucs=r.peak_stress, youngs_modulus=r.youngs_modulus,
                             poisson_ratio=r.poisson_ratio)
            return r.peak_stress

        r = find_root(ucs, t["ucs"], self.p["cohesion"], self.bounds["cohesion"], rtol=tol["ucs"] / 2,
                      max_evals=cal["max_evaluations"])
        self._fail_if_unbracketed(r, "targets.ucs", "cohesion")
        self.p["cohesion"] = r.x
        # the summaries of the best point
        for row in self.history["compressive"][::-1]:
            if row.get("cohesion") == r.x and "ucs_sim" in row:
                self.last.update(ucs=row["ucs_sim"], youngs_modulus=row["E_sim"], poisson_ratio=row["nu_sim"])
                break
        self.log(f"compressive: c {r.x / 1e6:.3f} MPa -> UCS {r.value / 1e6:.3f} MPa ({r.evaluations} runs)")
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

        def slope(phi):
            mat = self.material(internal_friction_deg=phi, cohesion=c_for(phi))
            jobs = [("ucs", mat, 0.0)] + [("biaxial", mat, b["confining_pressure"]) for b in t["biaxial"]]
            res = self.simulate("compressive", jobs)
            peaks = [dict(confining_pressure=b["confining_pressure"], peak=r.peak_stress)
                     for b, r in zip(t["biaxial"], res[1:])]
            k = envelope_slope(res[0].peak_stress, peaks)
            self._record("compressive", dict(cohesion=c_for(phi), internal_friction_deg=phi,
                                             ucs_sim=res[0].peak_stress, biaxial_sim=[p["peak"] for p in peaks],
                                             slope_sim=k, slope_target=target_slope))
            return k

        r = find_root(slope, target_slope, phi0, self.bounds["internal_friction_deg"],
                      rtol=tol["biaxial"] / 2, max_evals=max(3, cal["max_evaluations"] // 2), proportional=False)
        self._fail_if_unbracketed(r, "the slope of the targets.biaxial envelope", "internal_friction_deg")
        self.p["internal_friction_deg"] = r.x
        self.p["cohesion"] = c_for(r.x)
        self.log(f"compressive: phi_i {r.x:.2f} deg -> envelope slope {r.value:.3f} (target {target_slope:.3f})")
        return r

    def compressive_step(self):
        self._ucs_search()
        if self.tg["targets"]["biaxial"]:
            tol = self.tg["tolerances"]["ucs"]
            for _ in range(self.tg["calibration"]["max_rounds"]):
                self._phi_search()
                r = self._ucs_search()
                if abs(r.value / self.tg["targets"]["ucs"] - 1) <= tol and r.evaluations <= 1:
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
        return dict(table=table, ucs=u, bd=bdr, biaxial=res[2:], sims=sims, pattern_ok=pattern_ok,
                    central_share=share)

    # -- the procedure
    def run(self) -> dict:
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
                    E3, nu3 = self.last_linear
                    self.elastic_targets[0] *= self.tg["targets"]["youngs_modulus"] / ver["ucs"].youngs_modulus
                    self.elastic_targets[1] *= self.tg["targets"]["poisson_ratio"] / ver["ucs"].poisson_ratio
                    self.elastic_step()
                if "bd_tensile_strength" in bad or bad & {"youngs_modulus", "poisson_ratio"}:
                    self.tensile_step()
                if bad & {"ucs", "biaxial", "youngs_modulus", "poisson_ratio"}:
                    self.compressive_step()
        except CalibrationError as exc:
            status, message = "conflict", str(exc)
        if cal["quasi_static_check"] and ver is not None:
            half = self.simulate("verify", [("ucs", self.material(), 0.0)], tag="_halfrate", velocity_factor=0.5)[0]
            qs = _rel(half.peak_stress, ver["ucs"].peak_stress)
            ver["quasi_static_change"] = qs
        wall = time.perf_counter() - self.t0
        result = dict(status=status, message=message, material=self.material(), verification=ver,
                      simulations=len(self.sims), linear_solves=self.linear_solves, wall_seconds=wall,
                      history=self.history, element_size=self.h, characteristic_length=self.l_ch)
        write_calibrated_toml(os.path.join(self.out, "calibrated.toml"), self)
        write_report(os.path.join(self.out, "report.md"), self, result)
        with open(os.path.join(self.out, "calibration.json"), "w") as f:
            json.dump(_json_safe(dict(result, sims=[{k: v for k, v in s.items()} for s in self.sims])), f, indent=1)
        return result


def _json_safe(x):
    from .lab.result import json_safe

    return json_safe(x)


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
    lines = ["# Calibrated by `warpfdem calibrate` (see report.md). Switch test.kind to \"bd\" or \"biaxial\"",
             "# (with test.confining_pressure) for the other laboratory tests."]
    for section in ("test", "mesh", "material", "solver", "output"):
        lines.append(f"\n[{section}]")
        for k, v in data[section].items():
            lines.append(f"{k} = {_toml_value(v)}")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    from .lab import load_config

    load_config(path)  # what we wrote must load


def write_report(path: str, cal: Calibrator, res: dict):
    L = ["# Calibration report", ""]
    L.append(f"Status: **{res['status']}**" + (f" - {res['message']}" if res["message"] else ""))
    L.append("")
    L.append(f"Simulations: {res['simulations']} dynamic runs + {res['linear_solves']} linear static solves; "
             f"total wall time {res['wall_seconds']:.0f} s; element size {cal.h * 1e3:g} mm; "
             f"device {cal.solver['device']}, {cal.solver['precision']}, plane {cal.solver['plane']}.")
    L.append("")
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
    L += ["## Simulations", "", "| # | step | test | wall [s] | peak [MPa] | dir |", "|---|---|---|---|---|---|"]
    for i, s in enumerate(cal.sims):
        L.append(f"| {i} | {s['step']} | {s['kind']}" + (f" {s['confinement'] / 1e6:g} MPa" if s['kind'] == 'biaxial' else "")
                 + f" | {s['wall']:.1f} | {s['result'].peak_stress / 1e6:.3f} | `{s['dir']}` |")
    with open(path, "w") as f:
        f.write("\n".join(L) + "\n")


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, list):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, float):
        return f"{v:.5g}"
    return str(v)


def calibrate(targets_path: str, out_dir: str, device: str | None = None, log=None, data: dict | None = None) -> dict:
    """`warpfdem calibrate`: read the targets, run the procedure, write calibrated.toml and report.md."""
    tg = load_targets(targets_path, data)
    cal = Calibrator(tg, out_dir, device=device, log=log)
    try:
        return cal.run()
    finally:
        cal.close()
